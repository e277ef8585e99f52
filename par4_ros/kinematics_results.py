"""What the Par4 kinematics answers (par4_ros.kinematics): the status codes as ints, the IK and FK
results, the plate points and the full analysis of one pose, and a short reason for each code.

Pure numpy, no ROS.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .codes import Code

SUCCESS = int(Code.SUCCESS)
INVALID_INPUT = int(Code.INVALID_INPUT)
UNREACHABLE = int(Code.UNREACHABLE)
OUT_OF_ROTATION_RANGE = int(Code.OUT_OF_ROTATION_RANGE)
SINGULAR = int(Code.SINGULAR)
JOINT_LIMITS = int(Code.JOINT_LIMITS)


@dataclass(frozen=True)
class IKResult:
    q: np.ndarray        # (N, 4) rad; NaN where not computable
    code: np.ndarray     # (N,) int, Code values
    margin: np.ndarray   # (N,) normalised internal-singularity margin (max |D_ijk|, 0..1), NaN if no q

    @property
    def ok(self) -> np.ndarray:
        return self.code == SUCCESS


@dataclass(frozen=True)
class FKResult:
    X: np.ndarray          # (N, 4) x, y, z (m), phi (rad); NaN where no working-mode solution
    code: np.ndarray       # (N,) int, Code values
    residual: np.ndarray   # (N,) m, max over chains of | |B_i - A_i| - l |
    condition: np.ndarray  # (N,) 2-norm condition number of J_x (or an upper bound of it when small)
    margin: np.ndarray     # (N,) normalised internal-singularity margin
    iterations: np.ndarray  # (N,) Newton iterations used

    @property
    def ok(self) -> np.ndarray:
        return self.code == SUCCESS



@dataclass(frozen=True)
class PlatePoints:
    D: np.ndarray      # (N, 3) controlled point on half 1
    C: np.ndarray      # (N, 3) reference point of half 2
    B: np.ndarray      # (N, 4, 3) forearm attachment points
    theta: np.ndarray  # (N,) plate rod angle, phi / rho


@dataclass(frozen=True)
class PoseAnalysis:
    """Everything analyze_pose reports for one pose (single-pose shapes)."""

    X: np.ndarray
    q: np.ndarray
    code: int
    message: str
    jacobian_x: np.ndarray   # (4, 4)
    jacobian_q: np.ndarray   # (4,) diagonal
    jacobian: np.ndarray     # (4, 4) Xdot = J qdot
    condition_jx: float
    condition_jq: float
    condition_jacobian: float
    margin: float
    usable: bool


_DESCRIPTIONS = {
    SUCCESS: "",
    INVALID_INPUT: "non-finite value in the input",
    UNREACHABLE: "outside the workspace: a chain cannot close (or FK found no working-mode solution)",
    OUT_OF_ROTATION_RANGE: "tool yaw beyond the amplified plate range",
    SINGULAR: "singular: internal-singularity margin below threshold or J_x/J_q ill-conditioned",
    JOINT_LIMITS: "a joint angle is beyond its position limits",
}


def describe(code: int) -> str:
    """A short human-readable reason for a kinematics code."""
    return _DESCRIPTIONS.get(int(code), Code(int(code)).name.lower().replace("_", " "))


__all__ = ["FKResult", "IKResult", "INVALID_INPUT", "JOINT_LIMITS", "OUT_OF_ROTATION_RANGE", "PlatePoints",
           "PoseAnalysis", "SINGULAR", "SUCCESS", "UNREACHABLE", "describe"]
