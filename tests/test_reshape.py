"""Runtime reshape and retarget: the checks (safety/reshape.py, control/shapes.py) and the
controller's blend (FormationController.reshape), closed around ideal double integrators."""

from __future__ import annotations

import numpy as np
import pytest

from gcs_formation.control import FormationLaw, Obstacles, Switches, adjacency
from gcs_formation.control.controller import FormationController, LoopSettings
from gcs_formation.control.tuning import flight_gains
from gcs_formation.errors import GcsError, SafetyError
from gcs_formation.safety import reshape

NAMES = ["a", "b", "c"]
OFFSETS = np.array([[0, 0, 0], [1.5, 0, 0.5], [0, 1.5, 0]], float)
NO_OBS = (np.zeros((0, 3)), np.zeros(0))


def plan(new: np.ndarray, old: np.ndarray = OFFSETS, **kw: object) -> reshape.ReshapePlan:
    args: dict = dict(collision_distance_m=0.2, leader_pos_m=np.array([0, 0, 5.0]),
                      target_m=np.array([3, 3, 6.0]), obstacle_centers_m=NO_OBS[0],
                      obstacle_radii_m=NO_OBS[1])
    args.update(kw)
    return reshape.plan_reshape(NAMES, old, new, **args)


def test_pair_minimum_along_the_blend_matches_a_fine_sampling() -> None:
    rng = np.random.default_rng(3)
    d0, d1 = rng.normal(size=(50, 3)), rng.normal(size=(50, 3))
    s = np.linspace(0, 1, 20001)[:, None, None]
    sampled = np.linalg.norm(d0 + s * (d1 - d0), axis=2).min(axis=0)
    assert np.allclose(reshape.pair_min_along(d0, d1), sampled, atol=1e-6)


def test_a_swap_through_each_other_is_refused_though_both_ends_are_far_apart() -> None:
    new = OFFSETS.copy()
    new[[0, 1]] = OFFSETS[[1, 0]]   # a and b swap places: they meet half-way
    with pytest.raises(GcsError, match=r"a and b would come 0\.000 m apart on the way there "
                                       r"\(< 0\.25 m = 1\.25 × limits\.collision_distance_m\)"):
        plan(new)
    tight = OFFSETS.copy()
    tight[1] = [0.2, 0, 0]
    with pytest.raises(GcsError, match=r"a and b would come 0\.200 m apart in the new shape"):
        plan(tight)


def test_slots_inside_an_obstacle_or_below_the_ground_are_refused() -> None:
    new = OFFSETS * 2.0
    with pytest.raises(GcsError, match=r"c's slot at the target would be 0\.50 m inside "
                                       r"obstacle 0"):
        plan(new, obstacle_centers_m=np.array([[3, 6, 6.0]]), obstacle_radii_m=np.array([0.5]))
    low = OFFSETS.copy()
    low[2, 2] = -4.8
    with pytest.raises(GcsError, match=r"c's slot now would be 0\.20 m up \(< 0\.5 m\)"):
        plan(low)
    with pytest.raises(GcsError, match=r"retarget refused: a's slot at the new target would "
                                       r"be 0\.00 m up"):
        reshape.check_target(NAMES, OFFSETS, np.array([1, 1, 0.0]),
                             obstacle_centers_m=NO_OBS[0], obstacle_radii_m=NO_OBS[1])


def test_an_expansion_is_planned_within_the_speed_and_acceleration_of_a_reshape() -> None:
    p = plan(OFFSETS * 2.0)
    assert p.max_move_m == pytest.approx(np.linalg.norm(OFFSETS[1]))
    assert p.min_separation_m == pytest.approx(1.5)   # a–c at the start, growing after
    assert 1.5 * p.max_move_m / p.duration_s <= reshape.RESHAPE_SPEED_MPS + 1e-12
    assert 6 * p.max_move_m / p.duration_s ** 2 <= reshape.RESHAPE_ACCEL_MPS2 + 1e-12
    assert reshape.blend_duration_s(0.0) == reshape.RESHAPE_MIN_S


def test_offsets_are_parsed_by_name_and_bad_entries_named() -> None:
    got = reshape.parse_offsets({"b": [2, 0, 0.5]}, NAMES, OFFSETS)
    assert np.array_equal(got[[0, 2]], OFFSETS[[0, 2]]) and got[1].tolist() == [2, 0, 0.5]
    for raw, text in (({"zz": [0, 0, 0]}, "no vehicle named 'zz'"),
                      ({"a": [0, 0]}, r"offsets_m\.a: expected \[e, n, u\]"),
                      ({"a": [0, 0, float("nan")]}, "expected finite numbers"),
                      ([1, 2], "expected a mapping")):
        with pytest.raises(GcsError, match=text):
            reshape.parse_offsets(raw, NAMES, OFFSETS)


def _law() -> FormationLaw:
    return FormationLaw(gains=flight_gains(0.02, 0.02, 0.05),
                        switches=Switches.for_variant("improved"), offsets_m=OFFSETS,
                        adjacency=adjacency(NAMES, "ring"), pinning=np.ones(3),
                        obstacles=Obstacles.none(), target_m=np.array([0, 0, 5.0]))


