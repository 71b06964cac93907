"""The MAVLink layer against real ``sim-bridge`` processes (PX4 personality).

Each test starts its own emulator on free ports (tests/emulator_process.py) and kills it at the
end. Simulated time runs 4x wall time to keep the suite short; every wait is on a condition.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

sys.path.insert(0, str(Path(__file__).parent))
from emulator_process import running_sim_bridge
from test_mavlink_peer import aio

from gcs_formation.errors import (
    CommandRejected,
    CommandTimeout,
    VehicleError,
    VehicleTimeout,
)
from gcs_formation.frames import CommonFrame
from gcs_formation.mavlink import Link, Vehicle
from gcs_formation.mavlink.codec import mav

pytestmark = pytest.mark.timeout(120)
SPEEDUP = 4.0
KEY_HEX = "42" * 32


def _prearm(t) -> bool:
    return t.health is not None and bool(t.health.prearm_ok)


REFUSAL = {"px4": mav.MAV_RESULT_TEMPORARILY_REJECTED, "ardupilot": mav.MAV_RESULT_FAILED}
OFFBOARD = {"px4": "OFFBOARD", "ardupilot": "GUIDED"}
HOLD = {"px4": "AUTO.LOITER", "ardupilot": "GUIDED"}


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
@aio
async def test_arm_refused_during_warmup_then_takeoff_offboard_hold_land(autopilot) -> None:
    with running_sim_bridge(vehicles=1, autopilot=autopilot, speedup=SPEEDUP,
                            ready_after_s=12.0) as sb:
        async with Link(sb.url(0)) as link, Vehicle(link, 1, name="uav1") as v:
            await v.connect(timeout_s=20)
            assert v.autopilot.name == autopilot
            # EKF still warming up: the vehicle refuses, and we surface its MAV_RESULT.
            with pytest.raises(CommandRejected) as err:
                await v.arm()
            e = err.value
            assert e.result == REFUSAL[autopilot]
            assert e.result_name == mav.enums["MAV_RESULT"][REFUSAL[autopilot]].name
            assert e.command == mav.MAV_CMD_COMPONENT_ARM_DISARM and e.vehicle == "uav1"
            assert str(e).startswith("uav1: MAV_CMD_COMPONENT_ARM_DISARM (400) refused")

            await v.wait_for(_prearm, 30, "pre-arm checks")
            await v.wait_origin(10)
            await v.takeoff(2.0, timeout_s=30)  # PX4: AUTO.TAKEOFF; ArduPilot: GUIDED + climb
            assert v.telemetry.armed
            assert v.altitude_above_home_m() == pytest.approx(2.0, abs=0.3)
            assert v.telemetry.landed.state == "in_air"

            north0 = v.telemetry.local_position.pos_ned_m[0]
            velocity = [0.0]

            async def stream() -> None:  # the station's way: stream first, then switch
                while True:
                    v.send_setpoint(vel_ned_mps=(velocity[0], 0.0, 0.0), acc_ned_mps2=(0, 0, 0))
                    await asyncio.sleep(0.02)

            streamer = asyncio.get_running_loop().create_task(stream())
            try:
                await asyncio.sleep(0.3)
                await v.start_offboard(prime=False)
                assert v.telemetry.mode == OFFBOARD[autopilot] and v.in_offboard
                velocity[0] = 1.0
                await asyncio.sleep(0.8)  # 3.2 s sim of 1 m/s north
                assert v.telemetry.local_position.pos_ned_m[0] > north0 + 0.5
                await v.hold()  # before the stream stops
            finally:
                streamer.cancel()
                await asyncio.gather(streamer, return_exceptions=True)
            assert v.telemetry.mode == HOLD[autopilot]
            await v.land()
            await v.wait_for(lambda t: t.landed.state == "on_ground", 60, "landing")
            assert link.stats().corrupt_frames == 0
    assert sb.stats[1]["sp_applied"] >= 30


#: Homes on MAVLink's 1e-7 deg grid, as a real EKF origin is (it comes from a GPS fix in
#: those units): ~10 m north of the first, and ~7 m south + 25 m east and 1.5 m higher. At
#: 60 deg N a degree of longitude is half a degree of latitude: a scale error would show.
HOMES = [(60.1699, 24.9384, 20.0), (60.1699898, 24.9384, 20.0),
         (60.1698372, 24.938848, 21.5)]


@aio
async def test_different_homes_land_in_the_right_common_frame_positions(tmp_path) -> None:
    fleet = tmp_path / "fleet.yaml"
    fleet.write_text(yaml.safe_dump({"autopilot": "ardupilot",
                                     "vehicles": [{"home": list(h)} for h in HOMES]}))
    with running_sim_bridge("--fleet", str(fleet), vehicles=None, count=len(HOMES),
                            autopilot="ardupilot", speedup=SPEEDUP, ready_after_s=1.0) as sb:
        async with contextlib.AsyncExitStack() as stack:
            vs = []
            for i in range(len(HOMES)):
                link = await stack.enter_async_context(Link(sb.url(i)))
                vs.append(await stack.enter_async_context(Vehicle(link, i + 1)))
            await asyncio.gather(*(v.connect(20) for v in vs))
            await asyncio.gather(*(v.wait_origin(20) for v in vs))
            frame = CommonFrame(HOMES[0])
            # Each vehicle's EKF origin lands where its home is in the common frame.
            for v, home in zip(vs, HOMES, strict=True):
                off = frame.place(v.telemetry.origin).offset_m
                assert np.allclose(off, frame.geodetic_to_enu(home), atol=1e-6), (v.name, off)
            assert np.allclose(frame.place(vs[1].telemetry.origin).offset_m, [0, 10.0, 0],
                               atol=0.01)
            # Each LOCAL_POSITION_NED placed through its own origin agrees with the absolute
            # GLOBAL_POSITION_INT taken within one 10 ms physics tick of it. A single pair
            # differs by the emulator's white estimate noise (~2 mm) and the 1e-7 deg rounding
            # of GLOBAL_POSITION_INT; the mean over 50 pairs must be within 0.01 m.
            for v in vs:
                local: dict[int, np.ndarray] = {}
                diffs: list[np.ndarray] = []
                async with asyncio.timeout(30):
                    async for t in v.stream():
                        lp, gp = t.local_position, t.global_position
                        if lp is None or gp is None:
                            continue
                        local[lp.time_boot_ms] = frame.to_common(lp.pos_ned_m, t.origin)
                        for dt in (0, -10, 10):
                            if gp.time_boot_ms + dt in local:
                                absolute = frame.geodetic_to_enu(
                                    (gp.lat_deg, gp.lon_deg, gp.alt_amsl_m))
                                diffs.append(local.pop(gp.time_boot_ms + dt) - absolute)
                                break
                        if len(diffs) >= 50:
                            break
                d = np.array(diffs)
                assert np.abs(d).max() < 0.05, (v.name, np.abs(d).max())
                assert np.linalg.norm(d.mean(axis=0)) <= 0.01, (v.name, d.mean(axis=0))
            # Mixing local frames without the origins would put the third vehicle ~26 m off.
            lp = vs[2].telemetry.local_position.pos_ned_m
            assert np.linalg.norm(frame.to_common(lp, vs[2].telemetry.origin)
                                  - frame.to_common(lp, vs[0].telemetry.origin)) > 25.0


@aio
async def test_two_emulated_vehicles_with_one_sysid_on_one_link() -> None:
    with running_sim_bridge(vehicles=1, autopilot="px4", speedup=SPEEDUP) as first, \
            running_sim_bridge("--udp-base", str(first.udp_base), vehicles=1, autopilot="px4",
                               speedup=SPEEDUP):
        async with Link(first.url(0)) as link, Vehicle(link, 1, name="uav1") as v:
            with pytest.raises(VehicleError, match=r"uav1: two vehicles send as sysid 1 on "
                                                   r"udpin://127\.0\.0\.1:\d+"):
                await v.connect(20, request_streams=False)
                await v.wait_for(lambda t: False, 20, "the duplicate to show up")


@aio
async def test_unreachable_vehicle_is_a_timeout_naming_it() -> None:
    with running_sim_bridge(vehicles=1, autopilot="px4", speedup=SPEEDUP) as sb:
        async with Link(sb.url(0)) as link:
            async with Vehicle(link, 1, name="present") as ok:
                await ok.connect(20, request_streams=False)
            async with Vehicle(link, 9, name="ghost") as ghost:
                with pytest.raises(VehicleTimeout, match=r"^ghost: no HEARTBEAT from sysid 9 "
                                                         r"\(compid 1\) on udpin://.*"
                                                         r"\(heard on this link: sysid 1\)$"):
                    await ghost.connect(timeout_s=1.0)
            assert set(link.systems()) == {1}


@aio
async def test_tcp_url_against_the_emulator() -> None:
    with running_sim_bridge(vehicles=1, autopilot="px4", link="tcp", speedup=SPEEDUP,
                            ready_after_s=1.0) as sb:
        assert sb.url(0).startswith("tcp://")
        async with Link(sb.url(0)) as link, Vehicle(link, 1) as v:
            await v.connect(20)
            await v.wait_for(_prearm, 30, "pre-arm")
            await v.arm()
            await v.wait_for(lambda t: t.armed, 10, "armed")
            await v.disarm()
            await v.wait_for(lambda t: not t.armed, 10, "disarmed")


class _EmulatorSide(asyncio.DatagramProtocol):
    """Owns the port the emulated vehicle sends to; ``forward`` gets what it sends."""

    def __init__(self, forward):
        self.forward = forward
        self.vehicle: tuple[str, int] | None = None
        self.transport = None

    def connection_made(self, transport) -> None:
        self.transport = transport

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self.vehicle = addr
        self.forward(data)

    def to_vehicle(self, data: bytes) -> None:
        if self.vehicle is not None:
            self.transport.sendto(data, self.vehicle)


@contextlib.asynccontextmanager
async def _relay(sb, kind: str):
    """A byte pipe between the emulator's UDP endpoint and a station URL of ``kind``
    (serial via a pty pair, udpout, tcpin): the emulator can only send UDP to a port, so the
    other URL kinds reach the real emulator through this pipe, as they would through a
    radio or a MAVLink router. Yields the station's URL."""
    loop = asyncio.get_running_loop()
    out: list = [lambda data: None]
    side = _EmulatorSide(lambda data: out[0](data))
    up, _ = await loop.create_datagram_endpoint(lambda: side,
                                                local_addr=("127.0.0.1", sb.udp_port(0)))
    cleanup = []
    try:
        if kind == "serial":
            master, slave = os.openpty()
            os.set_blocking(master, False)

            def from_pty() -> None:
                with contextlib.suppress(OSError):
                    side.to_vehicle(os.read(master, 4096))

            def to_pty(data: bytes) -> None:
                with contextlib.suppress(BlockingIOError):
                    os.write(master, data)

            out[0] = to_pty
            loop.add_reader(master, from_pty)
            cleanup += [lambda: loop.remove_reader(master), lambda: os.close(master),
                        lambda: os.close(slave)]
            yield f"serial://{os.ttyname(slave)}?baud=921600"
        elif kind == "udpout":
            station = _EmulatorSide(side.to_vehicle)  # learns the station from its packets
            down, _ = await loop.create_datagram_endpoint(lambda: station,
                                                          local_addr=("127.0.0.1", 0))
            out[0] = station.to_vehicle
            cleanup.append(down.close)
            yield f"udpout://127.0.0.1:{down.get_extra_info('sockname')[1]}"
        else:  # tcpin: the relay connects to the station's server once it listens
            state: dict = {}

            async def connect(port: int) -> None:
                reader, writer = await asyncio.open_connection("127.0.0.1", port)
                out[0] = writer.write
                while data := await reader.read(65536):
                    side.to_vehicle(data)

            state["connect"] = connect
            yield state
    finally:
        for fn in reversed(cleanup):
            fn()
        up.close()


