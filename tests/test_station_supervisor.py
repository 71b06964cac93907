"""The safety supervisor's checks (pure), its config section, and its wiring in the loop.

Unit tests of ``gcs_formation.safety.supervisor``: every breach kind with its figures, the
debounce (one noisy sample never fires), an ongoing breach reported once and again only after
it cleared, the speed margin, the escalation (hold, then land), and no false positive on a
nominal paper-demo-like flight. Then the ``safety:`` section of the flight file, and the
formation loop applying the supervisor's actions to in-process vehicles.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import yaml

from gcs_formation.config import SafetyConfig, load_config
from gcs_formation.safety.supervisor import Supervisor

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "vehicles" / "paper-five.yaml"
CHEVRON = ROOT / "vehicles" / "chevron.yaml"
T = 0.02  # the loop period at 50 Hz

NAMES = ("a", "b", "c")
OFFSETS = np.array([[0.0, 0, 0], [2, 0, 0], [0, 2, 0]])


def sup(**cfg: object) -> Supervisor:
    return Supervisor(NAMES, offsets_m=OFFSETS, collision_distance_m=1.0, speed_limit_mps=5.0,
                      obstacle_centers_m=np.array([[10.0, 10, 5], [20, 0, 5]]),
                      obstacle_radii_m=np.array([2.0, 0.0]),
                      config=dataclasses.replace(SafetyConfig(), **cfg))


def nominal() -> tuple[np.ndarray, np.ndarray]:
    """The three vehicles on their slots around (0, 0, 5), hovering."""
    return OFFSETS + np.array([0.0, 0, 5]), np.zeros((3, 3))


ALL = np.ones(3, dtype=bool)
AHEAD = np.array([0.45, 0.0, 0.0])  # a position setpoint this far ahead of the vehicle


def run(s: Supervisor, ticks: int, pos: np.ndarray, vel: np.ndarray, t0: float = 0.0,
        **kw: object) -> list:
    out = []
    for k in range(ticks):
        out += s.check(t0 + k * T, pos, vel, ALL, **kw)
    return out


# ------------------------------------------------------------------------- each breach kind


def test_separation_breach_names_both_and_gives_the_figures() -> None:
    s = sup()
    pos, vel = nominal()
    pos[1] = pos[0] + [0.34, 0, 0]
    assert s.check(0.0, pos, vel, ALL) == []  # the first tick is not enough (debounce)
    out = run(s, 10, pos, vel, t0=T)
    assert len(out) == 1
    b = out[0]
    assert (b.kind, b.vehicles, b.indices) == ("separation", ("a", "b"), (0, 1))
    assert b.value == pytest.approx(0.34) and b.bound == 1.0
    assert b.t_s == pytest.approx(0.1)  # held for debounce_s (0.1 s) on every tick
    assert b.text == "a and b 0.34 m apart (< limits.collision_distance_m 1 m)"
    assert b.escalates


def test_separation_in_a_large_fleet_is_found_by_neighbour_search_like_all_pairs() -> None:
    """120 vehicles 3 m apart (past the all-pairs size): the close pairs, and only those,
    fire; a stale vehicle's old position and a pair of two vehicles out of the formation
    do not."""
    n = 120
    grid = np.array([[3.0 * (i % 12), 3.0 * (i // 12), 5.0] for i in range(n)])
    names = [f"v{i}" for i in range(n)]
    s = Supervisor(names, offsets_m=grid, collision_distance_m=1.0, speed_limit_mps=5.0)
    pos, vel = grid.copy(), np.zeros((n, 3))
    pos[57] = pos[56] + [0.4, 0.3, 0.0]      # 0.5 m: fires
    pos[100] = pos[99] + [0.0, 0.0, 0.99]    # 0.99 m: fires
    pos[30] = pos[29] + [1.0, 0.0, 0.0]      # 1.0 m: not closer than the limit
    pos[5] = pos[4] + [0.2, 0.0, 0.0]        # stale: says nothing
    pos[11] = pos[10] + [0.2, 0.0, 0.0]      # both out of the formation
    pos[70] = np.nan                          # no position at all
    known = np.ones(n, dtype=bool)
    known[5] = known[70] = False
    active = np.ones(n, dtype=bool)
    active[10] = active[11] = False
    out = []
    for k in range(10):
        out += s.check(k * T, pos, vel, active, known=known)
    got = sorted((b.vehicles, round(b.value, 6)) for b in out if b.kind == "separation")
    assert got == [(("v56", "v57"), 0.5), (("v99", "v100"), 0.99)]


def test_obstacle_breach_gives_the_depth_and_point_obstacles_never_fire() -> None:
    s = sup()
    pos, vel = nominal()
    pos[2] = [10.0, 10, 7]        # 2 m from the centre of a 2 m obstacle: on the surface
    pos[0] = [20.0, 0, 5]         # exactly on a point obstacle (radius 0)
    assert run(s, 20, pos, vel) == []
    pos[2] = [10.0, 10, 5 + 0.5]  # 1.5 m inside
    out = run(s, 20, pos, vel, t0=1.0)
    assert [(b.kind, b.vehicles, b.obstacle) for b in out] == [("obstacle", ("c",), 0)]
    assert out[0].value == pytest.approx(0.5) and out[0].bound == 2.0
    assert out[0].text == "c 1.50 m inside obstacle 0 (0.50 m from its centre < radius 2 m)"


def test_speed_breach_above_the_limit_plus_the_margin() -> None:
    s = sup()
    pos, vel = nominal()
    vel[1] = [5.4, 0, 0]          # over the limit (5) but within the 10 % margin
    assert run(s, 50, pos, vel) == []
    vel[1] = [0, 5.6, 0.1]
    out = run(s, 10, pos, vel, t0=1.0)
    assert [(b.kind, b.vehicles) for b in out] == [("speed", ("b",))]
    assert out[0].value == pytest.approx(np.hypot(5.6, 0.1)) and out[0].bound == pytest.approx(5.5)
    assert out[0].text == "b at 5.60 m/s > 5.5 m/s (limits.speed_mps 5 + 10 %)"
    # The margin is the file's: with 0 the same 5.4 m/s is a breach.
    s0 = sup(speed_margin=0.0)
    vel[1] = [5.4, 0, 0]
    assert [b.kind for b in run(s0, 10, pos, vel)] == ["speed"]


def test_no_speed_check_without_a_speed_limit() -> None:
    s = Supervisor(NAMES, offsets_m=OFFSETS, collision_distance_m=1.0, speed_limit_mps=None)
    pos, vel = nominal()
    vel[:] = [50.0, 0, 0]
    assert run(s, 20, pos, vel) == [] and s.speed_bound_mps is None


def test_formation_error_breach_is_off_by_default() -> None:
    pos, vel = nominal()
    slots = pos.copy()
    pos[2] += [0, 0.8, 0]
    assert run(sup(), 20, pos, vel, slots_m=slots) == []
    s = sup(formation_error_max_m=0.5)
    assert run(s, 20, pos, vel) == []            # no slots known yet: nothing to compare
    out = run(s, 20, pos, vel, slots_m=slots)
    assert [(b.kind, b.vehicles) for b in out] == [("formation_error", ("c",))]
    assert out[0].text == "c 0.80 m from its slot (> safety.formation_error_max_m 0.5 m)"


def test_tracking_fires_when_a_vehicle_stops_following_not_when_it_lags() -> None:
    """The formation moves at 0.5 m/s. a stopped (its setpoint pinned 0.45 m ahead of it, as
    the controller's model radius pins it); b lags its setpoint by the same 0.45 m but moves
    with its slot (PX4 SIH's ≈ 0.5 s lag); c follows. Over 2 s the slot moves 1 m, beyond
    twice the bound, so a stopped vehicle can be told from a wandering one."""
    s = sup(tracking_error_max_m=0.4, tracking_timeout_s=2.0)
    pos0, _ = nominal()
    step = np.array([0.5, 0.0, 0.0]) * T
    stuck = pos0[0].copy()
    out = []
    k = 0
    while not out and k < 400:
        slots = pos0 + step * k
        pos = slots.copy()
        pos[0] = stuck
        pos[1] = slots[1] - [0.45, 0, 0]
        vel = np.tile([0.5, 0.0, 0.0], (3, 1))
        vel[0] = 0.0
        sp = pos + AHEAD
        sp[2] = slots[2]
        out = s.check(k * T, pos, vel, ALL, slots_m=slots, setpoint_pos_m=sp,
                      setpoint_dt_s=np.zeros(3))
        k += 1
    assert [(b.kind, b.vehicles) for b in out] == [("tracking", ("a",))]
    assert out[0].t_s == pytest.approx(2.0)                     # far for the timeout
    assert not out[0].escalates
    assert out[0].text == ("a not following its setpoints: 0.45 m from its position setpoint "
                           "for 2 s (> safety.tracking_error_max_m 0.4 m), moved 0.00 m while "
                           "its slot moved 1.00 m")
    # Over 1 s the slot moves only 0.5 m (< 2 x 0.4 m): a wandering vehicle (PX4 SIH) could
    # look the same, so nothing fires.
    s1 = sup(tracking_error_max_m=0.4, tracking_timeout_s=1.0)
    for k in range(300):
        slots = pos0 + step * k
        pos = slots.copy()
        pos[0] = stuck
        sp = pos + AHEAD
        assert s1.check(k * T, pos, np.zeros((3, 3)), ALL, slots_m=slots, setpoint_pos_m=sp,
                        setpoint_dt_s=np.zeros(3)) == []
    # The same far setpoint while the formation is at rest: nothing can be told.
    s2 = sup(tracking_error_max_m=0.4)
    pos, vel = nominal()
    sp = pos + AHEAD
    assert run(s2, 200, pos, vel, slots_m=pos, setpoint_pos_m=sp) == []
    # No position setpoint sent (NaN rows), or the check off: nothing.
    assert run(sup(), 200, pos, vel, slots_m=pos + step * 100,
               setpoint_pos_m=np.full((3, 3), np.nan)) == []
    assert sup(tracking_error_max_m=None).config.tracking_error_max_m is None


def test_mode_watch_arms_on_the_setpoint_mode_and_fires_at_once() -> None:
    s = sup()
    pos, vel = nominal()
    modes = ["AUTO.LOITER", "AUTO.LOITER", "AUTO.LOITER"]
    off = np.zeros(3, dtype=bool)
    # Never seen in OFFBOARD (still switching): not a breach.
    assert run(s, 5, pos, vel, mode_ok=off, modes=modes) == []
    on = np.ones(3, dtype=bool)
    assert run(s, 5, pos, vel, mode_ok=on, modes=["OFFBOARD"] * 3) == []
    left = np.array([True, False, True])
    out = s.check(1.0, pos, vel, ALL, mode_ok=left, modes=["OFFBOARD", "POSCTL", "OFFBOARD"])
    assert [(b.kind, b.vehicles, b.mode) for b in out] == [("mode", ("b",), "POSCTL")]
    assert out[0].text == ("b left its setpoint mode (now POSCTL): it ignores the setpoints "
                           "streamed to it")
    assert s.check(1.02, pos, vel, ALL, mode_ok=left, modes=modes) == []  # reported once
    # A mode change the station makes itself (land) is not a breach.
    s.expect_mode_change(0)
    assert s.check(1.04, pos, vel, ALL, mode_ok=np.array([False, False, True]),
                   modes=["AUTO.LAND", "POSCTL", "OFFBOARD"]) == []


# ------------------------------------------------------------------------- debounce, re-report


def test_one_noisy_sample_never_fires() -> None:
    s = sup(formation_error_max_m=0.5)
    pos, vel = nominal()
    slots = pos.copy()
    t = 0.0
    for k in range(200):
        p, v = pos.copy(), vel.copy()
        if k % 4 == 0:  # one bad sample every 4 ticks, twice in a row at most never happens
            p[1] = p[0] + [0.1, 0, 0]
            v[2] = [9.0, 0, 0]
            p[0] += [0, 3.0, 0]
        assert s.check(t, p, v, ALL, slots_m=slots) == [], k
        t += T


def test_an_ongoing_breach_is_reported_once_and_again_after_it_cleared() -> None:
    s = sup(clear_s=1.0)
    pos, vel = nominal()
    close = pos.copy()
    close[1] = close[0] + [0.5, 0, 0]
    assert len(run(s, 100, close, vel)) == 1            # 2 s ongoing: one report
    assert run(s, 25, pos, vel, t0=2.0) == []           # clear for 0.5 s (< clear_s)
    assert run(s, 20, close, vel, t0=2.5) == []         # back: still the same breach
    assert run(s, 55, pos, vel, t0=3.0) == []           # clear for 1.1 s: re-armed
    out = run(s, 10, close, vel, t0=4.1)
    assert len(out) == 1 and out[0].t_s == pytest.approx(4.1 + 0.1)


def test_stale_and_inactive_vehicles() -> None:
    s = sup()
    pos, vel = nominal()
    pos[1] = pos[0] + [0.3, 0, 0]
    vel[2] = [9.0, 0, 0]
    # b's telemetry is stale: its old position says nothing; c is out of the formation.
    known = np.array([True, False, True])
    active = np.array([True, True, False])
    for k in range(20):
        assert s.check(k * T, pos, vel, active, known=known) == []
    # A vehicle already out still has a body: an active one coming close is a breach.
    pos[2] = pos[0] + [0, 0.3, 0]
    out = []
    for k in range(20):
        out += s.check(1.0 + k * T, pos, vel, active, known=known)
    assert [(b.kind, b.vehicles) for b in out] == [("separation", ("a", "c"))]


def test_escalation_hold_then_land_and_one_tick_is_one_incident() -> None:
    s = sup()
    pos, vel = nominal()
    pos[1] = pos[0] + [0.3, 0, 0]
    vel[1] = [6.0, 0, 0]
    out = run(s, 10, pos, vel)
    assert sorted(b.kind for b in out) == ["separation", "speed"]   # the same tick
    assert s.decide(out) == "hold" and s.incidents == 1
    assert s.decide([]) is None and s.incidents == 1
    vel[2] = [0, 6.0, 0]
    out2 = run(s, 10, pos, vel, t0=1.0)
    assert [b.vehicles for b in out2] == [("c",)]
    assert s.decide(out2) == "land" and s.incidents == 2
    # Out-of-formation events (tracking, mode) do not escalate.
    s2 = sup(action="none", second_action="land")
    mode = s2.check(0.0, pos * 0 + 100 * OFFSETS, vel * 0, ALL, mode_ok=ALL)
    assert mode == []
    left = s2.check(0.02, pos * 0 + 100 * OFFSETS, vel * 0, ALL,
                    mode_ok=np.array([False, True, True]))
    assert [b.kind for b in left] == ["mode"] and s2.decide(left) is None
    assert s2.decide(out) == "none" and s2.decide(out2) == "land"


# ------------------------------------------------------------------------- nominal flights


@pytest.mark.parametrize("path", [PAPER, CHEVRON], ids=["paper-five", "chevron"])
def test_no_false_positive_on_a_nominal_flight(path: Path) -> None:
    """The formation flown as designed, with telemetry noise, a lagging autopilot and the
    reference moving at up to the flight's speed: nothing fires."""
    cfg = load_config(path)
    shift = np.array([0.0, 0, 5])
    s = Supervisor(cfg.names, offsets_m=cfg.offsets_m,
                   collision_distance_m=cfg.limits.collision_distance_m,
                   speed_limit_mps=cfg.limits.speed_mps,
                   obstacle_centers_m=cfg.obstacles.centers_m + shift,
                   obstacle_radii_m=cfg.obstacles.radii_m, config=cfg.safety)
    rng = np.random.default_rng(0)
    start = cfg.leader_start_m + shift
    goal = cfg.leader_target_m + shift
    n = len(cfg.names)
    speed = min(1.0, cfg.limits.speed_mps or 1.0)
    d = goal - start
    length = float(np.linalg.norm(d))
    act = np.ones(n, dtype=bool)
    mode_ok = np.ones(n, dtype=bool)
    t, out = 0.0, []
    while t * speed < length:
        lead = start + d / length * speed * t
        slots = lead + cfg.offsets_m
        vel = np.tile(d / length * speed, (n, 1)) + rng.normal(0, 0.03, (n, 3))
        sp = slots + rng.normal(0, 0.05, (n, 3))          # the model, a few cm off
        if len(cfg.obstacles.radii_m) and cfg.obstacles.radii_m.max() > 0:
            # The law steers the model around obstacles (the formation deforms).
            c, r = cfg.obstacles.centers_m + shift, cfg.obstacles.radii_m
            dist = np.linalg.norm(sp[:, None] - c[None], axis=2)
            inside = dist < r[None] + 0.7
            for i, o in zip(*np.nonzero(inside), strict=True):
                away = (sp[i] - c[o]) / max(dist[i, o], 1e-6)
                sp[i] = c[o] + away * (r[o] + 0.7)
        pos = sp - vel * 0.1 + rng.normal(0, 0.02, (n, 3))  # 0.1 s behind it, noisy
        out += s.check(t, pos, vel, act, slots_m=slots, setpoint_pos_m=sp, mode_ok=mode_ok,
                       modes=["OFFBOARD"] * n)
        t += T
    assert out == []
    assert t > 10


# ------------------------------------------------------------------------- config


def test_safety_section_defaults_and_values(tmp_path: Path) -> None:
    cfg = load_config(PAPER)
    assert cfg.safety == SafetyConfig()
    assert (cfg.safety.action, cfg.safety.second_action) == ("hold", "land")
    assert cfg.safety.formation_error_max_m is None
    raw = yaml.safe_load(PAPER.read_text())
    raw["safety"] = {"action": "land", "second_action": "none", "debounce_s": 0.2,
                     "clear_s": 0.5, "speed_margin": 0.05, "formation_error_max_m": 1.5,
                     "tracking_error_max_m": None, "tracking_timeout_s": 2}
    p = tmp_path / "s.yaml"
    p.write_text(yaml.safe_dump(raw))
    s = load_config(p).safety
    assert s == SafetyConfig(action="land", second_action="none", debounce_s=0.2, clear_s=0.5,
                             speed_margin=0.05, formation_error_max_m=1.5,
                             tracking_error_max_m=None, tracking_timeout_s=2.0)
    # The policy's keys (docs/safety.md): defaults, and every one set.
    assert (cfg.safety.jump_max_m, cfg.safety.battery_low_pct, cfg.safety.leader_stall_s,
            cfg.safety.operator_timeout_s, cfg.safety.lost_link_failsafe) == \
        (1.0, 20.0, 30.0, None, "keep")
    raw["safety"] = {"jump_max_m": None, "battery_low_pct": 30, "leader_stall_s": 12,
                     "operator_timeout_s": 4.5, "lost_link_failsafe": "rtl"}
    p.write_text(yaml.safe_dump(raw))
    s = load_config(p).safety
    assert (s.jump_max_m, s.battery_low_pct, s.leader_stall_s, s.operator_timeout_s,
            s.lost_link_failsafe) == (None, 30.0, 12.0, 4.5, "rtl")


BAD_SAFETY = [
    ("unknown-key", "safety.debounce", 0.1,
     "safety.debounce: expected a known key (got 'debounce'; did you mean 'debounce_s'?)"),
    ("bad-action", "safety.action", "brake",
     "safety.action: expected one of hold, land, none (got 'brake')"),
    ("wrong-type", "safety.speed_margin", "10%",
     "safety.speed_margin: expected a number (got '10%')"),
    ("negative", "safety.debounce_s", -1, "safety.debounce_s: expected a number >= 0 (got -1)"),
    ("zero-bound", "safety.formation_error_max_m", 0,
     "safety.formation_error_max_m: expected a number > 0 (got 0)"),
    ("not-a-mapping", "safety", ["hold"], "safety: expected a mapping (got a list of 1 items)"),
    ("battery-over-100", "safety.battery_low_pct", 150,
     "safety.battery_low_pct: expected a percentage in 0..100 (got 150)"),
    ("bad-failsafe", "safety.lost_link_failsafe", "brake",
     "safety.lost_link_failsafe: expected one of keep, land, rtl (got 'brake')"),
    ("zero-operator-timeout", "safety.operator_timeout_s", 0,
     "safety.operator_timeout_s: expected a number > 0 (got 0)"),
    ("stall-not-a-number", "safety.leader_stall_s", "long",
     "safety.leader_stall_s: expected a number (got 'long')"),
    ("negative-jump", "safety.jump_max_m", -1,
     "safety.jump_max_m: expected a number > 0 (got -1)"),
]


@pytest.mark.parametrize(("case", "path", "value", "expected"), BAD_SAFETY,
                         ids=[b[0] for b in BAD_SAFETY])
def test_bad_safety_section_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                        case: str, path: str, value: object,
                                        expected: str) -> None:
    from tests.test_config import BASE, _run_cli, _set

    f = tmp_path / f"{case}.yaml"
    f.write_text(yaml.safe_dump(_set(BASE, path, value), sort_keys=False))
    status, err = _run_cli(f, capsys)
    assert status == 2
    assert err == f"gcs-formation: error: {f}: {expected}\n"


# ------------------------------------------------------------------------- in the loop


def _plants_loop(cfg_changes: dict, *, speedup: float = 1.0):
    """station-three's three in-process double integrators, the real controller and loop,
    with a supervisor built as the station builds it."""
    from gcs_formation.station.clock import StationClock
    from gcs_formation.station.core import build_supervisor, flight_config, shifted_law
    from tests.test_station_loop import DATA, Plant, _loop

    class ModePlant(Plant):
        mode = "OFFBOARD"

        def setpoint_mode(self):
            return self.mode == "OFFBOARD", self.mode

    base = flight_config(load_config(DATA))
    cfg = dataclasses.replace(base, **cfg_changes)
    clock = StationClock(speedup=speedup)
    plants = [ModePlant(n, clock, s) for n, s in zip(cfg.names, cfg.starts_m, strict=True)]
    calls: list = []
    supervisor = build_supervisor(cfg, shifted_law(cfg, np.zeros(3)))
    loop = _loop(cfg, clock, plants, supervisor=supervisor,
                 on_safety=lambda b, action: calls.append((b, action)))
    loop.supervising = True
    return loop, plants, calls, clock


def _run_loop(loop, clock, until, timeout_s: float = 5.0) -> None:
    import asyncio

    async def main() -> None:
        task = asyncio.create_task(loop.run())
        t_end = clock.now_s() + timeout_s
        while not until() and clock.now_s() < t_end:  # noqa: ASYNC110 -- polling the loop
            await asyncio.sleep(0.01)
        await clock.sleep(0.2)
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)

    asyncio.run(main())


