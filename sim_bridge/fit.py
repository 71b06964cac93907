"""Fit the calibrated response models to the recorded step responses; replay helpers.

Usage::

    python -m sim_bridge.fit [--reference DIR] [--only px4|ardupilot] [--no-write]
                             [--plot DIR] [--maxiter N]

``DIR`` holds ``ardupilot-step-responses.csv`` and ``px4-step-responses-groundtruth.csv``
(default: ``/work/shared/reference`` if it exists, else ``<repo>/../shared/reference``). The
script replays the recorded setpoint sequence through :func:`sim_bridge.physics.step`,
minimises the per-segment velocity rms error over a few model parameters (scipy, imported
here only: it is not a runtime dependency of the package), writes
``sim_bridge/calibration/<personality>.json`` and prints the fitted parameters and a
per-segment rms table.

Replay protocol (shared with tests/test_emulator_replay.py): the whole recording (settle and
every segment) is replayed continuously, starting from the first row's position and velocity
as a trimmed airborne state; the command of row *i* (its ``cmd_*`` columns and mask) is held
from ``t_i`` to ``t_{i+1}``; the emulator's true velocity at ``t_i`` is compared with the
recorded velocity of row *i*. The error of a segment is the rms over its rows of the 3-D
velocity error norm. For PX4 the comparison is against SIH ground truth (the emulator's state
is the true airframe state; the EKF estimate differs from the truth by ≈0.25 m/s rms by itself,
which :class:`~sim_bridge.physics.NoiseModel` adds on top when the emulator reports).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sim_bridge.models import ResponseModel, calibrated_model, calibration_path, get_model
from sim_bridge.physics import DEFAULT_ENV, Command, Environment, VehicleState, initial_state, step

MASK_ACCEL = 3135   # acceleration only
MASK_VEL = 3527     # velocity only
MASK_VEL_ACCEL = 3079
FILES = {"ardupilot": "ardupilot-step-responses.csv",
         "px4": "px4-step-responses-groundtruth.csv"}
ESTIMATE_FILES = {"px4": "px4-step-responses.csv"}
TOLERANCE_MPS = {"ardupilot": 0.10, "px4": 0.25}


@dataclass(frozen=True)
class Recording:
    """One reference CSV as arrays: ``t_s (n,)``, ``vel (n, 3)``, ``pos (n, 3)``, the
    segment label of each row, and the command in force at each row."""

    personality: str
    source: Path
    t_s: np.ndarray
    segment: tuple[str, ...]
    commands: tuple[Command, ...]
    pos: np.ndarray
    vel: np.ndarray
    att: np.ndarray

    def segment_names(self) -> list[str]:
        """Segment labels in recording order."""
        seen: list[str] = []
        for s in self.segment:
            if s not in seen:
                seen.append(s)
        return seen


def default_reference_dir() -> Path:
    """``/work/shared/reference`` if present, else ``<repo>/../shared/reference``."""
    fixed = Path("/work/shared/reference")
    if fixed.is_dir():
        return fixed
    return Path(__file__).resolve().parents[1].parent / "shared" / "reference"


def _command(mask: int, row: dict[str, str], where: str) -> Command:
    def vec(prefix: str) -> tuple[float, float, float]:
        return tuple(float(row[f"{prefix}{a}"]) for a in "xyz")  # type: ignore[return-value]

    if mask == MASK_ACCEL:
        return Command("accel", acc_ned_mps2=vec("cmd_a"))
    if mask == MASK_VEL:
        return Command("vel", vel_ned_mps=vec("cmd_v"))
    if mask == MASK_VEL_ACCEL:
        return Command("vel_accel", vel_ned_mps=vec("cmd_v"), acc_ned_mps2=vec("cmd_a"))
    raise ValueError(f"{where}: cmd_type_mask {mask}: expected 3135, 3527 or 3079")


def load_recording(path: Path, personality: str) -> Recording:
    """Read one reference CSV; one clear ``ValueError`` naming file and line on bad data."""
    t, seg, cmds, pos, vel, att = [], [], [], [], [], []
    with path.open(newline="", encoding="utf-8") as fh:
        for lineno, row in enumerate(csv.DictReader(fh), start=2):
            where = f"{path}:{lineno}"
            try:
                cmds.append(_command(int(row["cmd_type_mask"]), row, where))
                t.append(float(row["t_s"]))
                pos.append([float(row[k]) for k in ("x", "y", "z")])
                vel.append([float(row[k]) for k in ("vx", "vy", "vz")])
                att.append([float(row[k]) for k in ("roll", "pitch", "yaw")])
            except (KeyError, ValueError) as exc:
                raise ValueError(f"{where}: {exc}") from exc
            seg.append(row["segment"])
    if not t:
        raise ValueError(f"{path}: no rows")
    return Recording(personality, path, np.array(t), tuple(seg), tuple(cmds), np.array(pos),
                     np.array(vel), np.array(att))


def load_reference(personality: str, reference: Path | None = None,
                   *, estimate: bool = False) -> Recording:
    """The recording used to fit ``personality`` (PX4: ground truth unless ``estimate``)."""
    ref = reference or default_reference_dir()
    name = ESTIMATE_FILES[personality] if estimate else FILES[personality]
    return load_recording(ref / name, personality)


def replay(model: ResponseModel, rec: Recording, env: Environment = DEFAULT_ENV,
           ) -> tuple[np.ndarray, list[VehicleState]]:
    """Replay the recording's commands continuously; returns the emulator's velocity at each
    row time ``(n, 3)`` and the states."""
    s = initial_state(rec.pos[0], rec.vel[0], yaw_rad=float(rec.att[0, 2]), on_ground=False,
                      time_s=float(rec.t_s[0]), model=model)
    t = rec.t_s
    out = np.empty_like(rec.vel)
    states = []
    out[0] = s.vel
    states.append(s)
    cmds = rec.commands
    for i in range(1, len(t)):
        s = step(s, cmds[i - 1], float(t[i] - t[i - 1]), model, env)
        out[i] = s.vel
        states.append(s)
    return out, states


def segment_rms(rec: Recording, sim_vel: np.ndarray) -> dict[str, float]:
    """Per-segment rms (over rows) of the 3-D velocity error norm, m/s."""
    err2 = np.sum((sim_vel - rec.vel) ** 2, axis=1)
    labels = np.array(rec.segment)
    return {name: float(math.sqrt(err2[labels == name].mean()))
            for name in rec.segment_names()}


def segment_axis_rms(rec: Recording, sim_vel: np.ndarray) -> dict[str, tuple[float, ...]]:
    """Per-segment rms per axis (N, E, D), m/s."""
    labels = np.array(rec.segment)
    out = {}
    for name in rec.segment_names():
        e = sim_vel[labels == name] - rec.vel[labels == name]
        out[name] = tuple(float(x) for x in np.sqrt((e ** 2).mean(axis=0)))
    return out


def rms_table(rec: Recording, sim_vel: np.ndarray, tol: float | None = None) -> str:
    """A printable per-segment table: rows, rms |dv|, rms per axis, pass/fail vs ``tol``."""
    rms = segment_rms(rec, sim_vel)
    axes = segment_axis_rms(rec, sim_vel)
    labels = np.array(rec.segment)
    lines = [f"{'segment':<14} {'rows':>5} {'rms|dv|':>8} {'rms vN':>7} {'rms vE':>7} "
             f"{'rms vD':>7}" + ("  result" if tol is not None else "")]
    for name, r in rms.items():
        ax = axes[name]
        line = (f"{name:<14} {int((labels == name).sum()):>5} {r:>8.3f} {ax[0]:>7.3f} "
                f"{ax[1]:>7.3f} {ax[2]:>7.3f}")
        if tol is not None:
            line += "  ok" if r <= tol else f"  FAIL (> {tol})"
        lines.append(line)
    return "\n".join(lines)


def tilt_accel(att: np.ndarray, g: float = 9.80665) -> np.ndarray:
    """Horizontal acceleration a level-holding thrust along the attitude ``att`` (n, 3:
    roll, pitch, yaw rad) produces, (n, 3) NED with zero D: ``-g (R e_z)_NE / (R e_z)_D``."""
    r, p, y = att[:, 0], att[:, 1], att[:, 2]
    ez_n = np.cos(y) * np.sin(p) * np.cos(r) + np.sin(y) * np.sin(r)
    ez_e = np.sin(y) * np.sin(p) * np.cos(r) - np.cos(y) * np.sin(r)
    ez_d = np.cos(p) * np.cos(r)
    return np.stack([-g * ez_n / ez_d, -g * ez_e / ez_d, np.zeros_like(ez_d)], axis=1)


class RecordedEstimatorError:
    """The recorded EKF error of PX4 SIH (estimate minus ground truth), as an
    ``Environment.estimator_error``: zero-order hold between rows.

    ``pos``/``vel``: estimate - truth. ``thrust``: the horizontal acceleration the true
    attitude gives minus the one the estimated attitude gives (yaw error 6-19°, pitch -1.8°
    mean): what the rotors deliver beyond what the autopilot believes.
    """

    def __init__(self, truth: Recording, est: Recording) -> None:
        if len(truth.t_s) != len(est.t_s) or not np.allclose(truth.t_s, est.t_s):
            raise ValueError(f"{truth.source} and {est.source}: rows do not match")
        self.t = truth.t_s
        self.rows = [(tuple(p), tuple(v), tuple(a)) for p, v, a in zip(
            (est.pos - truth.pos).tolist(), (est.vel - truth.vel).tolist(),
            (tilt_accel(truth.att) - tilt_accel(est.att)).tolist(), strict=True)]

    def __call__(self, t_s: float) -> tuple:
        i = int(np.searchsorted(self.t, t_s + 1e-9, side="right")) - 1
        return self.rows[max(0, min(i, len(self.rows) - 1))]


# ---------------------------------------------------------------------------------------------
# Fitting.

# Free parameters per personality, with bounds. The rest of each model is fixed from the
# autopilot's documented defaults (shared/reference/README.md): PX4's MPC_XY_VEL_P/I/D_ACC
# 1.8/0.4/0.2 and MPC_Z_VEL_P/I_ACC 4/2; ArduPilot's structure (PSC_* loops, jerk-limited
# shaper) with its gains left free because SITL's closed loop hides the airframe.
FREE: dict[str, dict[str, tuple[float, float]]] = {
    "ardupilot": {
        "tau_s": (0.0, 0.4), "delay_s": (0.0, 0.3), "drag_per_s": (0.0, 1.0),
        "pos_p_xy": (0.2, 3.0), "vel_p_xy": (0.5, 6.0), "vel_i_xy": (0.0, 4.0),
        "vel_d_xy": (0.0, 1.0), "jerk_xy_mps3": (2.0, 12.0),
        "shape_accel_xy_mps2": (1.0, 5.0), "accel_ff_gain": (0.7, 1.4),
        "pos_p_z": (0.2, 3.0), "vel_p_z": (0.5, 8.0), "jerk_z_mps3": (1.0, 12.0),
        "shape_accel_z_mps2": (0.5, 5.0),
    },
    "px4": {
        "tau_s": (0.0, 0.4), "delay_s": (0.0, 0.3), "plant_gain": (0.7, 1.3),
        "drag_per_s": (0.7, 1.3), "dist_n": (-1.0, 1.0), "dist_e": (-1.0, 1.0),
        "dist_d": (-1.0, 1.0),
    },
}
CHOICES: dict[str, dict[str, tuple]] = {
    "ardupilot": {"reinit_on_kind_change": (False, True)},
    "px4": {"integrator_in_accel": ("drop", "reset", "keep")},
}


def _apply(model: ResponseModel, names: list[str], x: np.ndarray) -> ResponseModel:
    changes: dict[str, object] = {}
    dist = list(model.disturbance_mps2)
    for name, value in zip(names, x.tolist(), strict=True):
        if name.startswith("dist_"):
            dist["ned".index(name[-1])] = value
        else:
            changes[name] = value
    return model.replace(disturbance_mps2=tuple(dist), **changes)


def _get(model: ResponseModel, name: str) -> float:
    if name.startswith("dist_"):
        return model.disturbance_mps2["ned".index(name[-1])]
    return float(getattr(model, name))


def replay_env(personality: str, reference: Path | None = None) -> Environment:
    """The environment the replay runs in: for PX4 the recorded EKF error is injected (the
    autopilot flew on its estimate), for ArduPilot none (its estimate is the only record)."""
    if personality == "px4":
        truth = load_reference("px4", reference)
        est = load_reference("px4", reference, estimate=True)
        return Environment(estimator_error=RecordedEstimatorError(truth, est))
    return DEFAULT_ENV


def fit(personality: str, reference: Path | None = None, *, start: ResponseModel,
        maxiter: int = 500, log=print, steps: list[Path] | None = None,
        keep_choice: bool = False, free: list[str] | None = None,
        ) -> tuple[ResponseModel, dict[str, float]]:
    """Minimise the mean of squared per-segment rms velocity errors over the free
    parameters (bounded Powell, scipy) for each discrete choice; returns the best model and
    its per-segment rms. ``steps``: recordings of :mod:`sim_bridge.step_replay` whose
    segments join the cost (their velocity rms, and the position rms of the position form);
    ``keep_choice``: only the start model's discrete choice; ``free``: only these of the
    personality's free parameters (the rest stay at ``start``)."""
    from scipy.optimize import minimize  # fit-time only: scipy is not a runtime dependency

    from sim_bridge import step_replay

    step_recs = [step_replay.load(p) for p in steps or []]
    step_recs = [r for r in step_recs if r.autopilot == personality]
    rec = load_reference(personality, reference)
    env = replay_env(personality, reference)
    if maxiter <= 0:  # evaluate only
        v, _ = replay(start, rec, env)
        return start, segment_rms(rec, v)
    names = list(FREE[personality])
    if free:
        unknown = sorted(set(free) - set(names))
        if unknown:
            raise ValueError(f"--free: {unknown[0]!r} is not a free parameter of {personality} "
                             f"(expected some of {', '.join(names)})")
        names = [n for n in names if n in free]
    bounds = [FREE[personality][n] for n in names]
    best: tuple[float, ResponseModel] | None = None
    (choice_name, options), = CHOICES[personality].items()
    if keep_choice:
        options = (getattr(start, choice_name),)
    for option in options:
        base = start.replace(**{choice_name: option})
        x0 = np.array([min(max(_get(base, n), lo), hi) for n, (lo, hi) in zip(
            names, bounds, strict=True)])

        def cost(x: np.ndarray, base: ResponseModel = base) -> float:
            try:
                m = _apply(base, names, x)
            except ValueError:
                return 1e6
            v, _ = replay(m, rec, env)
            r = list(segment_rms(rec, v).values())
            for srec in step_recs:
                r += step_replay.cost_terms(m, srec)
            return float(np.mean(np.square(r)))

        res = minimize(cost, x0, method="Powell", bounds=bounds,
                       options={"maxfev": maxiter, "xtol": 1e-3, "ftol": 1e-6})
        model = _apply(base, names, res.x)
        log(f"{personality}: {choice_name}={option!r}: cost {res.fun:.5f} "
            f"({res.nfev} replays)")
        if best is None or res.fun < best[0]:
            best = (float(res.fun), model)
    assert best is not None
    model = best[1]
    v, _ = replay(model, rec, env)
    return model, segment_rms(rec, v)


