"""MAVSDK conformance: MAVSDK's own C++ core (``mavsdk`` 4.x, ctypes binding) flies sim-bridge.

Each test starts a real ``sim-bridge`` process on free ports and drives it with the
``mavsdk.asyncio`` API exactly as an application would drive PX4 or ArduPilot SITL; every step
is asserted on what MAVSDK reports (not on the emulator's internals).

MAVSDK's timing is wall-clock (0.5 s command timeout, 3 s heartbeat timeout, 20 Hz offboard
re-send, 3 s offboard watchdog), so the emulator runs at a modest ``--speedup`` only.
"""

from __future__ import annotations

import asyncio
import csv
import math
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import Any, TypeVar

import pytest
from emulator_process import running_sim_bridge

mavsdk_asyncio = pytest.importorskip("mavsdk.asyncio")

from mavsdk.asyncio import Autopilot, ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.offboard import (  # noqa: E402
    AccelerationNed,
    OffboardAsync,
    OffboardError,
    OffboardResult,
)
from mavsdk.asyncio.plugins.param import ParamAsync  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import (  # noqa: E402
    FlightMode,
    LandedState,
    TelemetryAsync,
)

HOME = (47.397742, 8.545594, 488.0)      # PX4 SITL's default home (lat, lon deg, alt m AMSL)
APM_HOME = (-35.363261, 149.16523, 584.0)  # ArduPilot SITL's default home (CMAC)
SPEEDUP = 2.0                             # sim seconds per wall second; MAVSDK tolerates it
# The clients see SITL-like estimator error (the station-facing default is none): conformance
# must hold against what real autopilots report, not against a perfect estimate.
SITL_NOISE = ("--noise", "sitl")
T = TypeVar("T")


# ----------------------------------------------------------------------------- MAVSDK helpers

async def until(subscribe: Callable[[], AsyncIterator[T]], pred: Callable[[T], bool],
                timeout_s: float, what: str) -> T:
    """Iterate a MAVSDK subscription until ``pred(value)``; else fail naming ``what``."""
    last: list[Any] = ["nothing received"]
    agen = subscribe()
    try:
        async with asyncio.timeout(timeout_s):
            async for value in agen:
                last[0] = value
                if pred(value):
                    return value
    except TimeoutError:
        pass
    finally:
        await agen.aclose()
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}; "
                         f"last: {_show(last[0])}")


def _show(v: Any) -> str:
    d = getattr(v, "__dict__", None)
    return repr(d) if d else repr(v)


async def sim_sleep(sim_s: float) -> None:
    """Sleep a duration of emulator time."""
    await asyncio.sleep(sim_s / SPEEDUP)


async def local_ned(tel: TelemetryAsync) -> Any:
    """The next LOCAL_POSITION_NED as MAVSDK decodes it (position.north_m..., velocity...)."""
    return await until(tel.subscribe_position_velocity_ned, lambda _: True, 10, "local position")


async def start_offboard(offboard: OffboardAsync, setpoint: AccelerationNed) -> None:
    """Stream ``setpoint``, then ``offboard.start()``.

    Retried once on NO_SETPOINT_SET: MAVSDK's offboard watchdog can reset the stream when a
    heartbeat arrives between the first ``set_*()`` and ``start()`` (mavlink/MAVSDK#2927);
    a heartbeat every 1/SPEEDUP s makes that race possible here.
    """
    for attempt in range(2):
        await offboard.set_acceleration_ned(setpoint)
        try:
            await offboard.start()
            return
        except OffboardError as exc:
            if exc.result != OffboardResult.NO_SETPOINT_SET or attempt:
                raise


async def connect(url: str) -> tuple[Mavsdk, Any]:
    """A ground-station MAVSDK instance connected to the first autopilot on ``url``."""
    m = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    await m.add_any_connection(url)
    system = await m.first_autopilot(timeout_s=30.0)
    assert system is not None, f"MAVSDK saw no autopilot on {url}"
    return m, system


# ----------------------------------------------------------------------------- PX4

