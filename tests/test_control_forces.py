"""The APF forces and sal: hand-computed values, F = −∇U by central differences, edge cases."""

from __future__ import annotations

import numpy as np
import pytest

from gcs_formation.control import (
    OBSTACLE_MIN_DISTANCE_M,
    Obstacles,
    damping,
    formation_attraction,
    formation_potential,
    obstacle_potential,
    obstacle_repulsion,
    sal,
    sal_slope,
    target_attraction,
    target_potential,
    vehicle_repulsion,
    vehicle_repulsion_magnitude,
    vehicle_repulsion_potential,
)
from gcs_formation.control.forces import _pairs_dense, _pairs_grid


def neg_grad(u, x: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """−∇u at x by central differences, for u: (..., 3) -> scalar."""
    g = np.zeros_like(x)
    for idx in np.ndindex(x.shape):
        xp, xm = x.copy(), x.copy()
        xp[idx] += h
        xm[idx] -= h
        g[idx] = -(float(u(xp)) - float(u(xm))) / (2 * h)
    return g


# --- sal ----------------------------------------------------------------------------------

def test_sal_hand_values():
    assert sal(np.array(0.5), 10, 0.1, 0.01) == pytest.approx(9.330329915368074)
    assert sal(np.array(0.005), 10, 0.1, 0.01) == pytest.approx(3.1547867224009667)
    assert sal(np.array(-0.5), 10, 0.1, 0.01) == pytest.approx(-9.330329915368074)
    assert sal(np.array(0.0), 10, 0.1, 0.01) == 0.0
    assert sal_slope(10, 0.1, 0.01) == pytest.approx(10 / 0.01**0.9)


def test_sal_odd_and_elementwise():
    x = np.random.default_rng(3).normal(scale=0.05, size=(7, 3))
    y = sal(x, 30.0, 0.1, 0.01)
    assert y.shape == (7, 3)
    np.testing.assert_allclose(sal(-x, 30.0, 0.1, 0.01), -y, rtol=0, atol=1e-15)
    # per axis: each element depends only on itself
    np.testing.assert_allclose(y[2, 1], sal(np.array(x[2, 1]), 30.0, 0.1, 0.01))


@pytest.mark.parametrize("delta", [0.01, 0.1, 1.0])
def test_sal_continuous_at_delta(delta):
    eps = 1e-12
    for sign in (1.0, -1.0):
        inside = sal(np.array(sign * (delta - eps)), 10, 0.1, delta)
        outside = sal(np.array(sign * (delta + eps)), 10, 0.1, delta)
        assert inside == pytest.approx(sign * 10 * delta**0.1, rel=1e-9)
        assert outside == pytest.approx(inside, rel=1e-9)


# --- target attraction --------------------------------------------------------------------

T = np.array([19.0, 19.0, 19.0])


def test_target_attraction_hand_values():
    far = target_attraction(np.zeros(3), T, alpha1=1.0, d_tmin=10.0)
    np.testing.assert_allclose(far, [19, 19, 19])
    near = np.array([16.0, 19.0, 19.0])          # d = 3 < d_tmin: alpha1 d_tmin n
    np.testing.assert_allclose(target_attraction(near, T, alpha1=2.0, d_tmin=10.0), [20, 0, 0])
    close = np.array([18.75, 19.0, 19.0])        # d = 0.25
    np.testing.assert_allclose(target_attraction(close, T, alpha1=1.0, d_tmin=10.0), [10, 0, 0])
    np.testing.assert_allclose(
        target_attraction(close, T, alpha1=1.0, d_tmin=10.0, r_goal=0.5), [5, 0, 0])
    np.testing.assert_array_equal(
        target_attraction(T.copy(), T, alpha1=1.0, d_tmin=10.0, r_goal=0.5), [0, 0, 0])
    np.testing.assert_array_equal(target_attraction(T.copy(), T, alpha1=1.0, d_tmin=10.0),
                                  [0, 0, 0])


@pytest.mark.parametrize("r_goal", [None, 0.5])
@pytest.mark.parametrize("dist", [0.2, 0.7, 4.0, 15.0])
def test_target_attraction_is_minus_grad(r_goal, dist):
    u = np.random.default_rng(int(dist * 10)).normal(size=3)
    x = T + dist * u / np.linalg.norm(u)
    kw = dict(alpha1=1.5, d_tmin=10.0, r_goal=r_goal)
    f = target_attraction(x, T, **kw)
    g = neg_grad(lambda p: target_potential(p, T, **kw), x)
    np.testing.assert_allclose(f, g, rtol=1e-6, atol=1e-6)


def test_target_attraction_broadcasts():
    x = np.array([[0.0, 0, 0], [16.0, 19, 19]])
    out = target_attraction(x, T, alpha1=1.0, d_tmin=10.0)
    np.testing.assert_allclose(out, [[19, 19, 19], [10, 0, 0]])


# --- formation-point attraction -----------------------------------------------------------

def test_formation_attraction_hand_values():
    x = np.zeros((3, 3))
    slots = np.array([[0.003, 0, 0], [0.3, 0.4, 0], [0, 0, -2]])
    out = formation_attraction(x, slots, alpha2=2.0, d_bmin=0.005)
    np.testing.assert_allclose(out, [[0, 0, 0], [0.6, 0.8, 0], [0, 0, -4]])


def test_formation_attraction_is_minus_grad():
    rng = np.random.default_rng(5)
    x = rng.normal(size=(4, 3))
    slots = rng.normal(size=(4, 3))
    f = formation_attraction(x, slots, alpha2=3.0, d_bmin=0.005)
    g = neg_grad(lambda p: formation_potential(p, slots, alpha2=3.0, d_bmin=0.005).sum(), x)
    np.testing.assert_allclose(f, g, rtol=1e-6, atol=1e-6)


# --- obstacle repulsion -------------------------------------------------------------------

ONE = Obstacles(centers_m=np.zeros((1, 3)), radii_m=np.zeros(1))


def test_obstacle_hand_values():
    x = np.array([1.0, 0, 0])
    np.testing.assert_allclose(obstacle_repulsion(x, ONE, alpha4=400, d_o=2), [200, 0, 0])
    np.testing.assert_allclose(
        obstacle_repulsion(x, ONE, alpha4=400, d_o=2, gradient=False), [400, 0, 0])
    ball = Obstacles(centers_m=np.zeros((1, 3)), radii_m=np.array([0.5]))
    np.testing.assert_allclose(  # distance is to the surface: d = 1 again
        obstacle_repulsion(np.array([0, -1.5, 0]), ball, alpha4=400, d_o=2), [0, -200, 0])
    np.testing.assert_array_equal(
        obstacle_repulsion(np.array([0, 0, 2.6]), ball, alpha4=400, d_o=2), [0, 0, 0])


def test_obstacle_inside_is_finite_and_pushes_out():
    ball = Obstacles(centers_m=np.array([[1.0, 1, 1]]), radii_m=np.array([0.5]))
    inside = obstacle_repulsion(np.array([1.2, 1, 1]), ball, alpha4=400, d_o=2)
    d = OBSTACLE_MIN_DISTANCE_M
    np.testing.assert_allclose(inside, [400 * (1 / d - 0.5) / d**2, 0, 0])
    assert inside[0] == pytest.approx(3.98e8)
    centre = obstacle_repulsion(np.array([1.0, 1, 1]), ball, alpha4=400, d_o=2)
    assert centre[2] > 0 and centre[0] == 0 and centre[1] == 0     # straight up
    assert np.isfinite(obstacle_repulsion(np.ones(3), ball, alpha4=400, d_o=2,
                                          gradient=False)).all()


def test_obstacle_sums_over_obstacles_and_vehicles():
    two = Obstacles(centers_m=np.array([[0.0, 0, 0], [2.0, 0, 0]]), radii_m=np.zeros(2))
    x = np.array([[1.0, 0, 0], [1.0, 1.0, 0]])
    out = obstacle_repulsion(x, two, alpha4=400, d_o=2)
    np.testing.assert_allclose(out[0], [0, 0, 0], atol=1e-12)          # cancel at the middle
    d = np.sqrt(2)
    mag = 400 * (1 / d - 0.5) / d**2
    np.testing.assert_allclose(out[1], [0, 2 * mag / d, 0])
    assert obstacle_repulsion(x, Obstacles.none(), alpha4=400, d_o=2).shape == (2, 3)


def test_obstacle_gradient_is_minus_grad():
    rng = np.random.default_rng(11)
    obs = Obstacles(centers_m=rng.uniform(-2, 2, size=(4, 3)), radii_m=rng.uniform(0, 0.5, 4))
    checked = 0
    for x in rng.uniform(-3, 3, size=(40, 3)):
        d = np.linalg.norm(x - obs.centers_m, axis=1) - obs.radii_m
        if (d < 0.05).any() or (np.abs(d - 2.0) < 1e-3).any():
            continue
        f = obstacle_repulsion(x, obs, alpha4=400, d_o=2)
        g = neg_grad(lambda p: obstacle_potential(p, obs, alpha4=400, d_o=2), x)
        np.testing.assert_allclose(f, g, rtol=1e-5, atol=1e-5)
        checked += 1
    assert checked >= 10


# --- inter-vehicle repulsion --------------------------------------------------------------

def test_vehicle_repulsion_hand_values():
    assert vehicle_repulsion_magnitude(np.array(0.2), alpha3=10, d_safe=0.5) == pytest.approx(
        19.30050538172711)
    assert vehicle_repulsion_magnitude(np.array(0.5), alpha3=10, d_safe=0.5) == 0.0
    assert vehicle_repulsion_magnitude(np.array(0.02), alpha3=10, d_safe=0.05,
                                       corrected=False) == pytest.approx(-328.35833295834016)
    x = np.array([[0.0, 0, 0], [0.2, 0, 0], [5.0, 0, 0]])
    out = vehicle_repulsion(x, alpha3=10, d_safe=0.5)
    np.testing.assert_allclose(out, [[-19.30050538172711, 0, 0], [19.30050538172711, 0, 0],
                                     [0, 0, 0]])
    printed = vehicle_repulsion(np.array([[0.0, 0, 0], [0.02, 0, 0]]), alpha3=10, d_safe=0.05,
                                corrected=False)
    assert printed[0, 0] > 0 > printed[1, 0]          # the print pulls the pair together


def test_vehicle_repulsion_grows_and_stays_finite():
    mags = vehicle_repulsion_magnitude(np.array([0.4, 0.1, 0.01, 1e-3, 1e-9, 0.0]),
                                       alpha3=10, d_safe=0.5)
    assert (np.diff(mags[:4]) > 0).all() and np.isfinite(mags).all()
    same = vehicle_repulsion(np.zeros((3, 3)), alpha3=10, d_safe=0.5)
    np.testing.assert_array_equal(same, np.zeros((3, 3)))   # coincident: no direction
    at = vehicle_repulsion_magnitude(np.array(0.05 + 1e-15), alpha3=10, d_safe=0.05 + 2e-15,
                                     corrected=False)
    assert np.isfinite(at)


def test_vehicle_repulsion_is_minus_grad_of_corrected_potential():
    rng = np.random.default_rng(2)
    x = rng.uniform(0, 0.4, size=(6, 3))
    f = vehicle_repulsion(x, alpha3=10, d_safe=0.5)
    g = neg_grad(lambda p: vehicle_repulsion_potential(p, alpha3=10, d_safe=0.5), x)
    assert np.abs(f).max() > 1.0
    np.testing.assert_allclose(f, g, rtol=1e-5, atol=1e-5)


def _fleets():
    """(positions, d_safe) exercising each path of the grid pair search."""
    rng = np.random.default_rng(7)
    uniform = rng.uniform(0, 4, size=(300, 3))                     # cell table path
    crowded = rng.uniform(0, 0.6, size=(120, 3))                   # > 8 per cell: runs path
    spread = (rng.integers(0, 3, size=(200, 3)) * 1000.0            # huge box: cells grown
              + rng.uniform(0, 1.5, size=(200, 3)))
    tight = rng.uniform(0, 1.0, size=(400, 3))                     # small d_safe: cells grown
    return {"uniform": (uniform, 0.5), "crowded": (crowded, 0.5), "spread": (spread, 0.5),
            "tight": (tight, 0.05)}


@pytest.mark.parametrize("kind", ["uniform", "crowded", "spread", "tight"])
def test_vehicle_repulsion_grid_matches_dense_and_is_antisymmetric(kind):
    x, ds = _fleets()[kind]
    i_d, j_d = _pairs_dense(x, ds)
    i_g, j_g = _pairs_grid(x, ds)
    assert len(i_d) > 20
    want = sorted(zip(i_d.tolist(), j_d.tolist(), strict=True))
    got = sorted((min(a, b), max(a, b)) for a, b in zip(i_g.tolist(), j_g.tolist(), strict=True))
    assert got == want
    f = vehicle_repulsion(x, alpha3=10, d_safe=ds)
    np.testing.assert_allclose(f.sum(axis=0), 0, atol=1e-7)     # action = reaction
    # a shifted fleet (different cell boundaries) feels the same forces
    np.testing.assert_allclose(vehicle_repulsion(x + 123.37, alpha3=10, d_safe=ds), f,
                               atol=1e-7)
    # and equals the explicit O(n²) sum
    diff = x[:, None, :] - x[None, :, :]
    d = np.linalg.norm(diff, axis=2)
    np.fill_diagonal(d, np.inf)
    mag = vehicle_repulsion_magnitude(d, alpha3=10, d_safe=ds)
    np.testing.assert_allclose(f, (mag[..., None] * diff / d[..., None]).sum(axis=1),
                               atol=1e-7)


def test_vehicle_repulsion_active_mask():
    x = np.array([[0.0, 0, 0], [0.2, 0, 0], [0.0, 0.2, 0]])
    out = vehicle_repulsion(x, alpha3=10, d_safe=0.5, active=np.array([True, True, False]))
    np.testing.assert_allclose(out, vehicle_repulsion(
        np.vstack([x[:2], [[9, 9, 9]]]), alpha3=10, d_safe=0.5) * [[1], [1], [0]])


# --- damping ------------------------------------------------------------------------------

def test_damping_hand_values():
    v = np.array([[1.0, 2, 3]])
    np.testing.assert_allclose(damping(v, alpha5=50), [[-50, -100, -150]])
    np.testing.assert_allclose(damping(v, alpha5=50, v_ref=np.ones(3)), [[0, -50, -100]])


# m = 3: plain-float point path, dense batched path; m = 20: numpy point path, and with
# 133 points x 20 obstacles > 2048 pairs, the sparse batched path.
@pytest.mark.parametrize("m", [3, 20])
@pytest.mark.parametrize("gradient", [True, False])
def test_single_point_paths_equal_the_batched_ones(m, gradient):
    rng = np.random.default_rng(m)
    obs = Obstacles(centers_m=rng.uniform(-2, 2, size=(m, 3)), radii_m=rng.uniform(0, 0.6, m))
    pts = np.vstack([rng.uniform(-3, 3, size=(130, 3)), obs.centers_m[:2],
                     obs.centers_m[2] + [0.1, 0, 0]])        # at a centre, inside a ball
    batched = obstacle_repulsion(pts, obs, alpha4=400, d_o=2, gradient=gradient)
    for p, want in zip(pts, batched, strict=True):
        np.testing.assert_allclose(obstacle_repulsion(p, obs, alpha4=400, d_o=2,
                                                      gradient=gradient), want, rtol=1e-12)
    for r_goal in (None, 0.5):
        kw = dict(alpha1=1.0, d_tmin=10.0, r_goal=r_goal)
        tgt = np.array([0.3, 0.2, 0.1])
        many = np.vstack([pts * 5, tgt, tgt + 0.1])
        rows = target_attraction(many, tgt, **kw)
        for p, want in zip(many, rows, strict=True):
            np.testing.assert_allclose(target_attraction(p, tgt, **kw), want, rtol=1e-12)