@pytest.mark.parametrize("kind", ["serial", "udpout", "tcpin"])
@aio
async def test_other_url_kinds_reach_the_emulator_through_a_relay(kind) -> None:
    with running_sim_bridge(vehicles=1, autopilot="px4", speedup=SPEEDUP,
                            ready_after_s=1.0) as sb:
        async with _relay(sb, kind) as target:
            url = "tcpin://127.0.0.1:0" if kind == "tcpin" else target
            async with Link(url) as link, Vehicle(link, 1) as v:
                task = None
                if kind == "tcpin":
                    task = asyncio.get_running_loop().create_task(
                        target["connect"](link.local_address[1]))
                try:
                    await v.connect(20)
                    await v.wait_for(_prearm, 30, "pre-arm")
                    await v.arm()
                    await v.wait_for(lambda t: t.armed, 10, f"armed over {kind}")
                    assert link.spec.kind == kind and link.stats().corrupt_frames == 0
                finally:
                    if task is not None:
                        task.cancel()
                        await asyncio.gather(task, return_exceptions=True)


@aio
async def test_signed_link_is_accepted_and_unsigned_is_not() -> None:
    with running_sim_bridge("--signing-key", KEY_HEX, vehicles=1, autopilot="px4",
                            speedup=SPEEDUP, ready_after_s=1.0) as sb:
        async with Link(sb.url(0), signing_key=bytes.fromhex(KEY_HEX)) as link, \
                Vehicle(link, 1) as v:
            await v.connect(20, request_streams=False)
            await v.wait_for(_prearm, 30, "pre-arm")
            ack = await v.arm()
            assert ack.result == mav.MAV_RESULT_ACCEPTED
            await v.disarm()
        async with Link(sb.url(0)) as link, Vehicle(link, 1, command_retries=1) as v:
            await v.connect(20, request_streams=False)  # its telemetry still reaches us
            with pytest.raises(CommandTimeout, match="not acknowledged after 2 attempts"):
                await v.arm()
    assert sb.stats[1]["reasons"]  # the unsigned commands were counted as rejected
