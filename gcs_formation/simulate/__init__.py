"""The offline closed-loop simulator: the reference the MAVLink path must match.

``run_simulation(config, ...)`` integrates every vehicle as a double integrator (semi-implicit
Euler, optional acceleration cap and first-order acceleration lag) or an autopilot's fitted
model, and the leader reference as a state under ``FormationLaw.leader``, either with the law
evaluated every step (continuous loop) or through a sampled loop (period, latency, zero-order
hold) run by the same ``FormationController`` the station uses; trajectories come back as
numpy arrays in a :class:`SimResult`. It owns the integrator and the plant models, and may
import ``gcs_formation.config``, ``control``, ``report`` and ``errors`` (never the station or
MAVLink). Its modules: ``engine`` (``run_simulation``, ``station_run``: setup and the step
loops), ``sampled`` (``SampledLoop`` and its controller), ``plant`` (the vehicle models),
``result`` (``SimResult``: trajectories, metrics, report), ``compare`` (offline against a
flight's report) and ``traps`` (the generated trap families). ``docs/simulate.md`` documents
the command, the API and the metrics.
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
