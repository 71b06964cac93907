"""Metrics from hand-made trajectories whose every figure can be worked out on paper."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from gcs_formation.report.metrics import METRIC_KEYS, Trajectory, compute_metrics, series


def _line(times: np.ndarray, n: int = 2, spacing: float = 1.0) -> Trajectory:
    """Leader reference moving along x at 1 m/s to x = 10, vehicles exactly in their slots
    (offsets spacing·i along y)."""
    xd = np.zeros((times.size, 3))
    xd[:, 0] = np.minimum(times, 10.0)
    offsets = np.array([[0.0, spacing * i, 0.0] for i in range(n)])
    x = xd[:, None, :] + offsets[None]
    return Trajectory(times_s=times, positions_m=x, leader_pos_m=xd)


OFFSETS2 = np.array([[0.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
TARGET = np.array([10.0, 0.0, 0.0])


def test_keys_and_perfect_formation() -> None:
    t = np.arange(0.0, 20.0 + 1e-9, 0.01)
    m = compute_metrics(_line(t), offsets_m=OFFSETS2, target_m=TARGET)
    assert tuple(m) == METRIC_KEYS
    # Enters 0.1 m of the target at x = 9.9 m, t = 9.9 s and stays.
    assert m["arrival_time_s"] == pytest.approx(9.9, abs=0.011)
    assert m["settled_time_s"] == pytest.approx(9.9, abs=0.011)
    assert m["post_avoidance_error_mean_m"] == 0.0      # no obstacles: whole record
    assert m["final_error_max_m"] == 0.0 and m["max_deformation_m"] == 0.0
    assert m["min_obstacle_clearance_m"] is None
    assert m["min_separation_m"] == pytest.approx(1.0)
    assert m["collisions"] == 0
    assert m["peak_accel_mps2"] is None and m["loop_closure_fraction"] is None
    assert m["peak_speed_mps"] == pytest.approx(1.0, abs=0.06)  # finite differences


def test_arrival_requires_staying_and_none_if_not_there_at_the_end() -> None:
    t = np.arange(0.0, 10.0, 0.5)
    traj = _line(t)
    xd = traj.leader_pos_m.copy()
    xd[:, 0] = 10.0
    xd[8, 0] = 9.0  # leaves the 0.1 m ball at t = 4 s, back at 4.5 s
    x = xd[:, None, :] + OFFSETS2[None]
    m = compute_metrics(Trajectory(times_s=t, positions_m=x, leader_pos_m=xd),
                        offsets_m=OFFSETS2, target_m=TARGET)
    assert m["arrival_time_s"] == 4.5 and m["settled_time_s"] == 4.5
    m = compute_metrics(traj, offsets_m=OFFSETS2, target_m=TARGET)  # ends at x = 9.5
    assert m["arrival_time_s"] is None and m["settled_time_s"] is None


def test_post_avoidance_window_starts_after_the_last_sample_in_influence() -> None:
    t = np.arange(0.0, 10.0, 1.0)
    traj = _line(t, n=1)
    x = traj.positions_m.copy()
    x[:, 0, 1] = np.where(t <= 3.0, 0.5, 0.0)     # error 0.5 m until t = 3 s
    x[7:, 0, 1] = 0.2                             # then 0 for t = 4..6, 0.2 for t = 7..9
    obst = np.array([[3.0, 2.0, 0.0]])            # within 2 m (d_o) only at t = 2, 3 s
    traj = Trajectory(times_s=t, positions_m=x, leader_pos_m=traj.leader_pos_m)
    m = compute_metrics(traj, offsets_m=np.zeros((1, 3)), target_m=TARGET,
                        obstacle_centers_m=obst, influence_m=2.0)
    clear = series(traj, offsets_m=np.zeros((1, 3)), target_m=TARGET,
                   obstacle_centers_m=obst).clearance_m
    assert clear is not None
    last_in = int(np.flatnonzero(clear[:, 0] < 2.0)[-1])
    assert last_in == 3
    after = np.arange(last_in + 1, t.size)
    expected = np.abs(x[after, 0, 1]).mean()
    assert m["post_avoidance_error_mean_m"] == pytest.approx(expected)
    assert m["max_deformation_m"] == pytest.approx(0.5)
    assert m["min_obstacle_clearance_m"] == pytest.approx(clear.min())
    # Still in the influence range at the end: undefined.
    obst_end = np.array([[9.0, 1.0, 0.0]])
    m = compute_metrics(traj, offsets_m=np.zeros((1, 3)), target_m=TARGET,
                        obstacle_centers_m=obst_end, influence_m=2.0)
    assert m["post_avoidance_error_mean_m"] is None


def test_time_weighted_mean_for_irregular_samples() -> None:
    t = np.array([0.0, 1.0, 1.1, 1.2, 5.0])
    x = np.zeros((5, 1, 3))
    x[:, 0, 1] = [1.0, 0.0, 0.0, 0.0, 0.0]  # error 1 m for the first second of five
    traj = Trajectory(times_s=t, positions_m=x, leader_pos_m=np.zeros((5, 3)))
    m = compute_metrics(traj, offsets_m=np.zeros((1, 3)), target_m=np.zeros(3))
    # weights: 1.0, 0.1, 0.1, 3.8 and the median 0.55 for the last sample
    assert m["post_avoidance_error_mean_m"] == pytest.approx(1.0 / 5.55)


def test_collisions_count_pairs_and_obstacle_intrusions_once() -> None:
    t = np.arange(0.0, 3.0, 1.0)
    x = np.zeros((3, 3, 3))
    x[:, 1, 0] = [1.0, 0.1, 0.1]   # vehicles 0 and 1: 0.1 m apart twice -> one pair
    x[:, 2, 0] = [5.0, 5.0, 5.0]
    obst = np.array([[5.0, 0.0, 0.0], [20.0, 0.0, 0.0]])
    radii = np.array([0.5, 1.0])   # vehicle 2 sits inside obstacle 0
    traj = Trajectory(times_s=t, positions_m=x, leader_pos_m=np.zeros((3, 3)),
                      accels_mps2=np.ones((3, 3, 3)),
                      loop_closure=np.array([True, False, False]))
    m = compute_metrics(traj, offsets_m=np.zeros((3, 3)), target_m=np.zeros(3),
                        obstacle_centers_m=obst, obstacle_radii_m=radii,
                        collision_distance_m=0.2)
    assert m["collisions"] == 2
    assert m["min_separation_m"] == pytest.approx(0.1)
    assert m["min_obstacle_clearance_m"] == pytest.approx(-0.5)
    assert m["peak_accel_mps2"] == pytest.approx(np.sqrt(3))
    assert m["peak_accel_after_1s_mps2"] == pytest.approx(np.sqrt(3))
    assert m["loop_closure_fraction"] == pytest.approx(1 / 3)


def test_peak_accel_after_1s_ignores_the_start() -> None:
    t = np.arange(0.0, 3.0, 0.5)
    a = np.zeros((t.size, 1, 3))
    a[0, 0, 0] = 30.0
    a[3, 0, 1] = 4.0
    traj = Trajectory(times_s=t, positions_m=np.zeros((t.size, 1, 3)),
                      leader_pos_m=np.zeros((t.size, 3)), accels_mps2=a,
                      velocities_mps=np.zeros((t.size, 1, 3)))
    m = compute_metrics(traj, offsets_m=np.zeros((1, 3)), target_m=np.zeros(3))
    assert m["peak_accel_mps2"] == 30.0 and m["peak_accel_after_1s_mps2"] == 4.0
    assert m["peak_speed_mps"] == 0.0


def test_shapes_are_checked() -> None:
    with pytest.raises(ValueError, match=r"positions_m: expected shape \(4, n, 3\)"):
        Trajectory(times_s=np.zeros(4), positions_m=np.zeros((3, 2, 3)),
                   leader_pos_m=np.zeros((4, 3)))


def test_plot_writes_a_png(tmp_path: Path) -> None:
    from gcs_formation.report.plot import plot_flight

    t = np.arange(0.0, 12.0, 0.1)
    out = plot_flight(_line(t), tmp_path / "p.png", offsets_m=OFFSETS2, target_m=TARGET,
                      obstacle_centers_m=np.array([[5.0, 3.0, 0.0]]),
                      obstacle_radii_m=np.array([0.5]), influence_m=2.0, title="line")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_time_and_vehicles_inside_the_obstacle_margin() -> None:
    """Two vehicles along y = 0 and y = 1 pass a sphere of radius 0.5 at (5, -0.8, 0): the
    first comes within 0.3 m of its surface (x from 5 − 0.4 to 5 + 0.4 at 1 m/s inside a
    0.4 m margin: |(x−5, 0.8)| − 0.5 < 0.4 ⇔ |x−5| < 0.4123), the second never."""
    t = np.arange(0.0, 20.0 + 1e-9, 0.001)
    traj = _line(t)
    c, r = np.array([[5.0, -0.8, 0.0]]), np.array([0.5])
    m = compute_metrics(traj, offsets_m=OFFSETS2, target_m=TARGET, obstacle_centers_m=c,
                        obstacle_radii_m=r, obstacle_margin_m=0.4)
    assert m["min_obstacle_clearance_m"] == pytest.approx(0.3)
    assert m["inside_margin_s"] == pytest.approx(2 * np.sqrt(0.9**2 - 0.8**2), abs=0.003)
    assert m["inside_margin_vehicles"] == 1
    # Default margin: the collision distance (0.2 m): never inside.
    m = compute_metrics(traj, offsets_m=OFFSETS2, target_m=TARGET, obstacle_centers_m=c,
                        obstacle_radii_m=r)
    assert m["inside_margin_s"] == 0.0 and m["inside_margin_vehicles"] == 0
    # No obstacles: undefined.
    m = compute_metrics(traj, offsets_m=OFFSETS2, target_m=TARGET)
    assert m["inside_margin_s"] is None and m["inside_margin_vehicles"] is None
