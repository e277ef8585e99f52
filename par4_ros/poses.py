"""Poses as other software writes them: a position and a quaternion -> the Par4's (x, y, z, yaw). No ROS.

One function, `pose_to_x`, reads every pose that comes into par4_ros (SolveIK, AnalyzePose, the
pick/place poses of a CycleSpec, MoveTo's target, poses read back from bags), with the same rules:

- q and -q are the same rotation (tf2, Eigen and many vision stacks return either sign): the sign is
  made canonical (w >= 0) before the angle is read, so (0, 0, 0, -1) is the identity.
- The yaw is the rotation angle about z, wrapped to (-pi, pi]; the plate's range is checked against
  that angle by the kinematics (OUT_OF_ROTATION_RANGE beyond it).
- A quaternion whose norm is within `norm_tolerance` of 1 (hand-typed, float32-rounded) is normalised
  and accepted; beyond it INVALID_INPUT names the norm. A zero quaternion is refused (no rotation).
- A Par4 only yaws about z: the tilt (the angle between the tool's z axis and the base's z axis,
  2 asin(hypot(x, y)) of the unit quaternion) must be within `tilt_tolerance` radians, else
  TILTED_ORIENTATION names the tilt. Within it, the yaw is the twist about z (swing-twist split:
  2 atan2(z, w)), so a slightly rounded quaternion gives the yaw it was meant to have.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from .codes import Code

__all__ = ["DEFAULT_NORM_TOLERANCE", "DEFAULT_TILT_TOLERANCE", "PoseRules", "pose_to_x", "quaternion_yaw",
           "wrap_angle", "yaw_quaternion"]

# |norm - 1| accepted and normalised: a quaternion typed with 4 decimals, e.g. (0, 0, 0.1494, 0.9888),
# is off by up to about 1e-4; float32 rounding by about 1e-7.
DEFAULT_NORM_TOLERANCE = 1e-3
# Radians of tilt treated as rounding: 4-decimal x, y components (off by up to 5e-5 each) tilt by at
# most 1.5e-4 rad; a real tilt of a degree (0.017 rad) is refused.
DEFAULT_TILT_TOLERANCE = 1e-3


@dataclass(frozen=True)
class PoseRules:
    """The tolerances of pose_to_x (the nodes' parameters pose_input.norm_tolerance, .tilt_tolerance)."""

    norm_tolerance: float = DEFAULT_NORM_TOLERANCE
    tilt_tolerance: float = DEFAULT_TILT_TOLERANCE  # rad

    def __post_init__(self) -> None:
        for name in ("norm_tolerance", "tilt_tolerance"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 <= value < 1:
                raise ValueError(f"pose_input.{name}: must be a number in [0, 1), got {value!r}")


DEFAULT_RULES = PoseRules()


def wrap_angle(angle: float) -> float:
    """angle wrapped to (-pi, pi]."""
    wrapped = math.remainder(angle, 2.0 * math.pi)  # [-pi, pi]
    return math.pi if wrapped <= -math.pi else wrapped


def quaternion_yaw(qx: float, qy: float, qz: float, qw: float,
                   rules: PoseRules = DEFAULT_RULES) -> tuple[float | None, Code, str]:
    """(yaw in (-pi, pi], SUCCESS, '') of a quaternion, or (None, code, message) as the module says."""
    # Written out, not with generators: a single IK request spends a good part of its time here.
    if not math.isfinite(qx + qy + qz + qw):  # NaN or inf in a term (or an overflowing sum, checked next)
        if not (math.isfinite(qx) and math.isfinite(qy) and math.isfinite(qz) and math.isfinite(qw)):
            return None, Code.INVALID_INPUT, "orientation contains NaN or infinity"
    norm = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    if not abs(norm - 1.0) <= rules.norm_tolerance:
        return None, Code.INVALID_INPUT, (f"orientation quaternion has norm {norm:.9g}, not 1 within "
                                          f"{rules.norm_tolerance:g} (pose_input.norm_tolerance)")
    if qx or qy:
        tilt = 2.0 * math.asin(min(1.0, math.hypot(qx, qy) / norm))
        if tilt > rules.tilt_tolerance:
            return None, Code.TILTED_ORIENTATION, (f"orientation tilts the tool by {tilt:.6g} rad (tolerance "
                                                   f"{rules.tilt_tolerance:g} rad, pose_input.tilt_tolerance); "
                                                   "a Par4 only yaws about z")
    # q and -q: with w >= 0 (and z >= 0 when w = 0) the twist angle 2 atan2(z, w) lies in (-pi, pi]
    # (the scale of q does not change the angle).
    if qw < 0.0 or (qw == 0.0 and qz < 0.0):
        qz, qw = -qz, -qw
    yaw = 2.0 * math.atan2(qz, qw)
    return (math.pi if yaw <= -math.pi else yaw), Code.SUCCESS, ""


def pose_to_x(x: float, y: float, z: float, qx: float, qy: float, qz: float, qw: float,
              rules: PoseRules = DEFAULT_RULES) -> tuple[tuple[float, float, float, float] | None, Code, str]:
    """(x, y, z, yaw) of a position and a quaternion (x, y, z, w), or (None, code, message)."""
    if not math.isfinite(x + y + z):
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
            return None, Code.INVALID_INPUT, "position contains NaN or infinity"
    yaw, code, message = quaternion_yaw(qx, qy, qz, qw, rules)
    if yaw is None:
        return None, code, message
    return (x, y, z, yaw), Code.SUCCESS, ""


def yaw_quaternion(phi: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation by phi about z (w >= 0 for |phi| <= pi)."""
    return 0.0, 0.0, math.sin(phi / 2), math.cos(phi / 2)


ECHO_LIMIT = 64  # characters of a client's own text (a frame, names) repeated in an answer or a log line


def echoed(text: str, limit: int = ECHO_LIMIT) -> str:
    """A client's text as an answer repeats it, cut to limit characters (a 10,000-character frame_id
    came back as a 10 kB message and log line)."""
    text = str(text)
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


def frame_problem(frame: str, base_frame: str) -> str:
    """The one-line reason a pose's frame_id is refused: '' for the base frame or empty."""
    if frame in ("", base_frame):
        return ""
    return f"unknown frame_id '{echoed(frame)}' (only '{base_frame}' or empty)"
