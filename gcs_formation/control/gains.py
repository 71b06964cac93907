"""Gains (Table 1 of the paper), the ERRATA switches, and input checks for the control law.

Everything here is immutable: a law is built once from a ``Gains`` and a ``Switches`` and then
evaluated many times, so there is no global state to drift between the simulator and the
station. Units: metres, seconds, m/s, m/s^2; gains carry the units that make each force an
acceleration (see docs/control.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Literal

import numpy as np

__all__ = [
    "PAPER_ETA",
    "PAPER_GAINS",
    "ControlInputError",
    "Gains",
    "Switches",
    "check_rows",
    "check_vector",
]


_NUMBER = (int, float, np.integer, np.floating)


class ControlInputError(ValueError):
    """An array or gain handed to the control law has the wrong shape or a non-finite value.

    A ``ValueError`` so that callers that do not know this module still catch it; the message
    is one line naming the argument and the problem, e.g. ``x: expected shape (5, 3), got (4, 3)``
    or ``v: non-finite value in row 2``.
    """


def check_vector(name: str, value: object) -> np.ndarray:
    """Return ``value`` as a finite float64 array of shape (3,), or raise ControlInputError."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ControlInputError(f"{name}: expected a 3-vector of numbers ({exc})") from exc
    if arr.shape != (3,):
        raise ControlInputError(f"{name}: expected shape (3,), got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ControlInputError(f"{name}: non-finite value {arr.tolist()}")
    return arr


def check_rows(name: str, value: object, n: int | None = None, width: int | None = 3) -> np.ndarray:
    """Return ``value`` as a finite float64 array of shape (n, width) (or (n,) if width is None).

    ``n=None`` accepts any number of rows. Raises ControlInputError naming the first bad row.
    """
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ControlInputError(f"{name}: expected an array of numbers ({exc})") from exc
    if width is None:
        ok = arr.ndim == 1 and (n is None or arr.shape[0] == n)
        shown = f"({'n' if n is None else n},)"
    else:
        ok = arr.ndim == 2 and arr.shape[1] == width and (n is None or arr.shape[0] == n)
        shown = f"({'n' if n is None else n}, {width})"
    if not ok:
        raise ControlInputError(f"{name}: expected shape {shown}, got {arr.shape}")
    finite = np.isfinite(arr)
    if not finite.all():
        bad = np.argwhere(~finite)[0]
        raise ControlInputError(f"{name}: non-finite value in row {int(bad[0])}")
    return arr


@dataclass(frozen=True, kw_only=True)
class Gains:
    """The paper's gains (Table 1) under the paper's names, plus the three we had to add.

    sal / consensus: ``alpha`` (s^-2 scale of the position term), ``gamma`` (s, velocity weight),
    ``a`` (sal exponent, 0 < a <= 1), ``b`` (m, sal's linear-zone half-width unless
    ``sal_delta`` is given). Forces: ``alpha1`` target attraction (s^-2), ``alpha2`` formation
    point attraction (s^-2), ``alpha3`` inter-vehicle repulsion (m/s^2), ``alpha4`` obstacle
    repulsion (m^4/s^2 in the Khatib form), ``alpha5`` damping (s^-1), ``alpha6`` loop-closure
    force (m/s^2). Thresholds (m): ``d_tmin`` near-target switch, ``d_bmin`` formation dead
    zone, ``d_safe`` inter-vehicle range, ``d_o`` obstacle influence range (from the surface).
    ``k1..k4`` weight the followers' F_b, F_rep, F_o, F_k. ``eta`` (m/s^2) is the loop-closure
    trigger (not in the paper; 0 disables loop closure). ``r_goal`` (m) is the improved
    near-target scaling radius; ``sal_delta`` (m) overrides ``b`` as sal's switch point.
    """

    alpha: float
    gamma: float
    a: float
    b: float
    alpha1: float
    alpha2: float
    alpha3: float
    alpha4: float
    alpha5: float
    alpha6: float
    d_tmin: float
    d_bmin: float
    d_safe: float
    d_o: float
    k1: float
    k2: float
    k3: float
    k4: float
    eta: float
    r_goal: float = 0.5
    sal_delta: float | None = None

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if value is None and f.name == "sal_delta":
                continue
            if isinstance(value, bool) or not isinstance(value, _NUMBER):
                raise ControlInputError(f"gains.{f.name}: expected a number, got {value!r}")
            if not math.isfinite(value):
                raise ControlInputError(f"gains.{f.name}: expected a finite number, got {value}")
            if value < 0:
                raise ControlInputError(f"gains.{f.name}: expected >= 0, got {value}")
        if not 0 < self.a <= 1:
            raise ControlInputError(f"gains.a: expected 0 < a <= 1, got {self.a}")
        for name in ("b", "r_goal", "d_o"):
            if getattr(self, name) <= 0:
                raise ControlInputError(f"gains.{name}: expected > 0, got {getattr(self, name)}")
        if self.sal_delta is not None and self.sal_delta <= 0:
            raise ControlInputError(f"gains.sal_delta: expected > 0, got {self.sal_delta}")

    @property
    def delta(self) -> float:
        """sal's linear-zone half-width in metres (``sal_delta`` if set, else ``b``)."""
        return float(self.b if self.sal_delta is None else self.sal_delta)


#: The loop-closure trigger we chose (m/s^2); see docs/control.md, "Choosing eta".
PAPER_ETA = 0.5

#: Table 1 of the paper exactly, plus our documented ``eta`` and ``r_goal = 0.5`` m.
PAPER_GAINS = Gains(
    alpha=10.0, gamma=3.0, a=0.1, b=0.01,
    alpha1=1.0, alpha2=1.0, alpha3=10.0, alpha4=400.0, alpha5=50.0, alpha6=1.0,
    d_tmin=10.0, d_bmin=0.005, d_safe=0.05, d_o=2.0,
    k1=500.0, k2=10.0, k3=100.0, k4=1.0,
    eta=PAPER_ETA, r_goal=0.5,
)


@dataclass(frozen=True, kw_only=True)
class Switches:
    """Each ERRATA.md improvement as a named switch (False/0 = the formula as printed).

    ``target_near_scaled``: the near-target branch alpha1*d_tmin*n is multiplied by
    min(1, d/r_goal) so the leader settles instead of chattering at the target.
    ``obstacle_gradient``: obstacle repulsion is the Khatib gradient
    alpha4 (1/d - 1/d_o) n / d^2 instead of the printed alpha4 (d_o - d) n / d^2.
    ``repulsion_corrected``: inter-vehicle repulsion alpha3 (e^ds - e^d)/(e^d - 1) (zero at
    d_safe, unbounded at contact, pushes i away from j) instead of the printed
    alpha3 e^d/(e^d - e^ds) (attractive, singular at d_safe).
    ``relative_damping``: followers are damped by -alpha5 (v_i - v_d) instead of -alpha5 v_i.
    ``loop_trigger_excludes_damping``: the loop-closure trigger is |F_t + F_o| <= eta outside
    r_goal of the target, instead of the printed |F_t + F_o + F_k| <= eta (which fires whenever
    the leader cruises at terminal speed).
    ``signed_loop_noise``: the loop-closure noise M is drawn in [-1, 1]^3 instead of [0, 1]^3.
    ``min_d_safe`` (m): the effective inter-vehicle range is max(gains.d_safe, min_d_safe).
    ``escape``: stall detection and a navigation function over the known obstacles take the
    leader reference out of real local minima (cups, walls, U-corridors) where the loop
    closure cannot, and a target that cannot be reached is reported and held (escape.py).
    ``saturation_priority``: under the acceleration cap the obstacle repulsion gets the cap
    first and the rest of the law (inter-vehicle repulsion included) what is left (law.py).
    ``safety_filter``: the flight loop (``FormationController``) passes the law's command
    through the barrier filter that keeps ``limits.collision_distance_m`` between pairs and
    ``limits.obstacle_margin_m`` from obstacles (barrier.py); the law itself is unchanged.
    ``passage``: where the way ahead is narrower than the formation, the sampled loop holds
    the reference and reshapes the formation to a template that fits (centred, turned,
    scaled, a column), then back (passage.py).
    ``follower_escape``: a follower stalled in its own local minimum is led out along the
    reference's track while the reference holds (followers.py).
    ``obstacle_slide``: the part of a follower's pull blocked by an obstacle's surface is
    turned along it towards the slot's side (slide.py), so a follower whose slot lies behind
    an obstacle goes round it instead of stopping on its near side. On in ``improved`` since
    the safety filter predicts each vehicle's response (before, with ArduPilot's plant it
    brought pairs closer; docs/control.md "The long leg").
    """

    target_near_scaled: bool
    obstacle_gradient: bool
    repulsion_corrected: bool
    relative_damping: bool
    loop_trigger_excludes_damping: bool
    signed_loop_noise: bool
    min_d_safe: float
    escape: bool = False
    saturation_priority: bool = False
    safety_filter: bool = False
    passage: bool = False
    follower_escape: bool = False
    obstacle_slide: bool = False

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "min_d_safe":
                if (isinstance(value, bool) or not isinstance(value, _NUMBER)
                        or not math.isfinite(value) or value < 0):
                    raise ControlInputError(
                        f"switches.min_d_safe: expected a finite number >= 0, got {value!r}")
            elif not isinstance(value, (bool, np.bool_)):
                raise ControlInputError(f"switches.{f.name}: expected true/false, got {value!r}")

    @classmethod
    def for_variant(cls, variant: Literal["paper", "improved", "printed"]) -> Switches:
        """The switch set of a named variant.

        ``improved`` (the default everywhere): every ERRATA improvement on.
        ``paper``: the paper's behaviour as ERRATA.md §6 reproduces it (constant near-target
        branch, absolute damping, the printed trigger, M in [0, 1]^3, d_safe = 0.05 m), with its
        potentials read correctly: the obstacle force is the gradient of the printed potential
        and the inter-vehicle force the corrected (non-inverted) one, which with d_safe = 0.05 m
        never activates in the paper's scenario. These two are corrections of misprints, not
        changes of method, and the §6 figures (0.078 m separation, 1.37 m deformation) are only
        obtained with them.
        ``printed``: every formula literally as printed (for study only: in the paper's
        scenario the printed inter-vehicle force pulls two vehicles together and blows up).
        """
        if variant == "paper":
            return cls(target_near_scaled=False, obstacle_gradient=True,
                       repulsion_corrected=True, relative_damping=False,
                       loop_trigger_excludes_damping=False, signed_loop_noise=False,
                       min_d_safe=0.0)
        if variant == "printed":
            return cls(target_near_scaled=False, obstacle_gradient=False,
                       repulsion_corrected=False, relative_damping=False,
                       loop_trigger_excludes_damping=False, signed_loop_noise=False,
                       min_d_safe=0.0)
        if variant == "improved":
            return cls(target_near_scaled=True, obstacle_gradient=True,
                       repulsion_corrected=True, relative_damping=True,
                       loop_trigger_excludes_damping=True, signed_loop_noise=True,
                       min_d_safe=0.5, escape=True, saturation_priority=True,
                       safety_filter=True, passage=True, follower_escape=True,
                       obstacle_slide=True)
        raise ControlInputError(
            f"variant: expected 'paper', 'improved' or 'printed', got {variant!r}")
