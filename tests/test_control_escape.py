"""Escape of local minima (control/escape.py) and the trap families (simulate/traps.py).

The offline flights use the station's loop (``station_run``: the station's settings and
gains, PX4's plant, 50 Hz), as the issue asks; the unit tests check the navigation function
itself (no local minimum, paths clear of blocked cells, unreachable targets named).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from gcs_formation.config import parse_config
from gcs_formation.control import PAPER_GAINS, Obstacles
from gcs_formation.control.escape import NavigationField, make_escape
from gcs_formation.simulate import run_simulation, station_run
from gcs_formation.simulate.traps import FAMILIES, random_field, scene


def _fly(raw: dict[str, Any], duration_s: float = 200.0) -> Any:
    return station_run(parse_config(raw, source="<trap>"), "px4", dt_s=0.01,
                       duration_s=duration_s, record_every=4)


def _vehicle_clearance(r: Any) -> float:
    x, c, rad = r.positions_m, r.obstacle_centers_m, r.obstacle_radii_m
    return float((np.linalg.norm(x[:, :, None, :] - c[None, None], axis=3) - rad).min())


@pytest.mark.parametrize("family,params", [
    ("cup", FAMILIES["cup"][1]), ("wall", FAMILIES["wall"][0]),
    ("u_corridor", FAMILIES["u_corridor"][0]), ("concave_cluster", FAMILIES["concave_cluster"][0]),
])
def test_each_trap_family_reaches_the_target_with_the_escape(family: str,
                                                             params: dict[str, Any]) -> None:
    r = _fly(scene(family, **params))
    rep = r.report()
    assert rep["arrival_time_s"] is not None, rep["escape"]
    assert rep["collisions"] == 0
    assert _vehicle_clearance(r) > 0.5          # never inside (nor at) an obstacle
    kinds = [e["kind"] for e in rep["escape"]["events"]]
    assert kinds[:2] == ["stall", "path"] and "arrived" in kinds, kinds


def test_the_cup_holds_the_paper_loop_closure_but_not_the_escape() -> None:
    raw = scene("cup", depth=0.5)
    raw["switches"] = {"escape": False}
    r = _fly(raw, duration_s=60.0)
    assert r.report()["arrival_time_s"] is None
    assert r.final_leader_distance_m > 5.0       # stuck in the cup for the whole run
    assert r.loop_closure.mean() > 0.5           # the loop closure fired and did not help


def test_an_enclosed_target_is_reported_and_the_reference_holds() -> None:
    r = _fly(scene("enclosed"), duration_s=15.0)
    assert r.escape_mode == "unreachable"
    assert "no path" in r.escape_events[0]["detail"] and r.escape_events[0]["t_s"] == 0.0
    start = np.zeros(3)
    # It never wanders: the reference stays where it started.
    assert np.linalg.norm(r.leader_pos_m - start, axis=1).max() < 0.01
    assert r.report()["collisions"] == 0


def test_a_target_inside_an_obstacle_is_named() -> None:
    raw = scene("cup")
    raw["obstacles"].append({"center_m": raw["leader"]["target_m"], "radius_m": 1.0})
    cfg = parse_config(raw)
    esc = cfg.law().escape(cfg.leader_start_m)
    assert esc is not None and esc.mode == "unreachable"
    assert f"inside obstacle {len(raw['obstacles']) - 1}" in esc.reason
    assert np.array_equal(esc.goal(5.0, np.array([1.0, 0, 0])), cfg.leader_start_m)


@pytest.mark.parametrize("seed", [0, 7])
def test_random_dense_fields_arrive_cleanly(seed: int) -> None:
    r = _fly(random_field(seed), duration_s=300.0)
    rep = r.report()
    assert rep["arrival_time_s"] is not None and rep["collisions"] == 0
    assert _vehicle_clearance(r) > 0
    assert rep["post_avoidance_error_mean_m"] <= 0.005


def test_the_navigation_function_has_no_local_minimum() -> None:
    """From any free cell, steepest descent on the cost reaches the target (the property the
    escape's proof rests on), and no waypoint of a path lies in a blocked cell."""
    raw = scene("cup", depth=0.7)
    cfg = parse_config(raw)
    nav = NavigationField(cfg.obstacles, cfg.leader_target_m, gains=PAPER_GAINS, gradient=True,
                          footprint_m=1.5, points_m=cfg.leader_start_m[None])
    rng = np.random.default_rng(0)
    finite = np.argwhere(np.isfinite(nav.cost))
    offs = [np.array(o) for o in np.ndindex(3, 3, 3) if o != (1, 1, 1)]
    shape = np.array(nav.cost.shape)
    for k in rng.choice(len(finite), 40, replace=False):
        cell = finite[k]
        # Steepest descent on the cost itself (not through ``path``, which always ends with
        # the target): every finite cell has a lower neighbour until the target's cost 0.
        cur = cell.copy()
        while nav.cost[tuple(cur)] > 0:
            nbrs = [cur + o - 1 for o in offs]
            nbrs = [c for c in nbrs if (c >= 0).all() and (c < shape).all()]
            best = min(nbrs, key=lambda c: nav.cost[tuple(c)])
            assert nav.cost[tuple(best)] < nav.cost[tuple(cur)], cur   # a local minimum
            cur = best
        p = nav.point(tuple(int(i) for i in cell))
        path = nav.path(p)
        assert path is not None and np.allclose(path[-1], cfg.leader_target_m)
        for a, b in zip([p, *path[:-1]], path, strict=True):
            for q in np.linspace(a, b, 20):
                assert np.isfinite(nav.weight[nav.index(q)]), (a, b)


def test_escape_is_off_in_the_paper_variant_and_without_obstacles() -> None:
    raw = scene("cup")
    raw["control"]["variant"] = "paper"
    assert parse_config(raw).law().escape(np.zeros(3)) is None
    assert make_escape(obstacles=Obstacles.none(), target_m=np.ones(3), gains=PAPER_GAINS,
                       gradient=True, offsets_m=np.zeros((1, 3)), start_m=np.zeros(3)) is None


def test_the_continuous_loop_escapes_too() -> None:
    """The offline continuous loop (not only the station's) carries the escape."""
    raw = scene("cup", depth=0.5)
    raw["control"] = {"variant": "improved", "sal_threshold": 0.1, "seed": 0}
    raw.pop("limits")
    r = run_simulation(parse_config(raw), dt_s=0.005, duration_s=300, record_every=4)
    assert r.report()["arrival_time_s"] is not None and r.report()["collisions"] == 0
