"""Flight log: what the loop saw and sent, tick by tick → trajectories for the report.

Why from the loop's own snapshots: the report must describe the flight as the station measured
it (telemetry in the common frame), with the same definitions as the offline simulator
(``gcs_formation.report``), so that the two can be compared number for number. The positions
recorded are the latest telemetry at each tick (not the predicted ones), the leader reference
and the commanded acceleration are what the controller produced at that tick.

A flight is flown ``shift_m`` above the scenario (the *start altitude*: the paper's scenario
starts at z = 0, on the ground); :meth:`FlightLog.trajectory` shifts everything back down so
the metrics and the plot are in the scenario's own frame (the law is translation invariant: the
obstacles and the target were shifted up by the same vector).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from gcs_formation.report import Trajectory


class FlightLog:
    """Append-only record of the formation phase. ``n`` vehicles; ENU common frame."""

    def __init__(self, names: tuple[str, ...] | list[str], *, shift_m: np.ndarray | None = None,
                 every: int = 1):
        self.names = tuple(names)
        self.shift_m = np.zeros(3) if shift_m is None else np.asarray(shift_m, dtype=float)
        self.every = max(1, int(every))
        self._count = 0
        self.t: list[float] = []
        self.pos: list[np.ndarray] = []
        self.vel: list[np.ndarray] = []
        self.acc: list[np.ndarray] = []
        self.pos_sp: list[np.ndarray] = []    # the model position / velocity sent (NaN: none)
        self.vel_sp: list[np.ndarray] = []
        self.leader: list[np.ndarray] = []
        self.active: list[np.ndarray] = []
        self.loop_closure: list[bool] = []
        self.sample_s: list[np.ndarray] = []
        self.age_s: list[np.ndarray] = []
        self.t0: float | None = None
        self.recording = False
        #: The slot assignment the formation flew (``station.assembly``): ``slot_of`` (n,)
        #: vehicle i flew vehicle ``slot_of[i]``'s slot of the file, ``offsets_m`` (n, 3)
        #: the offsets in vehicle order; None until the formation started.
        self.slot_of: np.ndarray | None = None
        self.offsets_m: np.ndarray | None = None

    def start(self, now_s: float) -> None:
        """Begin recording; times in the trajectory are relative to this instant."""
        self.t0 = now_s
        self.recording = True

    def stop(self) -> None:
        self.recording = False

    def __call__(self, now_s: float, pos: np.ndarray, vel: np.ndarray, active: np.ndarray,
                 sp: Any, sample_s: np.ndarray | None = None,
                 age_s: np.ndarray | None = None) -> None:
        """The loop's recorder hook (see ``FormationLoop``). ``sample_s`` (n,): each recorded
        state's time on its vehicle's own clock (NaN or None where unknown); ``age_s`` (n,):
        how old the loop took each state to be (receive age + the link's latency)."""
        if not self.recording or sp is None:
            return
        self._count += 1
        if (self._count - 1) % self.every:
            return
        self.t.append(now_s)
        self.pos.append(np.array(pos, dtype=float))
        self.vel.append(np.array(vel, dtype=float))
        self.acc.append(np.array(sp.accel_mps2, dtype=float))
        n = len(self.names)
        self.pos_sp.append(np.full((n, 3), np.nan) if sp.pos_m is None
                           else np.array(sp.pos_m, dtype=float))
        self.vel_sp.append(np.full((n, 3), np.nan) if sp.vel_mps is None
                           else np.array(sp.vel_mps, dtype=float))
        self.leader.append(np.array(sp.leader_pos_m, dtype=float))
        self.active.append(np.array(active, dtype=bool))
        self.loop_closure.append(bool(sp.loop_closure_active))
        self.sample_s.append(np.full(len(self.names), np.nan) if sample_s is None
                             else np.array(sample_s, dtype=float))
        self.age_s.append(np.full(len(self.names), np.nan) if age_s is None
                          else np.array(age_s, dtype=float))

    def __len__(self) -> int:
        return len(self.t)

    def trajectory(self) -> Trajectory:
        """The recorded flight in the scenario frame, times from :meth:`start`."""
        if not self.t:
            raise ValueError("flight log is empty: the formation never flew")
        t0 = self.t0 if self.t0 is not None else self.t[0]
        return Trajectory(
            times_s=np.asarray(self.t) - t0,
            positions_m=np.stack(self.pos) - self.shift_m,
            leader_pos_m=np.stack(self.leader) - self.shift_m,
            velocities_mps=np.stack(self.vel),
            accels_mps2=np.stack(self.acc),
            loop_closure=np.asarray(self.loop_closure, dtype=bool),
        )

    def vehicle_times_s(self) -> np.ndarray:
        """(T, n) when each recorded state was sampled, on its vehicle's own clock
        (``LOCAL_POSITION_NED.time_boot_ms``; the emulator's simulated time); NaN where the
        telemetry carried none."""
        if not self.sample_s:
            return np.full((0, len(self.names)), np.nan)
        return np.stack(self.sample_s)

    def ages_s(self) -> np.ndarray:
        """(T, n) each recorded state's age at its tick (station s; NaN where unknown)."""
        if not self.age_s:
            return np.full((0, len(self.names)), np.nan)
        return np.stack(self.age_s)

    def _assignment(self) -> dict[str, np.ndarray]:
        n = len(self.names)
        return {"slot_of": (np.full(n, -1) if self.slot_of is None
                            else np.asarray(self.slot_of, dtype=int)),
                "offsets_m": (np.full((n, 3), np.nan) if self.offsets_m is None
                              else np.asarray(self.offsets_m, dtype=float))}

    def save_npz(self, path: str | Path) -> None:
        """Raw arrays (scenario frame) for later analysis; a flight that never formed (a
        refusal or a safety stop before the formation phase) writes the same keys, empty.
        ``slot_of`` / ``offsets_m``: the slot assignment flown (-1 / NaN: none chosen)."""
        if not self.t:
            n = len(self.names)
            empty = np.zeros((0, n, 3))
            np.savez_compressed(path, names=np.array(self.names), times_s=np.zeros(0),
                                positions_m=empty, leader_pos_m=np.zeros((0, 3)),
                                velocities_mps=empty, accels_mps2=empty,
                                active=np.zeros((0, n), dtype=bool),
                                loop_closure=np.zeros(0, dtype=bool), setpoint_pos_m=empty,
                                setpoint_vel_mps=empty, vehicle_time_s=self.vehicle_times_s(),
                                age_s=self.ages_s(), t0_s=np.nan, **self._assignment())
            return
        tr = self.trajectory()
        np.savez_compressed(path, names=np.array(self.names), times_s=tr.times_s,
                            positions_m=tr.positions_m, leader_pos_m=tr.leader_pos_m,
                            velocities_mps=tr.velocities_mps, accels_mps2=tr.accels_mps2,
                            active=np.stack(self.active), loop_closure=tr.loop_closure,
                            setpoint_pos_m=np.stack(self.pos_sp) - self.shift_m,
                            setpoint_vel_mps=np.stack(self.vel_sp),
                            vehicle_time_s=self.vehicle_times_s(), age_s=self.ages_s(),
                            t0_s=np.nan if self.t0 is None else self.t0, **self._assignment())


def write_json(path: str | Path, obj: Any) -> None:
    """Write ``obj`` as indented JSON (numpy values converted), creating parent folders."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)

    def conv(o: Any) -> Any:
        if hasattr(o, "tolist"):
            return o.tolist()
        if hasattr(o, "item"):
            return o.item()
        return str(o)

    p.write_text(json.dumps(obj, indent=2, default=conv) + "\n")
