"""FormationLaw end to end: composition, invariances, variants, and input validation."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from gcs_formation.control import (
    PAPER_GAINS,
    ControlInputError,
    FormationLaw,
    Gains,
    Obstacles,
    Switches,
    adjacency,
    formation_attraction,
    obstacle_repulsion,
    pinning,
    sal,
    vehicle_repulsion,
)
from gcs_formation.control.slide import obstacle_normal_damping, obstacle_slide

OFFSETS = np.array([[0, 0, 0], [0.25, 0, 0.5], [0.5, 0.5, 0], [0.75, 0, 1], [1, 1, 0]], float)
NAMES = ["leader", "f1", "f2", "f3", "f4"]
OBST = Obstacles(centers_m=np.array([[2, 2, 4], [4.5, 4.5, 2], [7, 7.5, 6], [10, 10, 11.5],
                                     [13, 13.5, 12.5], [17, 15, 17]], float),
                 radii_m=np.zeros(6))


def paper_law(variant: str = "improved", **kw) -> FormationLaw:
    args = dict(gains=PAPER_GAINS, switches=Switches.for_variant(variant), offsets_m=OFFSETS,
                adjacency=adjacency(NAMES, "ring"), pinning=pinning(NAMES), obstacles=OBST,
                target_m=np.array([19.0, 19, 19]))
    args.update(kw)
    return FormationLaw(**args)


def busy_state(n: int = 5, seed: int = 0):
    """Vehicles off their slots, close to each other and inside obstacle ranges."""
    rng = np.random.default_rng(seed)
    x_d = np.array([2.0, 2.0, 2.5])
    x = x_d + OFFSETS[:n] + rng.normal(scale=0.1, size=(n, 3))
    v = rng.normal(scale=0.3, size=(n, 3))
    return x, v, x_d, np.array([0.3, 0.3, 0.3]), np.array([0.1, -0.2, 0.05])


def test_table1_and_variants():
    g = PAPER_GAINS
    assert (g.alpha, g.gamma, g.a, g.b) == (10, 3, 0.1, 0.01)
    assert (g.alpha1, g.alpha2, g.alpha3, g.alpha4, g.alpha5, g.alpha6) == (1, 1, 10, 400, 50, 1)
    assert (g.d_tmin, g.d_bmin, g.d_safe, g.d_o) == (10, 0.005, 0.05, 2)
    assert (g.k1, g.k2, g.k3, g.k4) == (500, 10, 100, 1)
    assert g.eta == 0.5 and g.r_goal == 0.5 and g.delta == 0.01
    imp = Switches.for_variant("improved")
    assert imp.target_near_scaled and imp.relative_damping and imp.signed_loop_noise
    assert imp.loop_trigger_excludes_damping and imp.min_d_safe == 0.5
    pap = Switches.for_variant("paper")
    assert not (pap.target_near_scaled or pap.relative_damping or pap.signed_loop_noise
                or pap.loop_trigger_excludes_damping) and pap.min_d_safe == 0.0
    assert pap.obstacle_gradient and pap.repulsion_corrected
    lit = Switches.for_variant("printed")
    assert not (lit.obstacle_gradient or lit.repulsion_corrected)
    assert paper_law("improved").d_safe_m == 0.5 and paper_law("paper").d_safe_m == 0.05


def test_vehicles_composition_matches_the_formula():
    law = paper_law("improved")
    law = dataclasses.replace(law, switches=dataclasses.replace(law.switches,
                                                                obstacle_slide=True))
    x, v, x_d, v_d, a_d = busy_state()
    g = law.gains
    slots = x_d + OFFSETS
    lap = np.diag(law.adjacency.sum(1)) - law.adjacency
    pull = (a_d - sal(x - slots, 10, 0.1, 0.01) - sal(v - v_d, 30, 0.1, 0.01)
            - lap @ (x - OFFSETS) - 3 * lap @ v
            + 500 * formation_attraction(x, slots, alpha2=1, d_bmin=0.005)
            + 10 * vehicle_repulsion(x, alpha3=10, d_safe=0.5)
            - 50 * (v - v_d))
    # obstacle_slide (improved): the blocked pull turned along the surface, and the law's own
    # k_v on the velocity into the obstacle, with the repulsion.
    want = (pull + obstacle_slide(x, pull, slots, OBST, d_o=2)
            + 100 * obstacle_repulsion(x, OBST, alpha4=400, d_o=2)
            + obstacle_normal_damping(x, v, OBST, d_o=2, sal_p=30, sal_a=0.1, sal_delta=0.01,
                                      linear_per_s=50))
    assert np.abs(obstacle_slide(x, pull, slots, OBST, d_o=2)).max() > 0  # it acts here
    # The slide acts under a cap (one far above these forces: the sum is not scaled).
    np.testing.assert_allclose(law.vehicles(x, v, x_d, v_d, a_d, accel_limit_mps2=1e12), want,
                               rtol=1e-12, atol=1e-6)
    # Uncapped, the pull it would turn is unbounded: the law without the slide.
    plain = dataclasses.replace(law, switches=dataclasses.replace(law.switches,
                                                                  obstacle_slide=False))
    np.testing.assert_allclose(law.vehicles(x, v, x_d, v_d, a_d),
                               plain.vehicles(x, v, x_d, v_d, a_d), rtol=1e-12, atol=1e-9)
    # paper damping is absolute
    pap = paper_law("paper")
    diff = pap.vehicles(x, v, x_d, v_d, a_d) - dataclasses.replace(
        pap, switches=dataclasses.replace(pap.switches, relative_damping=True)).vehicles(
        x, v, x_d, v_d, a_d)
    np.testing.assert_allclose(diff, np.tile(-g.k4 * g.alpha5 * v_d, (5, 1)), atol=1e-9)


def test_in_formation_at_rest_only_a_d_and_obstacles_remain():
    law = paper_law("improved", obstacles=Obstacles.none())
    x_d = np.array([5.0, 6.0, 7.0])
    v_d = np.array([0.2, 0.1, 0.0])
    a_d = np.array([0.01, 0.02, 0.03])
    u = law.vehicles(x_d + OFFSETS, np.tile(v_d, (5, 1)), x_d, v_d, a_d)
    np.testing.assert_allclose(u, np.tile(a_d, (5, 1)), atol=1e-12)


def test_unpinned_vehicle_has_no_sal_term():
    pin = np.array([1.0, 1, 0, 1, 1])
    law = paper_law("improved", pinning=pin, obstacles=Obstacles.none(),
                    adjacency=np.zeros((5, 5)))
    x_d = np.zeros(3)
    x = OFFSETS.copy()
    x[2] += [0.003, 0, 0]                         # inside d_bmin: F_b is zero too
    u = law.vehicles(x, np.zeros((5, 3)), x_d, np.zeros(3), np.zeros(3))
    np.testing.assert_allclose(u[2], 0, atol=1e-12)
    x[1] += [0.003, 0, 0]
    u = law.vehicles(x, np.zeros((5, 3)), x_d, np.zeros(3), np.zeros(3))
    assert u[1, 0] == pytest.approx(-sal(np.array(0.003), 10, 0.1, 0.01))


@pytest.mark.parametrize("variant", ["improved", "paper"])
def test_translation_invariance(variant):
    law = paper_law(variant)
    x, v, x_d, v_d, a_d = busy_state()
    shift = np.array([123.25, -47.5, 9.75])
    moved = paper_law(variant, target_m=law.target_m + shift,
                      obstacles=Obstacles(centers_m=OBST.centers_m + shift,
                                          radii_m=OBST.radii_m))
    u0 = law.vehicles(x, v, x_d, v_d, a_d)
    u1 = moved.vehicles(x + shift, v, x_d + shift, v_d, a_d)
    assert np.abs(u0).max() > 10
    np.testing.assert_allclose(u1, u0, rtol=1e-9, atol=1e-7)
    lo0 = law.leader(x_d, v_d, np.random.default_rng(3))
    lo1 = moved.leader(x_d + shift, v_d, np.random.default_rng(3))
    np.testing.assert_allclose(lo1.accel_mps2, lo0.accel_mps2, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("n", [5, 120])
def test_permutation_equivariance(n):
    rng = np.random.default_rng(n)
    off = rng.uniform(-3, 3, size=(n, 3))
    adj = adjacency([str(i) for i in range(n)], "ring")
    adj = adj * rng.uniform(0.5, 2, size=(n, n))             # weighted, directed
    pin = (rng.uniform(size=n) < 0.7).astype(float)
    obs = Obstacles(centers_m=rng.uniform(-3, 3, size=(3, 3)), radii_m=np.array([0, .3, .5]))
    law = FormationLaw(gains=PAPER_GAINS, switches=Switches.for_variant("improved"),
                       offsets_m=off, adjacency=adj, pinning=pin, obstacles=obs,
                       target_m=np.zeros(3))
    x_d = np.array([0.1, 0.2, 0.3])
    x = x_d + off + rng.normal(scale=0.3, size=(n, 3))
    v = rng.normal(size=(n, 3))
    p = rng.permutation(n)
    lawp = FormationLaw(gains=PAPER_GAINS, switches=Switches.for_variant("improved"),
                        offsets_m=off[p], adjacency=adj[np.ix_(p, p)], pinning=pin[p],
                        obstacles=obs, target_m=np.zeros(3))
    u = law.vehicles(x, v, x_d, np.zeros(3), np.ones(3))
    up = lawp.vehicles(x[p], v[p], x_d, np.zeros(3), np.ones(3))
    np.testing.assert_allclose(up, u[p], rtol=1e-10, atol=1e-8)


def test_active_mask_equals_the_law_over_the_active_subset():
    law = paper_law("improved")
    x, v, x_d, v_d, a_d = busy_state()
    active = np.array([True, False, True, True, False])
    u = law.vehicles(x, v, x_d, v_d, a_d, active=active)
    sub = paper_law("improved", offsets_m=OFFSETS[active],
                    adjacency=law.adjacency[np.ix_(active, active)], pinning=np.ones(3))
    np.testing.assert_allclose(u[active], sub.vehicles(x[active], v[active], x_d, v_d, a_d),
                               atol=1e-9)
    np.testing.assert_array_equal(u[~active], 0)


def test_outputs_finite_in_degenerate_geometry():
    law = paper_law("improved", obstacles=Obstacles(centers_m=np.zeros((1, 3)),
                                                    radii_m=np.array([1.0])))
    x = np.zeros((5, 3))                  # all coincident, all at an obstacle's centre
    u = law.vehicles(x, np.zeros((5, 3)), np.zeros(3), np.zeros(3), np.zeros(3))
    assert np.isfinite(u).all()
    lo = law.leader(np.array([19.0, 19, 19]), np.zeros(3), np.random.default_rng(0))
    assert np.isfinite(lo.accel_mps2).all()
    lit = paper_law("printed")
    x = OFFSETS.copy()
    x[1] = x[0] + [0.05, 0, 0]            # exactly at the printed force's singularity
    assert np.isfinite(lit.vehicles(x, np.zeros((5, 3)), np.zeros(3), np.zeros(3),
                                    np.zeros(3))).all()


def test_law_arrays_are_frozen_copies():
    off = OFFSETS.copy()
    law = paper_law("improved", offsets_m=off)
    off[0, 0] = 99.0
    assert law.offsets_m[0, 0] == 0.0
    with pytest.raises(ValueError):
        law.offsets_m[0, 0] = 1.0
    assert law.with_target(np.ones(3)).target_m.tolist() == [1, 1, 1]


# --- validation at the public boundary ----------------------------------------------------

def call(law, **over):
    x, v, x_d, v_d, a_d = busy_state()
    args = dict(x=x, v=v, x_d=x_d, v_d=v_d, a_d=a_d) | over
    return law.vehicles(args["x"], args["v"], args["x_d"], args["v_d"], args["a_d"],
                        **({"active": over["active"]} if "active" in over else {}))


NAN_ROW2 = np.zeros((5, 3))
NAN_ROW2[2, 1] = np.nan


@pytest.mark.parametrize(("over", "message"), [
    (dict(x=np.zeros((4, 3))), r"x: expected shape \(5, 3\), got \(4, 3\)"),
    (dict(x=np.zeros((5, 2))), r"x: expected shape \(5, 3\), got \(5, 2\)"),
    (dict(v=NAN_ROW2), r"v: non-finite value in row 2"),
    (dict(x=np.full((5, 3), np.inf)), r"x: non-finite value in row 0"),
    (dict(x_d=np.zeros(2)), r"x_d: expected shape \(3,\), got \(2,\)"),
    (dict(v_d=np.zeros((1, 3))), r"v_d: expected shape \(3,\), got \(1, 3\)"),
    (dict(a_d=np.array([0, np.nan, 0])), r"a_d: non-finite value"),
    (dict(x=[["a", "b", "c"]] * 5), r"x: expected an array of numbers"),
    (dict(active=np.ones(5)), r"active: expected a bool array of shape \(5,\)"),
    (dict(active=np.ones(4, bool)), r"active: expected a bool array of shape \(5,\)"),
])
def test_vehicles_rejects_bad_inputs(over, message):
    with pytest.raises(ControlInputError, match=message):
        call(paper_law(), **over)


def test_leader_rejects_bad_inputs():
    law = paper_law()
    with pytest.raises(ControlInputError, match=r"x_d: non-finite"):
        law.leader(np.array([np.nan, 0, 0]), np.zeros(3), np.random.default_rng(0))
    with pytest.raises(ControlInputError, match=r"v_d: expected shape \(3,\)"):
        law.leader(np.zeros(3), np.zeros(4), np.random.default_rng(0))


@pytest.mark.parametrize(("over", "message"), [
    (dict(offsets_m=np.zeros((0, 3))), "offsets_m: expected at least one vehicle"),
    (dict(offsets_m=np.zeros(3)), r"offsets_m: expected shape \(n, 3\)"),
    (dict(adjacency=np.zeros((4, 4))), r"adjacency: expected shape \(5, 5\), got \(4, 4\)"),
    (dict(adjacency=-np.ones((5, 5))), r"adjacency: expected finite a_ij >= 0"),
    (dict(pinning=np.ones(3)), r"pinning: expected shape \(5,\), got \(3,\)"),
    (dict(pinning=-np.ones(5)), r"pinning: expected weights >= 0"),
    (dict(target_m=[1, 2]), r"target_m: expected shape \(3,\)"),
    (dict(target_m=[1, 2, np.inf]), r"target_m: non-finite"),
    (dict(gains={"alpha": 1}), "gains: expected Gains, got dict"),
    (dict(obstacles=None), "obstacles: expected Obstacles, got NoneType"),
])
def test_law_construction_rejects_bad_inputs(over, message):
    with pytest.raises(ControlInputError, match=message):
        paper_law(**over)


@pytest.mark.parametrize(("over", "message"), [
    (dict(alpha1=-1.0), r"gains.alpha1: expected >= 0, got -1.0"),
    (dict(alpha=float("nan")), r"gains.alpha: expected a finite number"),
    (dict(a=1.5), r"gains.a: expected 0 < a <= 1"),
    (dict(b=0.0), r"gains.b: expected > 0"),
    (dict(sal_delta=0.0), r"gains.sal_delta: expected > 0"),
    (dict(k1="500"), r"gains.k1: expected a number, got '500'"),
    (dict(eta=True), r"gains.eta: expected a number, got True"),
])
def test_gains_reject_bad_values(over, message):
    with pytest.raises(ControlInputError, match=message):
        dataclasses.replace(PAPER_GAINS, **over)
    assert isinstance(ControlInputError("x"), ValueError)


def test_switches_and_obstacles_reject_bad_values():
    with pytest.raises(ControlInputError, match="variant: expected 'paper', 'improved'"):
        Switches.for_variant("best")  # type: ignore[arg-type]
    with pytest.raises(ControlInputError, match=r"switches\.min_d_safe"):
        dataclasses.replace(Switches.for_variant("paper"), min_d_safe=-1.0)
    with pytest.raises(ControlInputError, match=r"switches\.relative_damping: expected true/false"):
        dataclasses.replace(Switches.for_variant("paper"), relative_damping=1)
    with pytest.raises(ControlInputError, match=r"obstacles.radii_m: expected >= 0, got -1.0"):
        Obstacles(centers_m=np.zeros((2, 3)), radii_m=np.array([0.0, -1.0]))
    with pytest.raises(ControlInputError, match=r"obstacles.radii_m: expected shape \(2,\)"):
        Obstacles(centers_m=np.zeros((2, 3)), radii_m=np.zeros(3))
    with pytest.raises(ControlInputError, match=r"obstacles.centers_m: non-finite"):
        Obstacles(centers_m=np.full((1, 3), np.nan), radii_m=np.zeros(1))
    assert isinstance(Gains(**{f.name: getattr(PAPER_GAINS, f.name)
                               for f in dataclasses.fields(Gains)}), Gains)


def test_leader_rejects_a_missing_generator_and_numpy_gains_are_fine():
    with pytest.raises(ControlInputError, match=r"rng: expected a numpy.random.Generator"):
        paper_law().leader(np.zeros(3), np.zeros(3), None)  # type: ignore[arg-type]
    g = dataclasses.replace(PAPER_GAINS, k1=np.int64(500), alpha=np.float64(10))
    assert g.k1 == 500
