"""sim_bridge: a MAVLink-speaking multicopter emulator with PX4 and ArduPilot personalities.

It owns everything of the emulated vehicles: the ``sim-bridge`` command and fleet file (``cli``,
``fleet``), the process loop and endpoints (``server``, ``link``, ``rxfast``), one vehicle's
messages and streams (``vehicle``, ``telemetry``), the personalities (``autopilot/``), the
airframe (``plant``; the pure physics in ``state``, ``environment``, ``control_loops``,
``physics`` and the fitted numbers in ``models`` with ``calibration/``; many vehicles at once in
``fleetstep``, ``fleetplant``), the wrappers and services around them (``faults``, ``signing``,
``truth``, ``stats``, ``params``, ``geo``, ``codec``, ``clock``, ``errors``) and the offline
fitting and replay tools (``fit``, ``step_replay``, ``flight_replay``). It may import pymavlink,
numpy, pymap3d and PyYAML (scipy and matplotlib only inside the offline tools' functions),
never ``gcs_formation``: sharing no code with the ground station beyond the MAVLink library
keeps it an independent check of it.
"""

__version__ = "0.1.0"
