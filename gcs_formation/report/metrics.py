"""Formation-flight metrics from trajectory arrays (ERRATA.md §6 definitions).

Why arrays and nothing else: the same numbers must come out of the offline simulator and out of
a real flight's telemetry, so this module takes sampled trajectories (any, possibly irregular,
sampling) and never looks at a law, a config or a clock. Every metric is defined in
``docs/simulate.md``; the definitions are repeated in :func:`compute_metrics`.

Shapes: ``T`` samples, ``n`` vehicles, ``m`` obstacles; ENU metres, seconds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["METRIC_KEYS", "Series", "Trajectory", "compute_metrics", "series"]

#: The report's metric keys, in report order (issue 2 item 5). Values are float or None
#: (None = undefined for this flight, e.g. never arrived, no obstacles); ``collisions`` is int.
METRIC_KEYS = (
    "arrival_time_s",
    "settled_time_s",
    "post_avoidance_error_mean_m",
    "final_error_max_m",
    "max_deformation_m",
    "min_obstacle_clearance_m",
    "min_separation_m",
    "collisions",
    "inside_margin_s",
    "inside_margin_vehicles",
    "peak_accel_mps2",
    "peak_accel_after_1s_mps2",
    "peak_speed_mps",
    "loop_closure_fraction",
)

# Bound the temporary (chunk, n, n) / (chunk, n, m) arrays to about this many floats.
_CHUNK_FLOATS = 4_000_000


@dataclass(frozen=True, kw_only=True, eq=False)
class Trajectory:
    """Sampled flight. ``times_s`` (T,) increasing; ``positions_m`` (T, n, 3);
    ``leader_pos_m`` (T, 3) the leader reference x_d; optional ``velocities_mps`` (T, n, 3)
    (estimated by finite differences when absent), ``accels_mps2`` (T, n, 3) the commanded
    accelerations, ``loop_closure`` (T,) bool (leader's loop-closure force active)."""

    times_s: np.ndarray
    positions_m: np.ndarray
    leader_pos_m: np.ndarray
    velocities_mps: np.ndarray | None = None
    accels_mps2: np.ndarray | None = None
    loop_closure: np.ndarray | None = None

    def __post_init__(self) -> None:
        t, x, xd = self.times_s, self.positions_m, self.leader_pos_m
        if t.ndim != 1 or t.size == 0:
            raise ValueError(f"times_s: expected shape (T,) with T >= 1, got {t.shape}")
        if x.ndim != 3 or x.shape[0] != t.size or x.shape[2] != 3:
            raise ValueError(f"positions_m: expected shape ({t.size}, n, 3), got {x.shape}")
        if xd.shape != (t.size, 3):
            raise ValueError(f"leader_pos_m: expected shape ({t.size}, 3), got {xd.shape}")
        for name in ("velocities_mps", "accels_mps2"):
            arr = getattr(self, name)
            if arr is not None and arr.shape != x.shape:
                raise ValueError(f"{name}: expected shape {x.shape}, got {arr.shape}")
        if self.loop_closure is not None and self.loop_closure.shape != t.shape:
            raise ValueError(f"loop_closure: expected shape {t.shape}, "
                             f"got {self.loop_closure.shape}")


@dataclass(frozen=True, eq=False)
class Series:
    """Per-sample curves for plots and for the metrics. All (T,) except where noted."""

    times_s: np.ndarray
    formation_error_m: np.ndarray       # (T, n) |x_i - x_d - δ_i|
    clearance_m: np.ndarray | None      # (T, n) min over obstacles of distance to the surface
    separation_m: np.ndarray | None     # (T,) min over pairs, centre to centre
    leader_distance_m: np.ndarray       # (T,) |x_d - target|
    slot_distance_m: np.ndarray         # (T, n) |x_i - (target + δ_i)|


def _chunks(total: int, per_sample: int) -> list[slice]:
    """Slices of at most ~_CHUNK_FLOATS / per_sample samples covering range(total)."""
    step = max(1, _CHUNK_FLOATS // max(1, per_sample))
    return [slice(k, min(total, k + step)) for k in range(0, total, step)]


def series(traj: Trajectory, *, offsets_m: np.ndarray, target_m: np.ndarray,
           obstacle_centers_m: np.ndarray | None = None,
           obstacle_radii_m: np.ndarray | None = None) -> Series:
    """Compute the per-sample curves: formation error, obstacle clearance, separation."""
    x = traj.positions_m
    n_samples, n = x.shape[:2]
    offsets = np.asarray(offsets_m, dtype=float).reshape(n, 3)
    target = np.asarray(target_m, dtype=float).reshape(3)
    err = np.linalg.norm(x - traj.leader_pos_m[:, None, :] - offsets[None], axis=2)
    slot = np.linalg.norm(x - (target + offsets)[None], axis=2)
    lead = np.linalg.norm(traj.leader_pos_m - target, axis=1)

    clearance = None
    if obstacle_centers_m is not None and len(obstacle_centers_m):
        c = np.asarray(obstacle_centers_m, dtype=float).reshape(-1, 3)
        r = (np.zeros(len(c)) if obstacle_radii_m is None
             else np.asarray(obstacle_radii_m, dtype=float).reshape(len(c)))
        clearance = np.empty((n_samples, n))
        for sl in _chunks(n_samples, n * len(c) * 3):
            d = np.linalg.norm(x[sl][:, :, None, :] - c[None, None], axis=3) - r
            clearance[sl] = d.min(axis=2)

    separation = None
    if n > 1:
        iu, ju = np.triu_indices(n, k=1)
        separation = np.empty(n_samples)
        for sl in _chunks(n_samples, len(iu) * 3):
            blk = x[sl]
            separation[sl] = np.linalg.norm(blk[:, iu] - blk[:, ju], axis=2).min(axis=1)
    return Series(traj.times_s, err, clearance, separation, lead, slot)


def _settle_time(times: np.ndarray, inside: np.ndarray) -> float | None:
    """First sample time from which ``inside`` holds to the end; None if it fails at the end."""
    if not inside[-1]:
        return None
    outside = np.flatnonzero(~inside)
    k = 0 if outside.size == 0 else int(outside[-1]) + 1
    return float(times[k] - times[0])


def _weights(times: np.ndarray) -> np.ndarray:
    """Each sample weighted by the time it represents (to the next sample), so that irregular
    telemetry gives a time average, and a regular grid a plain mean."""
    if times.size == 1:
        return np.ones(1)
    dt = np.diff(times)
    return np.append(dt, np.median(dt))


def _max_or_none(values: np.ndarray | None) -> float | None:
    if values is None or values.size == 0:
        return None
    return float(np.max(values))


def compute_metrics(traj: Trajectory, *, offsets_m: np.ndarray, target_m: np.ndarray,
                    obstacle_centers_m: np.ndarray | None = None,
                    obstacle_radii_m: np.ndarray | None = None,
                    influence_m: float = 2.0, collision_distance_m: float = 0.2,
                    tolerance_m: float = 0.1, obstacle_margin_m: float | None = None
                    ) -> dict[str, float | int | None]:
    """The report's metrics (keys :data:`METRIC_KEYS`), times relative to ``times_s[0]``.

    - ``arrival_time_s``: first time from which the leader reference stays within
      ``tolerance_m`` of the target to the end of the record (None if not there at the end).
    - ``settled_time_s``: same, for every vehicle within ``tolerance_m`` of its final slot
      target + δ_i.
    - ``post_avoidance_error_mean_m``: time-weighted mean over vehicles and samples of
      |x_i − x_d − δ_i|, from the first sample after the last one at which any vehicle was
      within ``influence_m`` (d_o) of any obstacle's surface, to the end (whole record if no
      vehicle ever entered an influence range; None if one is still inside at the end).
    - ``final_error_max_m``: max over vehicles of |x_i − x_d − δ_i| at the last sample.
    - ``max_deformation_m``: max over samples and vehicles of |x_i − x_d − δ_i|.
    - ``min_obstacle_clearance_m``: min over samples, vehicles, obstacles of the distance to
      the obstacle's surface (|x_i − c| − r); None without obstacles.
    - ``min_separation_m``: min over samples and pairs of |x_i − x_j|; None for one vehicle.
    - ``collisions``: number of distinct vehicle pairs ever closer than
      ``collision_distance_m`` plus distinct (vehicle, obstacle) pairs ever inside the obstacle
      (clearance < 0).
    - ``inside_margin_s``: total time (time-weighted samples) during which some vehicle was
      closer than ``obstacle_margin_m`` (None: the collision distance, as
      ``limits.obstacle_margin_m`` defaults) to an obstacle's surface; None without
      obstacles. ``inside_margin_vehicles``: how many vehicles ever were (None likewise).
      Compare ``min_obstacle_clearance_m`` with the margin for how deep.
    - ``peak_accel_mps2`` / ``peak_accel_after_1s_mps2``: max |a_i| of the commanded
      acceleration over the record / from 1 s on (None without accelerations).
    - ``peak_speed_mps``: max |v_i| (velocities by finite differences if not given).
    - ``loop_closure_fraction``: fraction of samples with the leader's loop closure active
      (None if not recorded).
    """
    t = traj.times_s
    s = series(traj, offsets_m=offsets_m, target_m=target_m,
               obstacle_centers_m=obstacle_centers_m, obstacle_radii_m=obstacle_radii_m)
    w = _weights(t)

    post: float | None
    if s.clearance_m is None:
        start = 0
    else:
        influenced = (s.clearance_m < influence_m).any(axis=1)
        hits = np.flatnonzero(influenced)
        start = 0 if hits.size == 0 else int(hits[-1]) + 1
    if start >= t.size:
        post = None
    else:
        ww = w[start:]
        post = float(np.sum(s.formation_error_m[start:].mean(axis=1) * ww) / np.sum(ww))

    collisions = 0
    x = traj.positions_m
    n = x.shape[1]
    if n > 1:
        iu, ju = np.triu_indices(n, k=1)
        close = np.zeros(len(iu), dtype=bool)
        for sl in _chunks(t.size, len(iu) * 3):
            blk = x[sl]
            close |= (np.linalg.norm(blk[:, iu] - blk[:, ju], axis=2)
                      < collision_distance_m).any(axis=0)
        collisions += int(close.sum())
    if obstacle_centers_m is not None and len(obstacle_centers_m):
        c = np.asarray(obstacle_centers_m, dtype=float).reshape(-1, 3)
        r = (np.zeros(len(c)) if obstacle_radii_m is None
             else np.asarray(obstacle_radii_m, dtype=float).reshape(len(c)))
        inside = np.zeros((n, len(c)), dtype=bool)
        for sl in _chunks(t.size, n * len(c) * 3):
            blk = x[sl]
            inside |= ((np.linalg.norm(blk[:, :, None, :] - c[None, None], axis=3) - r)
                       < 0.0).any(axis=0)
        collisions += int(inside.sum())

    margin = collision_distance_m if obstacle_margin_m is None else float(obstacle_margin_m)
    inside_s: float | None = None
    inside_n: int | None = None
    if s.clearance_m is not None:
        inside = s.clearance_m < margin
        inside_s = float(np.sum(w[inside.any(axis=1)]))
        inside_n = int(inside.any(axis=0).sum())

    accel_norm = None if traj.accels_mps2 is None else np.linalg.norm(traj.accels_mps2, axis=2)
    if traj.velocities_mps is not None:
        speed = np.linalg.norm(traj.velocities_mps, axis=2)
    elif t.size > 1:
        speed = np.linalg.norm(np.gradient(x, t, axis=0), axis=2)
    else:
        speed = np.zeros((1, n))
    after = (t - t[0]) >= 1.0

    return {
        "arrival_time_s": _settle_time(t, s.leader_distance_m <= tolerance_m),
        "settled_time_s": _settle_time(t, (s.slot_distance_m <= tolerance_m).all(axis=1)),
        "post_avoidance_error_mean_m": post,
        "final_error_max_m": float(s.formation_error_m[-1].max()),
        "max_deformation_m": float(s.formation_error_m.max()),
        "min_obstacle_clearance_m": (None if s.clearance_m is None
                                     else float(s.clearance_m.min())),
        "min_separation_m": None if s.separation_m is None else float(s.separation_m.min()),
        "collisions": collisions,
        "inside_margin_s": inside_s,
        "inside_margin_vehicles": inside_n,
        "peak_accel_mps2": _max_or_none(accel_norm),
        "peak_accel_after_1s_mps2": (None if accel_norm is None
                                     else _max_or_none(accel_norm[after])),
        "peak_speed_mps": float(speed.max()),
        "loop_closure_fraction": (None if traj.loop_closure is None
                                  else float(np.mean(traj.loop_closure))),
    }