def test_loop_holds_the_formation_and_takes_the_offenders_out() -> None:
    from gcs_formation.config import Limits

    # a and c start 1.5 m apart (a and b 1.58 m): closer than a 1.55 m collision distance.
    loop, plants, calls, clock = _plants_loop(
        {"limits": Limits(accel_mps2=5.0, speed_mps=3.0, collision_distance_m=1.55)})
    _run_loop(loop, clock, lambda: bool(calls))
    assert [(b.kind, b.vehicles, action) for b, action in calls] == [
        ("separation", ("a", "c"), "hold")]
    assert list(loop.active) == [False, True, False]
    assert loop.held and loop.controller.held
    sent = plants[0].sent, plants[2].sent
    assert plants[1].sent > 0
    stats = loop.stats()
    assert [e["kind"] for e in stats["safety_events"]] == ["separation"]
    assert stats["safety_events"][0]["vehicle"] == "a,c"
    assert stats["stale_events"] == []
    assert (plants[0].sent, plants[2].sent) == sent  # nothing more sent to them


def test_loop_takes_out_a_vehicle_that_leaves_its_setpoint_mode() -> None:
    loop, plants, calls, clock = _plants_loop({})
    _run_loop(loop, clock, lambda: loop.ticks > 5)
    assert calls == [] and loop.active.all()
    plants[2].mode = "POSCTL"
    _run_loop(loop, clock, lambda: bool(calls))
    assert [(b.kind, b.vehicles, b.mode, action) for b, action in calls] == [
        ("mode", ("c",), "POSCTL", "out")]
    assert list(loop.active) == [True, True, False] and loop.held
    # A mode the station sets itself is not a breach.
    loop.expect_mode_change(0)
    plants[0].mode = "AUTO.LAND"
    _run_loop(loop, clock, lambda: loop.ticks > 40)
    assert len(calls) == 1


def test_loop_second_incident_lands() -> None:
    from gcs_formation.config import Limits

    # First incident: a and c too close (held); second: b flies off at 6 m/s (> 3.3 m/s).
    loop, plants, calls, clock = _plants_loop(
        {"limits": Limits(accel_mps2=5.0, speed_mps=3.0, collision_distance_m=1.55)})
    _run_loop(loop, clock, lambda: bool(calls))
    assert [(b.kind, action) for b, action in calls] == [("separation", "hold")]
    plants[1].vel = np.array([6.0, 0.0, 0.0])
    _run_loop(loop, clock, lambda: len(calls) > 1)
    assert [(b.kind, b.vehicles, action) for b, action in calls][1:] == [
        ("speed", ("b",), "land")]
