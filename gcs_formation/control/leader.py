"""The leader reference's acceleration F_l = F_t + F_o + F_k + F_h (ERRATA.md §3, §4).

The leader reference (x_d, v_d) is a state the caller integrates (ẍ_d = F_l); every vehicle,
including the one whose offset is zero, tracks x_d + δ_i. This module only evaluates F_l at
(x_d, v_d); it keeps no state, and the loop-closure noise comes from the caller's generator so a
run is reproducible from its seed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .forces import Obstacles, damping, obstacle_repulsion, target_attraction
from .gains import Gains, Switches

__all__ = ["LeaderOutput", "leader_accel", "loop_closure"]

_EPS_B2 = 1e-18   # |B|² below this (m²/s⁴) means "no obstacle force": do not project.


@dataclass(frozen=True, eq=False)
class LeaderOutput:
    """F_l at the leader reference: ``accel_mps2`` (3,) ENU m/s^2, and whether F_h was on."""

    accel_mps2: np.ndarray
    loop_closure_active: bool


def loop_closure(f_t: np.ndarray, f_o: np.ndarray, f_k: np.ndarray, *, alpha6: float,
                 eta: float, rng: np.random.Generator, trigger_excludes_damping: bool,
                 signed_noise: bool, allowed: bool = True) -> tuple[np.ndarray, bool]:
    """F_h, the loop-closure force (3,) m/s^2, and whether it fired.

    Trigger: |F_t + F_o + F_k| <= eta (paper) or |F_t + F_o| <= eta (improved), and only if
    ``allowed`` (the law passes False inside r_goal of the target under the improved trigger,
    where F_t legitimately vanishes) and eta > 0. When it fires:
    A = F_t + 0.01·M·|F_t| (= F_tᵀF_t/|F_t|), M ~ U[0,1]³ or U[−1,1]³ drawn from ``rng``
    (drawn only when it fires); B = F_o; F_h1 = A − B (AᵀB)/(BᵀB), or A when B = 0;
    F_h = alpha6·F_h1/sqrt(F_h1ᵀF_h1 + 1e-6).
    """
    if not allowed or eta <= 0:
        return np.zeros(3), False
    net = f_t + f_o if trigger_excludes_damping else f_t + f_o + f_k
    if math.sqrt(float(net @ net)) > eta:
        return np.zeros(3), False
    m = rng.uniform(-1.0, 1.0, 3) if signed_noise else rng.uniform(0.0, 1.0, 3)
    a = f_t + 0.01 * m * float(np.sqrt(f_t @ f_t))
    b2 = float(f_o @ f_o)
    h1 = a - f_o * (float(a @ f_o) / b2) if b2 > _EPS_B2 else a
    return alpha6 * h1 / np.sqrt(float(h1 @ h1) + 1e-6), True


def leader_accel(x_d: np.ndarray, v_d: np.ndarray, target: np.ndarray, obstacles: Obstacles,
                 gains: Gains, switches: Switches, rng: np.random.Generator,
                 goal: np.ndarray | None = None) -> LeaderOutput:
    """F_l = F_t + F_o + F_k + F_h at the leader reference (x_d m, v_d m/s, both (3,)).

    ``goal`` (3,): a sub-goal of the escape (escape.py) that F_t pulls towards instead of the
    target; the loop closure is off then (the path, not a random push, leaves the minimum).
    """
    if goal is not None:
        f_t = target_attraction(x_d, goal, alpha1=gains.alpha1, d_tmin=gains.d_tmin,
                                r_goal=gains.r_goal if switches.target_near_scaled else None)
        f_o = obstacle_repulsion(x_d, obstacles, alpha4=gains.alpha4, d_o=gains.d_o,
                                 gradient=switches.obstacle_gradient)
        return LeaderOutput(accel_mps2=f_t + f_o + damping(v_d, alpha5=gains.alpha5),
                            loop_closure_active=False)
    f_t = target_attraction(x_d, target, alpha1=gains.alpha1, d_tmin=gains.d_tmin,
                            r_goal=gains.r_goal if switches.target_near_scaled else None)
    f_o = obstacle_repulsion(x_d, obstacles, alpha4=gains.alpha4, d_o=gains.d_o,
                             gradient=switches.obstacle_gradient)
    f_k = damping(v_d, alpha5=gains.alpha5)
    allowed = True
    if switches.loop_trigger_excludes_damping:
        diff = target - x_d
        allowed = math.sqrt(float(diff @ diff)) > gains.r_goal
    f_h, active = loop_closure(f_t, f_o, f_k, alpha6=gains.alpha6, eta=gains.eta, rng=rng,
                               trigger_excludes_damping=switches.loop_trigger_excludes_damping,
                               signed_noise=switches.signed_loop_noise, allowed=allowed)
    return LeaderOutput(accel_mps2=f_t + f_o + f_k + f_h, loop_closure_active=active)
