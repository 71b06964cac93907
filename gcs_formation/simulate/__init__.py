"""The offline closed-loop simulator: the reference the MAVLink path must match.

``run_simulation(config, ...)`` integrates every vehicle as a double integrator (semi-implicit
Euler, optional acceleration cap and first-order acceleration lag) and the leader reference as
a state under ``FormationLaw.leader``, either with the law evaluated every step (continuous
loop) or through a sampled loop (period, latency, zero-order hold) run by the same
``FormationController`` the station uses. Trajectories come back as numpy arrays in a
:class:`SimResult`; ``docs/simulate.md`` documents the command, the API and the metrics.
"""

from gcs_formation.simulate.engine import (
    PX4_POS_GAIN,
    PX4_VEL_GAIN,
    SampledLoop,
    SimResult,
    run_simulation,
    station_run,
    station_settings,
)

__all__ = ["PX4_POS_GAIN", "PX4_VEL_GAIN", "SampledLoop", "SimResult", "run_simulation",
           "station_run", "station_settings"]
