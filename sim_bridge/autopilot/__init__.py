"""The autopilot personalities: PX4 and ArduPilot Copter as seen over MAVLink, behind one
interface (``base.Autopilot``). This package owns the mode rules, command result codes,
setpoint rules, failsafes, parameters and default streams of each (``px4``, ``ardupilot``),
what they share (``base``: arming, commands, parameters, services; ``flying``: hold, takeoff,
land, RTL and setpoints turned into physics ``Command``\\ s; ``messages``: result codes,
type_mask bits, ``Setpoint``) and the vehicle as they see it (``host.Host``, a Protocol that
``sim_bridge.vehicle.Vehicle`` satisfies). It may import pymavlink (through
``sim_bridge.codec``), numpy and the lower sim_bridge modules (``plant``, ``params``,
``clock``, ``faults``, ``stats``, ``geo``), never ``sim_bridge.vehicle`` (which builds the
personalities) and never ``gcs_formation``.
"""
