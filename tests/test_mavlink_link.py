"""Links by every URL kind against a real MAVLink peer over real sockets and a pty pair."""

from __future__ import annotations

import asyncio

import pytest
from test_mavlink_peer import (
    PeerCore,
    aio,
    mav,
    pty_peer,
    tcp_client_peer,
    tcp_server_peer,
    udp_peer,
)

from gcs_formation.errors import LinkError, UrlError, VehicleError, VehicleTimeout
from gcs_formation.mavlink import Link, Vehicle

pytestmark = pytest.mark.timeout(60)


async def _until(cond, timeout_s: float = 10.0, what: str = "condition") -> None:
    """Poll a condition on state the peer/link update from their own callbacks."""
    async with asyncio.timeout(timeout_s):
        while not cond():  # noqa: ASYNC110 - the state has no event to wait on
            await asyncio.sleep(0.02)


async def _check_vehicle(link: Link, core: PeerCore, sysid: int = 1) -> None:
    """Connect, read a position, see our GCS heartbeat on the peer's side."""
    async with Vehicle(link, sysid, name=f"uav{sysid}") as v:
        await v.connect(timeout_s=10, request_streams=False)
        t = await v.wait_for(lambda t: t.local_position is not None, 10, "position")
        assert t.local_position.pos_ned_m == pytest.approx(tuple(core.pos_ned))
        assert t.local_position.vel_ned_mps == pytest.approx(tuple(core.vel_ned))
        assert t.status.autopilot == mav.MAV_AUTOPILOT_PX4
        await _until(lambda: core.of_type("HEARTBEAT"), what="GCS heartbeat at the peer")
        hb = core.of_type("HEARTBEAT")[0]
        assert hb.type == mav.MAV_TYPE_GCS and hb.autopilot == mav.MAV_AUTOPILOT_INVALID
        assert (hb.get_srcSystem(), hb.get_srcComponent()) == (link.sysid, link.compid)
        ack = await v.arm()
        assert ack.result == mav.MAV_RESULT_ACCEPTED
        await v.wait_for(lambda t: t.armed, 5, "armed")


@aio
async def test_udpin_listens_and_learns_the_peer() -> None:
    core = PeerCore()
    async with Link("udpin://127.0.0.1:0") as link:
        async with udp_peer(core, remote=link.local_address):
            await _check_vehicle(link, core)


@aio
async def test_mavsdk_udp_spelling_listens() -> None:
    core = PeerCore()
    async with Link("udp://127.0.0.1:0") as link:
        assert link.spec.kind == "udpin"
        async with udp_peer(core, remote=link.local_address):
            await _check_vehicle(link, core)


@aio
async def test_udpout_speaks_first() -> None:
    core = PeerCore()
    async with udp_peer(core) as (host, port):
        async with Link(f"udpout://{host}:{port}", heartbeat_hz=5) as link:
            await _check_vehicle(link, core)


@aio
async def test_tcp_client_connects_and_reconnects() -> None:
    core = PeerCore()
    async with tcp_server_peer(core) as (host, port, sessions):
        async with Link(f"tcp://{host}:{port}") as link:
            await _check_vehicle(link, core)
            for task in list(sessions):  # the vehicle drops the connection
                task.cancel()
            await _until(lambda: link.stats().reconnects >= 1, what="reconnect")
            before = link.stats().packets_received
            await _until(lambda: link.stats().packets_received > before + 5, what="telemetry")


@aio
async def test_tcp_client_waits_for_a_server_that_comes_later() -> None:
    core = PeerCore()
    # Find a free port, close it, start the link (refused, backing off), then serve there.
    probe = await asyncio.start_server(lambda r, w: None, "127.0.0.1", 0)
    port = probe.sockets[0].getsockname()[1]
    probe.close()
    await probe.wait_closed()
    async with Link(f"tcp://127.0.0.1:{port}") as link:
        await asyncio.sleep(0.3)

        async def handle(reader, writer):
            from test_mavlink_peer import _tcp_session
            await _tcp_session(core, reader, writer)

        server = await asyncio.start_server(handle, "127.0.0.1", port)
        try:
            await _check_vehicle(link, core)
        finally:
            server.close()


@aio
async def test_tcpin_serves_vehicles() -> None:
    core = PeerCore()
    async with Link("tcpin://127.0.0.1:0") as link:
        host, port = link.local_address
        async with tcp_client_peer(core, host, port):
            await _check_vehicle(link, core)


