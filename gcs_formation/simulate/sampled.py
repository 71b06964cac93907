"""The simulator's sampled loop: what it is (:class:`SampledLoop`: period, latency,
prediction, setpoint form) and which controller runs it (:func:`make_controller`).

The sampled loop must be the station's own tick (``gcs_formation.control.controller.
FormationController``, owned by loop-design) so that the offline and MAVLink paths can be
compared number for number. Until that module exists, :class:`ReferenceController` stands in:
the same ``tick(now_s, pos_m, vel_mps, age_s, active) -> setpoints`` interface, acceleration
setpoints only, the leader reference integrated between ticks at a fine internal step.
"""

from __future__ import annotations

import dataclasses
import importlib
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from gcs_formation.control import FormationLaw
from gcs_formation.errors import ConfigError

if TYPE_CHECKING:
    from gcs_formation.config import FlightConfig

__all__ = ["ReferenceController", "ReferenceSetpoints", "SampledLoop", "make_controller"]

#: The reference controller integrates the leader reference at this step between ticks (s).
DEFAULT_INTERNAL_STEP_S = 0.001


@dataclass(frozen=True, kw_only=True)
class SampledLoop:
    """A discrete control loop: tick every ``period_s``, measurements ``latency_s`` old,
    zero-order hold. ``predict``: the controller moves each measurement forward by its age.
    ``setpoint_form``: what is sent (acceleration only, or with velocity / position); None:
    the autopilot profile's (``run_simulation(autopilot=...)``), else the file's
    ``control.setpoint_form``. ``internal_step_s``: the controller's integration step of the
    leader reference between ticks (None: the controller's default)."""

    period_s: float
    latency_s: float = 0.0
    predict: bool = True
    setpoint_form: Literal["accel", "vel_accel", "pos_vel_accel"] | None = None
    internal_step_s: float | None = None


@dataclass(frozen=True)
class ReferenceSetpoints:
    """Same fields as the contract's ``Setpoints`` (ENU, per vehicle)."""

    accel_mps2: np.ndarray
    vel_mps: np.ndarray | None
    pos_m: np.ndarray | None
    leader_pos_m: np.ndarray
    leader_vel_mps: np.ndarray
    loop_closure_active: bool


class ReferenceController:
    """A minimal sampled-loop controller with the contract's ``tick`` interface.

    Each tick: integrate the leader reference from the previous tick to ``now_s`` (semi-implicit
    Euler at ``internal_step_s``), optionally predict each measurement forward by its age with
    the last command (x += v·age + ½·u·age², v += u·age), evaluate the law, cap the
    acceleration norm, and, with a speed limit, drop the component that would speed up a
    vehicle already at the limit.
    """

    def __init__(self, law: FormationLaw, *, leader_start_m: np.ndarray, period_s: float,
                 predict: bool = True, accel_limit_mps2: float | None = None,
                 speed_limit_mps: float | None = None, internal_step_s: float | None = None,
                 seed: int = 0):
        self.law = law
        self.period_s = period_s
        self.predict = predict
        self.accel_limit = accel_limit_mps2
        self.speed_limit = speed_limit_mps
        self.h = internal_step_s or DEFAULT_INTERNAL_STEP_S
        self.rng = np.random.default_rng(seed)
        self.xd = np.array(leader_start_m, dtype=float)
        self.vd = np.zeros(3)
        self.t: float | None = None
        self.last_u = np.zeros((law.n, 3))
        self.escape = law.escape(self.xd)
        self._t_ref = 0.0

    def _leader(self) -> Any:
        goal = None if self.escape is None else self.escape.goal(self._t_ref, self.xd)
        return self.law.leader(self.xd, self.vd, self.rng, goal_m=goal)

    def _advance(self, now_s: float) -> None:
        """Integrate the reference to ``now_s``; F_l is evaluated once per fine step (at the
        step's start, as the continuous loop does), so loop-closure draws match it too."""
        if self.t is None:
            self.t = now_s
            self.out = self._leader()
            return
        span = now_s - self.t
        steps = max(1, math.ceil(span / self.h - 1e-9)) if span > 0 else 0
        if steps:
            h = span / steps
            for _ in range(steps):
                self.vd += self.out.accel_mps2 * h
                self.xd += self.vd * h
                self._t_ref += h
                self.out = self._leader()
        self.t = now_s

    def tick(self, now_s: float, pos_m: np.ndarray, vel_mps: np.ndarray, age_s: np.ndarray,
             active: np.ndarray) -> ReferenceSetpoints:
        """Setpoints for ``now_s`` from measurements ``age_s`` old (see the class docstring)."""
        self._advance(now_s)
        out = self.out
        x, v = pos_m, vel_mps
        if self.predict:
            age = np.asarray(age_s, dtype=float)[:, None]
            x = x + v * age + 0.5 * self.last_u * age**2
            v = v + self.last_u * age
        u = self.law.vehicles(x, v, self.xd, self.vd, out.accel_mps2, active=active,
                              accel_limit_mps2=self.accel_limit)
        if not np.isfinite(u).all():
            raise ValueError("non-finite acceleration")
        if self.speed_limit is not None:
            speed = np.linalg.norm(v, axis=1)
            at_limit = speed >= self.speed_limit
            if at_limit.any():
                unit = v[at_limit] / speed[at_limit, None]
                along = np.einsum("ij,ij->i", u[at_limit], unit)
                u[at_limit] -= np.maximum(along, 0.0)[:, None] * unit
        if self.accel_limit is not None:
            norm = np.linalg.norm(u, axis=1)
            over = norm > self.accel_limit
            u[over] *= (self.accel_limit / norm[over])[:, None]
        self.last_u = u
        return ReferenceSetpoints(accel_mps2=u, vel_mps=None, pos_m=None,
                                  leader_pos_m=self.xd.copy(), leader_vel_mps=self.vd.copy(),
                                  loop_closure_active=out.loop_closure_active)


