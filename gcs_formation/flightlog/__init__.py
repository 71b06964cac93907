"""The flight log: what a flight measured and sent, written down for the report.

Owns the in-memory record of the formation phase and its trajectories for
``gcs_formation.report`` (``trajectories``: ``FlightLog``, ``write_json``) and the ``.tlog``
recorder that writes every MAVLink frame with the station's events and references, and
rebuilds a report from such a file (``tlog``: ``FlightRecorder``, ``rebuild``,
``report_from``; docs/flight-log.md). It may import ``report``, ``mavlink``, ``frames``,
``config`` and ``errors``; never ``station`` or above (the recorder sees the station through
the attributes it reads).
"""