@aio
async def test_serial_through_a_pty_pair() -> None:
    core = PeerCore()
    async with pty_peer(core) as (path, _):
        async with Link(f"serial://{path}?baud=115200") as link:
            await _check_vehicle(link, core)


@aio
async def test_serial_mavsdk_spelling() -> None:
    core = PeerCore()
    async with pty_peer(core) as (path, _):
        async with Link(f"serial://{path}:57600") as link:
            assert link.spec.baud == 57600
            await _check_vehicle(link, core)


@aio
async def test_serial_link_dies_and_the_stream_raises() -> None:
    core = PeerCore()
    async with pty_peer(core) as (path, state):
        async with Link(f"serial://{path}?baud=57600") as link, Vehicle(link, 1) as v:
            await v.connect(timeout_s=10, request_streams=False)
            stream = v.stream("local_position")
            await stream.__anext__()
            import os
            os.close(state["master"])  # the cable is pulled
            with pytest.raises(LinkError, match="serial"):
                async with asyncio.timeout(10):
                    while True:
                        await stream.__anext__()
            await stream.aclose()


@aio
async def test_missing_serial_device_is_a_link_error() -> None:
    with pytest.raises(LinkError, match="/dev/nonexistent-gcs-test"):
        async with Link("serial:///dev/nonexistent-gcs-test?baud=57600"):
            pass


@aio
async def test_port_in_use_is_a_link_error() -> None:
    async with Link("udpin://127.0.0.1:0") as first:
        port = first.local_address[1]
        with pytest.raises(LinkError, match=f"udpin://127.0.0.1:{port}"):
            async with Link(f"udpin://127.0.0.1:{port}"):
                pass


def test_unknown_scheme_names_the_url() -> None:
    with pytest.raises(UrlError, match=r"'foo://1.2.3.4:5'.*unknown scheme 'foo'.*expected"):
        Link("foo://1.2.3.4:5")


@aio
async def test_unreachable_vehicle_times_out_naming_it() -> None:
    async with Link("udpin://127.0.0.1:0") as link, Vehicle(link, 7, name="uav7") as v:
        with pytest.raises(VehicleTimeout) as err:
            await v.connect(timeout_s=0.5)
    text = str(err.value)
    assert text.startswith("uav7: no HEARTBEAT from sysid 7")
    assert "udpin://127.0.0.1:0" in text and "0.5 s" in text
    assert text.endswith("(nothing received on this link)")
    assert err.value.vehicle == "uav7"


@aio
async def test_unreachable_tcp_vehicle_says_why() -> None:
    probe = await asyncio.start_server(lambda r, w: None, "127.0.0.1", 0)
    port = probe.sockets[0].getsockname()[1]
    probe.close()
    await probe.wait_closed()
    async with Link(f"tcp://127.0.0.1:{port}") as link, Vehicle(link, 1, name="uav1") as v:
        with pytest.raises(VehicleTimeout, match=r"\(cannot connect: Connection refused\)$"):
            await v.connect(timeout_s=0.5)


@aio
async def test_several_sysids_on_one_link_are_demultiplexed() -> None:
    a, b = PeerCore(sysid=1), PeerCore(sysid=2)
    b.pos_ned = [10.0, 20.0, -5.0]
    async with Link("udpin://127.0.0.1:0") as link:
        async with udp_peer(a, remote=link.local_address), \
                udp_peer(b, remote=link.local_address):
            async with Vehicle(link, 1, name="a") as va, Vehicle(link, 2, name="b") as vb:
                await va.connect(10, request_streams=False)
                await vb.connect(10, request_streams=False)
                ta = await va.wait_for(lambda t: t.local_position is not None, 10, "pos")
                tb = await vb.wait_for(lambda t: t.local_position is not None, 10, "pos")
                assert ta.local_position.pos_ned_m == pytest.approx((1.0, 2.0, -3.0))
                assert tb.local_position.pos_ned_m == pytest.approx((10.0, 20.0, -5.0))
                await va.arm()
                assert not b.of_type("COMMAND_LONG")  # routed to a's peer only
                assert {s for s in link.systems()} == {1, 2}