def test_the_controller_blends_the_offsets_and_the_vehicles_follow_without_jumps() -> None:
    ctl = FormationController(_law(), leader_start_m=np.array([0, 0, 5.0]),
                              settings=LoopSettings(period_s=0.02, accel_limit_mps2=5.0))
    x = np.array([0, 0, 5.0]) + OFFSETS
    v = np.zeros((3, 3))
    dt = 0.02
    new = OFFSETS * 2.0
    p = plan(new, leader_pos_m=np.array([0, 0, 5.0]), target_m=np.array([0, 0, 5.0]))
    offs, seps, t = [], [], 0.0
    for k in range(int((p.duration_s + 8.0) / dt)):
        t = k * dt
        if k == 50:
            ctl.reshape(p.offsets_m, p.duration_s)
        sp = ctl.tick(t, x, v, np.zeros(3), np.ones(3, bool))
        offs.append(ctl.offsets_m)
        v = v + sp.accel_mps2 * dt      # an ideal double integrator per vehicle
        x = x + v * dt
        d = [np.linalg.norm(x[i] - x[j]) for i, j in ((0, 1), (0, 2), (1, 2))]
        seps.append(min(d))
    offs_a = np.array(offs)
    assert np.array_equal(offs_a[50], OFFSETS) and np.allclose(offs_a[-1], new)
    assert not ctl.reshaping
    slot_speed = np.linalg.norm(np.diff(offs_a, axis=0), axis=2).max() / dt
    assert slot_speed <= reshape.RESHAPE_SPEED_MPS * 1.01   # smooth: no slot jumps
    assert min(seps) >= p.min_separation_m - 0.05
    assert np.linalg.norm(x - (np.array([0, 0, 5.0]) + new), axis=1).max() < 0.02


def test_reshape_refuses_bad_offsets_or_duration() -> None:
    ctl = FormationController(_law(), leader_start_m=np.zeros(3))
    with pytest.raises(SafetyError, match=r"expected offsets of shape \(3, 3\)"):
        ctl.reshape(np.zeros((2, 3)), 1.0)
    with pytest.raises(SafetyError, match="non-finite"):
        ctl.reshape(np.full((3, 3), np.nan), 1.0)
    with pytest.raises(SafetyError, match="duration_s: expected a number > 0"):
        ctl.reshape(OFFSETS, 0.0)
    assert not ctl.reshaping


def _plan_pairs(off: np.ndarray) -> np.ndarray:
    i, j = np.triu_indices(len(off), 1)
    return np.linalg.norm(off[i, :2] - off[j, :2], axis=1)


def test_the_landing_spread_puts_the_papers_footprint_apart_keeping_altitudes() -> None:
    paper = np.array([[0, 0, 0], [0.25, 0, 0.5], [0.5, 0.5, 0], [0.75, 0, 1], [1, 1, 0]],
                     dtype=float)
    candidates = reshape.landing_spreads(paper, 0.6)
    assert len(candidates) == 2            # the scaled footprint and the ring
    moves = [np.linalg.norm(c - paper, axis=1).max() for c in candidates]
    assert moves == sorted(moves)
    scaled = [c for c in candidates
              if np.allclose(_plan_pairs(c) / _plan_pairs(paper), 0.6 / 0.25)]
    assert len(scaled) == 1                # the scale keeps the shape
    for new in candidates:
        assert _plan_pairs(new).min() >= 0.6 - 1e-9
        np.testing.assert_array_equal(new[:, 2], paper[:, 2])
    # The scaled one moves every pair apart all along the blend: the reshape's check passes.
    plan = reshape.plan_reshape([f"v{k}" for k in range(5)], paper, scaled[0],
                                collision_distance_m=0.2, leader_pos_m=np.array([0, 0, 5.0]),
                                target_m=np.array([0, 0, 5.0]),
                                obstacle_centers_m=np.zeros((0, 3)),
                                obstacle_radii_m=np.zeros(0))
    assert plan.min_separation_m >= 0.25


def test_a_footprint_already_wide_enough_is_left_alone() -> None:
    chevron = np.array([[-9, -6, 0], [-4.5, -3, 0], [0, 0, 0], [4.5, -3, 0], [9, -6, 0]],
                       dtype=float)
    assert reshape.landing_spreads(chevron, 3.0) == []
    assert reshape.landing_spreads(chevron, 0.0) == []


def test_stacked_slots_go_on_a_ring_and_non_members_keep_their_offsets() -> None:
    stack = np.array([[0, 0, 0], [0, 0, 1], [0, 0, 2], [5, 5, 0]], dtype=float)
    members = np.array([True, True, True, False])
    candidates = reshape.landing_spreads(stack, 1.0, members)
    assert len(candidates) == 1            # no scale separates stacked slots
    new = candidates[0]
    assert _plan_pairs(new[:3]).min() >= 1.0 - 1e-9
    np.testing.assert_array_equal(new[3], stack[3])
    np.testing.assert_array_equal(new[:, 2], stack[:, 2])


def test_the_landing_spacing_defaults_to_three_collision_distances() -> None:
    assert reshape.landing_spacing_m(0.2, None) == pytest.approx(0.6)
    assert reshape.landing_spacing_m(0.2, 1.5) == 1.5
    assert reshape.landing_spacing_m(0.2, 0.0) == 0.0
