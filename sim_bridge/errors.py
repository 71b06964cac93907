"""sim_bridge's own errors (it shares nothing with gcs_formation).

    SimBridgeError
     ├── FleetError      bad flags or fleet YAML: names the file and the key path
     └── EndpointError   a socket could not be opened (port in use, bad address)
"""

from __future__ import annotations


class SimBridgeError(Exception):
    """Base of every error sim-bridge reports as one line."""


class FleetError(SimBridgeError):
    """A fleet definition problem; ``str()`` is ``FILE: key.path: problem``."""

    def __init__(self, message: str, *, file: str | None = None, key_path: str | None = None):
        self.file = file
        self.key_path = key_path
        where = ": ".join(p for p in (file, key_path) if p)
        super().__init__(f"{where}: {message}" if where else message)


class EndpointError(SimBridgeError):
    """A vehicle's MAVLink endpoint could not be opened."""
