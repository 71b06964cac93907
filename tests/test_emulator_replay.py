"""Replay of the recorded PX4 SIH / ArduCopter SITL step responses through the emulator.

What is compared (see sim_bridge/fit.py for the protocol): the whole recorded setpoint
sequence (settle + segments a-g, 59 s) is replayed continuously through ``step()`` from the
first row's state, each row's command held until the next row; per segment, the rms over its
rows of the 3-D velocity error norm |v_emulator - v_recorded| must be <= 0.10 m/s
(ArduPilot, against its LOCAL_POSITION_NED) and <= 0.25 m/s (PX4, against SIH ground truth,
with the recorded EKF error injected as the estimate the autopilot flew on).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from sim_bridge import fit
from sim_bridge.models import get_model
from sim_bridge.physics import DEFAULT_ENV


def reference_dir() -> Path:
    for d in (Path("/work/shared/reference"),
              Path(__file__).resolve().parents[1].parent / "shared" / "reference"):
        if (d / fit.FILES["px4"]).is_file():
            return d
    pytest.fail("shared/reference not found at /work/shared/reference or "
                "<repo>/../shared/reference (CI copies shared/ beside the clone)")


@pytest.fixture(scope="module")
def ref() -> Path:
    return reference_dir()


@pytest.mark.parametrize("personality", ["ardupilot", "px4"])
def test_calibrated_model_reproduces_recorded_velocity(personality: str, ref: Path) -> None:
    rec = fit.load_reference(personality, ref)
    env = fit.replay_env(personality, ref)
    tol = fit.TOLERANCE_MPS[personality]
    sim, _ = fit.replay(get_model(personality, "calibrated"), rec, env)
    rms = fit.segment_rms(rec, sim)
    assert len(rms) == 20
    table = fit.rms_table(rec, sim, tol)
    print(f"\n{personality} calibrated, per-segment velocity rms (tolerance {tol} m/s)\n{table}")
    bad = {k: round(v, 3) for k, v in rms.items() if not v <= tol}
    assert not bad, f"{personality}: segments over {tol} m/s: {bad}\n{table}"


@pytest.mark.parametrize("personality", ["ardupilot", "px4"])
def test_ideal_model_does_not_pass_the_replay(personality: str, ref: Path) -> None:
    # The replay must be able to tell models apart: the ideal double integrator fails it.
    rec = fit.load_reference(personality, ref)
    sim, _ = fit.replay(get_model(personality, "ideal"), rec, fit.replay_env(personality, ref))
    rms = fit.segment_rms(rec, sim)
    assert max(rms.values()) > 2 * fit.TOLERANCE_MPS[personality]


def test_px4_without_the_recorded_estimator_error(ref: Path) -> None:
    # Documented, not a target: without the EKF error the emulator's truth differs from SIH's
    # truth by the EKF error itself in the velocity holds (the controller zeroes the estimate).
    rec = fit.load_reference("px4", ref)
    est = fit.load_reference("px4", ref, estimate=True)
    sim, _ = fit.replay(get_model("px4", "calibrated"), rec, DEFAULT_ENV)
    ekf_rms = float(np.sqrt(np.mean(np.sum((est.vel - rec.vel) ** 2, axis=1))))
    print(f"\npx4 vs ground truth, no EKF error injected:\n{fit.rms_table(rec, sim)}")
    print(f"EKF estimate vs ground truth, rms |dv| over the recording: {ekf_rms:.3f} m/s")
    print(f"\npx4 vs LOCAL_POSITION_NED estimate, no EKF error injected:\n"
          f"{fit.rms_table(est, sim)}")
    assert 0.3 < ekf_rms < 0.6


def test_fit_cli_evaluates_and_names_a_missing_reference(ref: Path, tmp_path: Path,
                                                         capsys: pytest.CaptureFixture) -> None:
    # --maxiter 0: no optimisation (no scipy), just the table of the current calibration.
    assert fit.main(["--reference", str(ref), "--only", "px4", "--maxiter", "0",
                     "--no-write"]) == 0
    out = capsys.readouterr().out
    assert "px4: per-segment velocity rms error" in out and "c_accDown_1" in out
    assert "FAIL" not in out
    assert fit.main(["--reference", str(tmp_path), "--no-write"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"sim_bridge.fit: error: {tmp_path / fit.FILES['ardupilot']}: not found"]


def test_ardupilot_replay_attitude_matches(ref: Path) -> None:
    # ATTITUDE is derived from the rotor acceleration and the yaw: per-segment mean roll and
    # pitch of the replay against the recorded ATTITUDE (body angles of a yawing vehicle).
    from sim_bridge.physics import attitude

    rec = fit.load_reference("ardupilot", ref)
    _, states = fit.replay(get_model("ardupilot", "calibrated"), rec)
    att = np.degrees(np.array([attitude(s)[:2] for s in states]))
    labels = np.array(rec.segment)
    worst = {name: float(np.abs(att[labels == name].mean(axis=0)
                                - np.degrees(rec.att[labels == name, :2]).mean(axis=0)).max())
             for name in rec.segment_names()}
    assert max(worst.values()) <= 1.5, worst


def test_fit_does_not_make_the_calibration_worse(ref: Path) -> None:
    # The optimiser path of sim_bridge.fit (scipy, fit-time only) on a short budget: starting
    # from the shipped calibration, the returned model is at least as good.
    pytest.importorskip("scipy")
    start = get_model("ardupilot", "calibrated")
    rec = fit.load_reference("ardupilot", ref)
    before = fit.segment_rms(rec, fit.replay(start, rec)[0])
    model, after = fit.fit("ardupilot", ref, start=start, maxiter=12, log=lambda _m: None)
    cost = lambda r: float(np.mean(np.square(list(r.values()))))  # noqa: E731
    assert cost(after) <= cost(before) + 1e-12
    assert model.family == "ardupilot"


@pytest.mark.parametrize("personality", ["ardupilot", "px4"])
def test_replay_holds_at_a_finer_physics_rate(personality: str, ref: Path) -> None:
    # sim-bridge steps the physics at 100 Hz (and faster with --physics-hz); the fit used the
    # recording's ~50 Hz rows. Sub-stepping at 200 Hz must still meet the tolerance.
    rec = fit.load_reference(personality, ref)
    model = get_model(personality, "calibrated").replace(max_substep_s=0.005)
    sim, _ = fit.replay(model, rec, fit.replay_env(personality, ref))
    rms = fit.segment_rms(rec, sim)
    assert max(rms.values()) <= fit.TOLERANCE_MPS[personality], fit.rms_table(
        rec, sim, fit.TOLERANCE_MPS[personality])
