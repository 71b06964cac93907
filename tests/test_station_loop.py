"""The formation loop's tick with in-process double-integrator vehicles (no MAVLink).

Real controller, real clock and scheduler; each member is a tiny plant that applies the
acceleration setpoints it receives and reports its state with the monotonic time, like the
MAVLink layer's snapshots. One stops reporting: it must leave the formation within
stale_after_s (+ one tick) of its last report and the others must hold.
"""

from __future__ import annotations

import asyncio
import dataclasses
import time
from pathlib import Path

import numpy as np
import pytest

from gcs_formation.config import load_config
from gcs_formation.errors import SafetyError
from gcs_formation.flightlog.trajectories import FlightLog
from gcs_formation.station.clock import StationClock
from gcs_formation.station.core import flight_config, loop_settings, shifted_law
from gcs_formation.station.loop import FormationLoop, MemberState

DATA = Path(__file__).parent / "data" / "station-three.yaml"


class Plant:
    """A double integrator that integrates itself between reports (ENU, common frame)."""

    setpoint_form = "accel"

    def __init__(self, name: str, clock: StationClock, pos: np.ndarray):
        self.name = name
        self.clock = clock
        self.pos = np.array(pos, dtype=float)
        self.vel = np.zeros(3)
        self.acc = np.zeros(3)
        self.t = clock.now_s()
        self.silent_after: float | None = None
        self.last_report_mono = time.monotonic()
        self.sent = 0

    def _advance(self) -> None:
        now = self.clock.now_s()
        dt = now - self.t
        self.vel += self.acc * dt
        self.pos += self.vel * dt
        self.t = now

    def latest_state(self) -> MemberState | None:
        self._advance()
        if self.silent_after is None or self.t < self.silent_after:
            self.last_report_mono = time.monotonic()
            self.snapshot = MemberState(self.pos.copy(), self.vel.copy(), self.last_report_mono)
        return self.snapshot

    def send_setpoint_enu(self, *, pos_m, vel_mps, accel_mps2) -> None:
        assert np.isfinite(accel_mps2).all()
        self._advance()
        self.acc = np.asarray(accel_mps2, dtype=float)
        self.sent += 1


def _loop(cfg, clock, plants, **kw):
    from gcs_formation.control.controller import FormationController

    law = shifted_law(cfg, np.zeros(3))
    ctl = FormationController(law, leader_start_m=cfg.leader_start_m,
                              settings=loop_settings(cfg, "accel").replace(law_input="measured"),
                              seed=0)
    loop = FormationLoop(plants, ctl, clock=clock, period_s=0.02,
                         stale_after_s=cfg.station.stale_after_s, **kw)
    loop.streaming[:] = True
    return loop


def test_silent_vehicle_leaves_the_formation_and_the_others_hold() -> None:
    cfg = flight_config(load_config(DATA))
    clock = StationClock(speedup=2.0)
    plants = [Plant(n, clock, s) for n, s in zip(cfg.names, cfg.starts_m, strict=True)]
    stale: list[tuple[int, float]] = []
    log = FlightLog(cfg.names)
    loop = _loop(cfg, clock, plants, recorder=log,
                 on_stale=lambda i: stale.append((i, clock.now_s())))
    plants[1].silent_after = clock.now_s() + 2.0

    async def main() -> None:
        log.start(clock.now_s())
        task = asyncio.create_task(loop.run())
        while not stale and clock.now_s() < 10.0:  # noqa: ASYNC110 -- polling a list
            await asyncio.sleep(0.01)
        await clock.sleep(1.0)  # the others keep flying (holding) for a while
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)

    asyncio.run(main())
    assert [i for i, _ in stale] == [1]
    _, t_out = stale[0]
    last = clock.from_monotonic(plants[1].last_report_mono)
    # Out once older than stale_after_s, at the first tick after that (+ slack for a loaded
    # machine: the bound that matters, 0.5 s, is checked against sim-bridge).
    assert cfg.station.stale_after_s < t_out - last <= cfg.station.stale_after_s + 0.3
    assert list(loop.active) == [True, False, True]
    assert loop.held and loop.controller.held
    # The silent vehicle receives nothing any more; the others keep their stream.
    sent_b = plants[1].sent
    assert plants[0].sent > 0 and plants[2].sent > 0
    traj = log.trajectory()
    assert np.isfinite(traj.accels_mps2).all()
    assert np.abs(traj.accels_mps2).max() <= cfg.limits.accel_mps2 + 1e-9
    assert sent_b == plants[1].sent
    stats = loop.stats()
    assert stats["stale_events"][0]["vehicle"] == cfg.names[1]
    assert stats["ticks"] > 50


