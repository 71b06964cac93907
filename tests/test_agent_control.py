"""The agent's controller (distributed mode): the same tick as the station's, with the leader
reference taken from the reference agent and the neighbours' rows from their own models."""

from __future__ import annotations

import itertools
from typing import Any

import numpy as np
from test_controller import ALL, OFFSETS, make_law

from gcs_formation.agent.control import AgentController, Sample, brake
from gcs_formation.control.controller import FormationController, LoopSettings

SETTINGS = LoopSettings(period_s=0.02, setpoint_form="pos_vel_accel", law_input="model",
                        accel_limit_mps2=5.0, hold_decel_mps2=1.0)


def fly_pair(until_s: float, ref_until_s: float | None = None):
    """A central controller and a follower agent (vehicle 1) fed the central reference as the
    reference agent would publish it (each tick, until ``ref_until_s``)."""
    law = make_law()
    central = FormationController(law, leader_start_m=np.zeros(3), settings=SETTINGS)
    box: dict[str, Any] = {"ref": None, "now": 0.0}

    def reference():
        s = box["ref"]   # stale after 0.5 s, as an agent's stale_after_s
        return s, s is not None and box["now"] - s.t_s <= 0.5

    agent = AgentController(law, leader_start_m=np.zeros(3), settings=SETTINGS, seed=0, own=1,
                            reference=reference)
    central.resume()
    agent.resume()
    t = 0.0
    out = []
    while t <= until_s + 1e-9:
        xd, vd = central.leader_state
        x, v = xd + OFFSETS, np.repeat(vd[None], 5, axis=0)
        c = central.tick(t, x, v, np.zeros(5), ALL)
        if ref_until_s is None or t <= ref_until_s:
            box["ref"] = Sample(c.leader_pos_m, c.leader_vel_mps, c.leader_accel_mps2, t)
        box["now"] = t
        a = agent.tick(t, x, v, np.zeros(5), ALL)
        out.append((t, c, a, agent.following))
        t = round(t + 0.02, 9)
    return out


def test_follower_flies_the_published_reference_and_the_same_row():
    ticks = fly_pair(3.0)
    for _, c, a, following in ticks[1:]:
        assert following
        np.testing.assert_allclose(a.leader_pos_m, c.leader_pos_m, atol=1e-9)
    _, c, a, _ = ticks[-1]
    # The reference moved, and the follower's own row is the central station's row.
    assert np.linalg.norm(c.leader_pos_m) > 0.1
    np.testing.assert_allclose(a.accel_mps2[1], c.accel_mps2[1], atol=1e-6)
    np.testing.assert_allclose(a.pos_m[1], c.pos_m[1], atol=1e-6)


def test_stale_reference_is_braked_to_rest_from_its_last_copy():
    ticks = fly_pair(8.0, ref_until_s=2.0)
    _t_last, c_last, _, _ = [k for k in ticks if k[0] <= 2.0][-1]
    speed0 = float(np.linalg.norm(c_last.leader_vel_mps))
    assert speed0 > 0.05
    late = [k for k in ticks if k[0] > 2.5 + 1e-9]
    assert not any(k[3] for k in late)
    speeds = [float(np.linalg.norm(k[2].leader_vel_mps)) for k in late]
    assert all(s2 <= s1 + 1e-12 for s1, s2 in itertools.pairwise(speeds))
    assert speeds[-1] == 0.0
    # It stops where braking at hold_decel_mps2 from the last copy it followed stops.
    last = [k for k in ticks if k[3]][-1][2]
    x_stop, _, _ = brake(last.leader_pos_m, last.leader_vel_mps, 1.0, 100.0)
    np.testing.assert_allclose(late[-1][2].leader_pos_m, x_stop, atol=1e-9)


def test_neighbour_rows_use_their_published_models():
    law = make_law()
    pub = {j: (OFFSETS[j] + 0.3, np.array([0.1, 0.0, 0.0])) for j in range(5)}
    agent = AgentController(law, leader_start_m=np.zeros(3), settings=SETTINGS, seed=0, own=0,
                            neighbour_law=lambda j, now: pub[j])
    plain = FormationController(law, leader_start_m=np.zeros(3), settings=SETTINGS)
    x, v = OFFSETS.copy(), np.zeros((5, 3))
    a = agent.tick(0.0, x, v, np.zeros(5), ALL)
    p = plain.tick(0.0, x, v, np.zeros(5), ALL)
    # Vehicle 0 (its own) sees its neighbours where they say their models are: its command
    # differs from the one computed on the measurements.
    assert np.linalg.norm(a.accel_mps2[0] - p.accel_mps2[0]) > 1e-3
    own = agent.own_model()
    assert own is not None
    np.testing.assert_allclose(own[0], a.pos_m[0] - 0.0 * own[1], atol=0.02)
