"""Safety: the limits every setpoint obeys and the checks that take a vehicle out of the formation.

Owns the pure clamps (``clamps``: NaN refusal, acceleration and speed caps, geofence; re-exported
here, so ``from gcs_formation import safety; safety.clip_to_fence`` works as it always did), the
safety supervisor and its watches (``supervisor``, ``watch``, ``breach``), the policy steps that
set the vehicles' own failsafes and watch their modes and the operator (``policy``), and the
pure checks of a retarget or reshape (``reshape``). ``clamps`` imports only numpy and
``gcs_formation.errors``, because ``gcs_formation.control`` and ``gcs_formation.config`` import
it; the other modules may import ``control`` and ``config`` (never ``station`` or above), and
this file imports only ``clamps``, so that importing the clamps never loads the supervisor.
"""

from gcs_formation.safety.clamps import (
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
