"""The offline plant models, against responses worked out by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gcs_formation.simulate.plant import PLANTS, Plant, PlantModel

DT = 0.001


def _fly(model: PlantModel, seconds: float, *, a_sp: np.ndarray, vel_sp: np.ndarray | None = None,
         pos_sp: np.ndarray | None = None, limit: float | None = None,
         lag_s: float = 0.0) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    plant = Plant(model, n=1, dt=DT, lag_s=lag_s, accel_limit_mps2=limit)
    x, v = np.zeros((1, 3)), np.zeros((1, 3))
    demands = []
    for _ in range(round(seconds / DT)):
        d = plant.cap(plant.command(a_sp[None], v, x,
                                    None if vel_sp is None else vel_sp[None],
                                    None if pos_sp is None else pos_sp[None]))
        demands.append(d.copy())
        plant.step(d, x, v)
    return x, v, demands


def test_px4_acceleration_only_reaches_the_drag_terminal_speed() -> None:
    """PX4 SIH in acceleration-only offboard has no velocity feedback: 1 m/s² against the
    fitted drag gives a terminal speed g·a/k (plus the trim disturbance on z)."""
    m = PLANTS["px4"]
    _, v, _ = _fly(m, 30.0, a_sp=np.array([1.0, 0.0, 0.0]))
    terminal = (m.plant_gain * 1.0 + m.disturbance_mps2[0]) / m.drag_per_s
    assert v[0, 0] == pytest.approx(terminal, rel=1e-6)
    assert v[0, 2] == pytest.approx(m.disturbance_mps2[2] / m.drag_per_s, rel=1e-4)


def test_velocity_integrator_removes_the_drag_error() -> None:
    """With a velocity setpoint the cascade's integrator carries the drag: the speed settles on
    the setpoint, not short of it."""
    # ArduPilot's larger I gain settles within seconds; PX4's 0.4 takes tens of seconds.
    for name, seconds in (("px4", 60.0), ("ardupilot", 15.0)):
        _, v, _ = _fly(PLANTS[name], seconds, a_sp=np.zeros(3),
                       vel_sp=np.array([0.0, 1.0, 0.0]))
        assert v[0, 1] == pytest.approx(1.0, abs=2e-3), name


def test_two_first_order_stages_and_gain() -> None:
    """A step demand through the delay and lag stages: the exact discrete cascade."""
    m = PlantModel(name="t", delay_s=0.1, lag_s=0.05, plant_gain=0.5)
    steps = 200
    _, v, _ = _fly(m, steps * DT, a_sp=np.array([2.0, 0.0, 0.0]))
    g1, g2 = -math.expm1(-DT / 0.1), -math.expm1(-DT / 0.05)
    s1 = s2 = vx = 0.0
    for _ in range(steps):
        s1 += (2.0 - s1) * g1
        s2 += (s1 - s2) * g2
        vx += 0.5 * s2 * DT
    assert v[0, 0] == pytest.approx(vx, rel=1e-12)


def test_position_cascade_and_cap() -> None:
    """Ideal plant, position setpoint 1 m away: the demand is K_v·K_p·e at first, capped."""
    m = PLANTS["ideal"]
    _, _, d = _fly(m, 0.002, a_sp=np.zeros(3), vel_sp=np.zeros(3),
                   pos_sp=np.array([1.0, 0.0, 0.0]))
    assert d[0][0, 0] == pytest.approx(m.vel_p[0] * m.pos_p[0])
    _, _, d = _fly(m, 0.002, a_sp=np.zeros(3), vel_sp=np.zeros(3),
                   pos_sp=np.array([10.0, 0.0, 0.0]), limit=5.0)
    assert np.linalg.norm(d[0]) == pytest.approx(5.0)
    x, v, _ = _fly(m, 30.0, a_sp=np.zeros(3), vel_sp=np.zeros(3),
                   pos_sp=np.array([1.0, 0.0, 0.0]))
    assert x[0, 0] == pytest.approx(1.0, abs=1e-3) and abs(v[0, 0]) < 1e-3