async def fly_px4(url: str) -> None:
    m, system = await connect(url)
    try:
        assert await system.autopilot_type() == Autopilot.PX4
        assert await system.get_system_id() == 1
        tel, action = TelemetryAsync(system), ActionAsync(system)
        offboard, param = OffboardAsync(system), ParamAsync(system)

        # Health: gyro, accel, mag, local + global position, home position.
        await until(tel.subscribe_health_all_ok, bool, 60, "health_all_ok")
        home = await until(tel.subscribe_home, lambda h: not math.isnan(h.latitude_deg), 20,
                           "home position")
        assert home.latitude_deg == pytest.approx(HOME[0], abs=1e-5)
        pos = await until(tel.subscribe_position, lambda p: not math.isnan(p.latitude_deg), 20,
                          "position")
        assert pos.latitude_deg == pytest.approx(HOME[0], abs=1e-4)
        assert pos.longitude_deg == pytest.approx(HOME[1], abs=1e-4)
        assert pos.absolute_altitude_m == pytest.approx(HOME[2], abs=1.0)
        assert abs(pos.relative_altitude_m) < 1.0          # on the ground, estimator noise

        # MIS_TAKEOFF_ALT through MAVSDK's parameter client (and Action's view of it).
        await action.set_takeoff_altitude(3.0)
        assert await param.get_param_float("MIS_TAKEOFF_ALT") == pytest.approx(3.0)
        takeoff_alt = await action.get_takeoff_altitude()
        assert takeoff_alt == pytest.approx(3.0)

        await until(tel.subscribe_health, lambda h: h.is_armable, 60, "is_armable")
        await action.arm()
        await until(tel.subscribe_armed, bool, 10, "armed")

        await action.takeoff()
        await until(tel.subscribe_position, lambda p: p.relative_altitude_m > takeoff_alt - 0.25,
                    60, f"climb to MIS_TAKEOFF_ALT={takeoff_alt} m")
        await until(tel.subscribe_in_air, bool, 10, "in_air")
        # Settle into the post-takeoff hold before offboard.
        await until(tel.subscribe_velocity_ned,
                    lambda v: math.hypot(v.north_m_s, v.east_m_s, v.down_m_s) < 0.3, 30,
                    "hover after takeoff")
        # ... at MIS_TAKEOFF_ALT, not merely above it (the estimate the autopilot holds).
        hover = await until(tel.subscribe_position, lambda _: True, 10, "position")
        assert hover.relative_altitude_m == pytest.approx(takeoff_alt, abs=0.3)

        # Offboard: a zero-acceleration stream first (PX4 refuses OFFBOARD without one).
        await start_offboard(offboard, AccelerationNed(0.0, 0.0, 0.0))
        await until(tel.subscribe_flight_mode, lambda f: f == FlightMode.OFFBOARD, 10, "OFFBOARD")
        p0 = await local_ned(tel)
        await offboard.set_acceleration_ned(AccelerationNed(1.5, 0.0, 0.0))   # 1.5 m/s^2 north
        await sim_sleep(3.0)
        p1 = await local_ned(tel)
        # PX4's acceleration-only OFFBOARD has no velocity feedback (it drifts, couples axes
        # and delivers only part of the command, see shared/reference) and its estimate is
        # noisy (~0.3 m/s), so MAVSDK's view is judged on a large change of velocity; the
        # truth file is checked precisely after the flight.
        dvn = p1.velocity.north_m_s - p0.velocity.north_m_s
        dve = p1.velocity.east_m_s - p0.velocity.east_m_s
        assert dvn > 0.7 and dvn > abs(dve), (_show(p0), _show(p1))
        # PX4 drifts in altitude without velocity feedback (up to 9 m in the reference).
        assert abs(p1.position.down_m - p0.position.down_m) < 5.0
        # Still OFFBOARD: MAVSDK's own stream kept PX4's offboard-loss failsafe away.
        assert await tel.flight_mode() == FlightMode.OFFBOARD

        # Stop offboard -> Hold: PX4 brakes and holds position.
        await offboard.stop()
        await until(tel.subscribe_flight_mode, lambda f: f == FlightMode.HOLD, 10, "HOLD")
        await until(tel.subscribe_velocity_ned,
                    lambda v: math.hypot(v.north_m_s, v.east_m_s) < 0.2, 30, "hold stops vehicle")
        assert await tel.in_air()

        await action.land()
        await until(tel.subscribe_flight_mode, lambda f: f == FlightMode.LAND, 10, "LAND")
        await until(tel.subscribe_landed_state, lambda s: s == LandedState.ON_GROUND, 60,
                    "on ground")
        await until(tel.subscribe_armed, lambda a: not a, 30, "auto-disarm after landing")
        pos = await until(tel.subscribe_position, lambda _: True, 10, "position")
        assert abs(pos.relative_altitude_m) < 1.0          # estimator noise; truth checked below
    finally:
        m.destroy()


