"""Response models: how an emulated autopilot turns a setpoint into airframe acceleration.

A :class:`ResponseModel` is a frozen bag of numbers read by :func:`sim_bridge.physics.step`.
Its ``family`` picks the controller structure, the numbers tune it:

* ``"ideal"`` -- a double integrator behind a first-order lag with caps. Acceleration
  setpoints pass straight through; velocity and position setpoints use plain P loops.
* ``"ardupilot"`` -- ArduCopter GUIDED: every setpoint drives a jerk-limited kinematic target
  (position, velocity, acceleration; ArduPilot's ``shape_accel`` / ``shape_vel_accel`` with
  PSC_JERK_XY, WPNAV_ACCEL), which a closed position + velocity loop tracks. That is why
  acceleration-only setpoints arrive with a near-unit gain and why a velocity-zero hold after
  them creeps back onto the internal position target.
* ``"px4"`` -- PX4 mc_pos_control in OFFBOARD: acceleration-only setpoints are an open-loop tilt
  (no velocity feedback, the velocity integrator's trim is dropped); velocity setpoints go
  through the MPC_XY_VEL_P/I/D_ACC PID against a 1 /s linear-drag airframe (SIH_KDV/SIH_MASS).

``calibrated_model(personality)`` loads the parameters fitted to ``shared/reference/`` by
``python -m sim_bridge.fit`` from ``sim_bridge/calibration/<personality>.json`` (package data).
Units: s, m/s, m/s², m/s³, 1/s; vectors are NED tuples.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Literal

Family = Literal["ideal", "ardupilot", "px4"]
PERSONALITIES = ("px4", "ardupilot")
MODEL_KINDS = ("calibrated", "ideal")


class ModelError(ValueError):
    """A response model (or its JSON file) is malformed; the message names the field."""


@dataclass(frozen=True, kw_only=True)
class ResponseModel:
    """Parameters of one autopilot response model (see the module docstring).

    Not every field is used by every family: ``jerk_*``/``shape_accel_*`` only by
    ``ardupilot``, ``vel_i_*``/``vel_d_*``/``disturbance`` mostly by ``px4``.
    """

    name: str = "ideal"
    family: Family = "ideal"
    # Airframe: command -> (delay stage) -> (first-order lag tau) -> plant_gain -> + drag, bias.
    # The delay is approximated by a first-order stage of time constant delay_s, which keeps the
    # state small and the step independent of dt (a true delay line would need a buffer).
    tau_s: float = 0.05
    delay_s: float = 0.0
    # The vertical channel's own delay and lag (collective thrust: the rotors' spin-up, no
    # attitude change in between, unlike the horizontal channel's tilt); negative: the same
    # as the horizontal ones (tau_s, delay_s).
    tau_z_s: float = -1.0
    delay_z_s: float = -1.0
    plant_gain: float = 1.0
    drag_per_s: float = 0.0           # linear drag relative to the air (wind acts through it)
    disturbance_mps2: tuple[float, float, float] = (0.0, 0.0, 0.0)  # trim error of the airframe
    # Caps (hard limits of the airframe; controllers respect them too).
    max_accel_xy_mps2: float = 5.0
    max_accel_z_mps2: float = 5.0
    max_speed_xy_mps: float = 12.0
    max_speed_up_mps: float = 5.0
    max_speed_down_mps: float = 3.0
    # Autopilot position/velocity loops.
    pos_p_xy: float = 1.0
    pos_p_z: float = 1.0
    vel_p_xy: float = 3.0
    vel_i_xy: float = 0.0
    vel_d_xy: float = 0.0
    vel_p_z: float = 3.0
    vel_i_z: float = 0.0
    vel_d_z: float = 0.0
    integ_limit_mps2: float = 6.0     # anti-windup (PX4 limits it at the tilt limit)
    # ArduPilot kinematic shaper.
    jerk_xy_mps3: float = 5.0
    jerk_z_mps3: float = 5.0
    shape_accel_xy_mps2: float = 2.5
    shape_accel_z_mps2: float = 2.5
    accel_ff_gain: float = 1.0        # target acceleration fed forward into the airframe
    reinit_on_kind_change: bool = False
    # PX4: what the velocity integrator does while acceleration-only setpoints fly.
    integrator_in_accel: Literal["drop", "reset", "keep"] = "drop"
    # Yaw.
    yaw_follows_travel: bool = False
    yaw_follow_min_speed_mps: float = 0.5
    yaw_rate_max_radps: float = math.radians(90.0)
    # Integration.
    max_substep_s: float = 0.02
    notes: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        if self.family not in ("ideal", "ardupilot", "px4"):
            raise ModelError(f"model {self.name!r}: family: expected ideal|ardupilot|px4 "
                             f"(got {self.family!r})")
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or f.name in ("name", "family", "notes",
                                                      "integrator_in_accel"):
                continue
            values = value if isinstance(value, tuple) else (value,)
            if len(values) != (3 if isinstance(value, tuple) else 1) or not all(
                    isinstance(v, (int, float)) and math.isfinite(v) for v in values):
                raise ModelError(f"model {self.name!r}: {f.name}: expected finite number(s) "
                                 f"(got {value!r})")
            if not isinstance(value, tuple) and value < 0 and f.name not in ("tau_z_s",
                                                                               "delay_z_s"):
                raise ModelError(f"model {self.name!r}: {f.name}: expected >= 0 (got {value!r})")
        if self.max_substep_s <= 0:
            raise ModelError(f"model {self.name!r}: max_substep_s: expected > 0")
        if self.integrator_in_accel not in ("drop", "reset", "keep"):
            raise ModelError(f"model {self.name!r}: integrator_in_accel: expected "
                             f"drop|reset|keep (got {self.integrator_in_accel!r})")

    @property
    def lag_z_s(self) -> tuple[float, float]:
        """(delay, tau) of the vertical channel in force (see ``tau_z_s``)."""
        return (self.delay_s if self.delay_z_s < 0 else self.delay_z_s,
                self.tau_s if self.tau_z_s < 0 else self.tau_z_s)

    def replace(self, **changes: Any) -> ResponseModel:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (tuples become lists)."""
        return {k: list(v) if isinstance(v, tuple) else v
                for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, data: dict[str, Any], *, source: str = "<dict>") -> ResponseModel:
        """Build from a dict as written by :meth:`to_dict`; unknown keys are an error."""
        if not isinstance(data, dict):
            raise ModelError(f"{source}: expected a JSON object")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ModelError(f"{source}: unknown key {unknown[0]!r}")
        kwargs = {k: tuple(float(x) for x in v) if isinstance(v, list) else v
                  for k, v in data.items()}
        try:
            return cls(**kwargs)
        except TypeError as exc:
            raise ModelError(f"{source}: {exc}") from exc


