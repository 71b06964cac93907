"""gcs-formation: a ground station that flies PX4 and ArduPilot multicopters in formation.

Layout (one obvious place for each thing):
- ``control``  pure numpy: the paper's consensus + improved APF law, no I/O, no clock
- ``config``   YAML flight description, validated once into typed objects
- ``simulate`` the offline closed-loop simulator (the reference the MAVLink path must match)
- ``report``   metrics and plots from trajectories
- ``mavlink``  links by URL, codec, one Vehicle per system id (knows MAVLink, not formations)
- ``frames``   each vehicle's local NED + EKF origin -> the formation's common ENU frame
- ``station``  the fixed-rate formation loop and mission steps
- ``cli``      the operator's commands
"""

__version__ = "0.1.0"
