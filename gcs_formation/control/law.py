"""The complete formation law: the leader reference's F_l and every vehicle's u_i.

    F_l = F_t + F_o + F_k + F_h                                   (at x_d, see leader.py)
    u_i = a_d − pinning_i·[sal(E_x, α) + sal(E_v, αγ)] − [L @ (X − Δ + γV)]_i
              + k1 F_b + k2 F_rep + k3 F_o + k4 F_k               (see consensus.py, forces.py)

A ``FormationLaw`` is immutable and built once per flight: it validates its arrays, freezes
them and precomputes the Laplacian operator, so each call costs only the arithmetic. Inputs are
(n, 3) float64 ENU (m, m/s) relative to the formation origin; outputs are m/s^2.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .consensus import LaplacianOperator, consensus_term, tracking_term
from .escape import Escape, make_escape
from .forces import (
    Obstacles,
    damping,
    formation_attraction,
    obstacle_repulsion,
    vehicle_repulsion,
)
from .gains import ControlInputError, Gains, Switches, check_rows, check_vector
from .leader import LeaderOutput, leader_accel
from .slide import obstacle_normal_damping, obstacle_slide

__all__ = ["FormationLaw"]


def _frozen(arr: np.ndarray) -> np.ndarray:
    arr = np.array(arr, dtype=np.float64)
    arr.flags.writeable = False
    return arr


@dataclass(frozen=True, kw_only=True, eq=False)
class FormationLaw:
    """The paper's law for one formation (n vehicles), as configured.

    ``offsets_m`` (n, 3): each vehicle's slot δ_i relative to the leader reference.
    ``adjacency`` (n, n): a_ij >= 0, vehicle-vehicle links (row i: whom i listens to).
    ``pinning`` (n,): weight of each vehicle's link to the leader reference (1.0 = linked).
    ``obstacles``: static spheres. ``target_m`` (3,): where the leader reference goes.
    """

    gains: Gains
    switches: Switches
    offsets_m: np.ndarray
    adjacency: np.ndarray
    pinning: np.ndarray
    obstacles: Obstacles
    target_m: np.ndarray
    _graph: LaplacianOperator = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not isinstance(self.gains, Gains):
            raise ControlInputError(f"gains: expected Gains, got {type(self.gains).__name__}")
        if not isinstance(self.switches, Switches):
            raise ControlInputError(
                f"switches: expected Switches, got {type(self.switches).__name__}")
        if not isinstance(self.obstacles, Obstacles):
            raise ControlInputError(
                f"obstacles: expected Obstacles, got {type(self.obstacles).__name__}")
        offsets = check_rows("offsets_m", self.offsets_m)
        n = offsets.shape[0]
        if n < 1:
            raise ControlInputError("offsets_m: expected at least one vehicle, got 0")
        adj = np.asarray(self.adjacency, dtype=np.float64)
        if adj.shape != (n, n):
            raise ControlInputError(f"adjacency: expected shape ({n}, {n}), got {adj.shape}")
        if not np.isfinite(adj).all() or (adj < 0).any():
            raise ControlInputError("adjacency: expected finite a_ij >= 0")
        pin = check_rows("pinning", self.pinning, n=n, width=None)
        if (pin < 0).any():
            raise ControlInputError("pinning: expected weights >= 0")
        object.__setattr__(self, "offsets_m", _frozen(offsets))
        object.__setattr__(self, "adjacency", _frozen(adj))
        object.__setattr__(self, "pinning", _frozen(pin))
        object.__setattr__(self, "target_m", _frozen(check_vector("target_m", self.target_m)))
        object.__setattr__(self, "_graph", LaplacianOperator(adj))

    @property
    def n(self) -> int:
        """Number of vehicles."""
        return int(self.offsets_m.shape[0])

    @property
    def d_safe_m(self) -> float:
        """The inter-vehicle repulsion range in use: max(gains.d_safe, switches.min_d_safe)."""
        return float(max(self.gains.d_safe, self.switches.min_d_safe))

    def with_target(self, target_m: np.ndarray) -> FormationLaw:
        """The same law with a new leader target (the operator's retarget)."""
        return FormationLaw(gains=self.gains, switches=self.switches, offsets_m=self.offsets_m,
                            adjacency=self.adjacency, pinning=self.pinning,
                            obstacles=self.obstacles, target_m=target_m)

    def leader(self, x_d: np.ndarray, v_d: np.ndarray, rng: np.random.Generator, *,
               goal_m: np.ndarray | None = None) -> LeaderOutput:
        """F_l at the leader reference (x_d m, v_d m/s, both (3,)); the caller integrates it.

        ``goal_m``: the escape's sub-goal instead of the target (see ``escape``).
        """
        x_d = check_vector("x_d", x_d)
        v_d = check_vector("v_d", v_d)
        if not isinstance(rng, np.random.Generator):
            raise ControlInputError(
                f"rng: expected a numpy.random.Generator, got {type(rng).__name__}")
        return leader_accel(x_d, v_d, self.target_m, self.obstacles, self.gains,
                            self.switches, rng, goal=goal_m)

    def escape(self, start_m: np.ndarray, *, t_s: float = 0.0,
               bounds_m: tuple[np.ndarray, np.ndarray] | None = None) -> Escape | None:
        """The escape of local minima for a reference starting at ``start_m``, or None when
        the switch is off or there are no obstacles (escape.py)."""
        if not self.switches.escape:
            return None
        return make_escape(obstacles=self.obstacles, target_m=self.target_m, gains=self.gains,
                           gradient=self.switches.obstacle_gradient, offsets_m=self.offsets_m,
                           start_m=start_m, t_s=t_s, bounds_m=bounds_m)

    def vehicles(self, x: np.ndarray, v: np.ndarray, x_d: np.ndarray, v_d: np.ndarray,
                 a_d: np.ndarray, *, active: np.ndarray | None = None,
                 accel_limit_mps2: float | np.ndarray | None = None) -> np.ndarray:
        """u_i for every vehicle, (n, 3) ENU m/s^2.

        ``x``, ``v``: (n, 3) positions (m) and velocities (m/s); ``x_d``, ``v_d``, ``a_d``: (3,)
        the leader reference's state and its acceleration F_l. ``active`` (n,) bool, optional:
        inactive vehicles are removed from the graph and from the repulsion (as sources and as
        receivers) and get u = 0; None means all active. ``accel_limit_mps2`` (a number, or
        (n,) per vehicle): the cap the command will be held to. With the switch
        ``saturation_priority`` the obstacle repulsion gets the cap first and the rest
        (tracking, consensus, F_b, damping, a_d and the inter-vehicle repulsion) the largest
        share of it that still fits along its own direction; without it (or without a cap) u
        is the plain sum, which the caller's norm cap may then scale as a whole.
        """
        n = self.n
        x = check_rows("x", x, n=n)
        v = check_rows("v", v, n=n)
        x_d = check_vector("x_d", x_d)
        v_d = check_vector("v_d", v_d)
        a_d = check_vector("a_d", a_d)
        mask = None
        if active is not None:
            mask = np.asarray(active)
            if mask.shape != (n,) or mask.dtype != np.bool_:
                raise ControlInputError(
                    f"active: expected a bool array of shape ({n},), got {mask.dtype} {mask.shape}")
        g, s = self.gains, self.switches
        slots = x_d + self.offsets_m
        e_x = x - slots
        e_v = v - v_d
        u = a_d - tracking_term(e_x, e_v, self.pinning, alpha=g.alpha, gamma=g.gamma, a=g.a,
                                delta=g.delta)
        u -= consensus_term(x, v, self.offsets_m, self._graph, gamma=g.gamma, active=mask)
        u += g.k1 * formation_attraction(x, slots, alpha2=g.alpha2, d_bmin=g.d_bmin)
        u += g.k4 * damping(v, alpha5=g.alpha5, v_ref=v_d if s.relative_damping else None)
        if g.k2 != 0:
            # In the sum that the cap scales, not served first: neighbours at their nominal
            # spacing repel each other steadily (balanced by the slots' pull), and serving that
            # bias first under a saturated command starves the pull back to the slots (the
            # paper formation's assembly over a 100 ms ArduPilot link never settled, two
            # vehicles came 0.14 m apart: the fault matrix's lat100 cell).
            u += g.k2 * vehicle_repulsion(x, alpha3=g.alpha3, d_safe=self.d_safe_m,
                                          corrected=s.repulsion_corrected, active=mask)
        # The slide turns the pull the surface blocks; uncapped (the paper's gains, k1 = 500,
        # in the continuous reproduction) that pull is what the repulsion balances, and
        # turned it gave 113 m/s^2: it acts under an acceleration cap only.
        slide = (s.obstacle_slide and g.k3 != 0 and len(self.obstacles) > 0
                 and accel_limit_mps2 is not None)
        if slide:
            u += obstacle_slide(x, u, slots, self.obstacles, d_o=g.d_o)
        rep = np.zeros_like(u)
        if g.k3 != 0 and len(self.obstacles):
            rep += g.k3 * obstacle_repulsion(x, self.obstacles, alpha4=g.alpha4, d_o=g.d_o,
                                             gradient=s.obstacle_gradient)
            if slide:
                rep += obstacle_normal_damping(
                    x, v, self.obstacles, d_o=g.d_o, sal_p=g.alpha * g.gamma, sal_a=g.a,
                    sal_delta=g.delta, linear_per_s=g.k4 * g.alpha5, limit_mps2=accel_limit_mps2)
        if accel_limit_mps2 is not None and s.saturation_priority:
            u = prioritised_sum(rep, u, accel_limit_mps2)
        else:
            u += rep
        if mask is not None:
            u[~mask] = 0.0
        return u


def prioritised_sum(first: np.ndarray, second: np.ndarray,
                    limit: float | np.ndarray) -> np.ndarray:
    """The sum ``w = first + second`` per row, held to the norm ``limit`` with ``first``'s
    direction served first.

    Where w fits, w. Where it does not and w still points away along ``first`` (n = its unit
    vector, w·n > 0), the component along n is kept (up to the cap) and only the rest, across
    n, is scaled into what the cap leaves; otherwise (the law itself moves against the
    repulsion) the plain norm cap. A plain norm cap of the sum shrinks the outward component
    with everything else, so a strong pull along an obstacle's side towards a slot behind it
    squeezes the avoidance out of a saturated command; here the cap never weakens the
    repulsion's effect below what the uncapped law asks (continuous in w: both branches agree
    on the cap's boundary and at w·n = 0).
    """
    cap = np.broadcast_to(np.asarray(limit, dtype=np.float64), (first.shape[0],))
    w = first + second
    w2 = np.einsum("ij,ij->i", w, w)
    over = w2 > cap * cap
    if not over.any():
        return w
    r_norm = np.sqrt(np.einsum("ij,ij->i", first, first))
    n = first / np.where(r_norm > 0, r_norm, 1.0)[:, None]
    wn = np.einsum("ij,ij->i", w, n)
    wp = w - wn[:, None] * n
    un = np.minimum(wn, cap)
    room = np.sqrt(np.maximum(cap * cap - un * un, 0.0))
    wp_norm = np.sqrt(np.einsum("ij,ij->i", wp, wp))
    sp = np.where(wp_norm > room, room / np.where(wp_norm > 0, wp_norm, 1.0), 1.0)
    kept = un[:, None] * n + sp[:, None] * wp
    plain = w * (cap / np.sqrt(np.where(over, w2, 1.0)))[:, None]
    served = over & (wn > 0) & (r_norm > 0)
    return np.where(served[:, None], kept, np.where(over[:, None], plain, w))
