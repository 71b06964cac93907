"""Replay recorded SITL step responses to the station's three setpoint forms.

    python -m sim_bridge.step_replay [NPZ ...] [--channels] [--no-estimator-error]

``NPZ`` is a recording made by ``benchmarks/sitl_record.py`` (default: the two in
``tests/data/``, ``sitl-px4-steps.npz`` and ``sitl-ardupilot-steps.npz``): one real vehicle
flown through step programmes in each form the station can send -- position + velocity +
acceleration (mask 3072), velocity + acceleration (3079), acceleration only (3135) -- with
every setpoint as sent (on the vehicle's clock) and the vehicle's response at 25 Hz.

Protocol (shared with tests/test_emulator_step_replay.py): each form's part is replayed
continuously through :func:`sim_bridge.physics.step`, from the recorded state at its first
row, every setpoint held from its arrival until the next one. Compared per segment with the
recorded response: the rms over the segment's rows of the 3-D velocity error norm, and of the
3-D position error norm -- absolute for the position form (the position is commanded), and
relative to the segment's first row for the velocity and acceleration forms (their position is
the integral of everything before; the segment's own displacement is what it adds).

The reference is LOCAL_POSITION_NED for ArduCopter (its estimate tracks its truth within
centimetres) and SIH's ground truth for PX4, whose EKF is off by ~0.4 m / 0.3 m/s: as in
:mod:`sim_bridge.fit`, PX4's recorded estimator error (estimate minus truth, and the tilt error
of its attitude estimate) is injected as ``Environment.estimator_error`` because PX4 flew on
its estimate. Nothing of the ground station is imported.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sim_bridge.models import ResponseModel, get_model
from sim_bridge.physics import DEFAULT_ENV, Command, Environment, initial_state, step

DATA = Path(__file__).resolve().parents[1] / "tests" / "data"
FORM_OF_MASK = {3072: "pos_vel_accel", 3079: "vel_accel", 3135: "accel"}
FORMS = tuple(FORM_OF_MASK.values())
KEYS = ("sp_t_s", "sp_mask", "sp_pos_ned_m", "sp_vel_ned_mps", "sp_acc_ned_mps2", "sp_segment",
        "segments", "t_s", "pos_ned_m", "vel_ned_mps", "autopilot")


@dataclass(frozen=True)
class StepRecording:
    """A ``sitl_record.py`` export: setpoints ``(m,)``/``(m, 3)``, samples ``(k,)``/``(k, 3)``,
    NED, s on the vehicle's clock from the first setpoint."""

    source: Path
    autopilot: str
    segments: tuple[str, ...]      # "form:name", indexed by sp_segment
    sp_t: np.ndarray
    sp_mask: np.ndarray
    sp_pos: np.ndarray
    sp_vel: np.ndarray
    sp_acc: np.ndarray
    sp_seg: np.ndarray
    t_s: np.ndarray
    pos: np.ndarray                # LOCAL_POSITION_NED (the autopilot's estimate)
    vel: np.ndarray
    truth_pos: np.ndarray | None   # PX4 SIH ground truth
    truth_vel: np.ndarray | None
    thrust_err: np.ndarray | None
    made_by: str
    params: dict[str, float] = dataclasses.field(default_factory=dict)  # what it booted with

    def model(self, kind: str = "calibrated") -> ResponseModel:
        """The personality's model as the vehicle flew: for PX4 the loop gains it booted with
        (``params``, as the PX4 personality applies them: GAIN_PARAMS)."""
        m = get_model(self.autopilot, kind)
        if self.autopilot == "px4" and kind == "calibrated":
            from sim_bridge.autopilot.px4 import GAIN_PARAMS
            m = m.replace(**{f: self.params[n] for n, f in GAIN_PARAMS.items()
                             if n in self.params})
        return m

    @property
    def ref_pos(self) -> np.ndarray:
        return self.pos if self.truth_pos is None else self.truth_pos

    @property
    def ref_vel(self) -> np.ndarray:
        return self.vel if self.truth_vel is None else self.truth_vel

    def row_segment(self) -> np.ndarray:
        """(k,) the segment in force at each sample row (the last setpoint sent before it)."""
        j = np.searchsorted(self.sp_t, self.t_s, side="right") - 1
        return self.sp_seg[np.clip(j, 0, len(self.sp_t) - 1)]

    def form_segments(self, form: str) -> list[int]:
        return [i for i, s in enumerate(self.segments) if s.split(":")[0] == form]


