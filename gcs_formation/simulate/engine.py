"""The simulator's integrator: continuous loop or sampled loop over one plant model.

Plant (every vehicle, every step ``dt``; :mod:`gcs_formation.simulate.plant`): the acceleration
demand (the law's u, or the autopilot's response to held velocity / position setpoints),
norm-capped if an acceleration limit is set, goes through the model's first-order stages
(``ideal``: only the optional ``plant_lag_s``, discretised exactly as
``a += (u − a)(1 − e^(−dt/τ))``), then semi-implicit Euler ``v += a·dt; x += v·dt`` (with drag
for the autopilot presets). The leader reference (x_d, v_d) is integrated the same way under
``FormationLaw.leader`` (no cap, no lag: it is a state of the ground station, not an airframe).

Both loops start with the station's slot assignment (``control.assign.plan_assembly`` from
the start positions, ``formation.assign_slots``), so the offsets flown are the file's in the
order the station would give them.

Continuous loop: the law is evaluated at every step. Sampled loop (:class:`SampledLoop`): a
controller ticks every ``period_s``, sees each vehicle's state as it was ``latency_s`` earlier
(the whole link latency is modelled as measurement age, the part a controller can predict
away), and its setpoints are held (zero-order hold) until the next tick while the plant's
autopilot model tracks them every step.

This module is the integrator and its setup (:func:`run_simulation`, :func:`station_run`);
the loop's description and its controller are :mod:`gcs_formation.simulate.sampled`, the
plants :mod:`gcs_formation.simulate.plant`, and what a run gives back (:class:`SimResult`:
trajectories, metrics, report) :mod:`gcs_formation.simulate.result`; the names are importable
from here as before.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from types import EllipsisType
from typing import Any, Literal

import numpy as np

from gcs_formation.config import FlightConfig
from gcs_formation.control import FormationLaw, Gains
from gcs_formation.control.assign import Assembly, plan_assembly
from gcs_formation.errors import ConfigError, SafetyError
from gcs_formation.simulate.plant import PLANTS, Plant, PlantModel
from gcs_formation.simulate.result import SimResult, _Recorder
from gcs_formation.simulate.sampled import SampledLoop, make_controller

__all__ = [
    "DEFAULT_SETTLE_HOLD_S",
    "PLANTS",
    "PX4_POS_GAIN",
    "PX4_VEL_GAIN",
    "PlantModel",
    "SampledLoop",
    "SimResult",
    "run_simulation",
    "station_run",
    "station_settings",
]

#: PX4 multicopter position-controller defaults (MPC_XY_P, MPC_XY_VEL_P_ACC), s^-1: the
#: ``ideal`` plant's cascade that tracks velocity / position setpoints (horizontal axes).
PX4_POS_GAIN = PLANTS["ideal"].pos_p[0]
PX4_VEL_GAIN = PLANTS["ideal"].vel_p[0]

#: A state beyond this (m or m/s) is taken as divergence and ends the run.
DIVERGENCE_BOUND = 1e6
#: A run that stops when settled goes on for this long after settling (s). The post-avoidance
#: mean error is a time average to the end of the run, so this choice moves it (docs/simulate.md
#: gives the figures); 20 s puts the paper scenario's end near 137-144 s.
DEFAULT_SETTLE_HOLD_S = 20.0
#: Settling / divergence are checked every this many seconds of simulated time.
CHECK_EVERY_S = 0.1

ProgressFn = Callable[[float, float], None]  # (simulated_s, duration_s)


def _steps(value_s: float, dt_s: float, what: str) -> int:
    """``value_s`` as a whole number of simulator steps (the sampled loop lives on the grid)."""
    k = round(value_s / dt_s)
    if abs(k * dt_s - value_s) > 1e-9 * max(1.0, value_s):
        raise ConfigError(f"expected a multiple of dt = {dt_s:g} s (got {value_s:g} s)",
                          key_path=what)
    return int(k)


def run_simulation(
    config: FlightConfig,
    *,
    variant: Literal["paper", "improved"] | None = None,
    dt_s: float = 0.001,
    duration_s: float = 300.0,
    loop: SampledLoop | EllipsisType | None = ...,
    accel_limit_mps2: float | EllipsisType | None = ...,
    speed_limit_mps: float | EllipsisType | None = ...,
    plant_lag_s: float | None = None,
    plant: str | PlantModel | None = None,
    autopilot: Literal["px4", "ardupilot"] | None = None,
    loop_closure: bool = True,
    gains: Gains | None = None,
    law: FormationLaw | None = None,
    controller_factory: Callable[..., Any] | None = None,
    settings: Any = None,
    stop_when_settled: bool = True,
    settle_hold_s: float = DEFAULT_SETTLE_HOLD_S,
    tolerance_m: float = 0.1,
    record_every: int = 1,
    seed: int | None = None,
    progress: ProgressFn | None = None,
    force: bool = False,
) -> SimResult:
    """Fly ``config`` offline and return the recorded trajectories.

    ``variant`` overrides the file's (its switch overrides still apply). ``dt_s``: plant and
    (continuous) law step, s. ``duration_s``: upper bound of simulated time. ``loop``: a
    :class:`SampledLoop`, None for the continuous loop, or ``...`` to use the file's
    ``control:`` settings (sampled iff ``loop_period_s`` is set). ``accel_limit_mps2`` /
    ``speed_limit_mps``: ``...`` = the file's ``limits:``; the acceleration cap applies to the
    plant's command in both loops, the speed limit only to a sampled loop's controller.
    ``plant_lag_s``: first-order acceleration lag of the ``ideal`` plant (None = the file's
    ``control.plant_lag_s``; the autopilot presets carry their own). ``plant``: a name in
    :data:`PLANTS` (``ideal``, ``px4``, ``ardupilot``) or a :class:`PlantModel`; None (default):
    the ``autopilot``'s model when one is named, else ``ideal``.
    ``autopilot``: run the sampled loop with the station's settings for that autopilot
    (``control.tuning.loop_settings(config, autopilot)``: setpoint form, law input, integral,
    drag feed-forward) and, unless ``gains`` / ``law`` is given, the station's gains for them
    (``tuning.gains_for_config``); None: the station's settings without an autopilot profile.
    ``loop_closure`` False sets eta = 0 (the leader's loop-closure force never fires).
    ``gains`` replaces the file's effective gains (e.g. a flight profile); ``law`` replaces the
    whole law. ``controller_factory(law, leader_start_m=, settings=, seed=)`` builds the
    sampled-loop controller (default: ``gcs_formation.control.controller.FormationController``
    when present, else the simulator's own equivalent). ``settings``: a
    ``control.controller.LoopSettings`` the controller uses exactly as given (the station's:
    ``tuning.loop_settings(config, autopilot)``; see :func:`station_run`), nothing replaced; it
    implies a sampled loop at ``settings.period_s`` with the file's ``control.latency_s`` when
    ``loop`` is ``...``, the gains ``tuning.gains_for_config(config, settings)`` when neither
    ``gains`` nor ``law`` is given, and the settings' acceleration / speed limits.
    ``stop_when_settled``: end the run once
    the leader reference and every vehicle have stayed within ``tolerance_m`` of the target /
    their final slots for ``settle_hold_s`` (checked every 0.1 s). ``record_every``: keep every
    k-th step. ``seed``: the loop-closure generator (None = ``control.seed``). ``progress``
    is called as ``progress(simulated_s, duration_s)`` about 200 times per run.

    Before it runs, the loop goes through the product's one stability check
    (``control.stability.check_stability``: this loop, this plant's lags, this cap): a loop that
    cannot be stable raises ``SafetyError`` with the reason and the gains that would be
    stable, unless ``force`` (then the verdict is in ``report()["settings"]["stability"]``).
    A ``controller_factory``'s controller is the caller's, not the law's loop: not refused.
    """
    if not (math.isfinite(dt_s) and dt_s > 0):
        raise ConfigError(f"expected a positive number of seconds (got {dt_s!r})", key_path="dt")
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise ConfigError(f"expected a positive number of seconds (got {duration_s!r})",
                          key_path="duration")
    if variant is not None:
        config = config.with_variant(variant)
    ctl = config.control
    if settings is not None:
        if loop is ...:
            loop = SampledLoop(period_s=settings.period_s, latency_s=ctl.latency_s,
                               predict=settings.predict, setpoint_form=settings.setpoint_form)
        if loop is None or abs(loop.period_s - settings.period_s) > 1e-12:
            raise ConfigError(f"expected a sampled loop at the settings' period "
                              f"{settings.period_s:g} s", key_path="loop")
        if accel_limit_mps2 is ...:
            accel_limit_mps2 = settings.accel_limit_mps2
        if speed_limit_mps is ...:
            speed_limit_mps = settings.speed_limit_mps
        if gains is None and law is None:
            from gcs_formation.control.tuning import gains_for_config
            gains = gains_for_config(config, settings)
    if loop is ...:
        loop = (None if ctl.loop_period_s is None else
                SampledLoop(period_s=ctl.loop_period_s, latency_s=ctl.latency_s,
                            predict=ctl.predict))
    if (settings is None and autopilot is not None and loop is not None and gains is None
            and law is None):
        # The station builds its law with gains_for_config(config, its settings): with the
        # per-autopilot profiles (law on the ideal model) that is MODEL_PROFILE, not the
        # measured-loop flight gains effective_gains() would give.
        from gcs_formation.control.tuning import gains_for_config, loop_settings
        gains = gains_for_config(config, loop_settings(config, autopilot).replace(
            period_s=loop.period_s, predict=loop.predict))
    if settings is None and autopilot is not None and accel_limit_mps2 is ...:
        # The autopilot's own acceleration limit (LOOP_PROFILES), as the station flies it.
        from gcs_formation.control.tuning import loop_settings
        accel_limit_mps2 = loop_settings(config, autopilot).accel_limit_mps2
    accel_limit = config.limits.accel_mps2 if accel_limit_mps2 is ... else accel_limit_mps2
    speed_limit = config.limits.speed_mps if speed_limit_mps is ... else speed_limit_mps
    lag = ctl.plant_lag_s if plant_lag_s is None else plant_lag_s
    if plant is None:
        plant = autopilot if autopilot is not None else "ideal"
    if isinstance(plant, str):
        if plant not in PLANTS:
            raise ConfigError(f"expected one of {', '.join(PLANTS)} (got {plant!r})",
                              key_path="plant")
        plant = PLANTS[plant]
    if law is None:
        g = gains if gains is not None else config.effective_gains()
        if not loop_closure:
            g = dataclasses.replace(g, eta=0.0)
        law = config.law(gains=g)
    elif not loop_closure:
        law = dataclasses.replace(law, gains=dataclasses.replace(law.gains, eta=0.0))
    rng_seed = ctl.seed if seed is None else seed
    # The station's assembly: who flies which slot, from where the vehicles start (the
    # station chooses it at ``start`` from their measured positions: the same call).
    plan = plan_assembly(config.starts_m, config.leader_start_m, law.offsets_m,
                         keep=config.kept_slots())
    if plan.changed:
        law = dataclasses.replace(law, offsets_m=plan.offsets_m)

    n_steps = max(1, math.ceil(duration_s / dt_s - 1e-9))
    echo: dict[str, Any] = {
        "dt_s": dt_s, "duration_s": duration_s,
        "loop": "continuous" if loop is None else "sampled",
        "loop_period_s": None if loop is None else loop.period_s,
        "latency_s": 0.0 if loop is None else loop.latency_s,
        "predict": None if loop is None else loop.predict,
        "setpoint_form": "accel" if loop is None else loop.setpoint_form,
        "autopilot": autopilot,
        "accel_limit_mps2": accel_limit, "speed_limit_mps": speed_limit,
        "plant": plant.name, "plant_delay_s": plant.delay_s,
        "plant_lag_s": lag if plant.lag_s is None else plant.lag_s,
        "loop_closure": loop_closure, "seed": rng_seed,
        "stop_when_settled": stop_when_settled, "settle_hold_s": settle_hold_s,
        "record_every": record_every, "sal_delta_m": law.gains.delta,
        "d_safe_m": law.d_safe_m, "controller": None,
        "assignment": assignment_echo(plan, config),
    }
    model = Plant(plant, n=law.n, dt=dt_s, lag_s=lag, accel_limit_mps2=accel_limit)
    ctx = _Run(config=config, law=law, dt=dt_s, n_steps=n_steps, plant=model,
               stop=stop_when_settled, hold=settle_hold_s, tol=tolerance_m,
               record_every=max(1, int(record_every)), progress=progress,
               duration=duration_s)
    wall0 = time.perf_counter()
    if loop is None:
        _check(echo, config, law, force=force, settings=None, plant=plant, dt_s=dt_s,
               loop=None, accel_limit=accel_limit)
        ctx.run_continuous(np.random.default_rng(rng_seed))
    else:
        every = _steps(loop.period_s, dt_s, "loop period")
        if every < 1:
            raise ConfigError(f"expected a period >= dt = {dt_s:g} s (got {loop.period_s:g} s)",
                              key_path="loop period")
        delay = _steps(loop.latency_s, dt_s, "latency")
        controller, name, form = make_controller(
            law, config=config, loop=loop, accel_limit_mps2=accel_limit,
            speed_limit_mps=speed_limit, seed=rng_seed, autopilot=autopilot,
            factory=controller_factory, settings=settings)
        echo["controller"] = name
        echo["setpoint_form"] = form
        used = getattr(controller, "settings", None)
        # A caller's own controller (a test hook) is not the law's loop: nothing to check.
        _check(echo, config, law, force=force or controller_factory is not None,
               settings=used if hasattr(used, "law_input") else None, plant=plant, dt_s=dt_s,
               loop=loop, accel_limit=accel_limit)
        ctx.escape = getattr(controller, "escape", None)
        ctx.run_sampled(controller, every=every, delay=delay)
    wall = time.perf_counter() - wall0
    t, x, v, u, xd, vd, lc = ctx.rec.arrays()
    obstacles = law.obstacles
    return SimResult(
        times_s=t, positions_m=x, velocities_mps=v, accels_mps2=u, leader_pos_m=xd,
        leader_vel_mps=vd, loop_closure=lc, names=config.names,
        offsets_m=np.array(law.offsets_m), target_m=np.array(law.target_m),
        obstacle_centers_m=np.array(obstacles.centers_m),
        obstacle_radii_m=np.array(obstacles.radii_m), influence_m=float(law.gains.d_o),
        collision_distance_m=config.limits.collision_distance_m,
        variant=config.variant, settings=echo, steps=ctx.steps_done,
        simulated_s=ctx.steps_done * dt_s, stopped_early=ctx.stopped_early,
        diverged=ctx.diverged, wall_s=wall,
        escape_events=[] if ctx.escape is None else [
            {"t_s": e.t_s, "kind": e.kind, "detail": e.detail} for e in ctx.escape.events],
        escape_mode=None if ctx.escape is None else ctx.escape.mode,
        obstacle_margin_m=config.limits.obstacle_margin_m)


def assignment_echo(plan: Assembly, config: FlightConfig) -> dict[str, Any]:
    """The report's ``settings.assignment``: the mode, who flies whose slot, and the closest
    approach on straight paths with it and with the file's assignment (None: one vehicle)."""
    names = config.names
    def m(value: float) -> float | None:
        return float(value) if math.isfinite(value) else None
    return {"mode": config.formation.assign_slots, "changed": plan.changed,
            "slots": {names[i]: names[int(j)] for i, j in enumerate(plan.slot_of)},
            "min_separation_m": m(plan.min_separation_m),
            "file_min_separation_m": m(plan.file_min_separation_m)}


def _check(echo: dict[str, Any], config: FlightConfig, law: FormationLaw, *, force: bool,
           settings: Any, plant: PlantModel, dt_s: float, loop: SampledLoop | None,
           accel_limit: float | None) -> None:
    """The product's one stability check for the loop about to run (raises unless force)."""
    from gcs_formation.control.stability import check_stability

    report = check_stability(
        config, gains=law.gains, force=force, settings=settings, plant=plant, dt_s=dt_s,
        period_s=None if loop is None else loop.period_s,
        latency_s=None if loop is None else loop.latency_s, accel_limit_mps2=accel_limit)
    echo["stability"] = report.verdict
    echo["stable"] = report.stable


def station_settings(config: FlightConfig, autopilot: str | None) -> Any:
    """The ``LoopSettings`` the station flies ``config`` with for ``autopilot``:
    ``control.tuning.loop_settings(config, autopilot)`` (``config.control.loop_period_s`` must
    be the station's period, 1 / ``station.rate_hz``, as in the demo's flight file)."""
    from gcs_formation.control.tuning import loop_settings

    return loop_settings(config, autopilot)


def station_run(config: FlightConfig, autopilot: Literal["px4", "ardupilot"], **kwargs: Any
                ) -> SimResult:
    """The offline stand-in for a station flight: the station's exact loop settings
    (:func:`station_settings`), its gains (``tuning.gains_for_config(config, settings)``) and
    the ``autopilot``'s plant model (``kwargs`` go to :func:`run_simulation`)."""
    kwargs.setdefault("plant", autopilot)
    return run_simulation(config, settings=station_settings(config, autopilot),
                          autopilot=autopilot, **kwargs)


@dataclass(kw_only=True)
class _Run:
    """The mutable state of one run (kept out of the public API)."""

    config: FlightConfig
    law: FormationLaw
    dt: float
    n_steps: int
    plant: Plant
    stop: bool
    hold: float
    tol: float
    record_every: int
    progress: ProgressFn | None
    duration: float
    steps_done: int = 0
    stopped_early: bool = False
    diverged: bool = False
    escape: Any = None
    rec: _Recorder = field(init=False)

    def __post_init__(self) -> None:
        self.rec = _Recorder(self.n_steps, self.law.n, self.record_every)
        self.check_every = max(1, round(CHECK_EVERY_S / self.dt))
        self.progress_every = max(self.check_every, self.n_steps // 200)
        self.slots = self.law.target_m + self.law.offsets_m
        self.settled_since: float | None = None

    def _check(self, k: int, x: np.ndarray, v: np.ndarray, xd: np.ndarray) -> bool:
        """Every CHECK_EVERY_S: divergence, settling, progress. True means stop now."""
        if not (np.isfinite(x).all() and np.isfinite(v).all()
                and np.abs(x).max() < DIVERGENCE_BOUND and np.abs(v).max() < DIVERGENCE_BOUND):
            self.diverged = True
            return True
        t = k * self.dt
        if self.progress is not None and k % self.progress_every == 0:
            self.progress(t, self.duration)
        if self.stop:
            d_lead = float(np.linalg.norm(xd - self.law.target_m))
            d_slot = float(np.sqrt(((x - self.slots) ** 2).sum(axis=1)).max())
            if d_lead <= self.tol and d_slot <= self.tol:
                if self.settled_since is None:
                    self.settled_since = t
                elif t - self.settled_since >= self.hold:
                    self.stopped_early = True
                    return True
            else:
                self.settled_since = None
        return False

    def run_continuous(self, rng: np.random.Generator) -> None:
        law, dt, rec, plant = self.law, self.dt, self.rec, self.plant
        leader, vehicles = law.leader, law.vehicles
        x = self.config.starts_m.copy()
        v = np.zeros_like(x)
        xd = self.config.leader_start_m.copy()
        vd = np.zeros(3)
        every, check = rec.every, self.check_every
        self.escape = esc = law.escape(xd)
        goal = None
        k = 0
        try:
            for k in range(self.n_steps):
                if esc is not None:
                    goal = esc.goal(k * dt, xd)
                out = leader(xd, vd, rng, goal_m=goal)
                ad = out.accel_mps2
                u = plant.cap(plant.command(
                    vehicles(x, v, xd, vd, ad, accel_limit_mps2=plant.limit), v, x))
                if k % every == 0:
                    rec.put(k * dt, x, v, u, xd, vd, out.loop_closure_active)
                if k % check == 0 and self._check(k, x, v, xd):
                    break
                plant.step(u, x, v)
                vd += ad * dt
                xd += vd * dt
            else:
                k = self.n_steps
        except ValueError:  # the law refuses a non-finite state: the loop has blown up
            self.diverged = True
        self.steps_done = k
        if self.progress is not None:
            self.progress(k * dt, self.duration)

    def run_sampled(self, controller: Any, *, every: int, delay: int) -> None:
        law, dt, rec, plant = self.law, self.dt, self.rec, self.plant
        n = law.n
        x = self.config.starts_m.copy()
        v = np.zeros_like(x)
        check = self.check_every
        # Ring buffer of past true states: the controller sees them ``delay`` steps late.
        size = delay + 1
        hist_x = np.repeat(x[None], size, axis=0)
        hist_v = np.zeros_like(hist_x)
        age = np.full(n, delay * dt)
        active = np.ones(n, dtype=bool)
        sp = None
        t_tick = 0.0
        k = 0
        try:
            for k in range(self.n_steps):
                t = k * dt
                hist_x[k % size] = x
                hist_v[k % size] = v
                if k % every == 0:
                    # Slot (k + 1) % size holds the state of step k - delay (or the start).
                    old = (k + 1) % size
                    sp = controller.tick(t, hist_x[old].copy(), hist_v[old].copy(),
                                         age.copy(), active)
                    t_tick = t
                assert sp is not None
                # The autopilot tracks the held setpoints every step.
                demand = plant.cap(plant.command(sp.accel_mps2, v, x, sp.vel_mps, sp.pos_m))
                # The reference between ticks, extrapolated, so that the formation error is
                # not polluted by the hold of x_d itself.
                xd = sp.leader_pos_m + sp.leader_vel_mps * (t - t_tick)
                if k % rec.every == 0:
                    rec.put(t, x, v, plant.cap(sp.accel_mps2), xd, sp.leader_vel_mps,
                            sp.loop_closure_active)
                if k % check == 0 and self._check(k, x, v, xd):
                    break
                plant.step(demand, x, v)
            else:
                k = self.n_steps
        except (ValueError, SafetyError):  # the controller refuses a non-finite result
            self.diverged = True
        self.steps_done = k
        if self.progress is not None:
            self.progress(k * dt, self.duration)
