"""Replay a recorded closed-loop formation flight through the emulator's physics.

    python -m sim_bridge.flight_replay LOG --personality ardupilot|px4 [--model calibrated|ideal]
    python -m sim_bridge.flight_replay LOG --export OUT.npz [--vehicles 0,2,4]

``LOG`` is a ground station's flight log (``gcs-formation fly --log``, e.g. the
``sitl1-log.npz`` that ``benchmarks/sitl_flight.py`` writes): per tick and vehicle the
measured position and velocity (ENU, m, m/s) and the position, velocity and acceleration
setpoints the station sent. The replay starts each vehicle's emulated airframe at its first
measured state, holds each tick's setpoint (``pos_vel_accel``) until the next tick, and
compares the emulator's positions with the recorded ones: how well the personality predicts
what the real autopilot did with exactly the setpoints it was given in closed loop (the step
responses in ``shared/reference/`` cover open-loop steps only).

The recording is read as plain arrays (numpy), nothing of the ground station is imported: the
emulator stays an independent check. ``--export`` keeps only the arrays the replay needs
(float32) for the test data in ``tests/data/``.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sim_bridge.models import ResponseModel, get_model
from sim_bridge.physics import DEFAULT_ENV, Command, initial_state, step

#: The replay is flown this far up (NED down, m): the horizontal response does not depend on
#: the altitude, and the airframe must stay clear of the ground model.
REPLAY_DOWN_M = -20.0
KEYS = ("times_s", "positions_m", "velocities_mps", "setpoint_pos_m", "setpoint_vel_mps",
        "accels_mps2")


@dataclass(frozen=True)
class FlightRecording:
    """Per tick (T,) and vehicle (n): measurements and the setpoints sent, ENU."""

    source: Path
    t_s: np.ndarray
    pos: np.ndarray       # (T, n, 3)
    vel: np.ndarray
    pos_sp: np.ndarray    # NaN where no position setpoint was sent
    vel_sp: np.ndarray
    acc_sp: np.ndarray

    @property
    def n(self) -> int:
        return int(self.pos.shape[1])


def load(path: Path) -> FlightRecording:
    """Read a flight log (or an ``--export``); one ``ValueError`` naming the file if a key the
    replay needs is missing."""
    with np.load(path) as d:
        missing = [k for k in KEYS if k not in d]
        if missing:
            raise ValueError(f"{path}: not a flight log with setpoints (missing "
                             f"{', '.join(missing)})")
        arr = {k: np.asarray(d[k], dtype=np.float64) for k in KEYS}
    return FlightRecording(path, arr["times_s"], arr["positions_m"], arr["velocities_mps"],
                           arr["setpoint_pos_m"], arr["setpoint_vel_mps"], arr["accels_mps2"])


def _ned(a: np.ndarray) -> np.ndarray:
    return np.stack([a[..., 1], a[..., 0], -a[..., 2]], axis=-1)


def replay(model: ResponseModel, rec: FlightRecording, vehicle: int
           ) -> tuple[np.ndarray, np.ndarray]:
    """(emulated, recorded) horizontal positions (m, NE) of ``vehicle`` from its first tick with
    a position setpoint to the end."""
    down = np.array([0.0, 0.0, REPLAY_DOWN_M])
    pos, vel = _ned(rec.pos[:, vehicle]) + down, _ned(rec.vel[:, vehicle])
    sp, sv, sa = _ned(rec.pos_sp[:, vehicle]) + down, _ned(rec.vel_sp[:, vehicle]), \
        _ned(rec.acc_sp[:, vehicle])
    sent = np.isfinite(sp).all(axis=1) & np.isfinite(sv).all(axis=1)
    if not sent.any():
        raise ValueError(f"{rec.source}: vehicle {vehicle} was never sent a position setpoint")
    i0 = int(np.argmax(sent))
    s = initial_state(pos[i0], vel[i0], on_ground=False, time_s=float(rec.t_s[i0]), model=model)
    out = [np.asarray(s.pos_ned_m)]
    for i in range(i0 + 1, len(rec.t_s)):
        j = i - 1
        # A vehicle out of the formation was held where it was: so is its replay.
        cmd = (Command("pos_vel_accel", pos_ned_m=sp[j], vel_ned_mps=sv[j], acc_ned_mps2=sa[j])
               if sent[j] else Command("pos", pos_ned_m=pos[j]))
        s = step(s, cmd, float(rec.t_s[i] - rec.t_s[j]), model, DEFAULT_ENV)
        out.append(np.asarray(s.pos_ned_m))
    return np.array(out)[:, :2], pos[i0:, :2]


def position_rms(model: ResponseModel, rec: FlightRecording) -> list[float]:
    """Per vehicle: rms over the flight of |emulated − recorded| horizontal position (m)."""
    out = []
    for k in range(rec.n):
        sim, real = replay(model, rec, k)
        out.append(float(np.sqrt(np.mean(np.sum((sim - real) ** 2, axis=1)))))
    return out


def export(src: Path, dst: Path, vehicles: list[int] | None = None) -> Path:
    """Keep the replay's arrays (float32, the chosen vehicles) of ``src`` in ``dst``."""
    rec = load(src)
    idx = list(range(rec.n)) if vehicles is None else vehicles
    arrays = {"times_s": rec.t_s}
    for key, a in zip(KEYS[1:], (rec.pos, rec.vel, rec.pos_sp, rec.vel_sp, rec.acc_sp),
                      strict=True):
        arrays[key] = a[:, idx].astype(np.float32)
    dst.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(dst, **arrays)
    return dst


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sim_bridge.flight_replay",
                                 description=(__doc__ or "").split("\n")[0])
    ap.add_argument("log", type=Path)
    ap.add_argument("--personality", choices=("px4", "ardupilot"), default=None)
    ap.add_argument("--model", choices=("calibrated", "ideal"), default="calibrated")
    ap.add_argument("--export", type=Path, default=None, metavar="OUT")
    ap.add_argument("--vehicles", default=None, help="comma-separated indices for --export")
    a = ap.parse_args(argv)
    try:
        if a.export is not None:
            vehicles = None if a.vehicles is None else [int(x) for x in a.vehicles.split(",")]
            print(f"wrote {export(a.log, a.export, vehicles)}")
            return 0
        if a.personality is None:
            ap.error("--personality is needed to replay")
        rms = position_rms(get_model(a.personality, a.model), load(a.log))
    except (OSError, ValueError) as exc:
        print(f"sim_bridge.flight_replay: error: {exc}", file=sys.stderr)
        return 2
    for k, r in enumerate(rms):
        print(f"vehicle {k}: emulated vs recorded horizontal position rms {r:.3f} m")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