def load(path: Path) -> StepRecording:
    """Read one recording; a ``ValueError`` naming the file and the missing key otherwise."""
    try:
        d = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: cannot read ({exc})") from exc
    with d:
        missing = [k for k in KEYS if k not in d.files]
        if missing:
            raise ValueError(f"{path}: not a step recording (missing {', '.join(missing)})")
        f64 = {k: np.asarray(d[k], dtype=np.float64) for k in d.files
               if k not in ("segments", "autopilot", "made_by", "sp_mask", "sp_segment",
                            "params")}
        opt = {k: f64.get(k) for k in ("truth_pos_ned_m", "truth_vel_ned_mps",
                                       "thrust_err_ned_mps2")}
        bad = sorted(set(int(m) for m in d["sp_mask"]) - set(FORM_OF_MASK))
        if bad:
            raise ValueError(f"{path}: sp_mask {bad[0]}: expected 3072, 3079 or 3135")
        return StepRecording(
            path, str(d["autopilot"]), tuple(str(s) for s in d["segments"]), f64["sp_t_s"],
            np.asarray(d["sp_mask"], dtype=np.int64), f64["sp_pos_ned_m"], f64["sp_vel_ned_mps"],
            f64["sp_acc_ned_mps2"], np.asarray(d["sp_segment"], dtype=np.int64), f64["t_s"],
            f64["pos_ned_m"], f64["vel_ned_mps"], opt["truth_pos_ned_m"],
            opt["truth_vel_ned_mps"], opt["thrust_err_ned_mps2"],
            str(d["made_by"]) if "made_by" in d.files else "",
            {str(x).split()[0]: float(str(x).split()[1]) for x in d["params"]}
            if "params" in d.files else {})


class SampledEstimatorError:
    """The recorded estimate-minus-truth (position, velocity, tilt acceleration) as an
    ``Environment.estimator_error``, held between sample rows."""

    def __init__(self, t_s: np.ndarray, pos_err: np.ndarray, vel_err: np.ndarray,
                 thrust_err: np.ndarray) -> None:
        self.t = t_s
        self.rows = [(tuple(p), tuple(v), tuple(a)) for p, v, a in zip(
            pos_err.tolist(), vel_err.tolist(), thrust_err.tolist(), strict=True)]

    def __call__(self, t_s: float) -> tuple:
        i = int(np.searchsorted(self.t, t_s + 1e-9, side="right")) - 1
        return self.rows[max(0, min(i, len(self.rows) - 1))]


def replay_env(rec: StepRecording, *, inject_estimator_error: bool = True) -> Environment:
    """PX4 (a recording with ground truth): the recorded EKF error injected; else none."""
    if rec.truth_pos is None or rec.truth_vel is None or not inject_estimator_error:
        return DEFAULT_ENV
    thrust = rec.thrust_err if rec.thrust_err is not None else np.zeros_like(rec.pos)
    return Environment(estimator_error=SampledEstimatorError(
        rec.t_s, rec.pos - rec.truth_pos, rec.vel - rec.truth_vel, thrust))


def command(rec: StepRecording, j: int) -> Command:
    kind = FORM_OF_MASK[int(rec.sp_mask[j])]
    if kind == "accel":
        return Command("accel", acc_ned_mps2=rec.sp_acc[j])
    if kind == "vel_accel":
        return Command("vel_accel", vel_ned_mps=rec.sp_vel[j], acc_ned_mps2=rec.sp_acc[j])
    return Command("pos_vel_accel", pos_ned_m=rec.sp_pos[j], vel_ned_mps=rec.sp_vel[j],
                   acc_ned_mps2=rec.sp_acc[j])


@dataclass(frozen=True)
class FormReplay:
    """The emulator against the recording over one form's rows."""

    form: str
    rows: np.ndarray        # indices into the recording's sample rows
    segment: np.ndarray     # (r,) segment index per row
    pos: np.ndarray         # (r, 3) emulated
    vel: np.ndarray


def replay(model: ResponseModel, rec: StepRecording, form: str,
           env: Environment | None = None) -> FormReplay:
    """Replay one form's part continuously from its first recorded row (see the module
    docstring); the emulator's position and velocity at every row of that part."""
    if form not in FORMS:
        raise ValueError(f"form: expected {'|'.join(FORMS)} (got {form!r})")
    env = replay_env(rec) if env is None else env
    segs = rec.form_segments(form)
    if not segs:
        raise ValueError(f"{rec.source}: no {form} segments")
    row_seg = rec.row_segment()
    rows = np.flatnonzero(np.isin(row_seg, segs))
    sp_idx = np.flatnonzero(np.isin(rec.sp_seg, segs))
    i0 = int(rows[0])
    s = initial_state(rec.ref_pos[i0], rec.ref_vel[i0], on_ground=False,
                      time_s=float(rec.t_s[i0]), model=model)
    # The setpoint in force at the first row, then each later one at its arrival time.
    j = int(np.searchsorted(rec.sp_t, rec.t_s[i0], side="right")) - 1
    j = max(j, int(sp_idx[0]))
    cmd = command(rec, j)
    j += 1
    j_end = int(sp_idx[-1]) + 1
    pos, vel = [s.pos], [s.vel]
    t = float(rec.t_s[i0])
    for i in rows[1:]:
        t_row = float(rec.t_s[i])
        while j < j_end and rec.sp_t[j] <= t_row:
            t_sp = float(rec.sp_t[j])
            if t_sp > t:
                s = step(s, cmd, t_sp - t, model, env)
                t = t_sp
            cmd = command(rec, j)
            j += 1
        if t_row > t:
            s = step(s, cmd, t_row - t, model, env)
            t = t_row
        pos.append(s.pos)
        vel.append(s.vel)
    return FormReplay(form, rows, row_seg[rows], np.array(pos), np.array(vel))