def fit_yaw(model: ResponseModel, rec: Recording, log=print) -> ResponseModel:
    """ArduPilot turns to face its travel when yaw is ignored: grid-fit the yaw slew rate and
    the speed above which it turns, on the rms heading error (the heading does not feed back
    into translation in the model, so it is fitted apart)."""
    best: tuple[float, float, float] | None = None
    for rate_dps in range(30, 181, 15):
        for vmin in (0.25, 0.5, 0.75, 1.0, 1.25, 1.5):
            m = model.replace(yaw_rate_max_radps=math.radians(rate_dps),
                              yaw_follow_min_speed_mps=vmin)
            _, states = replay(m, rec)
            yaw = np.array([st.yaw_rad for st in states])
            err = np.angle(np.exp(1j * (yaw - rec.att[:, 2])))
            rms = math.degrees(float(np.sqrt((err ** 2).mean())))
            if best is None or rms < best[0]:
                best = (rms, rate_dps, vmin)
    assert best is not None
    log(f"{rec.personality}: yaw follows travel at {best[1]} deg/s above {best[2]} m/s: "
        f"heading rms error {best[0]:.1f} deg")
    return model.replace(yaw_rate_max_radps=math.radians(best[1]),
                         yaw_follow_min_speed_mps=best[2])


def _rounded(model: ResponseModel) -> ResponseModel:
    changes = {}
    for name, value in model.to_dict().items():
        if isinstance(value, float):
            changes[name] = round(value, 4)
        elif isinstance(value, list):
            changes[name] = tuple(round(v, 4) for v in value)
    return model.replace(**changes)


