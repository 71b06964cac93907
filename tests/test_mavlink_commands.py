"""Commands, setpoints, modes, streams and liveness against a real MAVLink peer over UDP."""

from __future__ import annotations

import asyncio
import math
import time

import pytest
from test_mavlink_peer import PX4_LOITER, PeerCore, aio, mav, udp_peer

from gcs_formation.errors import (
    CommandRejected,
    CommandTimeout,
    SafetyError,
    VehicleError,
    VehicleTimeout,
)
from gcs_formation.mavlink import (
    TYPE_MASK_ACCEL,
    TYPE_MASK_POS_VEL_ACCEL,
    TYPE_MASK_VEL_ACCEL,
    ArduPilot,
    Link,
    Vehicle,
)
from gcs_formation.mavlink.autopilots import PX4

pytestmark = pytest.mark.timeout(60)
ARM = mav.MAV_CMD_COMPONENT_ARM_DISARM


class _Station:
    """A connected (link, vehicle, peer) triple for one test."""

    def __init__(self, core: PeerCore, **vehicle_kw):
        self.core = core
        self.kw = vehicle_kw

    async def __aenter__(self):
        self._link = Link("udpin://127.0.0.1:0")
        link = await self._link.__aenter__()
        self._peer = udp_peer(self.core, remote=link.local_address)
        await self._peer.__aenter__()
        self._vehicle = Vehicle(link, self.core.sysid, name="uav", **self.kw)
        v = await self._vehicle.__aenter__()
        await v.connect(10, request_streams=False)
        return link, v

    async def __aexit__(self, *exc):
        await self._vehicle.__aexit__(*exc)
        await self._peer.__aexit__(*exc)
        await self._link.__aexit__(*exc)


def _commands(core: PeerCore, command: int) -> list:
    return [m for m in core.of_type("COMMAND_LONG") if m.command == command]


@aio
async def test_retry_increments_confirmation_until_acked() -> None:
    core = PeerCore()
    seen = []

    def third_time(m):
        seen.append(m.confirmation)
        return None if len(seen) < 3 else mav.MAV_RESULT_ACCEPTED

    core.replies[ARM] = third_time
    async with _Station(core, command_timeout_s=0.4) as (_, v):
        ack = await v.arm()
    assert ack.attempts == 3 and seen == [0, 1, 2]
    # Always to the vehicle's own sysid and compid 1, never broadcast.
    assert all((m.target_system, m.target_component) == (1, 1)
               for m in core.of_type("COMMAND_LONG"))


@aio
async def test_no_ack_after_every_retry_is_a_command_timeout() -> None:
    core = PeerCore()
    core.replies[ARM] = None
    async with _Station(core, command_timeout_s=0.1) as (_, v):
        with pytest.raises(CommandTimeout) as err:
            await v.arm()
    e = err.value
    assert (e.attempts, e.command, e.vehicle) == (4, ARM, "uav")
    assert str(e) == ("uav: MAV_CMD_COMPONENT_ARM_DISARM (400) not acknowledged after 4 "
                      "attempts (0.1 s each)")
    assert [m.confirmation for m in _commands(core, ARM)] == [0, 1, 2, 3]


@aio
async def test_in_progress_means_keep_waiting_without_resending() -> None:
    core = PeerCore()
    loop = asyncio.get_running_loop()

    def later(m):
        ack = core.tx.command_ack_encode(ARM, mav.MAV_RESULT_ACCEPTED, 100, 0, 255, 190)
        loop.call_later(1.5, core.send, ack)  # well past several attempt timeouts
        return mav.MAV_RESULT_IN_PROGRESS

    core.replies[ARM] = later
    async with _Station(core, command_timeout_s=0.3) as (_, v):
        ack = await v.arm()
    assert ack.result == mav.MAV_RESULT_ACCEPTED and ack.progress == 100
    assert len(_commands(core, ARM)) == 1


@pytest.mark.parametrize("result", [mav.MAV_RESULT_DENIED, mav.MAV_RESULT_FAILED,
                                    mav.MAV_RESULT_TEMPORARILY_REJECTED,
                                    mav.MAV_RESULT_UNSUPPORTED])
@aio
async def test_refusal_carries_result_command_and_vehicle(result) -> None:
    core = PeerCore()
    core.replies[ARM] = result
    async with _Station(core) as (_, v):
        with pytest.raises(CommandRejected) as err:
            await v.arm()
    e = err.value
    assert (e.result, e.command, e.vehicle) == (result, ARM, "uav")
    assert e.result_name == mav.enums["MAV_RESULT"][result].name
    assert e.command_name == "MAV_CMD_COMPONENT_ARM_DISARM"
    assert len(_commands(core, ARM)) == 1  # a refusal is final: no retry


