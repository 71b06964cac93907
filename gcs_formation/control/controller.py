"""The one implementation of a control tick, shared by the station and the offline simulator.

``FormationController.tick`` is everything that happens between "the latest telemetry of every
vehicle" and "the setpoints to send", so the MAVLink path and the simulator's sampled loop run
the same numbers (docs/contracts.md "Sampled loop", docs/loop-design.md):

1. **Leader reference.** (x_d, v_d) is a state of the ground station, integrated under
   ``FormationLaw.leader`` by semi-implicit Euler at a fixed fine step (``internal_step_s``,
   default 1 ms) on a grid anchored at the first tick. ``leader`` is called exactly once per
   fine step, so the reference path and the loop-closure generator's draws do not depend on
   the tick rate. The reference at ``now_s`` is the committed fine-grid state extrapolated
   over the remainder (< one fine step). The operator can ``hold`` (the reference brakes at
   ``hold_decel_mps2`` to rest and stays), ``resume``, ``retarget`` and ``reshape`` (new
   offsets δ_i, blended in over a given time with a smoothstep so that no slot jumps: the
   caller checks the new shape, this module only moves to it). A geofence clips the
   reference so that every slot x_d + δ_i stays inside it.
2. **Age compensation** (``predict``): each measurement is moved forward by its age with the
   last commanded acceleration: x̂ = x + v·age + ½·u_prev·age², v̂ = v + u_prev·age.
3. **The law** over active vehicles only (inactive ones leave the graph and the repulsion).
4. **Integral action** (optional, ``integral_gain_s3`` > 0): u −= k_i·∫E_x dt, integrated only
   while a vehicle's slot error is inside ``integral_band_m`` and clamped to
   ``integral_limit_mps2``. It removes the steady error left by a steady disturbance (drag,
   wind, trim), which a proportional loop leaves at disturbance / k_p.
5. **Safety** (gcs_formation.safety, in this order): geofence push, speed limit (the velocity
   one period ahead), acceleration norm cap, NaN/inf refusal (``SafetyError``; never emitted).
   Then the **safety filter** (``settings.barrier``, control/barrier.py) on the state the
   vehicles track (the models with ``law_input: model``, else the predicted measurements):
   the command closest to the law's that keeps every pair and every obstacle margin, within
   the cap; the vehicles it cannot serve brake and are listed in ``Setpoints.barrier``.
6. **Setpoint form.** ``accel``: acceleration only. ``vel_accel`` / ``pos_vel_accel``: the
   velocity / position a vehicle would have if it followed the commanded accelerations
   exactly, i.e. a per-vehicle double-integrator *model* driven by the same commands, started
   at the measurement and never allowed to diverge from the (predicted) measurement by more
   than ``model_radius_m`` / ``model_radius_mps``. The autopilot's own fast loop then makes
   the airframe behave like that ideal double integrator: it removes drag and trim errors the
   ground-station loop would otherwise see as disturbances. ``model_radius_* = 0`` gives the
   one-period prediction (x̂, v̂), with nothing for the autopilot to correct.

7. **What the law sees** (``law_input``). ``measured`` (default): the predicted measurements;
   the ground station closes the formation loop through the link, so its gains must be
   stable at T, L and the vehicle's lag (``stability.check_stability``). ``model``: the law runs
   on the per-vehicle ideal models above (no latency, no lag: the loop the offline continuous
   simulator integrates, sampled at T), and the vehicles' autopilots close the loop onboard
   by tracking the models' position and velocity. Use it with ``pos_vel_accel`` for an
   autopilot whose acceleration response is slow or open-loop (PX4: docs/loop-design.md).
   The measurement still bounds the model (``model_radius_*``), so a vehicle that cannot
   follow pulls its model (and the formation's view of it) along. The repulsion acts on the
   models too: evaluated on the measurements it closes the steep obstacle potential through
   the vehicle's tracking lag, and that limit-cycles at the edge of its range (measured on
   ArduCopter SITL and the emulator: docs/sitl.md). What the vehicles
   really do is watched by the station's safety supervisor (station/supervisor.py).

8. **Drag feed-forward** (``drag_ff_per_s`` D, default 0; one value, or one per vehicle for a
   mixed fleet): the acceleration sent is
   u + D·v (v the velocity the law used), capped again. An airframe with linear drag D loses
   exactly that; without it the autopilot's velocity integrator must build it up in cruise and
   unwind it when the formation stops, which shows as a transient formation error (PX4 SIH:
   D = SIH_KDV / SIH_MASS = 1 /s). The model and ``u_prev`` keep the net acceleration u.

9. **Setpoint lead** (``setpoint_lead_s``, default 0): the position / velocity sent are the
   model's state that far ahead (x + v·lead + ½·u·lead², v + u·lead), for an autopilot that
   tracks its targets with a lag of about that much.

Inactive vehicles get a hold: acceleration 0, velocity 0, position latched where the vehicle
was (predicted) when it left the formation. The station should also switch them to their
autopilot's own hold; they are not in the loop any more.

Arrays: ENU, (n, 3), m / m/s / m/s², relative to the formation origin.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from gcs_formation.control import limits as safety
from gcs_formation.errors import SafetyError

from .barrier import predicts_response, response_offsets, safety_filter
from .followers import make_follower_escape
from .law import FormationLaw
from .leader import leader_accel
from .loop_settings import SETPOINT_FORMS, LoopSettings, Setpoints, clip_norm, fence_bounds
from .passage import make_passage
from .response import measured_accel

if TYPE_CHECKING:
    from .escape import Escape

__all__ = [
    "DEFAULT_INTERNAL_STEP_S",
    "SETPOINT_FORMS",
    "FormationController",
    "LoopSettings",
    "Setpoints",
]

#: Fine step of the leader reference between ticks (s): the paper reproduction's dt.
DEFAULT_INTERNAL_STEP_S = 0.001


class FormationController:
    """The sampled formation loop: call ``tick`` once per period with the latest telemetry.

    ``law``: the formation (its gains should be stable at ``settings.period_s``: see
    ``stability.check_stability``). ``leader_start_m`` (3,): the leader reference's start.
    ``seed``: the loop-closure generator. Not thread-safe; one instance per flight.
    """

    def __init__(self, law: FormationLaw, *, leader_start_m: np.ndarray,
                 settings: LoopSettings | None = None, seed: int = 0):
        if not isinstance(law, FormationLaw):
            raise SafetyError(f"controller: expected a FormationLaw, got {type(law).__name__}")
        self.settings = LoopSettings() if settings is None else settings
        self.law = law
        self.n = law.n
        self.rng = np.random.default_rng(seed)
        self.h = float(self.settings.internal_step_s or DEFAULT_INTERNAL_STEP_S)
        s = self.settings
        for name, value in (("drag_ff_per_s", s.drag_ff_per_s),
                            ("vehicle_accel_limit_mps2", s.vehicle_accel_limit_mps2)):
            if isinstance(value, tuple) and len(value) != self.n:
                raise SafetyError(f"loop settings: {name}: expected {self.n} values, one per "
                                  f"vehicle (got {len(value)})")
        # (n, 1) / (n,) per-vehicle arrays, whatever form the settings give them in.
        self._drag = np.broadcast_to(np.asarray(s.drag_ff_per_s, dtype=float).reshape(-1, 1),
                                     (self.n, 1))
        self._caps = (None if s.vehicle_accel_limit_mps2 is None
                      else np.asarray(s.vehicle_accel_limit_mps2, dtype=float))
        # The cap each vehicle's command is held to (None: uncapped), for the law's priority
        # of repulsion over formation-keeping under saturation.
        each = np.full(self.n, np.inf if s.accel_limit_mps2 is None else s.accel_limit_mps2)
        if self._caps is not None:
            each = np.minimum(each, self._caps)
        self._cap_each = each if np.isfinite(each).all() else None
        x0 = np.array(leader_start_m, dtype=np.float64).reshape(3)
        safety.refuse_non_finite("leader_start_m", x0)
        self._xd = x0
        self._vd = np.zeros(3)
        self._t_ref: float | None = None     # time of the committed fine-grid state
        self._steps = 0                      # fine steps committed since the first tick
        self._t0 = 0.0
        self._ad = np.zeros(3)               # acceleration at the committed state
        self._lc = False
        self._held = False
        self._u_prev = np.zeros((self.n, 3))
        # The vehicles' measured acceleration (low-passed differences of their velocities),
        # for the safety filter's response prediction; None until a first measurement.
        self._v_meas: np.ndarray | None = None
        self._t_meas = np.full(self.n, np.nan)
        self._a_meas = np.zeros((self.n, 3))
        self._integ = np.zeros((self.n, 3))
        self._model_x: np.ndarray | None = None
        self._model_v: np.ndarray | None = None
        self._was_active = np.ones(self.n, dtype=bool)
        self._hold_pos = np.zeros((self.n, 3))
        self._last_seen = np.full((self.n, 3), np.nan)   # last finite predicted position
        self._last_now: float | None = None
        #: An operator's reshape in progress: (old offsets, new offsets, start s, duration s);
        #: the start is the first tick after the request.
        self._reshape: tuple[np.ndarray, np.ndarray, float | None, float] | None = None
        self.ticks = 0
        #: The reference's speed bound in force (m/s; None: unbounded): the settings' bound,
        #: lowered while a vehicle is far behind its slot (``_pace``).
        self._ref_speed = self.settings.reference_speed_mps
        fence = self.settings.geofence
        bounds = None if fence is None else fence_bounds(fence, law.offsets_m)
        self._bounds = bounds
        #: The leader reference's escape of local minima (None: off or no obstacles).
        self.escape = law.escape(x0, bounds_m=bounds)
        #: Narrow passages: reshapes through ``hold``/``reshape``/``resume`` (None: off).
        self.passage = make_passage(law, self.settings.passage)
        self.followers = make_follower_escape(law, self.settings.follower_escape)

    # -- the operator's reference -------------------------------------------------------------

    @property
    def held(self) -> bool:
        """True while the operator holds the reference."""
        return self._held

    @property
    def leader_state(self) -> tuple[np.ndarray, np.ndarray]:
        """(x_d, v_d) (3,) of the committed fine-grid reference state (copies)."""
        return self._xd.copy(), self._vd.copy()

    def hold(self) -> None:
        """Brake the reference to rest (``hold_decel_mps2``) and keep it there."""
        self._held = True
        self._ad = self._reference_accel()

    def resume(self) -> None:
        """Let the reference fly on under the law from where it is."""
        self._held = False
        self._ad = self._reference_accel()

    def escape_builder(self, target_m: np.ndarray) -> Callable[[], Escape | None]:
        """A call that builds the escape toward ``target_m`` from where the reference is now,
        on copies of what it needs. The navigation field takes seconds over a large obstacle
        field (1.7 s for the paper's six points, 6.5 s for a cup of 72, this machine), longer
        than an autopilot tolerates a silent stream: the station runs it in a worker thread
        while the loop goes on, then hands the result to :meth:`retarget`."""
        target = np.array(target_m, dtype=np.float64).reshape(3)
        safety.refuse_non_finite("target_m", target)
        law = self.law.with_target(target)
        t = self._t0 + self._steps * self.h if self._t_ref is not None else 0.0
        return functools.partial(law.escape, self._xd.copy(), t_s=t, bounds_m=self._bounds)

    def retarget(self, target_m: np.ndarray, *,
                 escape: Escape | Literal["build"] | None = "build") -> None:
        """Send the reference to a new target (3,) ENU m; keeps a hold in force. ``escape``:
        the one :meth:`escape_builder` built for this target, or ``"build"`` to build it
        here (offline, where nothing waits)."""
        target = np.array(target_m, dtype=np.float64).reshape(3)
        safety.refuse_non_finite("target_m", target)
        if isinstance(escape, str):
            escape = self.escape_builder(target)()
        self.law = self.law.with_target(target)
        self.escape = escape
        self._ad = self._reference_accel()

    @property
    def offsets_m(self) -> np.ndarray:
        """(n, 3) the offsets δ_i in use now (mid-way through a reshape: the blend)."""
        return np.array(self.law.offsets_m)

    @property
    def reshaping(self) -> bool:
        """True while a reshape is being blended in."""
        return self._reshape is not None

    def reshape(self, offsets_m: np.ndarray, duration_s: float) -> None:
        """Move the formation's offsets to ``offsets_m`` (n, 3) ENU m over ``duration_s`` s.

        Each slot follows δ(s) = δ_old + (δ_new − δ_old)·(3s² − 2s³), s = elapsed/duration,
        from the next tick: it starts and ends at rest, its peak speed is 1.5·|Δδ|/duration
        and its peak acceleration 6·|Δδ|/duration². A reshape during a reshape starts from
        the offsets in use at that moment. Separation along the way is the caller's check.
        """
        new = np.array(offsets_m, dtype=np.float64)
        if new.shape != (self.n, 3):
            raise SafetyError(f"reshape: expected offsets of shape ({self.n}, 3), got "
                              f"{new.shape}")
        safety.refuse_non_finite("reshape offsets_m", new)
        if isinstance(duration_s, bool) or not (math.isfinite(duration_s) and duration_s > 0):
            raise SafetyError(f"reshape: duration_s: expected a number > 0 (got {duration_s!r})")
        self._reshape = (self.offsets_m, new, None, float(duration_s))

    def assign(self, offsets_m: np.ndarray) -> None:
        """Fly ``offsets_m`` (n, 3) ENU m from the next tick, at once (no blend): the
        assembly's slot assignment (``assign.plan_assembly``), chosen before the formation
        starts from where the vehicles are, so no slot in use jumps. Cancels a reshape."""
        new = np.array(offsets_m, dtype=np.float64)
        if new.shape != (self.n, 3):
            raise SafetyError(f"assign: expected offsets of shape ({self.n}, 3), got "
                              f"{new.shape}")
        safety.refuse_non_finite("assign offsets_m", new)
        self._reshape = None
        self.law = dataclasses.replace(self.law, offsets_m=new)

    def _blend_offsets(self, now_s: float) -> None:
        if self._reshape is None:
            return
        old, new, t0, dur = self._reshape
        if t0 is None:
            t0 = now_s
            self._reshape = (old, new, t0, dur)
        s = min(1.0, max(0.0, (now_s - t0) / dur))
        offs = new if s >= 1.0 else old + (new - old) * (s * s * (3.0 - 2.0 * s))
        self.law = dataclasses.replace(self.law, offsets_m=offs)
        if s >= 1.0:
            self._reshape = None

    def _reference_accel(self) -> np.ndarray:
        if self._held:
            speed = float(np.linalg.norm(self._vd))
            if speed <= 0:
                return np.zeros(3)
            # Never reverse within one fine step: the last step lands exactly on zero.
            mag = min(self.settings.hold_decel_mps2, speed / self.h)
            self._lc = False
            return -mag * self._vd / speed
        goal = None
        if self.escape is not None:
            goal = self.escape.goal(self._steps * self.h, self._xd)
        # leader_accel, not law.leader: the reference is this controller's own state (checked
        # finite every tick), so the per-call input checks would run ~20 times a tick for
        # nothing.
        law = self.law
        out = leader_accel(self._xd, self._vd, law.target_m, law.obstacles, law.gains,
                           law.switches, self.rng, goal=goal)
        self._lc = bool(out.loop_closure_active)
        a = np.array(out.accel_mps2, dtype=np.float64)
        s = self.settings
        if s.reference_speed_mps is None and s.reference_accel_mps2 is None:
            return a
        speed = self._ref_speed
        if speed is not None and s.reference_accel_mps2 is not None:
            # Slow down in time to stop on the target, not at the bound's last moment.
            to_target = float(np.linalg.norm(law.target_m - self._xd))
            speed = min(speed, safety.stopping_speed(to_target, s.reference_accel_mps2))
        return safety.bound_reference_accel(self._vd, a, self.h, speed_mps=speed,
                                            accel_mps2=s.reference_accel_mps2)

    def _advance_reference(self, now_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Commit fine steps up to ``now_s``; return (x_d, v_d) at ``now_s`` exactly."""
        if self._t_ref is None:
            self._t0 = now_s
            self._t_ref = now_s
            self._ad = self._reference_accel()
        h = self.h
        fence = self.settings.geofence
        # The grid is t0 + k·h: count steps instead of summing h so it does not drift.
        target_steps = math.floor((now_s - self._t0) / h + 1e-9)
        while self._steps < target_steps:
            self._vd = self._vd + self._ad * h
            self._xd = self._xd + self._vd * h
            if fence is not None:
                self._xd, self._vd, _ = safety.clip_reference(
                    self._xd, self._vd, self.law.offsets_m, fence,
                    margin_m=self.settings.fence_margin_m)
            self._steps += 1
            self._ad = self._reference_accel()
        self._t_ref = self._t0 + self._steps * h
        r = max(0.0, now_s - self._t_ref)
        return self._xd + self._vd * r + 0.5 * self._ad * r * r, self._vd + self._ad * r

    # -- the tick -----------------------------------------------------------------------------

    def _inputs(self, pos_m: Any, vel_mps: Any, age_s: Any, active: Any
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        n = self.n
        x = np.array(pos_m, dtype=np.float64)
        v = np.array(vel_mps, dtype=np.float64)
        if x.shape != (n, 3) or v.shape != (n, 3):
            raise SafetyError(f"tick: expected pos_m and vel_mps of shape ({n}, 3), got "
                              f"{x.shape} and {v.shape}")
        age = np.broadcast_to(np.array(age_s, dtype=np.float64), (n,)).copy()
        act = np.broadcast_to(np.array(active, dtype=bool), (n,)).copy()
        # A vehicle in the loop must have a usable state; an inactive one may be anything.
        for name, arr in (("pos_m", x), ("vel_mps", v)):
            bad = act & ~np.isfinite(arr).all(axis=1)
            if bad.any():
                i = int(np.argmax(bad))
                raise SafetyError(f"tick: {name}: non-finite telemetry for active vehicle {i}; "
                                  "take it out of the formation")
        bad_age = act & ~(np.isfinite(age) & (age >= 0))
        if bad_age.any():
            i = int(np.argmax(bad_age))
            raise SafetyError(f"tick: age_s: expected a finite age >= 0 s for vehicle {i} "
                              f"(got {age[i]!r})")
        return x, v, np.where(act, age, 0.0), act

    def tick(self, now_s: float, pos_m: np.ndarray, vel_mps: np.ndarray, age_s: np.ndarray,
             active: np.ndarray) -> Setpoints:
        """Setpoints for ``now_s`` (monotonic s) from each vehicle's last measurement.

        ``pos_m``/``vel_mps`` (n, 3) ENU as last measured; ``age_s`` (n,) how old each
        measurement is at ``now_s``; ``active`` (n,) bool. Raises ``SafetyError`` (and emits
        nothing) on a non-finite input of an active vehicle or a non-finite result.
        """
        s = self.settings
        if not math.isfinite(now_s):
            raise SafetyError(f"tick: now_s: expected a finite time (got {now_s!r})")
        if self._last_now is not None and now_s < self._last_now:
            raise SafetyError(f"tick: time went backwards ({now_s} < {self._last_now})")
        x, v, age, act = self._inputs(pos_m, vel_mps, age_s, active)
        xd, vd = self._advance_reference(now_s)
        ad = self._ad.copy()
        self._blend_offsets(now_s)
        if self.passage is not None:
            self.passage.step(self, now_s, xd, vd)
        dt = s.period_s if self._last_now is None else max(now_s - self._last_now, 0.0)

        slots = xd + self.law.offsets_m
        if s.predict:
            a2 = age[:, None]
            x = x + v * a2 + 0.5 * self._u_prev * a2 * a2
            v = v + self._u_prev * a2
        x_meas = x
        # Rows of inactive vehicles must still be finite for the law; they are excluded anyway.
        x = np.where(act[:, None], x, slots)
        v = np.where(act[:, None], v, vd)
        if self.followers is not None:
            self.followers.step(self, now_s, xd, x, act)

        use_model = s.setpoint_form != "accel" or s.law_input == "model"
        mx = mv = None
        if use_model:
            mx, mv = self._model_state(x, v, act, dt)
        lx, lv = (mx, mv) if s.law_input == "model" else (x, v)
        assert lx is not None and lv is not None
        u = self.law.vehicles(lx, lv, xd, vd, ad, active=act, accel_limit_mps2=self._cap_each)
        self._pace(lx - slots, act)
        if s.integral_gain_s3 > 0:
            u = u - self._integral(lx - slots, act, dt)
        u[~act] = 0.0
        u = self._clamp(u, lx, lv)
        barrier = None
        a_meas = measured_accel(self._v_meas, self._t_meas, self._a_meas,
                                np.asarray(vel_mps, dtype=np.float64), now_s - age, act,
                                self._cap_each)
        if s.barrier is not None:
            # Last, so nothing after it undoes what it keeps; within the same caps.
            off_x = None if s.law_input != "model" else x - lx
            off_v = None
            if predicts_response(s.barrier):
                off_x, off_v = response_offsets(s.barrier, x, v, a_meas, lx, lv)
            res = safety_filter(u, lx, lv, settings=s.barrier, period_s=s.period_s,
                                obstacles=self.law.obstacles, cap_mps2=self._cap_each,
                                active=act, extra_reaction_s=age,
                                offset_m=off_x, offset_mps=off_v)
            u, barrier = res.accel_mps2.copy(), res.report

        vel_sp = pos_sp = None
        if s.setpoint_form != "accel":
            assert mx is not None and mv is not None
            lead = s.setpoint_lead_s
            # Where the model will be ``lead`` seconds on: an autopilot that tracks with a lag
            # of about ``lead`` then sits on the model instead of behind it.
            vel_sp = mv + u * lead
            if s.setpoint_form == "pos_vel_accel":
                pos_sp = mx + mv * lead + 0.5 * u * lead * lead
        a_out = u
        drag = self._drag
        if np.any(drag > 0):
            # The airframe loses drag·v; ask for it so the autopilot's integrator need not.
            a_out = safety.clamp_accel_norm(u + drag * lv, s.accel_limit_mps2)
            a_out[~act] = 0.0
        # Latch a hold position for vehicles leaving the formation.
        leaving = self._was_active & ~act
        good = np.isfinite(x_meas).all(axis=1)
        seen = np.where(good[:, None], x_meas, self._last_seen)
        latch = np.where(np.isfinite(seen).all(axis=1)[:, None], seen, slots)
        hold_pos = self._hold_pos.copy()
        hold_pos[leaving] = latch[leaving]
        if pos_sp is not None:
            pos_sp[~act] = hold_pos[~act]
            pos_sp = safety.clip_to_fence(pos_sp, s.geofence)
        if vel_sp is not None:
            vel_sp[~act] = 0.0
            if s.command_speed is not None:
                vel_sp = clip_norm(vel_sp, s.command_speed)

        safety.refuse_non_finite("accel setpoint", a_out)
        safety.refuse_non_finite("velocity setpoint", vel_sp)
        safety.refuse_non_finite("position setpoint", pos_sp)
        safety.refuse_non_finite("leader reference", xd)
        # Only a tick that emits commits its state.
        self._u_prev = u.copy()
        self._v_meas = np.where(act[:, None], np.asarray(vel_mps, dtype=np.float64), np.nan)
        self._t_meas, self._a_meas = np.where(act, now_s - age, np.nan), a_meas
        self._hold_pos = hold_pos
        self._last_seen = np.where((act & good)[:, None], x_meas, self._last_seen)
        self._was_active = act
        if mx is not None and mv is not None:
            # The model as of now; the next tick moves it on by the real interval under u.
            self._model_x, self._model_v = mx, mv
        self._last_now = now_s
        self.ticks += 1
        return Setpoints(accel_mps2=a_out, vel_mps=vel_sp, pos_m=pos_sp, leader_pos_m=xd,
                         leader_vel_mps=vd, loop_closure_active=self._lc,
                         leader_accel_mps2=ad, held=self._held, barrier=barrier)

    def _pace(self, err: np.ndarray, act: np.ndarray) -> None:
        """The reference's speed bound for the next fine steps: ``reference_speed_mps``
        scaled by ``safety.pace_factor`` of the worst slot error of the vehicles in the loop
        (on what the law sees): a formation waits for a vehicle held back (by an obstacle, by
        its autopilot) instead of leaving it further behind every second. The slowing itself
        is held to ``reference_accel_mps2`` by ``bound_reference_accel``."""
        s = self.settings
        if s.reference_speed_mps is None:
            return
        e = float(np.sqrt(np.max(np.einsum("ij,ij->i", err[act], err[act])))) if act.any() \
            else 0.0
        self._ref_speed = s.reference_speed_mps * safety.pace_factor(
            e, free_m=s.pace_free_m, span_m=s.pace_span_m, floor=s.pace_floor)

    def _integral(self, err: np.ndarray, act: np.ndarray, dt: float) -> np.ndarray:
        s = self.settings
        inside = act[:, None] & (np.abs(err) <= s.integral_band_m)
        self._integ = np.where(inside, self._integ + err * dt, self._integ)
        self._integ[~act] = 0.0
        # Anti-windup: the integrator never asks for more than its limit.
        cap = s.integral_limit_mps2 / s.integral_gain_s3
        self._integ = np.clip(self._integ, -cap, cap)
        return s.integral_gain_s3 * self._integ

    def _clamp(self, u: np.ndarray, x: np.ndarray, v: np.ndarray) -> np.ndarray:
        s = self.settings
        if s.geofence is not None:
            u = safety.fence_push(u, x, v, s.geofence, margin_m=s.fence_margin_m,
                                  push_mps2=s.fence_push_mps2)
        u = safety.limit_speed(u, v, s.period_s, s.command_speed)
        u = safety.clamp_accel_norm(u, s.accel_limit_mps2)
        if self._caps is not None:
            norm = np.linalg.norm(u, axis=1)
            over = norm > self._caps
            u[over] *= (self._caps[over] / norm[over])[:, None]
        return u

    def _model_state(self, x: np.ndarray, v: np.ndarray, act: np.ndarray, dt: float
                     ) -> tuple[np.ndarray, np.ndarray]:
        """The ideal double integrator's state now, kept within the radii of the measurement.

        The model moves on from the previous tick by the real interval ``dt`` under the
        command held since (u_prev), so a late or early tick does not shift it.
        """
        s = self.settings
        if self._model_x is None or self._model_v is None:
            mx, mv = x.copy(), v.copy()
        else:
            u = self._u_prev
            mx = self._model_x + self._model_v * dt + 0.5 * u * dt * dt
            mv = self._model_v + u * dt
            # A vehicle that (re)joins starts its model at its measurement.
            joined = act & ~self._was_active
            mx[joined], mv[joined] = x[joined], v[joined]
        mx = x + clip_norm(mx - x, s.model_radius_m)
        mv = v + clip_norm(mv - v, s.model_radius_mps)
        return mx, mv