def _project_controller() -> tuple[Any, Any] | None:
    """(FormationController, LoopSettings) from the control package, or None if not there yet."""
    try:
        mod = importlib.import_module("gcs_formation.control.controller")
    except ModuleNotFoundError as exc:
        if exc.name == "gcs_formation.control.controller":
            return None
        raise
    cls = getattr(mod, "FormationController", None)
    settings = getattr(mod, "LoopSettings", None)
    if cls is None or settings is None:
        return None
    return cls, settings


def make_controller(law: FormationLaw, *, config: FlightConfig, loop: SampledLoop,
                    accel_limit_mps2: float | None, speed_limit_mps: float | None, seed: int,
                    autopilot: str | None = None, factory: Callable[..., Any] | None = None,
                    prefer: str = "project", settings: Any = None) -> tuple[Any, str, str]:
    """Build the sampled loop's controller; returns (controller, name, setpoint form).

    With the project's controller present the settings are the station's own,
    ``control.tuning.loop_settings(config, autopilot, gains=law.gains)``, with the loop's
    period, prediction, internal step (and setpoint form if the loop sets one) and the run's
    limits replaced. ``factory`` (if given) is called as ``factory(law, leader_start_m=,
    settings=, seed=)`` with those settings (or the :class:`SampledLoop` when the controller
    module does not exist yet). Otherwise ``FormationController`` (``prefer="project"``), or
    :class:`ReferenceController` when it is absent or ``prefer="reference"``.
    ``settings``: a ``LoopSettings`` used exactly as given (the station's own, e.g.
    ``station.core.station_settings(config)``); nothing in it is replaced.
    """
    found = _project_controller() if prefer == "project" or factory is not None else None
    form = loop.setpoint_form
    exact = settings is not None
    if exact:
        if found is None:
            raise ConfigError("expected gcs_formation.control.controller for loop settings",
                              key_path="settings")
        form = settings.setpoint_form
    else:
        settings = loop
    if found is not None and not exact:
        _, settings_cls = found
        try:
            from gcs_formation.control.tuning import loop_settings
        except ImportError:
            loop_settings = None
        if loop_settings is not None:
            base = loop_settings(config, autopilot, gains=law.gains)
        else:
            base = settings_cls(period_s=loop.period_s)
        changes: dict[str, Any] = {
            "period_s": loop.period_s, "predict": loop.predict,
            "accel_limit_mps2": accel_limit_mps2, "speed_limit_mps": speed_limit_mps,
            "internal_step_s": loop.internal_step_s}
        if form is not None:
            changes["setpoint_form"] = form
        settings = dataclasses.replace(base, **changes)
        form = settings.setpoint_form
    form = form or config.control.setpoint_form
    leader_start_m = config.leader_start_m
    if factory is not None:
        return (factory(law, leader_start_m=leader_start_m, settings=settings, seed=seed),
                getattr(factory, "__qualname__", "custom"), form)
    if found is not None:
        cls, _ = found
        return (cls(law, leader_start_m=leader_start_m, settings=settings, seed=seed),
                "FormationController", form)
    if form != "accel":
        raise ConfigError(
            f"expected setpoint form accel until gcs_formation.control.controller exists "
            f"(got {form})", key_path="control.setpoint_form")
    return (ReferenceController(law, leader_start_m=leader_start_m, period_s=loop.period_s,
                                predict=loop.predict, accel_limit_mps2=accel_limit_mps2,
                                speed_limit_mps=speed_limit_mps,
                                internal_step_s=loop.internal_step_s, seed=seed),
            "ReferenceController", form)