PX4_OFFBOARD = 6 << 16          # HEARTBEAT custom_mode of PX4's OFFBOARD


def truth_rows(path: Path) -> list[dict[str, float]]:
    """sysid 1's rows of the emulator's truth CSV (sim time t_s, true NED state)."""
    with path.open() as f:
        return [{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)
                if float(r["sysid"]) == 1]


@pytest.mark.timeout(240)
def test_mavsdk_px4_full_flight(tmp_path: Path) -> None:
    truth = tmp_path / "truth.csv"
    with running_sim_bridge("--home", ",".join(str(x) for x in HOME), "--truth", str(truth),
                            *SITL_NOISE,
                            vehicles=1, autopilot="px4", speedup=SPEEDUP) as sb:
        try:
            asyncio.run(fly_px4(f"udpin://0.0.0.0:{sb.udp_port(0)}"))
        except BaseException:
            print("\n".join(sb.lines[-40:] + sb.stderr_lines[-40:]))
            raise
    assert sb.returncode == 0, sb.stderr_lines[-20:]
    # What really happened: the OFFBOARD segment accelerated north, and it ended on the ground.
    assert sb.stats[1]["sp_applied"] > 0
    rows = truth_rows(truth)
    off = [r for r in rows if int(r["custom_mode"]) == PX4_OFFBOARD]
    assert off, "no OFFBOARD in the truth file"
    dvn = max(r["vn_mps"] for r in off) - off[0]["vn_mps"]
    dve = max(abs(r["ve_mps"] - off[0]["ve_mps"]) for r in off)
    assert dvn > 1.0 and dve < 0.5 * dvn, (dvn, dve)
    assert abs(rows[-1]["d_m"]) < 0.05 and rows[-1]["armed"] == 0


# ----------------------------------------------------------------------------- ArduPilot
#
# What MAVSDK does differently for ArduPilot (mavlink/MAVSDK action_impl.cpp, system_impl.cpp,
# offboard_impl.cpp), and so what this test checks instead of the PX4 steps:
# * ArduPilot streams nothing but HEARTBEAT until asked: the application must call
#   telemetry.set_rate_*() (SET_MESSAGE_INTERVAL); MAVSDK does not request streams itself.
# * takeoff altitude is MAVSDK-local for ArduPilot (no MIS_TAKEOFF_ALT parameter): takeoff()
#   switches to GUIDED and sends NAV_TAKEOFF with param7 = set_takeoff_altitude()'s value.
# * FlightMode.OFFBOARD is how MAVSDK reports (and requests) GUIDED; HOLD is LOITER.
# * MAVSDK sends no PING to ArduPilot.


async def measured_rate_hz(tel: TelemetryAsync, wall_s: float) -> float:
    """GLOBAL_POSITION_INT updates per second of the vehicle's own time, over ``wall_s`` s.

    The vehicle's clock is read from ATTITUDE's time_boot_ms (MAVSDK: EulerAngle.timestamp_us),
    so a loaded machine that slows the emulator down does not skew the rate.
    """
    count, stamps = 0, []

    async def positions() -> None:
        nonlocal count
        async for _ in tel.subscribe_position():
            count += 1

    async def attitudes() -> None:
        async for e in tel.subscribe_attitude_euler():
            stamps.append(e.timestamp_us)

    tasks = [asyncio.create_task(positions()), asyncio.create_task(attitudes())]
    await asyncio.sleep(wall_s)
    for t in tasks:
        t.cancel()
    await asyncio.gather(*tasks, return_exceptions=True)
    assert len(stamps) >= 2, "no ATTITUDE to time the rate with"
    return count / ((stamps[-1] - stamps[0]) * 1e-6)


