"""The leader reference held to what the vehicles can follow (speed, acceleration, pacing) and
a follower's slide round an obstacle its slot lies behind (control/slide.py)."""

from __future__ import annotations

import dataclasses
import itertools
import math
from pathlib import Path

import numpy as np
import pytest

from gcs_formation.config import load_config
from gcs_formation.control import FormationLaw, Obstacles, Switches, adjacency, tuning
from gcs_formation.control import limits as safety
from gcs_formation.control.controller import FormationController, LoopSettings
from gcs_formation.control.slide import obstacle_normal_damping, obstacle_slide
from gcs_formation.control.tuning import flight_gains
from gcs_formation.errors import SafetyError

REPO = Path(__file__).resolve().parent.parent
OFFSETS = np.array([[0, 0, 0], [-4.5, -3, 0], [4.5, -3, 0]], float)
GAINS = flight_gains(0.02, 0.0, 0.0, accel_limit_mps2=5.0)
NONE = Obstacles(centers_m=np.zeros((0, 3)), radii_m=np.zeros(0))


def law(target=(0.0, 200.0, 0.0), obstacles: Obstacles = NONE) -> FormationLaw:
    return FormationLaw(gains=GAINS, switches=Switches.for_variant("improved"),
                        offsets_m=OFFSETS, adjacency=adjacency(["a", "b", "c"], "ring"),
                        pinning=np.ones(3), obstacles=obstacles, target_m=np.array(target))


def fly(settings: LoopSettings, *, held_back: int | None = None, seconds: float = 5.0):
    """Tick with the vehicles on their slots (one pinned at its start if ``held_back``);
    returns the reference speeds and the (v_d, a_d) of every tick."""
    ctl = FormationController(law(), leader_start_m=np.zeros(3), settings=settings)
    speeds, states = [], []
    t = 0.0
    while t <= seconds:
        xd, vd = ctl.leader_state
        x = xd + OFFSETS
        v = np.repeat(vd[None], 3, axis=0)
        if held_back is not None:
            x[held_back] = OFFSETS[held_back]
            v[held_back] = 0.0
        sp = ctl.tick(t, x, v, np.zeros(3), np.ones(3, dtype=bool))
        speeds.append(float(np.linalg.norm(sp.leader_vel_mps)))
        states.append((t, sp.leader_vel_mps.copy(), sp.leader_accel_mps2.copy()))
        t = round(t + 0.02, 9)
    return np.array(speeds), states


def test_bound_reference_accel_cuts_overspeed_keeps_turns_and_caps():
    v = np.array([0.0, 3.0, 0.0])
    a = safety.bound_reference_accel(v, np.array([2.0, 10.0, 0.0]), 0.01, speed_mps=3.0,
                                     accel_mps2=None)
    assert np.linalg.norm(v + a * 0.01) == pytest.approx(3.0)
    assert a[0] > 1.9                  # the turn passes
    brake = safety.bound_reference_accel(v, np.array([0.0, -4.0, 0.0]), 0.01, speed_mps=3.0,
                                         accel_mps2=1.0)
    assert brake == pytest.approx([0.0, -1.0, 0.0])
    free = np.array([0.3, -0.2, 0.1])
    assert safety.bound_reference_accel(v, free, 0.01, speed_mps=None, accel_mps2=None) is free


def test_pace_factor_shape():
    f = [safety.pace_factor(e, free_m=1.0, span_m=2.0, floor=0.5) for e in (0, 1, 2, 3, 9)]
    assert f == pytest.approx([1.0, 1.0, 0.75, 0.5, 0.5])


def test_reference_keeps_its_bounds_and_feeds_forward_what_it_does():
    unbounded, _ = fly(LoopSettings(period_s=0.02))
    assert unbounded.max() > 3.5       # the paper's reference on a long leg
    bounded, states = fly(LoopSettings(period_s=0.02, reference_speed_mps=2.0,
                                       reference_accel_mps2=1.5))
    assert bounded.max() <= 2.0 + 1e-9
    assert bounded[-1] == pytest.approx(2.0, abs=1e-6)
    for (t0, v0, a0), (t1, v1, _) in itertools.pairwise(states):
        # a_d is the derivative of the v_d that is flown, within the cap.
        assert np.linalg.norm(a0) <= 1.5 + 1e-9
        assert np.linalg.norm(v1 - v0) <= 1.5 * (t1 - t0) + 1e-6


