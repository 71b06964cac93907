"""The emulator against real SITL step responses, per autopilot and setpoint form.

tests/data/sitl-{px4,ardupilot}-steps{,-run2}.npz were recorded from one PX4 SIH and one
ArduCopter SITL vehicle, twice each, with ``benchmarks/sitl_record.py --autopilot
px4|ardupilot`` (2026-12-17, 07:34-07:52 UTC): step
programmes in each form the station sends -- position + velocity + acceleration (3072),
velocity + acceleration (3079), acceleration only (3135) -- streamed at 50 Hz with pymavlink.
Each form's part is replayed continuously through the calibrated personality
(sim_bridge/step_replay.py has the protocol); every segment's rms velocity error, and in the
position form its rms position error, must stay within the tolerance below. PX4 is compared
with SIH's ground truth, its recorded EKF error injected (it flew on its estimate).

The tolerances (docs/emulator-models.md, "Step recordings"): per autopilot and form, the worst
segment measured over both runs plus 20 %, rounded up to the centimetre. Two runs because SITL
does not repeat itself exactly: PX4 SIH's worst acceleration-form segment was 0.12 m/s in one
run and 0.22 m/s in the other (its hover-thrust trim, vertical, differs per run), ArduCopter's
differ by < 0.01 m/s. The ideal model fails every one of them. The PX4 calibration was refitted
with run 1 (and the older reference); run 2 was not used by the fit.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from sim_bridge import step_replay
from sim_bridge.models import get_model

DATA = Path(__file__).parent / "data"
AUTOPILOTS = ("px4", "ardupilot")
RUNS = ("", "-run2")
#: Per autopilot and form: (velocity rms m/s, position rms m) per segment. The position bound
#: of the velocity and acceleration forms is on the displacement within the segment.
#: Measured worst (run 1 / run 2), velocity m/s and position m:
#: px4 pva 0.075/0.066, 0.139/0.046; vel_accel 0.157/0.099, 0.274/0.156; accel 0.124/0.224,
#: 0.145/0.242; ardupilot pva 0.183/0.177, 0.132/0.124; vel_accel 0.044/0.046, 0.073/0.083;
#: accel 0.050/0.052, 0.153/0.158.
TOLERANCE = {
    ("px4", "pos_vel_accel"): (0.10, 0.17),
    ("px4", "vel_accel"): (0.19, 0.33),
    ("px4", "accel"): (0.27, 0.30),
    ("ardupilot", "pos_vel_accel"): (0.22, 0.16),
    ("ardupilot", "vel_accel"): (0.06, 0.10),
    ("ardupilot", "accel"): (0.07, 0.19),
}
CASES = [(p, f, r) for (p, f) in sorted(TOLERANCE) for r in RUNS]


@pytest.fixture(scope="module")
def recs() -> dict[str, step_replay.StepRecording]:
    return {p + r: step_replay.load(DATA / f"sitl-{p}-steps{r}.npz")
            for p in AUTOPILOTS for r in RUNS}


def errors(rec: step_replay.StepRecording, form: str, kind: str
           ) -> list[step_replay.SegmentError]:
    return step_replay.segment_errors(rec, step_replay.replay(get_model(rec.autopilot, kind),
                                                              rec, form))


@pytest.mark.parametrize(("autopilot", "form", "run"), CASES)
def test_calibrated_personality_reproduces_the_recorded_steps(recs, autopilot: str, form: str,
                                                              run: str) -> None:
    rec = recs[autopilot + run]
    tol_v, tol_p = TOLERANCE[(autopilot, form)]
    errs = errors(rec, form, "calibrated")
    print(f"\n{autopilot} {form} (tolerance {tol_v} m/s, {tol_p} m)\n{step_replay.table(errs)}")
    assert len(errs) == len(rec.form_segments(form)) >= 7
    bad = [(e.name, round(e.vel_rms_mps, 3), round(e.pos_rms_m, 3)) for e in errs
           if not (e.vel_rms_mps <= tol_v and e.pos_rms_m <= tol_p)]
    assert not bad, f"{autopilot} {form}: segments over ({tol_v} m/s, {tol_p} m): {bad}"


@pytest.mark.parametrize(("autopilot", "form", "run"), CASES)
def test_the_ideal_model_is_measurably_worse(recs, autopilot: str, form: str, run: str) -> None:
    # Where the segment moves the vehicle (not the settles), the ideal double integrator's
    # velocity error is at least twice the calibrated one's on average (measured 3.0-12.5x),
    # and its worst segment fails the tolerance (measured 0.38-1.68 m/s).
    rec = recs[autopilot + run]
    cal = [e.vel_rms_mps for e in errors(rec, form, "calibrated") if "settle" not in e.name]
    ideal = [e.vel_rms_mps for e in errors(rec, form, "ideal") if "settle" not in e.name]
    assert np.mean(ideal) >= 2.0 * np.mean(cal), (np.mean(ideal), np.mean(cal))
    assert max(ideal) > TOLERANCE[(autopilot, form)][0]


@pytest.mark.parametrize("autopilot", AUTOPILOTS)
@pytest.mark.parametrize("run", RUNS)
def test_the_recordings_hold_every_form_at_flight_scale(recs, autopilot: str, run: str) -> None:
    rec = recs[autopilot + run]
    assert set(rec.sp_mask.tolist()) == {3072, 3079, 3135}
    # The station's 50 Hz stream, and the vehicle's samples at 25 Hz over ~2 minutes.
    assert 0.019 <= float(np.median(np.diff(rec.sp_t))) <= 0.021
    assert len(rec.t_s) > 25 * 100
    forms = np.array([rec.segments[k].split(":")[0] for k in rec.sp_seg])
    speed = np.linalg.norm(rec.sp_vel[:, :2], axis=1)
    accel = np.linalg.norm(rec.sp_acc[:, :2], axis=1)
    pva = rec.sp_pos[forms == "pos_vel_accel", :2]
    assert np.ptp(pva, axis=0).max() >= 4.0                         # metres
    assert speed[forms == "vel_accel"].max() >= 3.0                   # 1-3 m/s steps
    assert 2.0 <= accel[forms == "accel"].max() <= 2.01               # 1-2 m/s^2 pulses
    # ... and the vehicle really moved like that (its response, not just the commands; PX4
    # SIH reached 2.46 m/s of the 3 m/s step within its 3 s, against its 1 /s drag).
    v = np.linalg.norm(rec.ref_vel[:, :2], axis=1)
    assert v.max() >= 2.0
    if autopilot == "px4":
        assert rec.truth_pos is not None and rec.thrust_err is not None


def test_px4_replay_needs_the_recorded_estimator_error(recs) -> None:
    # Without PX4's recorded EKF error the emulator's truth cannot follow SIH's truth: the
    # controller zeroed its estimate, not its truth (measured on run 1: pva 0.22-0.39 m/s and
    # 0.68-1.20 m per segment; with the error injected 0.035-0.075 m/s, 0.016-0.139 m).
    rec = recs["px4"]
    model = get_model("px4", "calibrated")
    with_err = step_replay.segment_errors(rec, step_replay.replay(model, rec, "pos_vel_accel"))
    env = step_replay.replay_env(rec, inject_estimator_error=False)
    without = step_replay.segment_errors(rec, step_replay.replay(model, rec, "pos_vel_accel",
                                                                 env))
    assert np.mean([e.pos_rms_m for e in without]) > 3 * np.mean([e.pos_rms_m
                                                                  for e in with_err])


def test_a_file_that_is_not_a_step_recording_is_a_clear_error(tmp_path) -> None:
    bad = tmp_path / "chevron.npz"
    np.savez(bad, times_s=np.zeros(3))
    with pytest.raises(ValueError, match=r"chevron.npz: not a step recording \(missing sp_t_s"):
        step_replay.load(bad)
    assert step_replay.main([str(tmp_path / "absent.npz")]) == 2


def test_the_cli_prints_each_form(capsys) -> None:
    assert step_replay.main([str(DATA / "sitl-ardupilot-steps.npz")]) == 0
    out = capsys.readouterr().out
    for form in step_replay.FORMS:
        assert f"== ardupilot {form}" in out
    assert "pva_jumpHome" in out and "acc_E-2_brake" in out
