"""sim_bridge: a MAVLink-speaking multicopter emulator with PX4 and ArduPilot personalities.

It shares no code with ``gcs_formation`` (only the MAVLink library), so that it stays an
independent check of the ground station.
"""

__version__ = "0.1.0"
