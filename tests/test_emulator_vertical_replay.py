"""The emulator against real SITL climbs and descents, per autopilot and setpoint form.

tests/data/sitl-{px4,ardupilot}-vertical.npz were recorded from one PX4 SIH (booted with
vehicles/px4-sih.params, kept in the file) and one ArduCopter SITL vehicle with
``benchmarks/sitl_record.py --autopilot px4|ardupilot --programme vertical`` (2026-12-25,
10:51-11:03 UTC): climbs and descents of 2-3 m alone and during horizontal legs, in each form
the station sends (3072, 3079, 3135), replayed as tests/test_emulator_step_replay.py does.

The level step recordings had hidden two defects of the vertical model (issue 28), fixed in
structure and checked here: the climb/descent speed limits were an airframe cap, while PX4
limits its velocity setpoint and ArduPilot only its position correction (ArduCopter descended
at 2.03 m/s with a 1.5 m/s WPNAV_SPEED_DN when the setpoint's feed-forward asked 1.86 m/s);
and the vertical channel shared the horizontal channel's delay and lag, while collective thrust
answers without the tilt's delay (PX4 SIH: 1.7 m/s of a 2 m/s climb step within 0.24 s).

Tolerances: per autopilot and form the worst segment measured plus 20 %, rounded up to the
centimetre (measured 11:20 UTC, velocity m/s / position m: px4 pva 0.454/0.235, vel_accel
0.378/0.617, accel 0.144/0.122; ardupilot pva 0.199/0.177, vel_accel 0.088/0.099, accel
0.140/0.160); the vertical channel's rms likewise (px4 0.073/0.082/0.051, ardupilot
0.089/0.054/0.057 m/s for pva/vel_accel/accel).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from sim_bridge import step_replay
from sim_bridge.models import get_model

DATA = Path(__file__).parent / "data"
AUTOPILOTS = ("px4", "ardupilot")
TOLERANCE = {
    ("px4", "pos_vel_accel"): (0.55, 0.29),
    ("px4", "vel_accel"): (0.46, 0.75),
    ("px4", "accel"): (0.18, 0.15),
    ("ardupilot", "pos_vel_accel"): (0.24, 0.22),
    ("ardupilot", "vel_accel"): (0.11, 0.12),
    ("ardupilot", "accel"): (0.17, 0.20),
}
#: The D channel's velocity rms bound per autopilot and form (m/s).
VERTICAL_RMS = {
    ("px4", "pos_vel_accel"): 0.09, ("px4", "vel_accel"): 0.10, ("px4", "accel"): 0.07,
    ("ardupilot", "pos_vel_accel"): 0.11, ("ardupilot", "vel_accel"): 0.07,
    ("ardupilot", "accel"): 0.07,
}


@pytest.fixture(scope="module")
def recs() -> dict[str, step_replay.StepRecording]:
    return {p: step_replay.load(DATA / f"sitl-{p}-vertical.npz") for p in AUTOPILOTS}


@pytest.mark.parametrize(("autopilot", "form"), sorted(TOLERANCE))
def test_calibrated_personality_reproduces_the_recorded_climbs(recs, autopilot: str,
                                                               form: str) -> None:
    rec = recs[autopilot]
    r = step_replay.replay(rec.model(), rec, form)
    errs = step_replay.segment_errors(rec, r)
    tol_v, tol_p = TOLERANCE[(autopilot, form)]
    print(f"\n{autopilot} {form} (tolerance {tol_v} m/s, {tol_p} m)\n{step_replay.table(errs)}")
    assert len(errs) == len(rec.form_segments(form)) >= 9
    bad = [(e.name, round(e.vel_rms_mps, 3), round(e.pos_rms_m, 3)) for e in errs
           if not (e.vel_rms_mps <= tol_v and e.pos_rms_m <= tol_p)]
    assert not bad, f"{autopilot} {form}: segments over ({tol_v} m/s, {tol_p} m): {bad}"
    vz = step_replay.channel_errors(rec, r)["D"][0]
    assert vz <= VERTICAL_RMS[(autopilot, form)], vz
    # The ideal double integrator does measurably worse where the vehicle moves (mean
    # velocity rms over the segments that are not settles; measured 1.8x (px4 vel_accel) to
    # 7x (px4 accel)).
    ideal = step_replay.segment_errors(rec, step_replay.replay(rec.model("ideal"), rec, form))
    mean = np.mean([e.vel_rms_mps for e in errs if "settle" not in e.name])
    assert np.mean([e.vel_rms_mps for e in ideal if "settle" not in e.name]) > 1.5 * mean


def test_the_recordings_climb_and_descend_in_every_form(recs) -> None:
    for autopilot, rec in recs.items():
        assert set(rec.sp_mask.tolist()) == {3072, 3079, 3135}, autopilot
        assert 0.019 <= float(np.median(np.diff(rec.sp_t))) <= 0.021
        assert rec.pos.dtype == np.float64 and len(rec.t_s) > 25 * 120
        forms = np.array([rec.segments[k].split(":")[0] for k in rec.sp_seg])
        for form in step_replay.FORMS:
            sel = forms == form
            vz = rec.sp_vel[sel, 2] if form != "accel" else rec.sp_acc[sel, 2]
            assert vz.min() < -0.9 and vz.max() > 0.9, (autopilot, form)   # up and down
            # ... with a horizontal component in some of them
            both = (np.abs(rec.sp_vel[sel, 2]) + np.abs(rec.sp_acc[sel, 2]) > 0.5) & (
                np.linalg.norm(rec.sp_vel[sel, :2], axis=1)
                + np.linalg.norm(rec.sp_acc[sel, :2], axis=1) > 1.0)
            assert both.any(), (autopilot, form)
        # The vehicle really climbed 2.5 m and more, at 2 m/s and more.
        assert np.ptp(rec.ref_pos[:, 2]) >= 2.5 and rec.ref_vel[:, 2].min() <= -2.0, autopilot


def test_ardupilot_descends_faster_than_its_correction_limit(recs) -> None:
    # WPNAV_SPEED_DN bounds the position correction only: the recorded descent of a 3 m
    # min-jerk move (feed-forward peak 1.86 m/s) reached 2.03 m/s; the emulator follows it
    # now (it was capped at max_speed_down_mps 1.5 by the airframe).
    rec = recs["ardupilot"]
    model = rec.model()
    r = step_replay.replay(model, rec, "pos_vel_accel")
    seg = rec.segments.index("pos_vel_accel:vpva_mjDown3")
    sel = r.segment == seg
    assert rec.ref_vel[r.rows[sel], 2].max() > model.max_speed_down_mps + 0.3
    assert r.vel[sel, 2].max() > model.max_speed_down_mps + 0.3
    # The ideal family keeps its airframe cap.
    ideal = step_replay.replay(rec.model("ideal"), rec, "pos_vel_accel")
    assert ideal.vel[:, 2].max() <= get_model("ardupilot", "ideal").max_speed_down_mps + 1e-9


def test_px4_vertical_channel_needs_its_own_lag(recs) -> None:
    # With the horizontal delay and lag on the vertical channel (the old structure) PX4's
    # vertical rms is more than twice as large (measured 0.19 vs 0.069 m/s, mean of the forms).
    rec = recs["px4"]
    shared = rec.model().replace(delay_z_s=-1.0, tau_z_s=-1.0)

    def vz(model) -> float:
        return float(np.mean([step_replay.channel_errors(
            rec, step_replay.replay(model, rec, f))["D"][0] for f in step_replay.FORMS]))

    assert vz(shared) > 2.0 * vz(rec.model())


def test_px4_replay_flies_the_gains_it_booted_with(recs) -> None:
    # The recording keeps PX4's boot parameters (vehicles/px4-sih.params: MPC_XY_P 2,
    # MPC_Z_VEL_P_ACC 8, ...) and the replay flies them as the PX4 personality does
    # (GAIN_PARAMS, the vertical gains included); with the stock gains the 3-D velocity rms
    # is about twice as large (measured pva 0.41 vs 0.19, vel_accel 0.28 vs 0.14 m/s).
    rec = recs["px4"]
    assert rec.params["MPC_Z_VEL_P_ACC"] == 8.0 and rec.model().vel_p_z == 8.0
    assert rec.model().pos_p_z == 1.5 and rec.model().pos_p_xy == 2.0
    stock = get_model("px4")

    def norm(model, form: str) -> float:
        ch = step_replay.channel_errors(rec, step_replay.replay(model, rec, form))
        return float(np.sqrt(sum(v[0] ** 2 for v in ch.values())))

    for form in ("pos_vel_accel", "vel_accel"):
        assert norm(stock, form) > 1.5 * norm(rec.model(), form), form


def test_the_cli_prints_the_channels(capsys) -> None:
    assert step_replay.main(["--channels", str(DATA / "sitl-ardupilot-vertical.npz")]) == 0
    out = capsys.readouterr().out
    assert "== ardupilot (sitl-ardupilot-vertical.npz)" in out
    for form in step_replay.FORMS:
        assert form in out


def test_ardupilot_fast_descents_pass_the_speed_limits_in_both_forms() -> None:
    # tests/data/sitl-ardupilot-fast-vertical.npz (benchmarks/sitl_record.py --autopilot
    # ardupilot --programme fast-vertical, 11:55 UTC): a 2.5 m/s descent ramp (3072) and a
    # 2.5 m/s descent velocity step (3079). ArduCopter reached 2.83 and 2.37 m/s (its
    # WPNAV_SPEED_DN is 1.5); the emulator 2.30 / 2.23 (1.50 / 1.50 with the old airframe cap),
    # and its vertical rms is 0.586 / 0.266 m/s (0.677 / 0.430 before).
    rec = step_replay.load(DATA / "sitl-ardupilot-fast-vertical.npz")
    model = rec.model()
    bound = {"pos_vel_accel": 0.65, "vel_accel": 0.32}
    for form, seg in (("pos_vel_accel", "fpva_rampDown2.5"), ("vel_accel", "fva_vDown2.5_stop")):
        r = step_replay.replay(model, rec, form)
        sel = r.segment == rec.segments.index(f"{form}:{seg}")
        assert rec.ref_vel[r.rows[sel], 2].max() > 2.2
        assert r.vel[sel, 2].max() > 2.0, (form, r.vel[sel, 2].max())
        assert step_replay.channel_errors(rec, r)["D"][0] <= bound[form]
