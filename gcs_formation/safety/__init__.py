"""Safety: the limits every setpoint obeys and the checks that take a vehicle out of the formation.

Owns the safety supervisor and its watches (``supervisor``, ``watch``, ``breach``), the policy
steps that set the vehicles' own failsafes and watch their modes and the operator (``policy``),
and the pure checks of a retarget or reshape (``reshape``). The pure setpoint clamps (NaN
refusal, acceleration and speed caps, geofence) live below the controller that applies them,
in ``gcs_formation.control.limits``, and are re-exported here, so ``from gcs_formation import
safety; safety.clip_to_fence`` works as it always did. This package may import ``control``,
``config``, ``mavlink`` and ``errors`` (never ``station`` or above); this file imports only the
clamps, so that importing them never loads the supervisor.
"""

from gcs_formation.control.limits import (
    Fence,
    FenceLike,
    LimitsLike,
    clamp_accel_norm,
    clip_reference,
    clip_to_fence,
    fence_distance,
    fence_push,
    limit_setpoint,
    limit_setpoints,
    limit_speed,
    refuse_non_finite,
)

__all__ = [
    "Fence",
    "FenceLike",
    "LimitsLike",
    "clamp_accel_norm",
    "clip_reference",
    "clip_to_fence",
    "fence_distance",
    "fence_push",
    "limit_setpoint",
    "limit_setpoints",
    "limit_speed",
    "refuse_non_finite",
]
