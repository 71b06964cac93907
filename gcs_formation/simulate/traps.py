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

``PASSAGE_FAMILIES`` (issue 22) have their own formations (``formation``: line abreast,
blocks, squares, chevrons) and the issue's collision distances: ``gate`` (a wall of spheres
whose only opening is narrower than the formation), ``corridor`` (a straight corridor
narrower than a block), ``slalom`` (posts alternately left and right, each blocking more than
half the path), ``starts`` (assembly from homes in a line, random within 20 m or a takeoff
spread, then a leg past two obstacles); ``mixed(seed)`` draws one of them at random.

``FAMILIES`` maps a family name to its parameter sets; ``scene(name, **params)`` builds one.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

__all__ = ["FAMILIES", "PASSAGE_FAMILIES", "concave_cluster", "corridor", "cup", "enclosed",
           "formation", "gate", "mixed", "off_slot_starts", "random_field", "scene", "slalom",
           "starts", "u_corridor", "wall"]

_OFFSETS = [[0, 0, 0], [0.25, 0, 0.5], [0.5, 0.5, 0], [0.75, 0, 1], [1, 1, 0]]
_NAMES = ["leader", "follower1", "follower2", "follower3", "follower4"]


#: The leader reference's damping: Table 1's α5 = 50 s⁻¹ cruises at α1·d_tmin/α5 = 0.2 m/s;
#: 10 s⁻¹ gives 1 m/s, a realistic speed, and flights five times shorter.
LEADER_DAMPING_PER_S = 10.0