@aio
async def test_setpoint_forms_and_type_masks() -> None:
    core = PeerCore()
    async with _Station(core) as (_, v):
        assert v.send_setpoint(acc_ned_mps2=(0.1, -0.2, 0.3))
        assert v.send_setpoint(vel_ned_mps=(1, 2, 3), acc_ned_mps2=(0, 0, 0))
        assert v.send_setpoint(pos_ned_m=(4, 5, -6), vel_ned_mps=(1, 2, 3),
                               acc_ned_mps2=(0, 0, 0))
        async with asyncio.timeout(10):
            while len(core.of_type("SET_POSITION_TARGET_LOCAL_NED")) < 3:  # noqa: ASYNC110
                await asyncio.sleep(0.02)
    a, b, c = core.of_type("SET_POSITION_TARGET_LOCAL_NED")
    assert [m.type_mask for m in (a, b, c)] == [TYPE_MASK_ACCEL, TYPE_MASK_VEL_ACCEL,
                                                TYPE_MASK_POS_VEL_ACCEL] == [3135, 3079, 3072]
    for m in (a, b, c):
        assert m.coordinate_frame == mav.MAV_FRAME_LOCAL_NED
        assert (m.target_system, m.target_component) == (1, 1)
        assert not m.type_mask & 0x200  # never the FORCE bit
    assert (a.afx, a.afy, a.afz) == pytest.approx((0.1, -0.2, 0.3))
    assert (c.x, c.y, c.z, c.vx) == pytest.approx((4, 5, -6, 1))


@pytest.mark.parametrize("kwargs", [
    {"acc_ned_mps2": (math.nan, 0, 0)},
    {"vel_ned_mps": (0, math.inf, 0), "acc_ned_mps2": (0, 0, 0)},
    {"pos_ned_m": (0, 0, -math.inf)},
    {"acc_ned_mps2": (1, 2)},
    {"acc_ned_mps2": "abc"},
    {},
])
@aio
async def test_bad_setpoints_are_refused_and_never_sent(kwargs) -> None:
    core = PeerCore()
    async with _Station(core) as (_, v):
        with pytest.raises(SafetyError, match="uav: "):
            v.send_setpoint(**kwargs)
        # A sentinel after the refusal proves the link works and nothing else went out.
        v.send_setpoint(acc_ned_mps2=(0, 0, 0))
        async with asyncio.timeout(10):
            while not core.of_type("SET_POSITION_TARGET_LOCAL_NED"):  # noqa: ASYNC110
                await asyncio.sleep(0.02)
    sent = core.of_type("SET_POSITION_TARGET_LOCAL_NED")
    assert len(sent) == 1 and sent[0].afx == 0.0


@aio
async def test_hard_limits_refuse_over_limit_setpoints() -> None:
    core = PeerCore()
    async with _Station(core, max_speed_mps=3.0, max_accel_mps2=5.0) as (_, v):
        with pytest.raises(SafetyError, match=r"speed 3\.606 m/s > limit 3 m/s"):
            v.send_setpoint(vel_ned_mps=(2, 3, 0), acc_ned_mps2=(0, 0, 0))
        with pytest.raises(SafetyError, match=r"acceleration 5\.099"):
            v.send_setpoint(acc_ned_mps2=(5, 1, 0))
        assert v.send_setpoint(acc_ned_mps2=(3, 4, 0))  # exactly at the limit is fine


def test_ardupilot_refuses_position_plus_acceleration_without_velocity() -> None:
    with pytest.raises(SafetyError, match="ArduPilot stops"):
        ArduPilot().check_setpoint(True, False, True, "uav")
    PX4().check_setpoint(True, False, True, "uav")  # PX4 takes it


def test_mode_encodings() -> None:
    px4, ap = PX4(), ArduPilot()
    assert px4.set_mode_params("OFFBOARD") == (1.0, 6.0, 0.0)
    assert px4.set_mode_params("hold") == (1.0, 4.0, 3.0)
    assert px4.set_mode_params("AUTO.TAKEOFF") == (1.0, 4.0, 2.0)
    assert px4.mode_name(1, PX4_LOITER) == "AUTO.LOITER"
    assert px4.mode_name(1, 6 << 16) == "OFFBOARD"
    assert px4.mode_name(1, (6 << 16) | (3 << 24)) == "OFFBOARD"  # sub only matters in AUTO
    assert px4.mode_name(0, 6 << 16) == "UNKNOWN"  # custom mode flag not set
    assert ap.set_mode_params("GUIDED") == (1.0, 4.0, 0.0)
    assert ap.set_mode_params("BRAKE") == (1.0, 17.0, 0.0)
    assert ap.mode_name(1, 4) == "GUIDED" and ap.mode_name(1, 9) == "LAND"
    with pytest.raises(VehicleError, match="uav: unknown px4 mode 'GUIDED'"):
        px4.set_mode_params("GUIDED", "uav")


@aio
async def test_set_mode_on_the_wire_and_heartbeat_decoding() -> None:
    core = PeerCore()
    async with _Station(core) as (_, v):
        await v.set_mode("AUTO.LOITER")
        assert v.telemetry.mode == "AUTO.LOITER"
    m = _commands(core, mav.MAV_CMD_DO_SET_MODE)[0]
    assert (m.param1, m.param2, m.param3) == (1.0, 4.0, 3.0)


