"""The paper's formation control law, as pure numpy (no I/O, no clock, no global state).

Arrays are (n, 3) float64 ENU relative to the formation origin, SI units. Build a
``FormationLaw`` once per flight; call ``leader`` for the leader reference's acceleration (the
caller integrates the reference) and ``vehicles`` for every vehicle's acceleration command.
See docs/control.md for every gain, switch and formula.
"""

from __future__ import annotations

from . import topology
from .consensus import LaplacianOperator, consensus_term, laplacian, tracking_term
from .forces import (
    OBSTACLE_MIN_DISTANCE_M,
    VEHICLE_MIN_DISTANCE_M,
    Obstacles,
    damping,
    formation_attraction,
    formation_potential,
    obstacle_potential,
    obstacle_repulsion,
    target_attraction,
    target_potential,
    vehicle_repulsion,
    vehicle_repulsion_magnitude,
    vehicle_repulsion_potential,
)
from .gains import PAPER_ETA, PAPER_GAINS, ControlInputError, Gains, Switches
from .law import FormationLaw
from .leader import LeaderOutput, leader_accel, loop_closure
from .sal import sal, sal_slope
from .topology import adjacency, pinning

__all__ = [
    "OBSTACLE_MIN_DISTANCE_M",
    "PAPER_ETA",
    "PAPER_GAINS",
    "VEHICLE_MIN_DISTANCE_M",
    "ControlInputError",
    "FormationLaw",
    "Gains",
    "LaplacianOperator",
    "LeaderOutput",
    "Obstacles",
    "Switches",
    "adjacency",
    "consensus_term",
    "damping",
    "formation_attraction",
    "formation_potential",
    "laplacian",
    "leader_accel",
    "loop_closure",
    "obstacle_potential",
    "obstacle_repulsion",
    "pinning",
    "sal",
    "sal_slope",
    "target_attraction",
    "target_potential",
    "topology",
    "tracking_term",
    "vehicle_repulsion",
    "vehicle_repulsion_magnitude",
    "vehicle_repulsion_potential",
]
