"""What a control tick is computed with (``LoopSettings``) and what it produces (``Setpoints``).

Split from ``controller.py``: the data a flight is configured with and the setpoints it
emits are read by the tuning, the stability check, the station and the simulator, none of
which needs the tick itself. Units in the field names; arrays (n, 3) ENU.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from gcs_formation.errors import SafetyError

from .barrier import BarrierReport, BarrierSettings
from .followers import FollowerEscapeSettings
from .passage import PassageSettings

__all__ = ["SETPOINT_FORMS", "LoopSettings", "SetpointForm", "Setpoints"]

SetpointForm = Literal["accel", "vel_accel", "pos_vel_accel"]
SETPOINT_FORMS: tuple[str, ...] = ("accel", "vel_accel", "pos_vel_accel")


@dataclass(frozen=True, kw_only=True)
class LoopSettings:
    """How a tick is computed (units in the names; see the module docstring).

    The first six fields are the contract's. The rest are documented extensions, all with
    defaults that leave the contract's behaviour unchanged.
    """

    period_s: float = 0.02
    predict: bool = True
    setpoint_form: SetpointForm = "accel"
    accel_limit_mps2: float | None = None
    speed_limit_mps: float | None = None
    internal_step_s: float | None = None
    integral_gain_s3: float = 0.0
    integral_band_m: float = 0.3
    integral_limit_mps2: float = 1.0
    model_radius_m: float = 0.5
    model_radius_mps: float = 0.5
    law_input: Literal["measured", "model"] = "measured"
    drag_ff_per_s: float | tuple[float, ...] = 0.0
    setpoint_lead_s: float = 0.0
    geofence: Any = None
    fence_margin_m: float = 1.0
    fence_push_mps2: float = 2.0
    hold_decel_mps2: float = 1.0
    #: Per vehicle: a tighter cap on the command than ``accel_limit_mps2`` (what that
    #: vehicle's autopilot can follow; a mixed fleet has one per autopilot). None: none.
    vehicle_accel_limit_mps2: tuple[float, ...] | None = None
    #: The speed the commands (and the models the vehicles track) are held to (m/s), below
    #: ``speed_limit_mps`` by the autopilot's measured overshoot so that the *vehicles* stay
    #: within the limit (``tuning.command_speed``); None: ``speed_limit_mps`` itself.
    command_speed_mps: float | None = None
    #: The leader reference's own bounds (m/s, m/s²; None: unbounded, the paper's
    #: reference): below the vehicles' command speed and acceleration cap by the headroom a
    #: follower needs to catch up with its slot (``tuning.reference_bounds``). A reference
    #: faster than the vehicles can fly leaves the formation behind it (the long leg:
    #: 27 m behind, docs/control.md).
    reference_speed_mps: float | None = None
    reference_accel_mps2: float | None = None
    #: Pacing (with ``reference_speed_mps``): the bound is scaled by
    #: ``limits.pace_factor(worst slot error)``: 1 up to ``pace_free_m``, down linearly to
    #: ``pace_floor`` over the next ``pace_span_m`` (1: not paced, the bound alone). The floor
    #: lets a follower held back by an obstacle its slot crosses catch up before the formation
    #: flies on (chevron-long offline, ArduPilot model: post-avoidance 0.19 m at a floor of
    #: 0.5, 0.04 m at 0.1; docs/control.md "The long leg"); above 0, a vehicle that cannot
    #: follow at all is the follower escape's, not a reason to stop for good.
    pace_free_m: float = 1.0
    pace_span_m: float = 2.0
    pace_floor: float = 0.1
    #: Narrow passages (control/passage.py): reshape where the way is narrower than the
    #: formation; None: off. ``tuning.loop_settings`` sets it with the ``passage`` switch.
    passage: PassageSettings | None = None
    #: Stalled followers led out along the reference's track (control/followers.py); None: off.
    follower_escape: FollowerEscapeSettings | None = None
    #: The safety filter between the law and the setpoint (control/barrier.py); None: off.
    #: The improved variant's flight loop has it (``tuning.loop_settings``).
    barrier: BarrierSettings | None = None

    def __post_init__(self) -> None:
        def positive(name: str, value: float | None, allow_none: bool = False) -> None:
            if value is None and allow_none:
                return
            if (value is None or isinstance(value, bool) or not math.isfinite(float(value))
                    or not value > 0):
                raise SafetyError(f"loop settings: {name}: expected a number > 0 (got {value!r})")

        def non_negative(name: str, value: float) -> None:
            if isinstance(value, bool) or not math.isfinite(float(value)) or value < 0:
                raise SafetyError(f"loop settings: {name}: expected a number >= 0 "
                                  f"(got {value!r})")

        positive("period_s", self.period_s)
        positive("accel_limit_mps2", self.accel_limit_mps2, allow_none=True)
        positive("speed_limit_mps", self.speed_limit_mps, allow_none=True)
        positive("command_speed_mps", self.command_speed_mps, allow_none=True)
        positive("reference_speed_mps", self.reference_speed_mps, allow_none=True)
        positive("reference_accel_mps2", self.reference_accel_mps2, allow_none=True)
        positive("pace_free_m", self.pace_free_m)
        positive("pace_span_m", self.pace_span_m)
        if isinstance(self.pace_floor, bool) or not 0.0 < float(self.pace_floor) <= 1.0:
            raise SafetyError(f"loop settings: pace_floor: expected a number in (0, 1] "
                              f"(got {self.pace_floor!r})")
        positive("internal_step_s", self.internal_step_s, allow_none=True)
        for name in ("integral_gain_s3", "integral_band_m", "integral_limit_mps2",
                     "model_radius_m", "model_radius_mps", "fence_push_mps2",
                     "setpoint_lead_s"):
            non_negative(name, getattr(self, name))
        drag = self.drag_ff_per_s
        for i, d in enumerate(drag if isinstance(drag, tuple) else (drag,)):
            non_negative("drag_ff_per_s" if not isinstance(drag, tuple)
                         else f"drag_ff_per_s[{i}]", d)
        for i, cap in enumerate(self.vehicle_accel_limit_mps2 or ()):
            # inf: no cap of its own for that vehicle (a PX4 beside ArduPilots, no file cap).
            if isinstance(cap, bool) or not float(cap) > 0:
                raise SafetyError(f"loop settings: vehicle_accel_limit_mps2[{i}]: expected a "
                                  f"number > 0 (got {cap!r})")
        if self.barrier is not None and not isinstance(self.barrier, BarrierSettings):
            raise SafetyError(f"loop settings: barrier: expected BarrierSettings or None "
                              f"(got {type(self.barrier).__name__})")
        positive("fence_margin_m", self.fence_margin_m)
        positive("hold_decel_mps2", self.hold_decel_mps2)
        if self.law_input not in ("measured", "model"):
            raise SafetyError(f"loop settings: law_input: expected measured or model "
                              f"(got {self.law_input!r})")
        if self.setpoint_form not in SETPOINT_FORMS:
            raise SafetyError(f"loop settings: setpoint_form: expected one of "
                              f"{', '.join(SETPOINT_FORMS)} (got {self.setpoint_form!r})")

    @property
    def command_speed(self) -> float | None:
        """The speed the commands are held to (m/s; None: no limit)."""
        if self.speed_limit_mps is None:
            return None
        if self.command_speed_mps is None:
            return self.speed_limit_mps
        return min(self.command_speed_mps, self.speed_limit_mps)

    def replace(self, **changes: Any) -> LoopSettings:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)


@dataclass(frozen=True)
class Setpoints:
    """What one tick produces (ENU, per vehicle).

    ``accel_mps2`` (n, 3) always finite and within the limits; ``vel_mps`` / ``pos_m`` (n, 3)
    when the form carries them, else None; ``leader_pos_m`` / ``leader_vel_mps`` (3,) the
    reference at ``now_s``; ``loop_closure_active`` the leader's loop-closure flag;
    ``leader_accel_mps2`` (3,) the reference's acceleration; ``held`` the operator's hold;
    ``barrier`` what the safety filter did this tick (None: no filter): its ``braked``
    entries are the vehicles it could not keep apart and made brake (for the station's
    events).
    """

    accel_mps2: np.ndarray
    vel_mps: np.ndarray | None
    pos_m: np.ndarray | None
    leader_pos_m: np.ndarray
    leader_vel_mps: np.ndarray
    loop_closure_active: bool
    leader_accel_mps2: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))
    held: bool = False
    barrier: BarrierReport | None = None


def fence_bounds(fence: Any, offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """The box the leader reference may fly in so every slot stays in a box geofence."""
    lo = getattr(fence, "min_m", None)
    hi = getattr(fence, "max_m", None)
    if getattr(fence, "kind", None) == "cylinder" and fence.radius_m is not None:
        # The box inscribed in the cylinder's disc: conservative, and a box is what the
        # planner's grid is.
        r = float(fence.radius_m) / math.sqrt(2.0)
        z_lo = -1e3 if fence.min_alt_m is None else float(fence.min_alt_m)
        z_hi = 1e3 if fence.max_alt_m is None else float(fence.max_alt_m)
        lo, hi = (-r, -r, z_lo), (r, r, z_hi)
    if lo is None or hi is None:
        return None
    off = np.asarray(offsets, dtype=float)
    return (np.asarray(lo, dtype=float) - off.min(axis=0),
            np.asarray(hi, dtype=float) - off.max(axis=0))


def clip_norm(d: np.ndarray, radius: float) -> np.ndarray:
    """Rows of d scaled down to at most ``radius`` in norm."""
    if radius <= 0:
        return np.zeros_like(d)
    norm = np.linalg.norm(d, axis=1)
    over = norm > radius
    out = d.copy()
    out[over] *= (radius / norm[over])[:, None]
    return out
