"""Generated, seeded obstacle scenes: the trap families and the random dense fields.

Each function returns a flight-file mapping (``parse_config`` turns it into a
``FlightConfig``) with the paper's five-vehicle formation (offsets of Table 2), the paper's
gains and the station's loop (flight gain profile, 50 Hz, the emulator's latency and lag,
a 5 m/s² cap), the leader reference damped for 1 m/s (``LEADER_DAMPING_PER_S``). Obstacles
are points or spheres. The families are the local minima users meet
(docs/control.md "Escape of local minima"):

- ``cup``: a spherical shell of points 1 m apart, open towards the start, the target behind it
  on its axis; ``depth`` is how much of the sphere is closed (0.5: a hemisphere);
- ``wall``: a square wall of points with a gap far from the start–target line;
- ``u_corridor``: a U of walls around the start (two side walls and a bottom between the start
  and the target), open backwards;
- ``concave_cluster``: spheres on a crescent facing the start;
- ``random_field``: a seeded dense field of spheres between start and target;
- ``enclosed``: a closed shell round the target (unreachable: must be reported and held).

``FAMILIES`` maps a family name to its parameter sets; ``scene(name, **params)`` builds one.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

__all__ = ["FAMILIES", "concave_cluster", "cup", "enclosed", "random_field", "scene",
           "u_corridor", "wall"]

_OFFSETS = [[0, 0, 0], [0.25, 0, 0.5], [0.5, 0.5, 0], [0.75, 0, 1], [1, 1, 0]]
_NAMES = ["leader", "follower1", "follower2", "follower3", "follower4"]


#: The leader reference's damping: Table 1's α5 = 50 s⁻¹ cruises at α1·d_tmin/α5 = 0.2 m/s;
#: 10 s⁻¹ gives 1 m/s, a realistic speed, and flights five times shorter.
LEADER_DAMPING_PER_S = 10.0


def _base(name: str, start: list[float], target: list[float],
          obstacles: list[dict[str, Any]], seed: int = 0,
          leader_damping_per_s: float = LEADER_DAMPING_PER_S) -> dict[str, Any]:
    return {
        "gains": {"alpha5": leader_damping_per_s},
        "name": name,
        "leader": {"start_m": start, "target_m": target},
        "vehicles": [{"name": n, "offset_m": o,
                      "start_m": [s + d for s, d in zip(start, o, strict=True)]}
                     for n, o in zip(_NAMES, _OFFSETS, strict=True)],
        "topology": {"kind": "ring", "leader_links": "all"},
        "obstacles": obstacles,
        "limits": {"accel_mps2": 5.0, "collision_distance_m": 0.1},
        "control": {"variant": "improved", "gain_profile": "flight", "loop_period_s": 0.02,
                    "latency_s": 0.02, "plant_lag_s": 0.05, "seed": seed},
        "station": {"rate_hz": 50},
    }


def _points(pts: np.ndarray) -> list[dict[str, Any]]:
    return [{"center_m": [round(float(c), 4) for c in p], "radius_m": 0.0} for p in pts]


def _shell(center: np.ndarray, radius: float, spacing: float, keep: Callable[[np.ndarray], bool]
           ) -> np.ndarray:
    """Points about ``spacing`` apart on a sphere, those whose direction ``keep`` accepts."""
    pts = []
    n_theta = max(2, math.ceil(math.pi * radius / spacing))
    for th in np.linspace(0.0, math.pi, n_theta + 1):
        ring = max(1, math.ceil(2 * math.pi * radius * math.sin(th) / spacing))
        for ph in np.linspace(-math.pi, math.pi, ring, endpoint=False):
            d = np.array([math.cos(th), math.sin(th) * math.cos(ph), math.sin(th) * math.sin(ph)])
            if keep(d):
                pts.append(center + radius * d)
    return np.array(pts)


def cup(depth: float = 0.5, radius_m: float = 3.0, spacing_m: float = 1.0,
        seed: int = 0) -> dict[str, Any]:
    """A cup on the x axis open towards the start at the origin; the target 10 m behind it."""
    c = np.array([10.0, 0.0, 0.0])
    # Closed where the direction's x component exceeds 1 − 2·depth (depth 1: a full sphere).
    edge = 1.0 - 2.0 * depth
    pts = _shell(c, radius_m, spacing_m, lambda d: d[0] >= edge - 1e-9)
    return _base(f"cup-{depth:g}", [0, 0, 0], [10.0 + radius_m + 8.0, 0, 0], _points(pts), seed)


def wall(gap_at_m: float = 5.0, gap_m: float = 5.0, half_m: float = 9.0, spacing_m: float = 0.8,
         seed: int = 0) -> dict[str, Any]:
    """A wall of points in the plane x = 8, ±``half_m`` in y and z, with a square gap of side
    ``gap_m`` centred ``gap_at_m`` off the start–target line (in y)."""
    ys = np.arange(-half_m, half_m + 1e-9, spacing_m)
    pts = [(8.0, y, z) for y in ys for z in ys
           if not (abs(y - gap_at_m) < gap_m / 2 and abs(z) < gap_m / 2)]
    return _base(f"wall-gap{gap_at_m:g}", [0, 0, 0], [16, 0, 0], _points(np.array(pts)), seed)


def u_corridor(length_m: float = 8.0, width_m: float = 6.0, height_m: float = 6.0,
               spacing_m: float = 0.8, seed: int = 0) -> dict[str, Any]:
    """A U of point walls round the start: side walls at y = ±width/2 from x = −2 to
    ``length_m``, a bottom wall at x = ``length_m``; open towards −x; target 6 m past the
    bottom."""
    pts = []
    zs = np.arange(-height_m / 2, height_m / 2 + 1e-9, spacing_m)
    for x in np.arange(-2.0, length_m + 1e-9, spacing_m):
        for z in zs:
            pts += [(x, -width_m / 2, z), (x, width_m / 2, z)]
    for y in np.arange(-width_m / 2, width_m / 2 + 1e-9, spacing_m):
        for z in zs:
            pts.append((length_m, y, z))
    # Roof and floor close the corridor, so only the open end leads out.
    for x in np.arange(-2.0, length_m + 1e-9, spacing_m):
        for y in np.arange(-width_m / 2, width_m / 2 + 1e-9, spacing_m):
            pts += [(x, y, -height_m / 2), (x, y, height_m / 2)]
    pts_a = np.unique(np.round(np.array(pts), 4), axis=0)
    return _base(f"u-corridor-{length_m:g}", [0, 0, 0], [length_m + 6.0, 0, 0],
                 _points(pts_a), seed)


def concave_cluster(n: int = 9, arc_deg: float = 200.0, radius_m: float = 3.5,
                    sphere_m: float = 0.7, seed: int = 0) -> dict[str, Any]:
    """``n`` spheres of radius ``sphere_m`` on a crescent (in the horizontal plane and above
    and below it) of radius ``radius_m`` round (10, 0, 0), facing the start."""
    c = np.array([10.0, 0.0, 0.0])
    obstacles = []
    half = math.radians(arc_deg) / 2
    for z in (-1.2, 0.0, 1.2):
        for a in np.linspace(-half, half, n):
            p = c + radius_m * np.array([math.cos(a), math.sin(a), 0.0]) + [0, 0, z]
            obstacles.append({"center_m": [round(float(q), 4) for q in p],
                              "radius_m": sphere_m})
    return _base(f"concave-{n}", [0, 0, 0], [20, 0, 0], obstacles, seed)


def enclosed(radius_m: float = 3.0, spacing_m: float = 0.8, seed: int = 0) -> dict[str, Any]:
    """A closed shell of points round the target: unreachable."""
    c = np.array([12.0, 0.0, 0.0])
    pts = _shell(c, radius_m, spacing_m, lambda d: True)
    return _base("enclosed", [0, 0, 0], c.tolist(), _points(pts), seed)


def random_field(seed: int, count: int = 14, box_m: float = 16.0,
                 leader_damping_per_s: float = 50.0) -> dict[str, Any]:
    """A seeded dense field: ``count`` spheres (radius 0.3–1.2 m) between the start (origin)
    and the target (box, box, box/2), none within 2.5 m of either end. The leader reference
    has Table 1's damping by default (the paper scenario's 0.2–0.3 m/s, where its
    millimetre-level accuracy is claimed); ``leader_damping_per_s=10`` flies it at 1 m/s."""
    rng = np.random.default_rng(seed)
    start = np.zeros(3)
    target = np.array([box_m, box_m, box_m / 2])
    obstacles: list[dict[str, Any]] = []
    while len(obstacles) < count:
        p = rng.uniform([1.0, 1.0, -1.0], [box_m - 1, box_m - 1, box_m / 2 + 1])
        r = float(rng.uniform(0.3, 1.2))
        if min(np.linalg.norm(p - start), np.linalg.norm(p - target)) - r < 2.5:
            continue
        obstacles.append({"center_m": [round(float(q), 4) for q in p], "radius_m": round(r, 3)})
    return _base(f"random-{seed}", start.tolist(), target.tolist(), obstacles, seed,
                 leader_damping_per_s)


#: Family name → list of parameter sets (what the tests and ``benchmarks/traps.py`` fly).
FAMILIES: dict[str, list[dict[str, Any]]] = {
    "cup": [{"depth": 0.35}, {"depth": 0.5}, {"depth": 0.7}],
    "wall": [{"gap_at_m": 5.0}, {"gap_at_m": -6.0}],
    "u_corridor": [{"length_m": 6.0}, {"length_m": 9.0}],
    "concave_cluster": [{"n": 7}, {"n": 9, "arc_deg": 240.0}],
    "enclosed": [{}],
}

_BUILDERS: dict[str, Callable[..., dict[str, Any]]] = {
    "cup": cup, "wall": wall, "u_corridor": u_corridor, "concave_cluster": concave_cluster,
    "enclosed": enclosed, "random_field": random_field,
}


def scene(family: str, **params: Any) -> dict[str, Any]:
    """One scene of ``family`` (a key of ``FAMILIES`` or ``random_field``)."""
    if family not in _BUILDERS:
        raise ValueError(f"unknown trap family {family!r} (expected one of "
                         f"{', '.join(_BUILDERS)})")
    return _BUILDERS[family](**params)
