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
from .trajectory import MAX_MOVE_DURATION, CartesianTrajectory, PlanningError, Samples, ToolLimits, peaks, sample_times

# Bounds of one plan (a cycle, a move, a stop), checked from its duration before it is sampled: the
# memory and time of a plan grow with its samples. 60 s covers any cycle or move of a Par4-sized
# robot at sane limits (the Adept cycle takes 0.3 s, a move across the workspace at 0.05 m/s 30 s).
MAX_PLAN_DURATION = MAX_MOVE_DURATION   # s
MAX_PLAN_SAMPLES = 200_000    # samples at the check or output period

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
    # (4,) N m: peak |tau| per motor over the samples and the plan's spline knots between them
    refined_peak_torques: np.ndarray | None = None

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
        """Peak |tau| per motor: at the samples and at the plan's knots between them."""
        sampled = _peak(self.torques)
        return sampled if self.refined_peak_torques is None else np.fmax(sampled, self.refined_peak_torques)

    @property
    def torque_ratio(self) -> float:
        """Largest peak |tau| / limit over the motors (1 = a motor at its limit)."""
        return float(np.max(self.peak_torques / self.torque_limits))

    @property
    def binding_motor(self) -> int:
        """The motor closest to (or furthest beyond) its torque limit."""
        return int(np.argmax(self.peak_torques / self.torque_limits))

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

    def __init__(self, dynamics, period: float = 0.001, max_time_scaling: float = 4.0,
                 max_duration: float = MAX_PLAN_DURATION, max_samples: int = MAX_PLAN_SAMPLES):
        if not (math.isfinite(period) and period > 0):
            raise ValueError(f"check period must be positive, got {period}")
        if not (math.isfinite(max_duration) and max_duration > 0) or max_samples < 2:
            raise ValueError(f"plan bounds must be positive, got {max_duration} s and {max_samples} samples")
        self.max_duration = float(max_duration)
        self.max_samples = int(max_samples)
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
        knots = None
        if samples is None:
            self.check_bounds(trajectory)
            t = sample_times(trajectory.duration, self.period)
            knots = _knots(trajectory)
            knots = knots[(knots > 0.0) & (knots < t[-1])]
            # one evaluation for both, in time order (the trajectory's fast path)
            times = np.concatenate([t, knots])
            order = np.argsort(times, kind="stable")
            both = trajectory.sample_at(times[order])
            grid = np.empty(len(times), dtype=np.intp)
            grid[order] = np.arange(len(times))
            grid = grid[:len(t)]  # rows of the regular samples in `both`
            samples = Samples(t, *(values.take(grid, axis=0) for values in (both.X, both.Xd, both.Xdd, both.Xddd)))
        # The torques also at every knot of the plan's splines (where its jerk steps): the acceleration,
        # and with it the torque, has a corner there, so a peak between two samples would read low (up
        # to ~2.7 % at 1 kHz). Between knots the torque is smooth: with the knots the sampled peaks are
        # within ~5e-5 of a 5 us sampling (test_fastest_cycle). One pass over both; the plan keeps the
        # regular samples, the torque check uses both.
        if knots is not None and knots.size:
            checked = self.dynamics.torques(both.X, both.Xd, both.Xdd)
            breakdown = checked.rows(grid, contributions=False)  # the plan keeps the totals only
        else:
            checked = breakdown = self.dynamics.torques(samples.X, samples.Xd, samples.Xdd)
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
        if checked is not breakdown and checked.valid.all():
            plan.refined_peak_torques = checked.peak()
        check = self.dynamics.check_limits(checked if checked.valid.all() else breakdown)
        if not check.within_limits:
            needed = max(needed, check.time_scaling)
            messages.append(check.message)
            if plan.code == Code.SUCCESS:
                plan.code = Code.TORQUE_LIMITS
        plan.message = "; ".join(messages)
        return plan, needed

    def check_bounds(self, trajectory, period: float | None = None) -> None:
        """PlanningError(INVALID_INPUT) for a plan longer than max_duration or with more than
        max_samples samples at `period` (default: the check period), from its duration alone: it
        costs nothing, and it comes before any array is built (a 1e4 s dwell once took 7 GB)."""
        duration = float(trajectory.duration)
        period = self.period if period is None else float(period)
        if not math.isfinite(duration) or duration > self.max_duration:
            raise PlanningError(Code.INVALID_INPUT, f"the plan lasts {duration:.6g} s, more than the allowed "
                                f"{self.max_duration:.6g} s (raise the limits, or shorten the dwell or the distance)")
        count = duration / period + 1
        if count > self.max_samples:
            raise PlanningError(Code.INVALID_INPUT, f"the plan needs {count:.6g} samples at {period:.3g} s, more "
                                f"than the allowed {self.max_samples}")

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


def _knots(trajectory) -> np.ndarray:
    """Times where a CartesianTrajectory's jerk steps (its splines' joints); none for other kinds."""
    segments = getattr(trajectory, "segments", None)
    if not segments:
        return np.zeros(0)
    knots = np.concatenate([start + getattr(segment, name).starts for start, segment
                            in zip(trajectory.starts, segments) for name in ("s_h", "s_v", "phi")])
    # np.unique's own steps (sort, keep the first of equal neighbours) without its wrapping
    knots.sort()
    if knots.size and np.isnan(knots[-1]):  # np.unique keeps one NaN (never for a valid plan)
        return np.unique(knots)
    first = np.empty(knots.shape, dtype=bool)
    first[:1] = True
    np.not_equal(knots[1:], knots[:-1], out=first[1:])
    return knots[first]


def _describe(code: Code) -> str:
    return {
        Code.INVALID_INPUT: "invalid (non-finite) pose",
        Code.UNREACHABLE: "pose out of reach",
        Code.OUT_OF_ROTATION_RANGE: "tool yaw beyond the plate's rotation range",
        Code.JOINT_LIMITS: "joint position beyond its limit",
        Code.SINGULAR: "singular or near-singular pose",
    }.get(code, code.name)