def test_the_safety_filter_braking_is_an_event_with_the_vehicles_and_figures() -> None:
    # a and b 1.0 m apart closing at 4 m/s: no acceleration within the cap keeps 0.2 m plus
    # the budget, so the filter brakes them and the loop says so once per vehicle. (At 0.6 m
    # they are already inside PX4's budget, 0.2 m + 2 x 0.15 m tracking margin + reaction:
    # the filter then only asks them to brake, which it can, and reports nothing more.)
    cfg = flight_config(load_config(DATA))
    clock = StationClock()
    plants = [Plant(n, clock, s) for n, s in zip(cfg.names, cfg.starts_m, strict=True)]
    plants[0].pos[:] = (0.0, 0.0, 0.5)
    plants[1].pos[:] = (1.0, 0.0, 0.5)
    plants[0].vel[:] = (2.0, 0.0, 0.0)
    plants[1].vel[:] = (-2.0, 0.0, 0.0)
    texts: list[str] = []
    loop = _loop(cfg, clock, plants, on_filter=texts.append)
    for p in plants:    # from here on: the setup's own time must not move them closer
        p.t = clock.now_s()
    for _ in range(3):
        loop.tick(clock.now_s())
    brakes = loop.stats()["filter_events"]
    assert sorted(e["vehicle"] for e in brakes) == ["a", "b"], loop.events
    assert len(texts) == 2      # once when each starts braking, not every tick
    loop._filter_events(clock.now_s() + 0.5, None)      # clear for half a second, then again:
    loop._filter_events(clock.now_s() + 0.6, loop.last_setpoints.barrier)
    assert len(texts) == 2      # the same episode
    loop._filter_events(clock.now_s() + 2.0, loop.last_setpoints.barrier)
    assert len(texts) == 4      # clear for over a second: a new episode for each
    assert any(t.startswith("a braking: b ") and "closing at" in t and "m/s^2 short" in t
               for t in texts), texts
    assert loop.stats()["safety_events"] == []   # an event, not a supervisor breach


def test_non_finite_setpoint_is_never_sent() -> None:
    cfg = flight_config(load_config(DATA))
    clock = StationClock()
    plants = [Plant(n, clock, s) for n, s in zip(cfg.names, cfg.starts_m, strict=True)]

    def poison(i, p, v, a):
        if i == 2:
            raise SafetyError("c: non-finite setpoint refused")
        return p, v, a

    loop = _loop(cfg, clock, plants, safety_fn=poison)
    for _ in range(5):
        loop.tick(clock.now_s())
    assert plants[2].sent == 0 and plants[0].sent == 5
    assert loop.held
    assert any(e.kind == "refused" for e in loop.events)


class _Corrupting:
    """The real controller, with member 2's acceleration replaced by ``bad`` (a fault in the
    law or its inputs), so that the loop's own checks are what stands between it and a send."""

    def __init__(self, ctl, bad: np.ndarray):
        self.ctl, self.bad = ctl, bad

    def tick(self, *args, **kw):
        sp = self.ctl.tick(*args, **kw)
        acc = sp.accel_mps2.copy()
        acc[2] = self.bad
        return dataclasses.replace(sp, accel_mps2=acc)

    def __getattr__(self, name):
        return getattr(self.ctl, name)


