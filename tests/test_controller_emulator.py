"""The per-autopilot loop profiles against the emulator's calibrated response models.

The station's FormationController drives sim_bridge.physics (the code the emulator runs) in
process: 50 Hz telemetry, samples 0.02 s old, commands held. This guards the choice recorded in
tuning.LOOP_PROFILES (docs/loop-design.md has the full-scenario table): the law on the ideal
model with pos+vel+acc setpoints tracks on both autopilots, while a loop closed on the
measurements through acceleration-only setpoints does markedly worse.
"""

from __future__ import annotations

from collections import deque

import numpy as np
import pytest

from gcs_formation.control import FormationLaw, Obstacles, Switches, adjacency
from gcs_formation.control.controller import FormationController, LoopSettings
from gcs_formation.control.tuning import LOOP_PROFILES, MODEL_PROFILE, flight_gains

physics = pytest.importorskip("sim_bridge.physics")
models = pytest.importorskip("sim_bridge.models")

OFFSETS = np.array([[0, 0, 0], [0.25, 0, 0.5], [0.5, 0.5, 0], [0.75, 0, 1], [1, 1, 0]], float)


def _ned(a: np.ndarray) -> np.ndarray:
    return np.stack([a[..., 1], a[..., 0], -a[..., 2]], axis=-1)


def fly(autopilot: str, settings: LoopSettings, seconds: float = 30.0) -> np.ndarray:
    """Mean formation error (m) per telemetry sample over a 30 s flight to (6, 6, 3)."""
    gains = (flight_gains(0.02, 0.0, 0.0, accel_limit_mps2=5.0, profile=MODEL_PROFILE)
             if settings.law_input == "model"
             else flight_gains(0.02, 0.02, 0.05, accel_limit_mps2=5.0))
    law = FormationLaw(gains=gains,
                       switches=Switches.for_variant("improved"), offsets_m=OFFSETS,
                       adjacency=adjacency(list("abcde"), "ring"), pinning=np.ones(5),
                       obstacles=Obstacles.none(), target_m=np.array([6.0, 6.0, 3.0]))
    ctl = FormationController(law, leader_start_m=np.zeros(3), settings=settings, seed=0)
    model = models.calibrated_model(autopilot)
    env = physics.Environment(ground_down_m=100.0)
    states = [physics.initial_state(_ned(OFFSETS[i]), (0.0, 0.0, 0.0), on_ground=False,
                                    model=model, env=env) for i in range(5)]
    hist: deque = deque(maxlen=2)      # samples are one period (0.02 s) old at use
    err = []
    for k in range(round(seconds / 0.02)):
        t = 0.02 * k
        p = _ned(np.array([s.pos for s in states]))
        v = _ned(np.array([s.vel for s in states]))
        hist.append((t, p, v))
        ts, ps, vs = hist[0]
        sp = ctl.tick(t, ps, vs, np.full(5, t - ts), np.ones(5, dtype=bool))
        err.append(float(np.linalg.norm(p - sp.leader_pos_m - OFFSETS, axis=1).mean()))
        if not np.isfinite(p).all() or err[-1] > 100:
            break
        a = _ned(sp.accel_mps2)
        vel = None if sp.vel_mps is None else _ned(sp.vel_mps)
        pos = None if sp.pos_m is None else _ned(sp.pos_m)
        cmds = [physics.Command(settings.setpoint_form, acc_ned_mps2=tuple(a[i]),
                                vel_ned_mps=None if vel is None else tuple(vel[i]),
                                pos_ned_m=None if pos is None else tuple(pos[i]))
                for i in range(5)]
        states = [physics.step(s, cmds[i], 0.02, model, env) for i, s in enumerate(states)]
    return np.array(err)


def profile_settings(autopilot: str) -> LoopSettings:
    prof = LOOP_PROFILES[autopilot]
    return LoopSettings(period_s=0.02, setpoint_form=prof["setpoint_form"],
                        law_input=prof["law_input"], accel_limit_mps2=5.0,
                        drag_ff_per_s=prof.get("drag_ff_per_s", 0.0))


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_the_chosen_profile_beats_acceleration_only_on_the_calibrated_model(autopilot):
    chosen = fly(autopilot, profile_settings(autopilot))
    accel = fly(autopilot, LoopSettings(period_s=0.02, setpoint_form="accel",
                                        accel_limit_mps2=5.0))
    cruise = slice(len(chosen) // 2, None)     # after the start transient
    assert chosen[cruise].mean() < 0.03
    # Acceleration-only through the link is at least 3x worse (ArduPilot: it diverges).
    worse = accel[cruise].mean() if len(accel) == len(chosen) else np.inf
    assert worse > 3 * chosen[cruise].mean()
