"""The safety policy's flight-wide checks (gcs_formation.safety.watch), pure: each fires on
its condition with its figures, and not on the nominal case next to it."""

from __future__ import annotations

import numpy as np

from gcs_formation.config import Geofence, SafetyConfig
from gcs_formation.safety.supervisor import Supervisor
from gcs_formation.safety.watch import FlightWatch

NAMES = ("a", "b")
FLOWN = np.array([True, True])


def watch(**kw: object) -> FlightWatch:
    fence = kw.pop("geofence", None)
    return FlightWatch(NAMES, config=SafetyConfig(**kw), geofence=fence)  # type: ignore[arg-type]


def test_geofence_breach_is_debounced_and_names_the_depth() -> None:
    box = Geofence(kind="box", min_m=np.array([-5.0, -5, 0]), max_m=np.array([5.0, 5, 10]))
    w = watch(geofence=box)
    pos = np.array([[0.0, 0, 5], [5.3, 0, 5]])
    vel = np.zeros((2, 3))
    fired = []
    for k in range(10):
        fired += w.check(0.02 * k, pos, vel, FLOWN)
    assert [(b.kind, b.vehicles) for b in fired] == [("geofence", ("b",))]
    assert abs(fired[0].value - 0.3) < 1e-9 and fired[0].t_s >= 0.1 - 1e-9
    assert "b 0.30 m outside the geofence (box)" in fired[0].text
    # Inside: nothing.
    w2 = watch(geofence=box)
    assert not any(w2.check(0.02 * k, pos * 0.5, vel, FLOWN) for k in range(10))


def test_position_jump_fires_on_the_sample_and_not_on_motion() -> None:
    w = watch()
    vel = np.array([[1.0, 0, 0], [1.0, 0, 0]])
    out = []
    for k in range(20):
        t = 0.02 * k
        pos = np.array([[t, 0, 5], [t, 1, 5]])
        if k >= 10:
            pos[1, 0] += 2.0                     # b's estimate jumps 2 m north-east-ish
        out += w.check(t, pos, vel, FLOWN, sample_s=np.array([t, t]))
    assert [(b.kind, b.vehicles) for b in out] == [("jump", ("b",))]
    assert abs(out[0].value - 2.0) < 1e-6 and out[0].t_s == 0.2
    # The same sample seen twice (no new telemetry) is not compared again; a long gap is not
    # compared at all.
    w2 = watch()
    p0 = np.zeros((2, 3))
    assert not w2.check(0.0, p0, np.zeros((2, 3)), FLOWN, sample_s=np.array([0.0, 0.0]))
    assert not w2.check(5.0, p0 + 3.0, np.zeros((2, 3)), FLOWN, sample_s=np.array([5.0, 5.0]))


def test_battery_low_fires_once_per_vehicle() -> None:
    w = watch(battery_low_pct=20.0)
    out = []
    for k in range(20):
        out += w.check(0.02 * k, np.zeros((2, 3)), np.zeros((2, 3)), FLOWN,
                       battery_pct=np.array([80.0, 15.0]))
    assert [(b.kind, b.vehicles, b.value) for b in out] == [("battery_low", ("b",), 15.0)]
    assert "b battery at 15 % (< safety.battery_low_pct 20 %)" in out[0].text
    # Unknown charge (NaN) never fires.
    w2 = watch(battery_low_pct=20.0)
    assert not any(w2.check(0.02 * k, np.zeros((2, 3)), np.zeros((2, 3)), FLOWN,
                            battery_pct=np.array([np.nan, np.nan])) for k in range(20))


def run_leader(w: FlightWatch, path: np.ndarray, released: bool = True) -> list:
    out = []
    target = np.array([10.0, 0, 5])
    for k, x in enumerate(path):
        out += w.check(0.1 * k, np.zeros((2, 3)), np.zeros((2, 3)), FLOWN,
                       leader_pos_m=np.array([x, 0, 5]), target_m=target, released=released)
    return out


def test_leader_stall_fires_after_the_window_without_progress() -> None:
    stuck = np.concatenate([np.linspace(0, 4, 20), np.full(40, 4.0)])
    out = run_leader(watch(leader_stall_s=2.0), stuck)
    assert [b.kind for b in out] == ["leader_stall"]
    assert 3.9 < out[0].t_s < 4.1          # 2 s after it stopped at 1.9 s
    assert "6.00 m from it: the formation is stuck" in out[0].text
    # Moving toward the target, or held by the operator: nothing.
    assert not run_leader(watch(leader_stall_s=2.0), np.linspace(0, 9, 60))
    assert not run_leader(watch(leader_stall_s=2.0), np.full(60, 4.0), released=False)


def test_operator_lost_fires_once_after_the_timeout_and_rearms() -> None:
    w = watch(operator_timeout_s=3.0)
    ages = [0.5, 2.9, 3.1, 3.5, 0.2, 3.2]
    out = []
    for k, a in enumerate(ages):
        out += w.check(float(k), np.zeros((2, 3)), np.zeros((2, 3)), FLOWN, operator_age_s=a)
    assert [b.kind for b in out] == ["operator_lost", "operator_lost"]
    assert out[0].vehicles == NAMES and out[0].value == 3.1
    assert "no operator heartbeat for 3.1 s (> safety.operator_timeout_s 3 s)" in out[0].text


def test_the_supervisor_runs_the_watch_and_escalates_a_geofence_breach() -> None:
    box = Geofence(kind="box", min_m=np.array([-5.0, -5, 0]), max_m=np.array([5.0, 5, 10]))
    sup = Supervisor(NAMES, offsets_m=np.zeros((2, 3)), collision_distance_m=0.2,
                     speed_limit_mps=None, geofence=box)
    pos = np.array([[0.0, 0, 5], [6.0, 0, 5]])
    out = []
    for k in range(10):
        out += sup.check(0.02 * k, pos, np.zeros((2, 3)), FLOWN)
    assert [b.kind for b in out] == ["geofence"] and out[0].escalates
    assert sup.decide(out) == "hold"
    assert out[0].response == "escalate"


def test_frozen_estimate_fires_when_its_velocity_should_have_moved_it() -> None:
    w = watch()
    out = []
    vel = np.array([[0.0, 0, 0], [0.9, 0, 0]])
    for k in range(30):
        t = 0.033 * k
        pos = np.array([[0.0, 0, 5], [0.5, 0, 5]])   # a at rest (never frozen), b frozen
        out += w.check(t, pos, vel, FLOWN, sample_s=np.array([t, t]))
    assert [(b.kind, b.vehicles) for b in out] == [("frozen", ("b",))]
    # 0.9 m/s carries it 0.1 m in 0.11 s: the fourth repeat (0.132 s) fires.
    assert 0.1 < out[0].value < 0.2
    assert "b's estimate is frozen: the same position and velocity (0.90 m/s)" in out[0].text
    # A moving estimate never fires.
    w2 = watch()
    assert not any(w2.check(0.033 * k, np.array([[0.0, 0, 5], [0.03 * k, 0, 5]]), vel, FLOWN,
                            sample_s=np.array([0.033 * k] * 2)) for k in range(30))
