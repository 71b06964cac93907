"""Fit the vertical channel's own airframe lag to the recorded climbs and descents.

    python -m sim_bridge.fit_vertical [--only px4|ardupilot] [--no-write]

The level step recordings (``tests/data/sitl-*-steps.npz``, the reference CSVs of
:mod:`sim_bridge.fit`) fixed one delay and lag for all three axes, because the vehicle hardly
moved vertically in them. The vertical recordings (``tests/data/sitl-<autopilot>-vertical.npz``,
``benchmarks/sitl_record.py --programme vertical``) show the collective-thrust channel
answering much faster than the tilt does (PX4 SIH: 1.7 m/s of a 2 m/s climb step within
0.24 s). This fits only ``delay_z_s`` and ``tau_z_s`` (the structure added for it in
:mod:`sim_bridge.physics`), every other number staying as :mod:`sim_bridge.fit` left it, by
minimising the vertical (D) velocity rms over every form of the vertical recording, and writes
them into ``sim_bridge/calibration/<autopilot>.json``. scipy is imported here only.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from sim_bridge import step_replay
from sim_bridge.models import calibration_path

NAMES = ("delay_z_s", "tau_z_s")


def vertical_cost(rec: step_replay.StepRecording, delay_z_s: float, tau_z_s: float) -> float:
    """Mean over the forms of the D-channel velocity rms (m/s) with that vertical lag."""
    model = rec.model().replace(delay_z_s=delay_z_s, tau_z_s=tau_z_s)
    env = step_replay.replay_env(rec)
    errs = [step_replay.channel_errors(rec, step_replay.replay(model, rec, f, env))["D"][0]
            for f in step_replay.FORMS if rec.form_segments(f)]
    return float(np.mean(errs))


def fit(rec: step_replay.StepRecording, log=print) -> tuple[float, float, float, float]:
    """(delay_z_s, tau_z_s, cost before, cost after): a bounded Nelder-Mead from the
    horizontal values."""
    from scipy.optimize import minimize

    m = rec.model()
    x0 = np.array(m.lag_z_s)
    before = vertical_cost(rec, *x0)

    def f(x: np.ndarray) -> float:
        d, t = float(np.clip(x[0], 0.0, 0.3)), float(np.clip(x[1], 0.005, 0.4))
        return vertical_cost(rec, d, t)

    res = minimize(f, x0, method="Nelder-Mead",
                   options={"xatol": 2e-3, "fatol": 2e-4, "maxiter": 80,
                            "initial_simplex": [x0, np.add(x0, (0.04, 0.0)),
                                                np.add(x0, (0.0, 0.05))]})
    d, t = float(np.clip(res.x[0], 0.0, 0.3)), float(np.clip(res.x[1], 0.005, 0.4))
    log(f"{rec.autopilot}: delay_z_s {x0[0]:.4f} -> {d:.4f}, tau_z_s {x0[1]:.4f} -> {t:.4f}; "
        f"D velocity rms (mean of the forms) {before:.4f} -> {res.fun:.4f} m/s "
        f"({res.nfev} replays)")
    return round(d, 4), round(t, 4), before, float(res.fun)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sim_bridge.fit_vertical",
                                 description=(__doc__ or "").split("\n")[0])
    ap.add_argument("--only", choices=("px4", "ardupilot"), default=None)
    ap.add_argument("--no-write", action="store_true")
    a = ap.parse_args(argv)
    for ap_name in ([a.only] if a.only else ["px4", "ardupilot"]):
        path = step_replay.DATA / f"sitl-{ap_name}-vertical.npz"
        try:
            rec = step_replay.load(path)
        except ValueError as exc:
            print(f"sim_bridge.fit_vertical: {exc}", file=sys.stderr)
            return 2
        d, t, _, _ = fit(rec)
        if a.no_write:
            continue
        cal = calibration_path(ap_name)
        data = json.loads(cal.read_text(encoding="utf-8"))
        data["model"]["delay_z_s"], data["model"]["tau_z_s"] = d, t
        data.setdefault("fit", {})["vertical"] = path.name
        cal.write_text(json.dumps(data, indent=2) + "\n", encoding="utf-8")
        print(f"wrote {cal}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
