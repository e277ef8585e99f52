"""Joint-space trajectories from Cartesian plans, checked sample by sample. Pure numpy, no ROS.

Every sample of a plan goes through the kinematics and the inverse dynamic model once
(Par4Dynamics.torques does the IK, J_x/J_q, joint velocities and accelerations and torques in one
vectorised pass), and must be:
  reachable (IK code SUCCESS: inside the workspace, the yaw range, the joint position limits),
  away from singularities (internal-singularity margin above the model's threshold, J_x, J_q regular),
  within the joint velocity and acceleration limits, and within the motors' torque limits.
When only the velocity, acceleration or torque limits fail, the plan is slowed down by uniform time
scaling (re-planned with limits v/s, a/s^2, j/s^3, which is the same path s times slower; dwell times
stay) and checked again; the factor is reported. A plan that still fails is infeasible and carries a
code and a message; callers must not send it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from .codes import Code
from .trajectory import CartesianTrajectory, Samples, ToolLimits, peaks

# Uniform time scaling is exact at the checked samples; the slowed plan's samples fall elsewhere on
# the path, so aim a little below the limits and check again.
SCALING_MARGIN = 1.005
MAX_SCALING_ROUNDS = 6


@dataclass
class JointPlan:
    """A checked plan: the Cartesian samples and their joint-space image, plus the verdict."""

    trajectory: object                 # CartesianTrajectory (or StoppedTrajectory)
    samples: Samples
    q: np.ndarray                      # (N, 4) rad
    qd: np.ndarray                     # (N, 4) rad/s
    qdd: np.ndarray                    # (N, 4) rad/s^2
    torques: np.ndarray                # (N, 4) N m
    margin: np.ndarray                 # (N,) internal-singularity margin (NaN where no IK)
    torque_limits: np.ndarray          # (4,)
    code: Code = Code.SUCCESS
    message: str = ""
    time_scaling: float = 1.0
    adjustments: list[str] = field(default_factory=list)

    @property
    def feasible(self) -> bool:
        return self.code == Code.SUCCESS

    @property
    def t(self) -> np.ndarray:
        return self.samples.t

    @property
    def duration(self) -> float:
        return float(self.trajectory.duration)

    @property
    def tool_peaks(self) -> dict[str, float]:
        return peaks(self.samples)

    @property
    def peak_joint_velocities(self) -> np.ndarray:
        return _peak(self.qd)

    @property
    def peak_joint_accelerations(self) -> np.ndarray:
        return _peak(self.qdd)

    @property
    def peak_torques(self) -> np.ndarray:
        return _peak(self.torques)

    @property
    def min_margin(self) -> float:
        finite = self.margin[np.isfinite(self.margin)]
        return float(np.min(finite)) if finite.size else math.nan

    def joint_state_at(self, t: np.ndarray) -> np.ndarray:
        """Planned joint positions at times t (linear between samples; dense samples make that exact
        to well below any tracking tolerance), (M, 4)."""
        t = np.asarray(t, dtype=float)
        return np.stack([np.interp(t, self.samples.t, self.q[:, k]) for k in range(self.q.shape[1])], axis=1)


def _peak(values: np.ndarray) -> np.ndarray:
    finite = np.where(np.isfinite(values), np.abs(values), np.nan)
    if not np.isfinite(finite).any():
        return np.full(values.shape[1], np.nan)
    return np.nanmax(finite, axis=0)


class MotionChecker:
    """Turns Cartesian plans into checked joint plans for one robot (model, kinematics, dynamics)."""

    def __init__(self, dynamics, period: float = 0.001, max_time_scaling: float = 4.0):
        if not (math.isfinite(period) and period > 0):
            raise ValueError(f"check period must be positive, got {period}")
        self.dynamics = dynamics
        self.kinematics = dynamics.kinematics
        self.model = dynamics.model
        self.period = float(period)
        self.max_time_scaling = float(max_time_scaling)
        limits = self.model.limits
        self.velocity_max = float(limits.velocity_max)
        self.acceleration_max = float(limits.acceleration_max)
        self.torque_limits = np.asarray(dynamics.torque_limits, dtype=float)

    # ------------------------------------------------------------------------------------------
    def evaluate(self, trajectory, samples: Samples | None = None) -> tuple[JointPlan, float]:
        """Check one trajectory as it is. Returns the plan and the time scaling that would fix its
        velocity, acceleration and torque violations (1 when none, inf when scaling cannot help)."""
        if samples is None:
            samples = trajectory.sample(self.period)
        breakdown = self.dynamics.torques(samples.X, samples.Xd, samples.Xdd)
        q, qd, qdd = breakdown.q, breakdown.qd, breakdown.qdd
        # The torques' IK carries the singularity margin; a dynamics without it gets the IK redone.
        margin = breakdown.margin if getattr(breakdown, "margin", None) is not None \
            else self.kinematics.inverse(samples.X).margin
        margin = np.asarray(margin, dtype=float)
        plan = JointPlan(trajectory, samples, q, qd, qdd, breakdown.total, margin, self.torque_limits)
        codes = np.asarray(breakdown.code)
        bad = np.flatnonzero(codes != int(Code.SUCCESS))
        if bad.size:
            k = int(bad[0])
            code = Code(int(codes[k]))
            plan.code = code
            plan.message = (f"{_describe(code)} at t = {samples.t[k]:.4f} s, pose "
                            f"({', '.join(f'{v:.4f}' for v in samples.X[k])})"
                            + (f"; {bad.size} of {len(samples)} samples affected" if bad.size > 1 else ""))
            if code == Code.SINGULAR and np.isfinite(margin[k]):
                plan.message += (f", internal-singularity margin {margin[k]:.3f} "
                                 f"(threshold {self.model.limits.internal_singularity_threshold:.3f})")
            return plan, math.inf
        # Kinematically fine everywhere: the rate limits, which time scaling can fix.
        needed = 1.0
        messages = []
        peak_qd, peak_qdd = float(np.max(np.abs(qd))), float(np.max(np.abs(qdd)))
        if peak_qd > self.velocity_max:
            needed = max(needed, peak_qd / self.velocity_max)
            messages.append(f"joint speed {peak_qd:.4g} rad/s exceeds {self.velocity_max:.4g}")
        if peak_qdd > self.acceleration_max:
            needed = max(needed, math.sqrt(peak_qdd / self.acceleration_max))
            messages.append(f"joint acceleration {peak_qdd:.4g} rad/s^2 exceeds {self.acceleration_max:.4g}")
        if messages:
            plan.code = Code.JOINT_LIMITS
        check = self.dynamics.check_limits(breakdown)
        if not check.within_limits:
            needed = max(needed, check.time_scaling)
            messages.append(check.message)
            if plan.code == Code.SUCCESS:
                plan.code = Code.TORQUE_LIMITS
        plan.message = "; ".join(messages)
        return plan, needed

    def check(self, trajectory, samples: Samples | None = None) -> JointPlan:
        return self.evaluate(trajectory, samples)[0]

    def plan(self, planner: Callable[[ToolLimits], CartesianTrajectory], limits: ToolLimits,
             allow_scaling: bool = True) -> JointPlan:
        """Plan with `planner(limits)`, check, and slow down (if allowed) until feasible.

        A PlanningError of the planner (bad input, ruckig failure) propagates to the caller; a plan that
        the checks refuse comes back with its code and message (feasible False)."""
        limits = limits.validate()
        factor = 1.0
        adjustments: list[str] = []
        trajectory = planner(limits)
        plan, needed = self.evaluate(trajectory)
        for _ in range(MAX_SCALING_ROUNDS):
            if plan.feasible or not allow_scaling or not math.isfinite(needed) or needed <= 1.0:
                break
            step = needed * SCALING_MARGIN
            if factor * step > self.max_time_scaling:
                plan.message += (f"; slowing by {factor * step:.3g} would exceed the allowed time scaling "
                                 f"{self.max_time_scaling:.3g}")
                break
            factor *= step
            adjustments.append(f"slowed by {factor:.4g} ({plan.message})")
            trajectory = planner(limits.slowed(factor))
            trajectory.time_scaling = factor
            plan, needed = self.evaluate(trajectory)
        plan.time_scaling = factor
        plan.adjustments = adjustments
        if not plan.feasible and not allow_scaling and math.isfinite(needed) and needed > 1.0:
            plan.message += f" (playing {needed:.4g} times slower would fit; time scaling is disabled)"
        return plan


def _describe(code: Code) -> str:
    return {
        Code.INVALID_INPUT: "invalid (non-finite) pose",
        Code.UNREACHABLE: "pose out of reach",
        Code.OUT_OF_ROTATION_RANGE: "tool yaw beyond the plate's rotation range",
        Code.JOINT_LIMITS: "joint position beyond its limit",
        Code.SINGULAR: "singular or near-singular pose",
    }.get(code, code.name)

