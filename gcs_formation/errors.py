"""The one error tree of gcs-formation.

Every error a user can cause is a ``GcsError``; the CLI prints ``str(error)`` as one line and
exits with ``error.exit_status`` (2 for bad input), never a traceback. Foreign exceptions
(OSError, yaml, pymavlink, aiomqtt) are translated at the boundary with the cause chained
(``raise ConfigError(...) from exc``).

    GcsError
     ├── ConfigError          a flight file is malformed: names file, key path, expectation
     ├── UrlError             a link URL cannot be parsed or has an unknown scheme
     ├── LinkError            a socket / serial port failed or closed
     ├── VehicleError         something about one vehicle (carries ``vehicle``)
     │    ├── CommandRejected  the vehicle answered COMMAND_ACK with a refusal (carries MAV_RESULT)
     │    ├── CommandTimeout   no COMMAND_ACK after every retry
     │    └── VehicleTimeout   the vehicle never appeared / went silent
     └── SafetyError          a setpoint or configuration would be unsafe to fly
"""

from __future__ import annotations


class GcsError(Exception):
    """Base of every error a user can cause; ``str()`` is one clear line."""

    exit_status: int = 2


class ConfigError(GcsError):
    """A flight configuration is invalid.

    ``str()`` reads ``FILE: KEY.PATH: what was expected (got ...)``.
    """

    def __init__(self, message: str, *, file: str | None = None, key_path: str | None = None):
        self.file = file
        self.key_path = key_path
        self.reason = message
        parts = [p for p in (file, key_path) if p]
        super().__init__(": ".join([*parts, message]))


class UrlError(GcsError):
    """A link URL is malformed or uses an unknown scheme."""


class LinkError(GcsError):
    """A transport (UDP/TCP/serial) failed."""


class VehicleError(GcsError):
    """Something went wrong with one vehicle; ``vehicle`` names it."""

    def __init__(self, message: str, *, vehicle: str):
        self.vehicle = vehicle
        super().__init__(f"{vehicle}: {message}")


class CommandRejected(VehicleError):
    """A COMMAND_LONG was answered with a refusal.

    ``result`` is the MAV_RESULT number, ``result_name`` its enum name, ``command`` the MAV_CMD.
    """

    def __init__(self, *, vehicle: str, command: int, command_name: str, result: int,
                 result_name: str, detail: str = ""):
        self.command = command
        self.command_name = command_name
        self.result = result
        self.result_name = result_name
        text = f"{command_name} ({command}) refused: {result_name} ({result})"
        if detail:
            text += f": {detail}"
        super().__init__(text, vehicle=vehicle)


class CommandTimeout(VehicleError):
    """No COMMAND_ACK arrived after every retry."""

    def __init__(self, *, vehicle: str, command: int, command_name: str, attempts: int,
                 timeout_s: float):
        self.command = command
        self.command_name = command_name
        self.attempts = attempts
        self.timeout_s = timeout_s
        super().__init__(
            f"{command_name} ({command}) not acknowledged after {attempts} attempts "
            f"({timeout_s:g} s each)",
            vehicle=vehicle,
        )


class VehicleTimeout(VehicleError):
    """A vehicle did not appear, or stopped talking, within the allowed time."""


class SafetyError(GcsError):
    """Flying this would be unsafe (NaN setpoint, over-limit, unstable loop...)."""
