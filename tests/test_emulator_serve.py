"""sim-bridge's serve mode: it binds its ports itself, reports them, shares one among vehicles.

A real emulator process (three vehicles, two sharing a port) and a pymavlink client writing to
the reported ports: nothing is picked by one process and bound by another.
"""

from __future__ import annotations

import os
import time

import pytest

os.environ["MAVLINK20"] = "1"

from pymavlink import mavutil

from gcs_formation.emulator import EmulatorProcess, served_urls
from sim_bridge.errors import FleetError
from sim_bridge.fleet import build_fleet


def _heard(conn, seconds: float) -> dict[int, set[str]]:
    out: dict[int, set[str]] = {}
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        m = conn.recv_match(blocking=True, timeout=0.2)
        if m is not None and m.get_type() != "BAD_DATA":
            out.setdefault(m.get_srcSystem(), set()).add(m.get_type())
    return out


def test_serve_mode_reports_its_ports_and_routes_a_shared_one_by_sysid(tmp_path) -> None:
    fleet = {"autopilot": "px4", "model": "ideal", "udp_mode": "serve", "udp_share": 2,
             "ready_after_s": 0.5, "vehicles": [{"name": "a"}, {"name": "b"}, {"name": "c"}]}
    with EmulatorProcess(fleet, workdir=tmp_path) as emu:
        assert emu.ports[0] == emu.ports[1] != emu.ports[2]
        assert served_urls(emu.ports)[2] == f"udpout://127.0.0.1:{emu.ports[2]}"
        conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{emu.ports[0]}",
                                          source_system=255, source_component=190)
        try:
            conn.mav.heartbeat_send(6, 8, 0, 0, 4)      # the vehicles answer who writes
            heard = _heard(conn, 1.5)
            assert set(heard) == {1, 2}                   # c is on its own port
            conn.mav.command_long_send(2, 1, 512, 0, 148, 0, 0, 0, 0, 0, 0)  # REQUEST_MESSAGE
            acks: dict[int, int] = {}
            end = time.monotonic() + 2.0
            while time.monotonic() < end:
                m = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.2)
                if m is not None and m.command == 512:
                    acks[m.get_srcSystem()] = m.result
            assert acks == {2: 0}                         # only the vehicle it named
        finally:
            conn.close()


def test_sysids_repeat_only_across_ports() -> None:
    ok = build_fleet({"udp_mode": "serve", "udp_share": 2,
                      "vehicles": [{"sysid": 1}, {"sysid": 2}, {"sysid": 1}]})
    assert [v.share_group for v in ok.vehicles] == [0, 0, 1]
    with pytest.raises(FleetError, match="duplicate sysids on shared port 0"):
        build_fleet({"udp_mode": "serve", "udp_share": 2,
                     "vehicles": [{"sysid": 1}, {"sysid": 1}]})
    with pytest.raises(FleetError, match="udp_share needs udp_mode: serve"):
        build_fleet({"udp_share": 2})
    with pytest.raises(FleetError, match="duplicate sysids"):
        build_fleet({"vehicles": [{"sysid": 1}, {"sysid": 1}]})