def _base(name: str, start: list[float], target: list[float],
          obstacles: list[dict[str, Any]], seed: int = 0,
          leader_damping_per_s: float = LEADER_DAMPING_PER_S,
          offsets: list[list[float]] | None = None, starts: list[list[float]] | None = None,
          collision_distance_m: float = 0.1) -> dict[str, Any]:
    offs = _OFFSETS if offsets is None else offsets
    names = _NAMES if offsets is None else [f"v{i}" for i in range(len(offs))]
    if starts is None:
        starts = [[s + d for s, d in zip(start, o, strict=True)] for o in offs]
    return {
        "gains": {"alpha5": leader_damping_per_s},
        "name": name,
        "leader": {"start_m": start, "target_m": target},
        "vehicles": [{"name": n, "offset_m": [round(float(c), 4) for c in o],
                      "start_m": [round(float(c), 4) for c in st]}
                     for n, o, st in zip(names, offs, starts, strict=True)],
        "topology": {"kind": "ring", "leader_links": "all"},
        "obstacles": obstacles,
        "limits": {"accel_mps2": 5.0, "collision_distance_m": collision_distance_m},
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


# -- passages narrower than the formation (issue 22): gates, corridors, slaloms; off-slot starts.
# Obstacles are spheres (walls and corridors are rows of touching spheres), the formation flies
# +x at 1 m/s in the plane z = 0, the collision distances are the (0.4 / 0.5 m).

#: Sphere radius and spacing of the walls: spheres 1 m apart with radius 0.55 overlap, so no
#: vehicle fits between two of them (the hole at the centre of four has 0.16 m of clearance).
_WALL_R = 0.55
_WALL_SP = 1.0


def formation(kind: str, n: int = 5, spacing_m: float = 1.0, cols: int = 3) -> list[list[float]]:
    """Offsets (n, 3) about the reference, flight direction +x: ``line`` (abreast, along y),
    ``block`` (``cols`` across, rows behind), ``square`` (2×2), ``chevron`` (a V behind the
    tip) or ``column`` (one behind the other)."""
    s = float(spacing_m)
    if kind == "line":
        return [[0.0, (i - (n - 1) / 2) * s, 0.0] for i in range(n)]
    if kind == "column":
        return [[-i * s, 0.0, 0.0] for i in range(n)]
    if kind == "square":
        return [[-r * s, (c - 0.5) * s, 0.0] for r in range(2) for c in range(2)]
    if kind == "block":
        return [[-(i // cols) * s, (i % cols - (cols - 1) / 2) * s, 0.0] for i in range(n)]
    if kind == "chevron":
        return [[-((i + 1) // 2) * s, ((i + 1) // 2) * s * (1 if i % 2 else -1), 0.0]
                for i in range(n)]
    raise ValueError(f"unknown formation {kind!r}")


def _spheres(centres: list[tuple[float, float, float]], r: float) -> list[dict[str, Any]]:
    return [{"center_m": [round(float(c), 4) for c in p], "radius_m": r} for p in centres]


def _wall_x(x: float, half_y: float, half_z: float, hole_y: float, hole_z: float
            ) -> list[tuple[float, float, float]]:
    """Sphere centres of a wall in the plane ``x``, ±half in y and z, with a free hole
    |y| < hole_y, |z| < hole_z (half-widths between sphere surfaces) at y = z = 0."""
    r, sp = _WALL_R, _WALL_SP
    pts: list[tuple[float, float, float]] = []
    ys_side = np.arange(hole_y + r, half_y + 1e-9, sp)
    zs = np.arange(-half_z, half_z + 1e-9, sp)
    for y in ys_side:
        pts += [(x, float(y), float(z)) for z in zs] + [(x, -float(y), float(z)) for z in zs]
    inner = max(1, math.ceil(2 * (hole_y + r) / sp))
    for y in np.linspace(-(hole_y + r) + sp / 2, hole_y + r - sp / 2, inner):
        for z in np.arange(hole_z + r, half_z + 1e-9, sp):
            pts += [(x, float(y), float(z)), (x, float(y), -float(z))]
    return pts


def gate(gap_m: float = 3.6, n: int = 5, spacing_m: float = 1.0, kind: str = "line",
         seed: int = 0, starts: str = "slots", half_y_m: float = 10.0, half_z_m: float = 6.0
         ) -> dict[str, Any]:
    """A wall at x = 8 (±``half_y_m`` in y, ±``half_z_m`` in z) whose only opening, a square
    ``gap_m`` wide (between surfaces) on the start–target line, is narrower than the
    formation."""
    obstacles = _spheres(_wall_x(8.0, half_y_m, half_z_m, gap_m / 2, gap_m / 2), _WALL_R)
    offs = formation(kind, n, spacing_m)
    return _base(f"gate-{kind}{n}x{spacing_m:g}-gap{gap_m:g}", [0, 0, 0], [20, 0, 0],
                 obstacles, seed, offsets=offs, starts=off_slot_starts(starts, offs, seed),
                 collision_distance_m=0.4)


def corridor(width_m: float = 3.4, length_m: float = 8.0, cols: int = 3, rows: int = 2,
             spacing_m: float = 1.5, seed: int = 0, starts: str = "slots") -> dict[str, Any]:
    """Two walls of spheres (x = 6 … 6 + ``length_m``, z ±3 m) leaving a straight corridor
    ``width_m`` wide (between surfaces), narrower than a ``cols`` × ``rows`` block; the
    target 16 m past its end, so that the last row's slots there are out of its influence."""
    r, sp = _WALL_R, _WALL_SP
    pts = [(float(x), sgn * (width_m / 2 + r), float(z))
           for x in np.arange(6.0, 6.0 + length_m + 1e-9, sp)
           for z in np.arange(-3.0, 3.0 + 1e-9, sp) for sgn in (-1.0, 1.0)]
    offs = formation("block", cols * rows, spacing_m, cols=cols)
    return _base(f"corridor-{cols}x{rows}x{spacing_m:g}-w{width_m:g}", [0, 0, 0],
                 [6.0 + length_m + 16.0, 0, 0], _spheres(pts, r), seed, offsets=offs,
                 starts=off_slot_starts(starts, offs, seed), collision_distance_m=0.5)


def slalom(posts: int = 4, radius_m: float = 1.2, reach_m: float = 0.4, pitch_m: float = 5.0,
           kind: str = "square", n: int = 4, spacing_m: float = 1.0, seed: int = 0,
           starts: str = "slots") -> dict[str, Any]:
    """``posts`` vertical posts (spheres stacked 1 m apart, z ±3 m) alternately left and
    right of the line every ``pitch_m``, each reaching ``reach_m`` past the line (so each
    blocks more than half of the formation's path)."""
    pts = []
    for k in range(posts):
        sgn = 1.0 if k % 2 == 0 else -1.0
        y = sgn * (radius_m - reach_m)
        pts += [(6.0 + k * pitch_m, y, float(z)) for z in np.arange(-3.0, 3.0 + 1e-9, 1.0)]
    offs = formation(kind, n, spacing_m)
    return _base(f"slalom-{kind}{n}-r{radius_m:.2f}-p{pitch_m:.1f}", [0, 0, 0],
                 [6.0 + posts * pitch_m + 8.0, 0, 0], _spheres(pts, radius_m), seed,
                 offsets=offs, starts=off_slot_starts(starts, offs, seed),
                 collision_distance_m=0.4)


def off_slot_starts(how: str, offsets: list[list[float]], seed: int = 0
                    ) -> list[list[float]] | None:
    """Start positions (n, 3) not on the slots: ``line`` (homes in a line 5 m apart, across
    the flight direction, behind the start), ``random`` (uniform within 20 m of the start,
    at least 2 m apart, seeded), ``spread`` (each within 2 m of its slot, a takeoff spread,
    seeded); ``slots``: None (on the slots)."""
    n = len(offsets)
    rng = np.random.default_rng(1000 + seed)
    if how == "slots":
        return None
    if how == "line":
        return [[-3.0, (i - (n - 1) / 2) * 5.0, 0.0] for i in range(n)]
    if how == "spread":
        off = np.asarray(offsets, dtype=float)
        while True:
            st = off + rng.uniform(-1.0, 1.0, (n, 3)) * [2.0, 2.0, 0.5]
            d = np.linalg.norm(st[:, None] - st[None], axis=2) + np.eye(n) * 9
            if d.min() >= 1.0:
                return st.tolist()
    if how == "random":
        pts: list[np.ndarray] = []
        while len(pts) < n:
            a, rad = rng.uniform(0, 2 * math.pi), 20.0 * math.sqrt(rng.uniform())
            p = np.array([rad * math.cos(a), rad * math.sin(a), rng.uniform(-1.0, 1.0)])
            if p[0] < 4.0 and all(np.linalg.norm(p - q) >= 2.0 for q in pts):
                pts.append(p)
        return [p.tolist() for p in pts]
    raise ValueError(f"unknown start layout {how!r} (expected slots, line, random, spread)")


def starts(how: str = "line", kind: str = "chevron", n: int = 5, spacing_m: float = 1.0,
           seed: int = 0) -> dict[str, Any]:
    """Assembly from wherever the vehicles are (``off_slot_starts``), then a 40 m leg past
    two obstacles (radius 1 m, 2.5 m either side of the line)."""
    offs = formation(kind, n, spacing_m)
    obstacles = _spheres([(15.0, 2.5, 0.0), (25.0, -2.5, 0.0)], 1.0)
    return _base(f"starts-{how}-{kind}{n}-s{seed}", [0, 0, 0], [40, 0, 0], obstacles, seed,
                 offsets=offs, starts=off_slot_starts(how, offs, seed),
                 collision_distance_m=0.4)


def mixed(seed: int) -> dict[str, Any]:
    """One seeded scene drawn from the passage families: a gate, a corridor or a slalom with
    a random formation, size and opening, flown from the slots or from off-slot starts."""
    rng = np.random.default_rng(seed)
    fam = ["gate", "corridor", "slalom", "starts"][int(rng.integers(4))]
    how = ["slots", "slots", "spread", "line", "random"][int(rng.integers(5))]
    spacing = float(np.round(rng.uniform(1.0, 1.8), 2))
    if fam == "gate":
        n = int(rng.integers(3, 7))
        kind = ["line", "chevron", "block"][int(rng.integers(3))]
        unit = max(abs(c[1]) for c in formation(kind, n, 1.0)) * 2
        spacing = max(spacing, round(4.4 / unit, 2))      # at least 4.4 m wide
        gap = float(np.round(rng.uniform(3.6, max(3.7, unit * spacing - 0.4)), 2))
        raw = gate(gap_m=gap, n=n, spacing_m=spacing, kind=kind, seed=seed, starts=how)
    elif fam == "corridor":
        cols, rows = [(3, 2), (2, 3), (3, 3), (2, 2)][int(rng.integers(4))]
        spacing = max(spacing, round(4.4 / (cols - 1), 2))   # at least 4.4 m wide
        width = float(np.round(rng.uniform(3.4, (cols - 1) * spacing - 0.4), 2))
        raw = corridor(width_m=width, cols=cols, rows=rows, spacing_m=spacing,
                       length_m=float(rng.uniform(5.0, 10.0)), seed=seed, starts=how)
    elif fam == "slalom":
        raw = slalom(posts=int(rng.integers(2, 5)), radius_m=float(rng.uniform(0.8, 1.5)),
                     reach_m=float(rng.uniform(0.2, 0.6)), pitch_m=float(rng.uniform(4.0, 7.0)),
                     kind=["square", "line", "chevron"][int(rng.integers(3))],
                     n=int(rng.integers(3, 6)), spacing_m=spacing, seed=seed, starts=how)
    else:
        raw = starts(how=["line", "random", "spread"][int(rng.integers(3))],
                     kind=["chevron", "line", "block"][int(rng.integers(3))],
                     n=int(rng.integers(3, 7)), spacing_m=spacing, seed=seed)
    raw["name"] = f"mixed-{seed}-{raw['name']}"
    return raw


#: Family name → list of parameter sets (what the tests and ``benchmarks/traps.py`` fly).
FAMILIES: dict[str, list[dict[str, Any]]] = {
    "cup": [{"depth": 0.35}, {"depth": 0.5}, {"depth": 0.7}],
    "wall": [{"gap_at_m": 5.0}, {"gap_at_m": -6.0}],
    "u_corridor": [{"length_m": 6.0}, {"length_m": 9.0}],
    "concave_cluster": [{"n": 7}, {"n": 9, "arc_deg": 240.0}],
    "enclosed": [{}],
}

#: The passage families (issue 22): narrower than the formation, or starting off the slots.
#: Openings are at least 3.6 m (gates) and 3.4 m (corridors): narrower, the reference's own
#: obstacle repulsion (d_o = 2 m, α4 = 400) exceeds half its attraction in front of the
#: opening, it stalls there and the escape takes it round the wall.
PASSAGE_FAMILIES: dict[str, list[dict[str, Any]]] = {
    "gate": [{"gap_m": 3.6, "n": 5, "spacing_m": 1.0}, {"gap_m": 3.6, "n": 3, "spacing_m": 2.5},
             {"gap_m": 4.0, "n": 5, "spacing_m": 1.5}, {"gap_m": 4.4, "n": 6, "spacing_m": 1.6},
             {"gap_m": 3.8, "n": 5, "spacing_m": 1.2, "kind": "chevron"}],
    "corridor": [{"width_m": 3.4, "cols": 3, "rows": 2, "spacing_m": 2.0},
                 {"width_m": 3.6, "cols": 3, "rows": 3, "spacing_m": 2.2},
                 {"width_m": 3.4, "cols": 2, "rows": 3, "spacing_m": 4.0}],
    "slalom": [{"radius_m": 1.2, "reach_m": 0.4, "pitch_m": 5.0},
               {"radius_m": 1.5, "reach_m": 0.6, "pitch_m": 6.0, "kind": "line", "n": 3}],
    "starts": [{"how": "line"}, {"how": "random", "seed": 1}, {"how": "spread", "seed": 2},
               {"how": "line", "kind": "line", "n": 4, "spacing_m": 1.5}],
}

_BUILDERS: dict[str, Callable[..., dict[str, Any]]] = {
    "cup": cup, "wall": wall, "u_corridor": u_corridor, "concave_cluster": concave_cluster,
    "enclosed": enclosed, "random_field": random_field, "gate": gate, "corridor": corridor,
    "slalom": slalom, "starts": starts, "mixed": mixed,
}


def scene(family: str, **params: Any) -> dict[str, Any]:
    """One scene of ``family`` (a key of ``FAMILIES``, ``PASSAGE_FAMILIES``,
    ``random_field`` or ``mixed``)."""
    if family not in _BUILDERS:
        raise ValueError(f"unknown trap family {family!r} (expected one of "
                         f"{', '.join(_BUILDERS)})")
    return _BUILDERS[family](**params)