@aio
async def test_two_vehicles_with_one_sysid_on_one_link_is_an_error() -> None:
    a, b = PeerCore(sysid=1), PeerCore(sysid=1)
    async with Link("udpin://127.0.0.1:0") as link:
        async with udp_peer(a, remote=link.local_address), \
                udp_peer(b, remote=link.local_address):
            async with Vehicle(link, 1, name="uav1") as v:
                with pytest.raises(VehicleError, match="two vehicles send as sysid 1") as err:
                    await v.connect(10, request_streams=False)
                    await v.wait_for(lambda t: False, 10, "the conflict to be seen")
                assert err.value.vehicle == "uav1"


@aio
async def test_one_sysid_claimed_twice_in_the_config_is_an_error() -> None:
    async with Link("udpin://127.0.0.1:0") as link, Vehicle(link, 1, name="alpha"):
        with pytest.raises(VehicleError, match=r"beta: sysid 1 .* taken by vehicle 'alpha'"):
            async with Vehicle(link, 1, name="beta"):
                pass


@aio
async def test_corrupt_frames_are_counted_not_fatal() -> None:
    core = PeerCore()
    async with Link("tcpin://127.0.0.1:0") as link:
        host, port = link.local_address
        async with tcp_client_peer(core, host, port), Vehicle(link, 1) as v:
            await v.connect(10, request_streams=False)
            good = core.tx.heartbeat_encode(2, 12, 0, 0, 0).pack(core.tx)
            bad = bytearray(good)
            bad[-1] ^= 0xFF  # CRC broken
            core.write(b"\x00garbage\x11" + bytes(bad))
            # A valid frame split byte by byte still decodes (partial frames are kept).
            frame = core.tx.local_position_ned_encode(1, 9.0, 8.0, 7.0, 0, 0, 0).pack(core.tx)
            core.heartbeats = False
            for byte in frame:
                core.write(bytes([byte]))
            await _until(lambda: link.stats().corrupt_frames >= 2, what="corrupt count")
            await v.wait_for(lambda t: t.local_position.pos_ned_m[0] == 9.0, 10, "split frame")


def test_bad_station_ids_and_keys_are_link_errors() -> None:
    with pytest.raises(LinkError, match=r"udpin://0\.0\.0\.0:1: station sysid/compid"):
        Link("udpin://0.0.0.0:1", sysid=0)
    with pytest.raises(LinkError, match="signing key is 32 bytes"):
        Link("udpin://0.0.0.0:1", signing_key=b"short")


@aio
async def test_unknown_autopilot_name_is_a_vehicle_error() -> None:
    async with Link("udpin://127.0.0.1:0") as link:
        with pytest.raises(VehicleError, match="uav: unknown autopilot 'betaflight'"):
            Vehicle(link, 1, name="uav", autopilot="betaflight")


@aio
async def test_two_vehicles_with_one_sysid_behind_one_radio_is_an_error() -> None:
    """Both vehicles' packets arrive through one serial line: told apart by their sequences."""
    a, b = PeerCore(sysid=1), PeerCore(sysid=1)
    b.pos_ned = [50.0, 0.0, -1.0]
    async with pty_peer(a) as (path, _):
        b.write = a.write  # the radio: one line, two senders
        task = asyncio.get_running_loop().create_task(b.run())
        try:
            async with Link(f"serial://{path}?baud=57600") as link, \
                    Vehicle(link, 1, name="uav1") as v:
                with pytest.raises(VehicleError, match=r"uav1: two vehicles send as sysid 1 "
                                                       r".*interleaved packet sequences"):
                    await v.connect(10, request_streams=False)
                    await v.wait_for(lambda t: False, 20, "the duplicate to show up")
        finally:
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)


@aio
async def test_one_vehicle_with_packet_loss_is_not_a_duplicate() -> None:
    core = PeerCore()
    sent = [0]
    async with pty_peer(core) as (path, _):
        write = core.write

        def lossy(data: bytes) -> None:  # drop every third packet: gaps, never backwards
            sent[0] += 1
            if sent[0] % 3:
                write(data)

        core.write = lossy
        async with Link(f"serial://{path}?baud=57600") as link, Vehicle(link, 1) as v:
            await v.connect(10, request_streams=False)
            await v.wait_for(lambda t: link.stats().packets_received > 80, 20, "traffic")
            assert v.connected and link.stats().packets_lost > 30
