"""Parameter values at boot (fleet ``params``, sim_bridge's PX4_PARAM_<NAME>) and the PX4
personality's horizontal gains (MPC_XY_P, MPC_XY_VEL_P/I/D_ACC) flying the response model, as
benchmarks/sitl_flight.py gives the emulator the gains of vehicles/px4-sih.params."""

from __future__ import annotations

import time

import pytest
import yaml

from sim_bridge.errors import FleetError
from sim_bridge.fleet import build_fleet
from tests.emulator_process import Client, mavlink, running_sim_bridge

ARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
POS_ONLY = 0x0DF8
OFFBOARD = 6
REAL32 = mavlink.MAV_PARAM_TYPE_REAL32


def read_param(c: Client, name: str) -> float:
    c.mav.param_request_read_send(c.target, 1, name.encode(), -1)
    return c.recv("PARAM_VALUE", 5, lambda m: m.param_id == name).param_value


def hold_then_step(clients: list[Client], wall_s: float, north_m: float) -> None:
    end = time.monotonic() + wall_s
    while time.monotonic() < end:
        for c in clients:
            c.setpoint(type_mask=POS_ONLY, pos=(north_m, 0.0, -3.0))
            c.pump(0.02)


def test_boot_params_set_the_table_and_stiffer_gains_close_a_step_faster(tmp_path) -> None:
    fleet = tmp_path / "fleet.yaml"
    fleet.write_text(yaml.safe_dump({
        "autopilot": "px4", "ready_after_s": 0.5, "params": {"MIS_TAKEOFF_ALT": 4.0},
        "vehicles": [{}, {"params": {"MPC_XY_P": 2.0, "MPC_XY_VEL_P_ACC": 3.0}}]}))
    with running_sim_bridge("--fleet", str(fleet), vehicles=None, count=2,
                            speedup=2) as sb:
        cs = [Client(sb.url(i), target=i + 1) for i in range(2)]
        for c in cs:
            c.wait_armable(30)
        # Top level for both; the vehicle's own on top; the rest are the model's values.
        assert [read_param(c, "MIS_TAKEOFF_ALT") for c in cs] == [4.0, 4.0]
        assert read_param(cs[0], "MPC_XY_P") == pytest.approx(0.95)
        assert read_param(cs[0], "MPC_XY_VEL_P_ACC") == pytest.approx(1.8)
        assert read_param(cs[1], "MPC_XY_P") == pytest.approx(2.0)
        assert read_param(cs[1], "MPC_XY_VEL_P_ACC") == pytest.approx(3.0)
        for c in cs:
            assert c.command(ARM, 1) == mavlink.MAV_RESULT_ACCEPTED
        hold_then_step(cs, 0.3, 0.0)
        for c in cs:
            assert c.set_mode_px4(OFFBOARD) == mavlink.MAV_RESULT_ACCEPTED
        hold_then_step(cs, 4.0, 0.0)     # 8 sim s: both hover at 3 m over home
        for c in cs:
            c.latest.pop("LOCAL_POSITION_NED", None)
        hold_then_step(cs, 0.6, 3.0)     # 1.2 sim s into a 3 m step north
        x = [c.recv("LOCAL_POSITION_NED", 5).x for c in cs]
        assert x[1] > 1.3 * x[0] > 0.0, x
        # PARAM_SET takes the gain like any parameter (and _apply_gains flies it).
        cs[0].mav.param_set_send(1, 1, b"MPC_XY_P", 2.0, REAL32)
        assert cs[0].recv("PARAM_VALUE", 5, lambda m: m.param_id == "MPC_XY_P"
                          ).param_value == pytest.approx(2.0)


@pytest.mark.parametrize(("cfg", "where"), [
    ({"params": {"WPNAV_ACCEL": 250}}, "params.WPNAV_ACCEL: px4 has no parameter"),
    ({"vehicles": [{"params": {"MPC_XY_P": "stiff"}}]},
     "vehicles[0].params.MPC_XY_P: expected a number"),
    ({"vehicles": [{"params": [1, 2]}]}, "vehicles[0].params: expected a mapping"),
    ({"vehicles": [{"autopilot": "ardupilot", "params": {"MPC_XY_P": 2.0}}]},
     "vehicles[0].params.MPC_XY_P: ardupilot has no parameter"),
])
def test_a_bad_boot_param_is_named(cfg: dict, where: str) -> None:
    with pytest.raises(FleetError) as exc:
        build_fleet(cfg, file="f.yaml")
    assert f"f.yaml: {where}" in str(exc.value)