def plot(personality: str, reference: Path | None, out: Path,
         model: ResponseModel | None = None) -> Path:
    """Emulator vs recorded velocity (N, E, D) over the whole sequence, PNG at ``out``.
    Matplotlib is imported here only."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rec = load_reference(personality, reference)
    model = model or calibrated_model(personality)
    sim, _ = replay(model, rec, replay_env(personality, reference))
    ideal, _ = replay(get_model(personality, "ideal"), rec, replay_env(personality, reference))
    rms = segment_rms(rec, sim)
    fig, axes = plt.subplots(3, 1, figsize=(13, 8), sharex=True)
    what = "SIH ground truth" if personality == "px4" else "LOCAL_POSITION_NED"
    for i, (ax, axis) in enumerate(zip(axes, "NED", strict=True)):
        if personality == "px4":
            est = load_reference("px4", reference, estimate=True)
            ax.plot(est.t_s, est.vel[:, i], color="0.75", lw=0.8, label="PX4 EKF estimate")
        ax.plot(rec.t_s, rec.vel[:, i], color="C0", lw=1.4, label=f"recorded ({what})")
        ax.plot(rec.t_s, sim[:, i], color="C3", lw=1.0, label="emulator, calibrated")
        ax.plot(rec.t_s, ideal[:, i], color="C2", lw=0.8, ls=":", label="emulator, ideal")
        ax.set_ylabel(f"v{axis} (m/s)")
        ax.grid(alpha=0.3)
    labels = np.array(rec.segment)
    for name in rec.segment_names():
        t0 = rec.t_s[labels == name][0]
        for ax in axes:
            ax.axvline(t0, color="0.85", lw=0.6, zorder=0)
        axes[-1].text(t0 + 0.1, 0.02, f"{name} {rms[name]:.2f}", fontsize=6, rotation=90,
                      va="bottom", transform=axes[-1].get_xaxis_transform(), color="0.4")
    axes[0].legend(fontsize=7, loc="lower right")
    axes[-1].set_xlabel("t (s) from segment a")
    fig.suptitle(f"{personality}: recorded vs emulator velocity (labels: segment, rms m/s); "
                 f"worst segment {max(rms.values()):.3f} m/s")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> int:
    """CLI: fit, write the calibration JSON files, print parameters and rms tables."""
    ap = argparse.ArgumentParser(prog="python -m sim_bridge.fit", description=__doc__.split(
        "\n")[0])
    ap.add_argument("reference", nargs="?", type=Path, default=None,
                    help="reference directory (default: /work/shared/reference or "
                         "<repo>/../shared/reference)")
    ap.add_argument("--reference", dest="reference_flag", type=Path, default=None)
    ap.add_argument("--only", choices=("px4", "ardupilot"), default=None)
    ap.add_argument("--no-write", action="store_true", help="print, do not write JSON")
    ap.add_argument("--maxiter", type=int, default=500,
                    help="replays per choice (Powell); 0 = keep the current parameters")
    ap.add_argument("--plot", type=Path, default=None, metavar="DIR",
                    help="also write DIR/replay-<personality>.png")
    ap.add_argument("--plot-only", action="store_true",
                    help="only plot and print the tables of the current calibration")
    ap.add_argument("--from-scratch", action="store_true",
                    help="start from the defaults instead of the current calibration")
    ap.add_argument("--steps", type=Path, nargs="+", default=None, metavar="NPZ",
                    help="also fit to these step recordings (benchmarks/sitl_record.py)")
    ap.add_argument("--keep-choice", action="store_true",
                    help="fit only the current calibration's discrete choice")
    ap.add_argument("--free", default=None, metavar="NAMES",
                    help="comma-separated: fit only these free parameters")
    args = ap.parse_args(argv)
    reference = args.reference_flag or args.reference or default_reference_dir()
    for p in ("ardupilot", "px4"):
        if not (reference / FILES[p]).is_file():
            print(f"sim_bridge.fit: error: {reference / FILES[p]}: not found", file=sys.stderr)
            return 2
    for personality in ([args.only] if args.only else ["ardupilot", "px4"]):
        if args.plot_only:
            rec = load_reference(personality, reference)
            v, _ = replay(calibrated_model(personality), rec, replay_env(personality, reference))
            print(f"\n== {personality}: per-segment velocity rms error (tolerance "
                  f"{TOLERANCE_MPS[personality]} m/s)")
            print(rms_table(rec, v, TOLERANCE_MPS[personality]))
            if args.plot:
                out = args.plot / f"replay-{personality}.png"
                print(f"wrote {plot(personality, reference, out)}")
            continue
        try:
            start = calibrated_model(personality)
        except ValueError:
            start = None
        if start is None or args.from_scratch:
            start = STARTS[personality]
        model, _ = fit(personality, reference, start=start, maxiter=args.maxiter,
                       steps=args.steps, keep_choice=args.keep_choice,
                       free=args.free.split(",") if args.free else None)
        if model.yaw_follows_travel:
            model = fit_yaw(model, load_reference(personality, reference))
        used = [FILES[personality]] + [p.name for p in args.steps or []
                                       if p.name.startswith(f"sitl-{personality}-")]
        model = _rounded(model).replace(
            notes=f"fitted by python -m sim_bridge.fit to {', '.join(used)}")
        rec = load_reference(personality, reference)
        v, _ = replay(model, rec, replay_env(personality, reference))
        print(f"\n== {personality}: fitted parameters")
        for name in FREE[personality]:
            print(f"  {name:<22} {_get(model, name):9.4f}")
        for name in CHOICES[personality]:
            print(f"  {name:<22} {getattr(model, name)!r:>9}")
        print(f"\n== {personality}: per-segment velocity rms error (tolerance "
              f"{TOLERANCE_MPS[personality]} m/s)")
        print(rms_table(rec, v, TOLERANCE_MPS[personality]))
        if not args.no_write:
            path = calibration_path(personality)
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps({
                "model": model.to_dict(),
                "fit": {"reference": FILES[personality], "steps": used[1:],
                        "segment_rms_mps": {k: round(x, 4) for k, x in segment_rms(
                            rec, v).items()}},
            }, indent=2) + "\n", encoding="utf-8")
            print(f"wrote {path}")
        if args.plot:
            out = plot(personality, reference, args.plot / f"replay-{personality}.png", model)
            print(f"wrote {out}")
    return 0


STARTS = {
    "ardupilot": ResponseModel(
        name="ardupilot", family="ardupilot", tau_s=0.1, delay_s=0.05, drag_per_s=0.3,
        pos_p_xy=1.0, pos_p_z=1.0, vel_p_xy=2.0, vel_i_xy=1.0, vel_p_z=5.0, vel_i_z=1.0,
        jerk_xy_mps3=5.0, jerk_z_mps3=5.0, shape_accel_xy_mps2=2.5, shape_accel_z_mps2=2.5,
        max_speed_up_mps=2.5, max_speed_down_mps=1.5, max_accel_xy_mps2=9.8,
        max_accel_z_mps2=5.0, yaw_follows_travel=True),
    "px4": ResponseModel(
        name="px4", family="px4", tau_s=0.15, delay_s=0.1, drag_per_s=1.0, pos_p_xy=0.95,
        pos_p_z=1.0, vel_p_xy=1.8, vel_i_xy=0.4, vel_d_xy=0.2, vel_p_z=4.0, vel_i_z=2.0,
        max_speed_up_mps=3.0, max_speed_down_mps=1.5, max_accel_xy_mps2=9.8,
        max_accel_z_mps2=5.0, disturbance_mps2=(-0.24, 0.11, -0.25),
        integrator_in_accel="drop"),
}


if __name__ == "__main__":
    raise SystemExit(main())