@pytest.mark.parametrize("safety", ["loop only", "station"])
@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_from_the_controller_is_never_sent(safety: str, bad: float) -> None:
    from gcs_formation.station.core import Station

    cfg_file = load_config(DATA)
    cfg = flight_config(cfg_file)
    clock = StationClock()
    plants = [Plant(n, clock, s) for n, s in zip(cfg.names, cfg.starts_m, strict=True)]
    fn = Station(cfg_file)._safety if safety == "station" else None
    loop = _loop(cfg, clock, plants, safety_fn=fn)
    loop.controller = _Corrupting(loop.controller, np.array([0.0, bad, 0.0]))
    for _ in range(5):
        loop.tick(clock.now_s())  # Plant.send_setpoint_enu asserts what it gets is finite
    assert plants[2].sent == 0 and plants[0].sent == 5 and plants[1].sent == 5
    assert loop.held
    refused = [e for e in loop.events if e.kind == "refused"]
    assert refused and all(e.vehicle == cfg.names[2] for e in refused)
    assert "non-finite" in refused[0].detail


def test_over_limit_from_the_controller_is_clamped_before_it_is_sent() -> None:
    from gcs_formation.station.core import Station

    cfg_file = load_config(DATA)
    cfg = flight_config(cfg_file)
    clock = StationClock()
    plants = [Plant(n, clock, s) for n, s in zip(cfg.names, cfg.starts_m, strict=True)]
    loop = _loop(cfg, clock, plants, safety_fn=Station(cfg_file)._safety)
    loop.controller = _Corrupting(loop.controller, np.array([300.0, -400.0, 0.0]))
    for _ in range(3):
        loop.tick(clock.now_s())
    assert plants[2].sent == 3
    sent = plants[2].acc
    assert np.linalg.norm(sent) == pytest.approx(cfg_file.limits.accel_mps2)
    assert np.allclose(sent / np.linalg.norm(sent), [0.6, -0.8, 0.0])  # direction kept


def test_never_heard_vehicle_is_out_at_the_first_tick() -> None:
    cfg = flight_config(load_config(DATA))
    clock = StationClock()
    plants = [Plant(n, clock, s) for n, s in zip(cfg.names, cfg.starts_m, strict=True)]
    plants[0].latest_state = lambda: None  # type: ignore[method-assign]
    loop = _loop(cfg, clock, plants)
    loop.tick(clock.now_s())
    assert list(loop.active) == [False, True, True]
    assert "no telemetry yet" in loop.events[0].detail


@pytest.mark.parametrize("alt", [0.0, 7.5])
def test_start_altitude_shift_keeps_the_geometry(alt: float) -> None:
    cfg = load_config(DATA)
    law = shifted_law(cfg, np.array([0.0, 0.0, alt]))
    assert np.allclose(law.target_m, cfg.leader_target_m + np.array([0, 0, alt]))
    assert np.allclose(law.obstacles.centers_m, cfg.obstacles.centers_m + np.array([0, 0, alt]))
    assert np.allclose(law.offsets_m, cfg.offsets_m)


def test_station_safety_clamps_clips_and_refuses(tmp_path: Path) -> None:
    """The station's own per-vehicle check, after the controller's: acceleration norm cap,
    speed cap, geofence clip of position setpoints, NaN refusal."""
    import yaml

    from gcs_formation.station.core import Station

    raw = yaml.safe_load(DATA.read_text())
    raw["geofence"] = {"kind": "box", "min_m": [-5, -5, 0.5], "max_m": [10, 10, 8]}
    path = tmp_path / "fenced.yaml"
    path.write_text(yaml.safe_dump(raw))
    st = Station(load_config(path))
    p, v, a = st._safety(0, np.array([20.0, -9.0, 3.0]), np.array([0.0, 6.0, 0.0]),
                         np.array([30.0, 40.0, 0.0]))
    assert np.allclose(p, [10.0, -5.0, 3.0])              # clipped into the box
    assert np.isclose(np.linalg.norm(v), 3.0)             # limits.speed_mps
    assert np.isclose(np.linalg.norm(a), 5.0) and a[1] > a[0] > 0  # norm cap, direction kept
    with pytest.raises(SafetyError):
        st._safety(1, None, None, np.array([np.nan, 0.0, 0.0]))
