"""The emulator against a real closed-loop flight: the setpoints the station sent to five
ArduCopter SITL instances (vehicles/chevron.yaml, benchmarks/sitl_flight.py, 2026-12-17) are
replayed through the ArduPilot personality and its positions compared with SITL's.

tests/data/sitl-ardupilot-chevron.npz was made with
``python -m sim_bridge.flight_replay <sitl_flight output>/sitl1-log.npz --export ...``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from sim_bridge import flight_replay
from sim_bridge.models import get_model

DATA = Path(__file__).parent / "data" / "sitl-ardupilot-chevron.npz"
#: Per vehicle, rms of |emulated − recorded| horizontal position over the flight.
TOLERANCE_M = 0.08


@pytest.fixture(scope="module")
def rec() -> flight_replay.FlightRecording:
    return flight_replay.load(DATA)


def test_ardupilot_personality_predicts_the_sitl_formation_flight(rec) -> None:
    rms = flight_replay.position_rms(get_model("ardupilot", "calibrated"), rec)
    print("\nemulated vs ArduCopter SITL, horizontal position rms per vehicle (m):",
          [round(r, 3) for r in rms])
    assert rec.n == 5 and len(rec.t_s) > 5000   # the whole 190 s flight at 50 Hz
    assert max(rms) <= TOLERANCE_M, rms


def test_the_flight_replay_tells_models_apart(rec) -> None:
    calibrated = flight_replay.position_rms(get_model("ardupilot", "calibrated"), rec)
    ideal = flight_replay.position_rms(get_model("ardupilot", "ideal"), rec)
    # The ideal double integrator tracks its setpoints too well: SITL does not.
    assert np.mean(ideal) > 1.3 * np.mean(calibrated), (ideal, calibrated)


def test_a_log_without_setpoints_is_a_clear_error(tmp_path) -> None:
    bad = tmp_path / "old-log.npz"
    np.savez(bad, times_s=np.zeros(3), positions_m=np.zeros((3, 1, 3)))
    with pytest.raises(ValueError, match=r"old-log.npz: not a flight log with setpoints "
                                         r"\(missing velocities_mps"):
        flight_replay.load(bad)
