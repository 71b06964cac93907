"""PNG plots of a formation flight (matplotlib, Agg backend).

Kept apart from the maths: nothing in control/, simulate/ or metrics.py imports this module,
so the simulator and the station run without a display or matplotlib's import cost.

One figure, three panels: 3D trajectories with the obstacles and their influence spheres;
formation error |x_i − x_d − δ_i| against time (log scale); obstacle clearance (to the surface)
and minimum vehicle separation (centre to centre) against time.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np

from gcs_formation.report.metrics import Trajectory, series

__all__ = ["plot_flight", "plot_result"]

#: Curves are drawn from at most this many samples (decimated), which keeps the PNG fast.
MAX_PLOT_SAMPLES = 4000


def _sphere(ax: Any, center: np.ndarray, radius: float, **style: Any) -> None:
    u, v = np.mgrid[0:2 * np.pi:24j, 0:np.pi:12j]
    ax.plot_wireframe(center[0] + radius * np.cos(u) * np.sin(v),
                      center[1] + radius * np.sin(u) * np.sin(v),
                      center[2] + radius * np.cos(v), **style)


def plot_flight(traj: Trajectory, path: str | Path, *, offsets_m: np.ndarray,
                target_m: np.ndarray, obstacle_centers_m: np.ndarray | None = None,
                obstacle_radii_m: np.ndarray | None = None, influence_m: float | None = None,
                names: tuple[str, ...] | None = None, title: str = "",
                collision_distance_m: float | None = None) -> Path:
    """Draw ``traj`` (any source: simulator or telemetry) into the PNG at ``path``."""
    step = max(1, traj.times_s.size // MAX_PLOT_SAMPLES)
    idx = np.r_[np.arange(0, traj.times_s.size, step), traj.times_s.size - 1]
    sub = Trajectory(times_s=traj.times_s[idx], positions_m=traj.positions_m[idx],
                     leader_pos_m=traj.leader_pos_m[idx])
    s = series(sub, offsets_m=offsets_m, target_m=target_m,
               obstacle_centers_m=obstacle_centers_m, obstacle_radii_m=obstacle_radii_m)
    t = s.times_s - s.times_s[0]
    x = sub.positions_m
    n = x.shape[1]
    names = names or tuple(f"vehicle {i}" for i in range(n))
    colors = plt.get_cmap("tab10")(np.arange(n) % 10)

    fig = plt.figure(figsize=(17, 5.8))
    grid = fig.add_gridspec(1, 3, width_ratios=(1.25, 1.0, 1.0), wspace=0.28)
    ax3 = fig.add_subplot(grid[0, 0], projection="3d")
    for i in range(n):
        ax3.plot(x[:, i, 0], x[:, i, 1], x[:, i, 2], color=colors[i], lw=1.0, label=names[i])
    ax3.plot(sub.leader_pos_m[:, 0], sub.leader_pos_m[:, 1], sub.leader_pos_m[:, 2], "k--",
             lw=0.8, label="leader reference")
    ax3.scatter(*np.asarray(target_m), marker="*", s=120, color="gold", edgecolor="k",
                label="target")
    if obstacle_centers_m is not None and len(obstacle_centers_m):
        radii = (np.zeros(len(obstacle_centers_m)) if obstacle_radii_m is None
                 else obstacle_radii_m)
        for c, r in zip(obstacle_centers_m, radii, strict=True):
            ax3.scatter(*c, color="red", s=25)
            if r > 0:
                _sphere(ax3, c, float(r), color="red", lw=0.5, alpha=0.6)
            if influence_m:
                _sphere(ax3, c, float(r) + influence_m, color="grey", lw=0.3, alpha=0.25)
    ax3.set_xlabel("x east (m)")
    ax3.set_ylabel("y north (m)")
    ax3.set_zlabel("z up (m)", labelpad=8)
    ax3.tick_params(axis="z", pad=4)
    ax3.set_aspect("equal")  # obstacles look like spheres, distances read true
    ax3.set_title("trajectories (grey: obstacle influence)")
    ax3.legend(fontsize=7, loc="upper left")

    ax = fig.add_subplot(grid[0, 1])
    floor = 1e-7
    for i in range(n):
        ax.semilogy(t, np.maximum(s.formation_error_m[:, i], floor), color=colors[i], lw=0.8,
                    label=names[i])
    ax.set_xlabel("time (s)")
    ax.set_ylabel("|x_i − x_d − δ_i| (m)")
    ax.set_title("formation error")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)

    ax = fig.add_subplot(grid[0, 2])
    if s.clearance_m is not None:
        ax.plot(t, s.clearance_m.min(axis=1), color="tab:red", lw=1.0,
                label="min obstacle clearance")
        if influence_m:
            ax.axhline(influence_m, color="tab:red", ls=":", lw=0.8, label="influence d_o")
    if s.separation_m is not None:
        ax.plot(t, s.separation_m, color="tab:blue", lw=1.0, label="min vehicle separation")
    if collision_distance_m:
        ax.axhline(collision_distance_m, color="tab:blue", ls=":", lw=0.8,
                   label="collision distance")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("distance (m)")
    ax.set_ylim(bottom=0.0)
    ax.set_title("clearance and separation")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)

    if title:
        fig.suptitle(title)
    fig.subplots_adjust(left=0.02, right=0.98, bottom=0.1, top=0.88)
    out = Path(path)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def plot_result(result: Any, path: str | Path) -> Path:
    """Plot a :class:`gcs_formation.simulate.SimResult`."""
    settings = result.settings
    loop = ("continuous" if settings.get("loop") == "continuous"
            else f"sampled T={settings.get('loop_period_s')} s L={settings.get('latency_s')} s")
    title = f"variant {result.variant}, dt={settings.get('dt_s')} s, {loop}"
    return plot_flight(result.trajectory(), path, offsets_m=result.offsets_m,
                       target_m=result.target_m, obstacle_centers_m=result.obstacle_centers_m,
                       obstacle_radii_m=result.obstacle_radii_m, influence_m=result.influence_m,
                       names=result.names, title=title,
                       collision_distance_m=result.collision_distance_m)