@dataclass(frozen=True)
class SegmentError:
    name: str
    rows: int
    vel_rms_mps: float      # rms over rows of |v_emu - v_rec| (3-D)
    pos_rms_m: float        # rms of |p_emu - p_rec| (3-D): absolute (position form) or
    #                         relative to the segment's first row (velocity/acceleration forms)


def segment_errors(rec: StepRecording, r: FormReplay) -> list[SegmentError]:
    out = []
    ref_p, ref_v = rec.ref_pos[r.rows], rec.ref_vel[r.rows]
    for k in dict.fromkeys(r.segment.tolist()):
        sel = r.segment == k
        dv = r.vel[sel] - ref_v[sel]
        dp = r.pos[sel] - ref_p[sel]
        if r.form != "pos_vel_accel":
            dp = dp - dp[0]
        out.append(SegmentError(rec.segments[k].split(":", 1)[1], int(sel.sum()),
                                float(math.sqrt(np.mean(np.sum(dv ** 2, axis=1)))),
                                float(math.sqrt(np.mean(np.sum(dp ** 2, axis=1))))))
    return out


AXES = ("N", "E", "D")


def channel_errors(rec: StepRecording, r: FormReplay) -> dict[str, tuple[float, float]]:
    """Per channel (N, E, D): (velocity rms m/s, position rms m) over the form's rows, the
    position as in :func:`segment_errors` (absolute in the position form, else relative to
    each segment's first row). Horizontal and vertical errors apart: a model can replay the
    level steps and still miss a climb."""
    ref_p, ref_v = rec.ref_pos[r.rows], rec.ref_vel[r.rows]
    dv = r.vel - ref_v
    dp = r.pos - ref_p
    if r.form != "pos_vel_accel":
        for k in dict.fromkeys(r.segment.tolist()):
            sel = r.segment == k
            dp[sel] -= dp[sel][0]
    return {a: (float(np.sqrt(np.mean(dv[:, i] ** 2))), float(np.sqrt(np.mean(dp[:, i] ** 2))))
            for i, a in enumerate(AXES)}


def cost_terms(model: ResponseModel, rec: StepRecording) -> list[float]:
    """The fit's terms from one recording: every segment's velocity rms (m/s) and, in the
    position form, its position rms (m)."""
    env = replay_env(rec)
    terms: list[float] = []
    for form in FORMS:
        if rec.form_segments(form):
            for e in segment_errors(rec, replay(model, rec, form, env)):
                terms.append(e.vel_rms_mps)
                if form == "pos_vel_accel":
                    terms.append(e.pos_rms_m)
    return terms


def table(errors: list[SegmentError], other: list[SegmentError] | None = None,
          other_name: str = "ideal") -> str:
    """Printable per-segment table (and a second model's errors beside it)."""
    head = f"{'segment':<16} {'rows':>5} {'rms|dv| m/s':>12} {'rms|dp| m':>10}"
    if other is not None:
        head += f" {other_name + ' |dv|':>12} {other_name + ' |dp|':>12}"
    lines = [head]
    for k, e in enumerate(errors):
        line = f"{e.name:<16} {e.rows:>5} {e.vel_rms_mps:>12.3f} {e.pos_rms_m:>10.3f}"
        if other is not None:
            line += f" {other[k].vel_rms_mps:>12.3f} {other[k].pos_rms_m:>12.3f}"
        lines.append(line)
    return "\n".join(lines)


def default_recordings() -> list[Path]:
    return [DATA / f"sitl-{p}-steps.npz" for p in ("px4", "ardupilot")]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sim_bridge.step_replay",
                                 description=(__doc__ or "").split("\n")[0])
    ap.add_argument("recordings", nargs="*", type=Path)
    ap.add_argument("--no-estimator-error", action="store_true",
                    help="PX4: do not inject the recorded EKF error")
    ap.add_argument("--channels", action="store_true",
                    help="per channel (N, E, D) rms per form instead of the segment tables")
    a = ap.parse_args(argv)
    try:
        for path in a.recordings or default_recordings():
            rec = load(path)
            env = replay_env(rec, inject_estimator_error=not a.no_estimator_error)
            if a.channels:
                print(f"\n== {rec.autopilot} ({path.name}): calibrated, rms per channel "
                      f"(velocity m/s / position m)")
                print(f"{'form':<14}" + "".join(f"{ax:>16}" for ax in AXES))
            for form in FORMS:
                if not rec.form_segments(form):
                    continue
                if a.channels:
                    ch = channel_errors(rec, replay(rec.model(), rec, form, env))
                    print(f"{form:<14}" + "".join(f"{ch[ax][0]:>8.3f}/{ch[ax][1]:<7.3f}"
                                                  for ax in AXES))
                    continue
                cal = segment_errors(rec, replay(rec.model(), rec, form, env))
                ideal = segment_errors(rec, replay(get_model(rec.autopilot, "ideal"), rec,
                                                   form, env))
                print(f"\n== {rec.autopilot} {form} ({path.name}): calibrated vs recorded")
                print(table(cal, ideal))
    except (OSError, ValueError) as exc:
        print(f"sim_bridge.step_replay: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