@aio
async def test_ardupilot_streams_are_requested_on_connect() -> None:
    core = PeerCore(autopilot=mav.MAV_AUTOPILOT_ARDUPILOTMEGA)
    async with Link("udpin://127.0.0.1:0") as link, \
            udp_peer(core, remote=link.local_address), \
            Vehicle(link, 1, telemetry_rate_hz=40.0) as v:
        await v.connect(10)
        assert v.autopilot.name == "ardupilot"
        await v.wait_origin(5)
    intervals = {int(m.param1): m.param2
                 for m in _commands(core, mav.MAV_CMD_SET_MESSAGE_INTERVAL)}
    assert set(intervals) == {32, 33, 30, 1, 245, 242}
    assert intervals[32] == pytest.approx(1e6 / 40.0)
    requested = {int(m.param1) for m in _commands(core, mav.MAV_CMD_REQUEST_MESSAGE)}
    assert requested == {242, 49}
    assert v.telemetry.origin.source == "gps_global_origin"


@aio
async def test_configured_autopilot_must_match_the_heartbeat() -> None:
    core = PeerCore(autopilot=mav.MAV_AUTOPILOT_PX4)
    async with Link("udpin://127.0.0.1:0") as link, \
            udp_peer(core, remote=link.local_address), \
            Vehicle(link, 1, name="uav", autopilot="ardupilot") as v:
        with pytest.raises(VehicleError, match="uav: configured as ardupilot but its "
                                               "HEARTBEAT says px4"):
            await v.connect(10)


@aio
async def test_lost_vehicle_ends_its_streams_with_a_timeout() -> None:
    core = PeerCore()
    async with _Station(core, lost_after_s=0.5) as (_, v):
        stream = v.stream("local_position")
        await stream.__anext__()
        core.heartbeats = False
        with pytest.raises(VehicleTimeout, match="uav: lost: no HEARTBEAT for"):
            async with asyncio.timeout(10):
                while True:
                    await stream.__anext__()
        await stream.aclose()
        assert not v.connected
        core.heartbeats = True  # it comes back: connected again, streams work again
        await v.wait_for(lambda t: v.connected, 10, "heartbeat back")
        stream = v.stream("status")
        assert (await stream.__anext__()).mode is not None
        await stream.aclose()


@aio
async def test_bounded_stream_drops_the_oldest_and_counts() -> None:
    core = PeerCore()
    async with _Station(core) as (_, v):
        stream = v.stream("local_position", maxsize=2)
        first = await stream.__anext__()
        await v.wait_for(lambda t: v.stats().stream_dropped >= 3, 10, "drops")
        a = await stream.__anext__()
        b = await stream.__anext__()
        assert first.received_s < a.received_s < b.received_s
        assert v.telemetry.local_position.received_s - a.received_s < 1.0  # recent ones kept
        await stream.aclose()
    assert v.stats().stream_dropped >= 3


@aio
async def test_snapshot_parts_carry_receive_and_boot_times() -> None:
    core = PeerCore()
    async with _Station(core) as (_, v):
        t = await v.wait_for(lambda t: t.local_position is not None
                             and t.local_position.time_boot_ms > 200, 10, "position")
        lp = t.local_position
        now = time.monotonic()
        assert 0 <= now - lp.received_s < 5 and 0 <= now - t.status.received_s < 5
        # time_boot_ms is the peer's own clock, carried beside our receive time.
        assert abs(lp.time_boot_ms / 1000 - (lp.received_s - core.t0)) < 1.0
        with pytest.raises(AttributeError):
            lp.pos_ned_m = (0, 0, 0)  # frozen


@aio
async def test_udpin_drops_sends_to_unknown_systems() -> None:
    async with Link("udpin://127.0.0.1:0") as link, Vehicle(link, 5) as v:
        assert v.send_setpoint(acc_ned_mps2=(0, 0, 0)) is False
        assert v.stats().setpoints_dropped == 1 and link.stats().send_dropped == 1


@aio
async def test_px4_start_offboard_streams_setpoints_before_switching() -> None:
    core = PeerCore()
    async with _Station(core) as (_, v):
        await v.wait_for(lambda t: t.local_position is not None, 10, "position")
        await v.start_offboard()
        assert v.telemetry.mode == "OFFBOARD"
    order = [m.get_type() for m in core.received
             if m.get_type() in ("SET_POSITION_TARGET_LOCAL_NED", "COMMAND_LONG")]
    first_mode = order.index("COMMAND_LONG")
    assert first_mode >= 5 and set(order[:first_mode]) == {"SET_POSITION_TARGET_LOCAL_NED"}
    sp = core.of_type("SET_POSITION_TARGET_LOCAL_NED")[0]
    assert (sp.x, sp.y, sp.z, sp.vx) == pytest.approx((*core.pos_ned, 0.0))  # hold in place