async def fly_ardupilot(url: str) -> None:
    m, system = await connect(url)
    try:
        assert await system.autopilot_type() == Autopilot.ARDUPILOT
        tel, action = TelemetryAsync(system), ActionAsync(system)
        offboard, param = OffboardAsync(system), ParamAsync(system)

        # Stream rates: nothing unasked, then what was asked for, at the asked rate.
        with pytest.raises(AssertionError, match="nothing received"):
            await until(tel.subscribe_position, lambda _: True, 1.0, "an unrequested position")
        await tel.set_rate_attitude_euler(20.0)
        await tel.set_rate_position(10.0)
        rate = await measured_rate_hz(tel, 2.0)
        assert 8.0 < rate < 12.0, f"GLOBAL_POSITION_INT at {rate:.1f} Hz, asked 10 Hz"
        await tel.set_rate_health(2.0)        # SYS_STATUS + EKF_STATUS_REPORT
        for set_rate in (tel.set_rate_position_velocity_ned, tel.set_rate_landed_state,
                         tel.set_rate_home, tel.set_rate_gps_info, tel.set_rate_battery):
            await set_rate(5.0)
        await until(tel.subscribe_health_all_ok, bool, 60, "health_all_ok")
        pos = await until(tel.subscribe_position, lambda p: not math.isnan(p.latitude_deg), 20,
                          "position")
        assert pos.latitude_deg == pytest.approx(APM_HOME[0], abs=1e-4)
        assert pos.longitude_deg == pytest.approx(APM_HOME[1], abs=1e-4)

        # Parameters through MAVSDK's client (ArduPilot's cast encoding of integers).
        assert await param.get_param_float("GUID_TIMEOUT") == pytest.approx(3.0)
        await param.set_param_int("DISARM_DELAY", 3)
        assert await param.get_param_int("DISARM_DELAY") == 3

        await action.set_takeoff_altitude(3.0)          # MAVSDK-local for ArduPilot
        assert await action.get_takeoff_altitude() == pytest.approx(3.0)
        await until(tel.subscribe_health, lambda h: h.is_armable, 60, "is_armable")
        await action.arm()
        await until(tel.subscribe_armed, bool, 10, "armed")
        await action.takeoff()                          # GUIDED + NAV_TAKEOFF(param7 = 3 m)
        await until(tel.subscribe_flight_mode, lambda f: f == FlightMode.OFFBOARD, 10,
                    "GUIDED (MAVSDK: OFFBOARD)")
        await until(tel.subscribe_position, lambda p: p.relative_altitude_m > 2.75, 60,
                    "climb to 3 m")
        await until(tel.subscribe_landed_state, lambda s: s == LandedState.IN_AIR, 30,
                    "takeoff complete (IN_AIR)")

        # Offboard = GUIDED setpoints (ArduPilot: no takeoff from setpoints, so after the climb).
        await start_offboard(offboard, AccelerationNed(0.0, 0.0, 0.0))
        p0 = await local_ned(tel)
        await offboard.set_acceleration_ned(AccelerationNed(0.0, 1.0, 0.0))   # 1 m/s^2 east
        await sim_sleep(2.0)
        p1 = await local_ned(tel)
        dve = p1.velocity.east_m_s - p0.velocity.east_m_s
        dvn = p1.velocity.north_m_s - p0.velocity.north_m_s
        assert dve > 1.2 and abs(dvn) < 0.5 * dve, (_show(p0), _show(p1))
        assert await offboard.is_active()
        assert await tel.flight_mode() == FlightMode.OFFBOARD

        await offboard.stop()                           # -> LOITER (MAVSDK: HOLD)
        await until(tel.subscribe_flight_mode, lambda f: f == FlightMode.HOLD, 10, "LOITER")
        await until(tel.subscribe_velocity_ned,
                    lambda v: math.hypot(v.north_m_s, v.east_m_s) < 0.2, 30, "loiter stops")

        await action.land()
        await until(tel.subscribe_flight_mode, lambda f: f == FlightMode.LAND, 10, "LAND")
        await until(tel.subscribe_landed_state, lambda s: s == LandedState.ON_GROUND, 60,
                    "on ground")
        await until(tel.subscribe_armed, lambda a: not a, 30, "disarmed after landing")
    finally:
        m.destroy()


@pytest.mark.timeout(240)
def test_mavsdk_ardupilot_flight(tmp_path: Path) -> None:
    truth = tmp_path / "truth.csv"
    with running_sim_bridge("--truth", str(truth), *SITL_NOISE, vehicles=1, autopilot="ardupilot",
                            speedup=SPEEDUP) as sb:
        try:
            asyncio.run(fly_ardupilot(f"tcpout://127.0.0.1:{sb.tcp_port(0)}"))
        except BaseException:
            print("\n".join(sb.lines[-40:] + sb.stderr_lines[-40:]))
            raise
    assert sb.returncode == 0, sb.stderr_lines[-20:]
    assert sb.stats[1]["sp_applied"] > 0
    rows = truth_rows(truth)
    assert max(-r["d_m"] for r in rows) == pytest.approx(3.0, abs=0.3)
    assert max(r["ve_mps"] for r in rows) > 1.5          # the GUIDED acceleration happened
    assert abs(rows[-1]["d_m"]) < 0.05 and rows[-1]["armed"] == 0
