"""Each vehicle flies its own autopilot's profile (issue 7): the acceleration its own guidance
can follow (ArduPilot GUIDED: WPNAV_ACCEL) and its drag feed-forward, also in a mixed fleet."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from gcs_formation.config import load_config
from gcs_formation.control.controller import FormationController, LoopSettings
from gcs_formation.control.tuning import (
    GUIDANCE_ACCEL_SHARE,
    LOOP_PROFILES,
    gains_for_config,
    loop_settings,
)
from gcs_formation.errors import SafetyError
from gcs_formation.station.core import station_settings

CHEVRON = Path(__file__).resolve().parents[1] / "vehicles" / "chevron.yaml"


def _chevron(autopilots: list[str], accel: float | None = 3.0):
    cfg = load_config(CHEVRON)
    vehicles = tuple(dataclasses.replace(v, autopilot=ap)
                     for v, ap in zip(cfg.vehicles, autopilots, strict=True))
    return dataclasses.replace(cfg, vehicles=vehicles,
                               limits=dataclasses.replace(cfg.limits, accel_mps2=accel))


def test_ardupilot_models_stay_within_guided_acceleration():
    ap = GUIDANCE_ACCEL_SHARE * LOOP_PROFILES["ardupilot"]["guidance_accel_mps2"]
    assert ap == pytest.approx(2.25)  # 90 % of WPNAV_ACCEL's default
    s = station_settings(_chevron(["ardupilot"] * 5, accel=3.0))
    assert s.accel_limit_mps2 == pytest.approx(ap) and s.vehicle_accel_limit_mps2 is None
    # A tighter file cap wins; PX4 keeps the file's.
    assert station_settings(_chevron(["ardupilot"] * 5, accel=1.5)).accel_limit_mps2 == 1.5
    assert station_settings(_chevron(["px4"] * 5, accel=3.0)).accel_limit_mps2 == 3.0


def test_a_mixed_fleet_gets_each_autopilots_drag_and_cap():
    cfg = _chevron(["px4", "px4", "px4", "ardupilot", "ardupilot"])
    s = station_settings(cfg)
    assert s.setpoint_form == "pos_vel_accel" and s.law_input == "model"
    assert s.accel_limit_mps2 == 3.0
    ap_cap = GUIDANCE_ACCEL_SHARE * LOOP_PROFILES["ardupilot"]["guidance_accel_mps2"]
    assert s.vehicle_accel_limit_mps2 == (3.0, 3.0, 3.0, ap_cap, ap_cap)
    px4_drag = LOOP_PROFILES["px4"]["drag_ff_per_s"]
    assert s.drag_ff_per_s == (px4_drag,) * 3 + (0.0, 0.0)


def test_the_controller_applies_per_vehicle_caps_and_drag():
    cfg = _chevron(["px4", "px4", "px4", "ardupilot", "ardupilot"])
    settings = station_settings(cfg)
    law = cfg.law(gains=gains_for_config(cfg, settings))
    ctl = FormationController(law, leader_start_m=cfg.leader_start_m, settings=settings)
    # Every vehicle 6 m south of its slot and flying north at 1 m/s: a saturated command.
    slots = cfg.leader_start_m + cfg.offsets_m
    pos = slots - np.array([0.0, 6.0, 0.0])
    vel = np.tile([0.0, 1.0, 0.0], (5, 1))
    sp = ctl.tick(0.0, pos, vel, np.zeros(5), np.ones(5, dtype=bool))
    sp = ctl.tick(0.02, pos, vel, np.zeros(5), np.ones(5, dtype=bool))
    norm = np.linalg.norm(sp.accel_mps2, axis=1)
    ap_cap = GUIDANCE_ACCEL_SHARE * LOOP_PROFILES["ardupilot"]["guidance_accel_mps2"]
    assert np.all(norm[3:] <= ap_cap + 1e-9) and np.all(norm[3:] > ap_cap - 1e-6)
    # PX4 rows: capped at the file's 3 m/s^2 after the drag feed-forward was added.
    assert np.all(norm[:3] <= 3.0 + 1e-9) and np.all(norm[:3] > ap_cap)


def test_per_vehicle_settings_are_checked():
    law = load_config(CHEVRON).law()
    bad = LoopSettings(drag_ff_per_s=(1.0, 0.0))
    with pytest.raises(SafetyError, match="drag_ff_per_s: expected 5 values"):
        FormationController(law, leader_start_m=np.zeros(3), settings=bad)
    with pytest.raises(SafetyError, match=r"drag_ff_per_s\[1\]"):
        LoopSettings(drag_ff_per_s=(1.0, -1.0))
    with pytest.raises(SafetyError, match=r"vehicle_accel_limit_mps2\[0\]"):
        LoopSettings(vehicle_accel_limit_mps2=(0.0,))
    with pytest.raises(SafetyError, match="guidance_accel_mps2: expected 5 values"):
        loop_settings(load_config(CHEVRON), ["ardupilot"] * 5, guidance_accel_mps2=[1.0])


def test_the_guidance_limit_read_from_each_vehicle_sets_its_cap():
    """A vehicle tuned softer than ArduPilot's default (WPNAV_ACCEL 100 cm/s^2) gets 0.9 m/s^2;
    one whose read failed (None) keeps the default's 2.25; PX4 has none of its own."""
    cfg = _chevron(["ardupilot", "ardupilot", "px4", "px4", "px4"])
    s = station_settings(cfg, [1.0, None, None, None, None])
    assert s.vehicle_accel_limit_mps2 == pytest.approx((0.9, 2.25, 3.0, 3.0, 3.0))
    same = station_settings(_chevron(["ardupilot"] * 5), [1.0] * 5)
    assert same.accel_limit_mps2 == pytest.approx(0.9) and same.vehicle_accel_limit_mps2 is None
    with pytest.raises(SafetyError, match="autopilot"):
        loop_settings(load_config(CHEVRON), ["px4", "inav"])
