"""What the physics steps: the :class:`Command` an autopilot gives, the :class:`VehicleState`.

Both are frozen and validated on construction; :func:`sim_bridge.physics.step` maps
``(VehicleState, Command)`` to the next ``VehicleState``. Conventions: NED, metres, seconds;
vectors in the state are ``(3,)`` tuples of floats (the hot path stays in Python floats, ~10x
cheaper than 3-element numpy arrays); the ``*_ned_*`` properties give fresh ``np.ndarray``
copies. ``z`` grows downwards.

Imports numpy only (the bottom of the physics: ``environment``, ``control_loops`` and
``physics`` build on it).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

Vec3 = tuple[float, float, float]
CommandKind = Literal["idle", "accel", "vel", "vel_accel", "pos", "pos_vel_accel"]
COMMAND_KINDS = ("idle", "accel", "vel", "vel_accel", "pos", "pos_vel_accel")
GRAVITY_MPS2 = 9.80665
ZERO: Vec3 = (0.0, 0.0, 0.0)
# Within this height of the ground, not climbing, counts as touched down (a P or sqrt position
# loop aimed exactly at the ground would otherwise approach it asymptotically).
TOUCHDOWN_HEIGHT_M = 0.02

_REQUIRED = {
    "idle": (),
    "accel": ("acc_ned_mps2",),
    "vel": ("vel_ned_mps",),
    "vel_accel": ("vel_ned_mps", "acc_ned_mps2"),
    "pos": ("pos_ned_m",),
    "pos_vel_accel": ("pos_ned_m", "vel_ned_mps"),
}


class PhysicsError(ValueError):
    """Bad input to the physics (non-finite setpoint, wrong shape, unknown kind, dt < 0)."""


def vec3(value: object, name: str) -> Vec3 | None:
    """``value`` (3 numbers, any sequence or array) as a tuple of finite floats; None stays
    None; anything else raises :class:`PhysicsError` naming ``name``."""
    if value is None:
        return None
    try:
        seq = value.tolist() if isinstance(value, np.ndarray) else list(value)  # type: ignore[attr-defined]
        x, y, z = (float(v) for v in seq)
    except (TypeError, ValueError) as exc:
        raise PhysicsError(f"{name}: expected 3 numbers (got {value!r})") from exc
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
        raise PhysicsError(f"{name}: expected finite numbers (got {value!r})")
    return (x, y, z)


@dataclass(frozen=True, slots=True)
class Command:
    """What the autopilot layer asks the airframe to do (NED; SI units).

    Validated on construction: the kind must be known, the fields it needs present, every
    number finite (a NaN setpoint is refused with :class:`PhysicsError`). Fields a kind does
    not use are ignored. ``pos_vel_accel`` without ``acc_ned_mps2`` means zero feed-forward.
    ``yaw_rad`` (optional) is a heading target; ``None`` = yaw not commanded.
    """

    kind: CommandKind
    pos_ned_m: np.ndarray | Sequence[float] | None = None
    vel_ned_mps: np.ndarray | Sequence[float] | None = None
    acc_ned_mps2: np.ndarray | Sequence[float] | None = None
    max_speed_mps: float | None = None
    yaw_rad: float | None = None
    _pos: Vec3 | None = field(init=False, repr=False, compare=False, default=None)
    _vel: Vec3 | None = field(init=False, repr=False, compare=False, default=None)
    _acc: Vec3 | None = field(init=False, repr=False, compare=False, default=None)

    def __post_init__(self) -> None:
        if self.kind not in _REQUIRED:
            raise PhysicsError(f"command kind: expected one of {', '.join(COMMAND_KINDS)} "
                               f"(got {self.kind!r})")
        object.__setattr__(self, "_pos", vec3(self.pos_ned_m, "pos_ned_m"))
        object.__setattr__(self, "_vel", vec3(self.vel_ned_mps, "vel_ned_mps"))
        object.__setattr__(self, "_acc", vec3(self.acc_ned_mps2, "acc_ned_mps2"))
        for name in _REQUIRED[self.kind]:
            if getattr(self, name) is None:
                raise PhysicsError(f"command {self.kind}: {name} is required")
        for name in ("max_speed_mps", "yaw_rad"):
            v = getattr(self, name)
            if v is not None and not (isinstance(v, (int, float)) and math.isfinite(v)):
                raise PhysicsError(f"command {self.kind}: {name}: expected a finite number "
                                   f"(got {v!r})")
        if self.max_speed_mps is not None and self.max_speed_mps <= 0:
            raise PhysicsError(f"command {self.kind}: max_speed_mps: expected > 0 "
                               f"(got {self.max_speed_mps!r})")


IDLE = Command("idle")


@dataclass(frozen=True, slots=True)
class VehicleState:
    """True state of one airframe plus its autopilot's internal controller state.

    Public: ``time_s``, ``pos``/``vel``/``acc`` (true NED position m, velocity m/s, net
    acceleration dv/dt m/s²), ``thrust`` (rotor acceleration with gravity compensated, NED
    m/s²: what the attitude shows, see :func:`attitude`), ``yaw_rad``, ``on_ground``.
    ``delay``/``lag``/``integ``/``kin_*``/``mode`` are the model's internal state; treat them
    as opaque. Build with :func:`initial_state`.
    """

    time_s: float = 0.0
    pos: Vec3 = ZERO
    vel: Vec3 = ZERO
    acc: Vec3 = ZERO
    thrust: Vec3 = ZERO
    yaw_rad: float = 0.0
    on_ground: bool = True
    delay: Vec3 = ZERO
    lag: Vec3 = ZERO
    integ: Vec3 = ZERO
    kin_valid: bool = False
    kin_pos: Vec3 = ZERO
    kin_vel: Vec3 = ZERO
    kin_acc: Vec3 = ZERO
    mode: str = "idle"

    @property
    def pos_ned_m(self) -> np.ndarray:
        """True position, NED m, a fresh (3,) array."""
        return np.array(self.pos)

    @property
    def vel_ned_mps(self) -> np.ndarray:
        """True velocity, NED m/s, a fresh (3,) array."""
        return np.array(self.vel)

    @property
    def acc_ned_mps2(self) -> np.ndarray:
        """Net acceleration dv/dt over the last step, NED m/s², a fresh (3,) array."""
        return np.array(self.acc)

    @property
    def thrust_acc_ned_mps2(self) -> np.ndarray:
        """Gravity-compensated rotor acceleration, NED m/s² (hover = 0), a fresh (3,) array."""
        return np.array(self.thrust)