def test_a_bounded_reference_stops_on_its_target_without_swinging_past():
    # ArduCopter SITL's long leg: braking only at the bound's last moment, the reference ran
    # 1.3 m past the target, back and past again. It now slows in time (stopping_speed).
    # The long leg's reference damping (alpha5 5 /s) on a 30 m leg.
    lw = FormationLaw(gains=dataclasses.replace(GAINS, alpha5=5.0),
                      switches=Switches.for_variant("improved"), offsets_m=OFFSETS,
                      adjacency=adjacency(["a", "b", "c"], "ring"), pinning=np.ones(3),
                      obstacles=NONE, target_m=np.array([0.0, 30.0, 0.0]))
    ctl = FormationController(lw, leader_start_m=np.zeros(3),
                              settings=LoopSettings(period_s=0.02, reference_speed_mps=4.0,
                                                    reference_accel_mps2=1.0))
    ys, t = [], 0.0
    while t <= 30.0:
        xd, vd = ctl.leader_state
        ctl.tick(t, xd + OFFSETS, np.repeat(vd[None], 3, axis=0), np.zeros(3),
                 np.ones(3, dtype=bool))
        ys.append(float(xd[1]))
        t = round(t + 0.02, 9)
    assert max(ys) <= 30.0 + 0.02
    assert ys[-1] == pytest.approx(30.0, abs=0.02)
    assert safety.stopping_speed(2.0, 1.0, share=0.5) == pytest.approx(math.sqrt(2.0))
    assert safety.stopping_speed(-1.0, 1.0) == 0.0


def test_the_reference_waits_for_a_vehicle_held_back():
    s = LoopSettings(period_s=0.02, reference_speed_mps=2.0, reference_accel_mps2=1.5)
    paced, _ = fly(s, held_back=1)
    # Vehicle 1 stays at its start: once it is beyond free + span the reference is on the floor.
    assert paced[-1] == pytest.approx(2.0 * s.pace_floor, abs=1e-6)
    with pytest.raises(SafetyError, match="pace_floor"):
        LoopSettings(pace_floor=0.0)


def test_reference_bounds_from_the_file():
    long_leg = load_config(REPO / "vehicles" / "chevron-long.yaml")
    s = tuning.loop_settings(long_leg, "px4")
    assert s.reference_speed_mps == pytest.approx(tuning.REFERENCE_SPEED_SHARE * s.command_speed)
    assert s.reference_accel_mps2 == pytest.approx(
        tuning.REFERENCE_ACCEL_SHARE * s.accel_limit_mps2)
    # Every fleet with a speed limit: ArduPilot's, a mixed one.
    for aps in ("ardupilot", ["px4", "ardupilot", "px4", "px4", "px4"]):
        s = tuning.loop_settings(long_leg, aps)
        assert s.reference_speed_mps == pytest.approx(
            tuning.REFERENCE_SPEED_SHARE * s.command_speed)
        assert s.reference_accel_mps2 == pytest.approx(
            tuning.REFERENCE_ACCEL_SHARE * min(s.vehicle_accel_limit_mps2 or
                                               [s.accel_limit_mps2]))
    # No speed limit (the paper's file, the demo): the paper's reference, unbounded.
    paper = tuning.loop_settings(load_config(REPO / "vehicles" / "paper-five.yaml"), "px4")
    assert paper.reference_speed_mps is None and paper.reference_accel_mps2 is None


SPHERE = Obstacles(centers_m=np.array([[0.0, 5.0, 0.0]]), radii_m=np.array([2.0]))


def test_slide_turns_the_blocked_pull_towards_the_slots_side():
    x = np.array([[0.0, 2.0, 0.0], [0.0, -9.0, 0.0]])        # 1 m off the surface; far away
    pull = np.array([[0.0, 3.0, 0.0], [0.0, 3.0, 0.0]])      # straight into the sphere
    slots = np.array([[0.3, 9.0, 0.0], [0.3, 9.0, 0.0]])     # behind it, a little east
    out = obstacle_slide(x, pull, slots, SPHERE, d_o=2.0)
    assert out[1] == pytest.approx(np.zeros(3))
    assert out[0][0] > 0 and abs(out[0][1]) < 1e-9           # along the surface, east
    assert np.linalg.norm(out[0]) == pytest.approx(0.5 * 3.0)  # w = 1 − 1/2, blocked 3
    away = obstacle_slide(x, -pull, slots, SPHERE, d_o=2.0)
    assert away == pytest.approx(np.zeros((2, 3)))           # nothing blocked


def test_normal_damping_only_into_the_obstacle_and_capped():
    x = np.array([[0.0, 2.0, 0.0], [0.0, 2.0, 0.0]])
    v = np.array([[0.0, 2.0, 0.0], [0.0, -2.0, 0.0]])        # into it; out of it
    lin = obstacle_normal_damping(x, v, SPHERE, d_o=2.0, sal_p=0.0, sal_a=1.0, sal_delta=1.0,
                                  linear_per_s=3.0)
    assert lin[0] == pytest.approx([0.0, -3.0, 0.0])        # w 0.5 · 3 /s · 2 m/s
    assert lin[1] == pytest.approx(np.zeros(3))
    # The flight gains' split (sal's linear zone + the linear share) is k_v; capped.
    d = obstacle_normal_damping(x, v, SPHERE, d_o=2.0, sal_p=6.0, sal_a=1.0, sal_delta=5.0,
                                linear_per_s=6.0, limit_mps2=5.0)
    assert d[0] == pytest.approx([0.0, -5.0, 0.0])          # 0.5·12·2 = 12, capped at 5
