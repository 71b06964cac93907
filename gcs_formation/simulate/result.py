"""What a simulator run gives back: the recorded trajectories (:class:`SimResult`), their
metrics and the JSON report, and the preallocated record the integrator fills.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from gcs_formation.report.metrics import Trajectory, compute_metrics


@dataclass(frozen=True, kw_only=True, eq=False)
class SimResult:
    """Recorded trajectories (every ``record_every``-th step) and what produced them.

    ``times_s`` (T,); ``positions_m``, ``velocities_mps`` (T, n, 3) true plant states;
    ``accels_mps2`` (T, n, 3) the commanded acceleration: the law's output (continuous loop)
    or the held acceleration setpoint (sampled loop), after the cap; ``leader_pos_m``,
    ``leader_vel_mps`` (T, 3) the leader reference;
    ``loop_closure`` (T,) whether the leader's loop-closure force was active. ``diverged``:
    the run was stopped because a state left ±1e6 or became non-finite.
    """

    times_s: np.ndarray
    positions_m: np.ndarray
    velocities_mps: np.ndarray
    accels_mps2: np.ndarray
    leader_pos_m: np.ndarray
    leader_vel_mps: np.ndarray
    loop_closure: np.ndarray
    names: tuple[str, ...]
    offsets_m: np.ndarray
    target_m: np.ndarray
    obstacle_centers_m: np.ndarray
    obstacle_radii_m: np.ndarray
    influence_m: float
    collision_distance_m: float
    variant: str
    settings: dict[str, Any]
    steps: int
    simulated_s: float
    stopped_early: bool
    diverged: bool
    wall_s: float
    #: The leader reference's escape of local minima (control/escape.py): its events as
    #: ``{"t_s", "kind", "detail"}`` and its mode at the end (``free``, ``escaping``,
    #: ``unreachable``; None when the escape was off or there were no obstacles).
    escape_events: list[dict[str, Any]] = field(default_factory=list)
    escape_mode: str | None = None
    #: ``limits.obstacle_margin_m`` (None: the collision distance) for the margin metrics.
    obstacle_margin_m: float | None = None
    _metrics: dict[str, Any] = field(default_factory=dict, repr=False)

    def trajectory(self) -> Trajectory:
        """The record as a :class:`~gcs_formation.report.metrics.Trajectory`."""
        return Trajectory(times_s=self.times_s, positions_m=self.positions_m,
                          leader_pos_m=self.leader_pos_m, velocities_mps=self.velocities_mps,
                          accels_mps2=self.accels_mps2, loop_closure=self.loop_closure)

    def metrics(self) -> dict[str, Any]:
        """The report metrics (computed once, then cached)."""
        if not self._metrics:
            self._metrics.update(compute_metrics(
                self.trajectory(), offsets_m=self.offsets_m, target_m=self.target_m,
                obstacle_centers_m=self.obstacle_centers_m,
                obstacle_radii_m=self.obstacle_radii_m, influence_m=self.influence_m,
                collision_distance_m=self.collision_distance_m,
                obstacle_margin_m=self.obstacle_margin_m))
        return dict(self._metrics)

    @property
    def final_leader_distance_m(self) -> float:
        """|x_d − target| at the end of the run (how far short a stalled leader is)."""
        return float(np.linalg.norm(self.leader_pos_m[-1] - self.target_m))

    @property
    def leader_min_obstacle_clearance_m(self) -> float | None:
        """Closest approach of the leader reference to an obstacle's surface (ERRATA §6's
        "closest approach to an obstacle" is this one), None without obstacles."""
        if len(self.obstacle_centers_m) == 0:
            return None
        d = np.linalg.norm(self.leader_pos_m[:, None, :] - self.obstacle_centers_m[None], axis=2)
        return float((d - self.obstacle_radii_m).min())

    def report(self) -> dict[str, Any]:
        """The JSON report: metrics, then ``variant``, ``settings`` (echo), ``leader_reference``
        (its final distance to the target and closest approach to an obstacle) and ``run``."""
        out: dict[str, Any] = self.metrics()
        out["variant"] = self.variant
        out["settings"] = dict(self.settings)
        out["leader_reference"] = {
            "final_distance_m": self.final_leader_distance_m,
            "min_obstacle_clearance_m": self.leader_min_obstacle_clearance_m,
        }
        out["escape"] = {"mode": self.escape_mode, "events": list(self.escape_events)}
        out["run"] = {
            "steps": self.steps,
            "simulated_s": self.simulated_s,
            "stopped_early": self.stopped_early,
            "diverged": self.diverged,
            "wall_s": self.wall_s,
        }
        return out


class _Recorder:
    """Preallocated record of every ``every``-th step (no per-step allocation)."""

    def __init__(self, n_steps: int, n: int, every: int):
        size = n_steps // every + 1
        self.every = every
        self.k = 0
        self.t = np.empty(size)
        self.x = np.empty((size, n, 3))
        self.v = np.empty((size, n, 3))
        self.u = np.empty((size, n, 3))
        self.xd = np.empty((size, 3))
        self.vd = np.empty((size, 3))
        self.lc = np.zeros(size, dtype=bool)

    def put(self, t: float, x: np.ndarray, v: np.ndarray, u: np.ndarray, xd: np.ndarray,
            vd: np.ndarray, lc: bool) -> None:
        k = self.k
        self.t[k] = t
        self.x[k] = x
        self.v[k] = v
        self.u[k] = u
        self.xd[k] = xd
        self.vd[k] = vd
        self.lc[k] = lc
        self.k = k + 1

    def arrays(self) -> tuple[np.ndarray, ...]:
        k = self.k
        return (self.t[:k], self.x[:k], self.v[:k], self.u[:k], self.xd[:k], self.vd[:k],
                self.lc[:k])