def ideal_model(*, tau_s: float = 0.05, max_accel_mps2: float = 5.0,
                max_speed_mps: float = 12.0, drag_per_s: float = 0.0,
                name: str = "ideal") -> ResponseModel:
    """Double integrator + first-order lag ``tau_s`` + caps; the house's reference plant.

    ``max_accel_mps2`` caps the horizontal norm and the vertical component separately;
    ``max_speed_mps`` caps the horizontal speed (vertical: 5 m/s up, 3 m/s down).
    """
    return ResponseModel(name=name, family="ideal", tau_s=tau_s,
                         max_accel_xy_mps2=max_accel_mps2, max_accel_z_mps2=max_accel_mps2,
                         max_speed_xy_mps=max_speed_mps, drag_per_s=drag_per_s)


def calibration_path(personality: str) -> Path:
    """Where the fitted parameters of ``personality`` live in the source tree."""
    return Path(__file__).with_name("calibration") / f"{personality}.json"


def calibrated_model(personality: str) -> ResponseModel:
    """The model fitted to the recorded step responses of ``personality`` (px4|ardupilot)."""
    if personality not in PERSONALITIES:
        raise ModelError(f"personality: expected px4|ardupilot (got {personality!r})")
    resource = resources.files("sim_bridge").joinpath("calibration", f"{personality}.json")
    source = f"sim_bridge/calibration/{personality}.json"
    try:
        data = json.loads(resource.read_text(encoding="utf-8"))
    except FileNotFoundError as exc:
        raise ModelError(f"{source}: missing (run python -m sim_bridge.fit)") from exc
    except json.JSONDecodeError as exc:
        raise ModelError(f"{source}: invalid JSON: {exc}") from exc
    params = data.get("model", data) if isinstance(data, dict) else data
    return ResponseModel.from_dict(params, source=source)


def default_ideal(personality: str) -> ResponseModel:
    """The ``ideal`` model as used for a personality (yaw behaviour kept from the autopilot)."""
    return ideal_model(name=f"ideal-{personality}").replace(
        yaw_follows_travel=(personality == "ardupilot"))


def get_model(personality: str, kind: str = "calibrated") -> ResponseModel:
    """The response model for ``--autopilot personality --model kind``."""
    if personality not in PERSONALITIES:
        raise ModelError(f"personality: expected px4|ardupilot (got {personality!r})")
    if kind == "calibrated":
        return calibrated_model(personality)
    if kind == "ideal":
        return default_ideal(personality)
    raise ModelError(f"model: expected calibrated|ideal (got {kind!r})")
