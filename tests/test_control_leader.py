"""The leader reference's F_l and the loop-closure force: trigger, formula, seed, and a trap."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from gcs_formation.control import (
    PAPER_GAINS,
    Obstacles,
    Switches,
    leader_accel,
    loop_closure,
    obstacle_repulsion,
    target_attraction,
)

IMPROVED = Switches.for_variant("improved")
PAPER = Switches.for_variant("paper")


def lc(f_t, f_o, f_k, *, paper: bool, eta: float = 0.5, seed: int = 0):
    return loop_closure(np.asarray(f_t, float), np.asarray(f_o, float), np.asarray(f_k, float),
                        alpha6=1.0, eta=eta, rng=np.random.default_rng(seed),
                        trigger_excludes_damping=not paper, signed_noise=not paper)


def test_trigger_improved_ignores_damping_paper_includes_it():
    # cruising at terminal speed: F_t balances F_k, no obstacle
    f_t, f_o, f_k = [10.0, 0, 0], [0, 0, 0], [-10.0, 0, 0]
    assert lc(f_t, f_o, f_k, paper=True)[1] is True        # the printed trigger misfires
    assert lc(f_t, f_o, f_k, paper=False)[1] is False
    # a trap: the obstacle cancels the attraction, the vehicle is moving
    f_t, f_o, f_k = [10.0, 0, 0], [-9.8, 0, 0], [-5.0, 0, 0]
    assert lc(f_t, f_o, f_k, paper=False)[1] is True
    assert lc(f_t, f_o, f_k, paper=True)[1] is False
    assert lc([10.0, 0, 0], [-9.0, 0, 0], [0, 0, 0], paper=False)[1] is False   # |F| = 1 > eta
    assert lc([10.0, 0, 0], [-10.0, 0, 0], [0, 0, 0], paper=False, eta=0.0)[1] is False
    off = loop_closure(np.zeros(3), np.zeros(3), np.zeros(3), alpha6=1, eta=0.5,
                       rng=np.random.default_rng(0), trigger_excludes_damping=True,
                       signed_noise=True, allowed=False)
    assert off[1] is False and not off[0].any()


def test_loop_force_formula_hand_computed():
    f_t = np.array([10.0, 0, 0])
    f_o = np.array([-10.0, 0, 0])
    f_h, on = lc(f_t, f_o, np.zeros(3), paper=False, seed=42)
    m = np.random.default_rng(42).uniform(-1, 1, 3)
    a = f_t + 0.01 * m * 10.0
    h1 = a - f_o * (a @ f_o) / (f_o @ f_o)        # = (0, 0.1 m_y, 0.1 m_z)
    np.testing.assert_allclose(h1, [0, 0.1 * m[1], 0.1 * m[2]], atol=1e-12)
    assert on
    np.testing.assert_allclose(f_h, h1 / np.sqrt(h1 @ h1 + 1e-6), atol=1e-12)
    assert f_h[0] == pytest.approx(0, abs=1e-12)            # sideways: perpendicular to B
    # paper noise is in [0, 1]^3
    f_h_p, _ = lc(f_t, f_o, [0, 0, 0], paper=True, seed=42)
    m_p = np.random.default_rng(42).uniform(0, 1, 3)
    np.testing.assert_allclose(f_h_p[1:] / np.linalg.norm(f_h_p[1:]),
                               m_p[1:] / np.linalg.norm(m_p[1:]))


def test_loop_force_b_zero_and_f_t_zero_are_guarded():
    f_h, on = lc([0.2, 0, 0], [0, 0, 0], [0, 0, 0], paper=False)     # B = 0: no projection
    assert on and np.isfinite(f_h).all() and f_h[0] > 0.9
    f_h, on = lc([0, 0, 0], [0, 0, 0], [0, 0, 0], paper=False)       # nothing at all
    assert on and np.array_equal(f_h, np.zeros(3))


def test_loop_closure_reproducible_with_seed_and_rng_used_only_when_firing():
    f = ([10.0, 0, 0], [-10.0, 0, 0], [0, 0, 0])
    a1, _ = lc(*f, paper=False, seed=7)
    a2, _ = lc(*f, paper=False, seed=7)
    b, _ = lc(*f, paper=False, seed=8)
    np.testing.assert_array_equal(a1, a2)
    assert not np.allclose(a1, b)
    rng = np.random.default_rng(5)
    state = rng.bit_generator.state
    loop_closure(np.array([10.0, 0, 0]), np.zeros(3), np.zeros(3), alpha6=1, eta=0.5, rng=rng,
                 trigger_excludes_damping=True, signed_noise=True)
    assert rng.bit_generator.state == state


def test_leader_accel_is_the_sum_of_its_forces():
    obs = Obstacles(centers_m=np.array([[2.0, 2, 4]]), radii_m=np.zeros(1))
    x_d = np.array([1.5, 1.5, 2.5])
    v_d = np.array([0.3, 0.2, 0.1])
    tgt = np.array([19.0, 19, 19])
    out = leader_accel(x_d, v_d, tgt, obs, PAPER_GAINS, IMPROVED, np.random.default_rng(0))
    want = (target_attraction(x_d, tgt, alpha1=1, d_tmin=10, r_goal=0.5)
            + obstacle_repulsion(x_d, obs, alpha4=400, d_o=2) - 50 * v_d)
    assert not out.loop_closure_active
    np.testing.assert_allclose(out.accel_mps2, want)


def test_improved_trigger_is_suppressed_at_the_goal():
    tgt = np.array([19.0, 19, 19])
    at_goal = tgt + np.array([0.001, 0, 0])                # |F_t| = 0.02 <= eta but this is arrival
    out = leader_accel(at_goal, np.zeros(3), tgt, Obstacles.none(), PAPER_GAINS, IMPROVED,
                       np.random.default_rng(0))
    assert not out.loop_closure_active
    out = leader_accel(at_goal, np.zeros(3), tgt, Obstacles.none(),
                       dataclasses.replace(PAPER_GAINS, d_tmin=0.0), PAPER,
                       np.random.default_rng(0))
    assert out.loop_closure_active is True       # the printed trigger has no goal exclusion
    far = leader_accel(np.zeros(3), np.array([0.38, 0.38, 0.38]), tgt, Obstacles.none(),
                       PAPER_GAINS, PAPER, np.random.default_rng(0))
    assert far.loop_closure_active               # printed trigger fires in plain cruise


def fly_leader(switches: Switches, eta: float, seconds: float, dt: float = 0.005):
    """Integrate the leader reference alone (semi-implicit Euler) through a trap."""
    obs = Obstacles(centers_m=np.array([[10.0, 0, 0]]), radii_m=np.array([1.0]))
    tgt = np.array([20.0, 0, 0])
    gains = dataclasses.replace(PAPER_GAINS, eta=eta)
    rng = np.random.default_rng(1)
    x, v = np.zeros(3), np.zeros(3)
    fired = 0
    for _ in range(int(seconds / dt)):
        out = leader_accel(x, v, tgt, obs, gains, switches, rng)
        fired += out.loop_closure_active
        v = v + out.accel_mps2 * dt
        x = x + v * dt
        if np.linalg.norm(x - tgt) < 0.1:
            break
    return x, fired


def test_trap_stalls_without_loop_closure_and_escapes_with_it():
    # The obstacle sits on the straight line to the target: attraction and repulsion cancel
    # at x ~ 7.3 m (F_t + F_o = 0), so the reference stops 12.7 m short.
    x, fired = fly_leader(IMPROVED, eta=0.0, seconds=60.0)
    assert fired == 0
    assert np.linalg.norm(x - [20, 0, 0]) > 12 and abs(x[0] - 7.31) < 0.05
    x, fired = fly_leader(IMPROVED, eta=PAPER_GAINS.eta, seconds=200.0)
    assert fired > 0
    assert np.linalg.norm(x - [20, 0, 0]) < 0.1


PAPER_OBSTACLES = Obstacles(
    centers_m=np.array([[2, 2, 4], [4.5, 4.5, 2], [7, 7.5, 6], [10, 10, 11.5], [13, 13.5, 12.5],
                        [17, 15, 17]], float),
    radii_m=np.zeros(6))


def fly_paper_reference(switches: Switches, seconds: float = 140.0, dt: float = 0.005):
    """The paper scenario's leader reference alone (it does not depend on the vehicles)."""
    tgt = np.array([19.0, 19, 19])
    rng = np.random.default_rng(0)
    x, v = np.zeros(3), np.zeros(3)
    fired, steps, arrival, margin = 0, 0, None, np.inf
    g = PAPER_GAINS
    for k in range(int(seconds / dt)):
        if np.linalg.norm(tgt - x) > g.r_goal:
            f = (target_attraction(x, tgt, alpha1=g.alpha1, d_tmin=g.d_tmin, r_goal=g.r_goal)
                 + obstacle_repulsion(x, PAPER_OBSTACLES, alpha4=g.alpha4, d_o=g.d_o))
            margin = min(margin, float(np.linalg.norm(f)))
        out = leader_accel(x, v, tgt, PAPER_OBSTACLES, g, switches, rng)
        fired += out.loop_closure_active
        steps += 1
        v = v + out.accel_mps2 * dt
        x = x + v * dt
        if arrival is None and np.linalg.norm(x - tgt) < 0.1:
            arrival = (k + 1) * dt
    return fired / steps, arrival, margin


def test_eta_never_fires_in_the_paper_scenario_under_improved():
    fraction, arrival, margin = fly_paper_reference(IMPROVED)
    assert fraction == 0.0
    assert arrival is not None and 120 < arrival < 128          # ERRATA §6: 124 s
    assert margin > 10 * PAPER_GAINS.eta                          # measured 6.2 m/s² at 1 ms


def test_printed_trigger_fires_in_plain_cruise_of_the_paper_scenario():
    fraction, arrival, _ = fly_paper_reference(PAPER)
    assert 0.3 < fraction < 0.55                                  # ERRATA §6: 43 % (140 s)
    assert arrival is not None and 113 < arrival < 121            # ERRATA §6: 117 s
