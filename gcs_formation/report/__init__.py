"""Metrics and plots of formation flights, from trajectory arrays.

``metrics`` is pure numpy and knows nothing of where the arrays came from (the offline
simulator or a flight's telemetry); ``plot`` draws them with matplotlib and is never imported
by the maths.
"""

from gcs_formation.report.metrics import METRIC_KEYS, Trajectory, compute_metrics, series

__all__ = ["METRIC_KEYS", "Trajectory", "compute_metrics", "series"]
