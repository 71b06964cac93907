"""Autopilot personalities: PX4 and ArduPilot Copter behind one interface (base.Autopilot)."""
