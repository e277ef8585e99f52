"""Node `trajectory`: plans Adept cycles and moves, checks them against the kinematics and dynamics,
and sends them to the CAN bridge as whole, time-stamped JointTrajectory messages.

Interfaces (relative names):
- service `plan_cycle` (par4_msgs/PlanCycle): plan and check, no motion;
- action `run_cycles` (par4_msgs/RunCycles): N cycles, feedback with the tracking error from
  `joint_states`, result with every measured cycle time;
- action `move_to` (par4_msgs/MoveTo): jerk-limited point-to-point (or pick/place arch) move;
- publishes `joint_trajectory` (trajectory_msgs/JointTrajectory, to the bridge), `reference_pose`
  (geometry_msgs/PoseStamped, the planned TCP pose while executing), `cycle_events`
  (par4_msgs/CycleEvent) and `cycle_metrics` (par4_msgs/CycleMetrics); subscribes `joint_states`.

One goal at a time, over both actions: a goal that arrives while another runs is accepted and at once
aborted with code BUSY (the running goal is not preempted). Cancel, a path-tolerance violation and a
lost joint_states stream bring the robot to a jerk-limited stop along its planned path, computed with
ruckig from the commanded state at the moment the stop takes over.

Cycles go out in JointTrajectory messages of about timing.message_duration s each (whole cycles),
stamped with their start time and sent while the one before plays; every message starts and ends at
rest at the pick point, so a message that arrives late only delays the next cycles and a node that
dies leaves the robot at rest. The bridge pauses its trajectory clock when it misses SYNC periods;
the node follows that playback delay (estimated from drive_states: position + following_error is
each drive's command) when it stamps later messages and compares joint_states with the plan.

Cycle times in the result and in cycle_metrics are measured from joint_states: from the start of
motion (the joints leave the start point by more than the goal tolerance) to the next cycle's start
of motion; the last cycle ends when the joints have settled within the goal tolerance at the start
point, plus the part of the plan spent inside that tolerance (final approach and dwell).
"""
from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from builtin_interfaces.msg import Duration as DurationMsg
from builtin_interfaces.msg import Time as TimeMsg
from geometry_msgs.msg import PoseStamped
from rcl_interfaces.msg import SetParametersResult
from rclpy.action import ActionServer, CancelResponse, GoalResponse
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from rclpy.exceptions import InvalidParameterValueException
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from par4_msgs.action import MoveTo, RunCycles
from par4_msgs.msg import CycleEvent, CycleMetrics, CycleSpec, DriveState
from par4_msgs.srv import PlanCycle

from ..codes import Code
from ..config import ConfigError, config_path, flatten, load_parameters, unflatten
from ..dynamics import PARAMETER_RANGES as DYNAMICS_RANGES
from ..dynamics import DynamicParameters, Par4Dynamics
from ..kinematics import Par4Kinematics
from ..model import Par4Model
from ..motion_check import JointPlan, MotionChecker
from ..trajectory import (CartesianTrajectory, CycleGeometry, PlanningError, ToolLimits, hold,
                          plan_cycle, plan_line, plan_move, plan_stop)
from .common import declare_config_parameters, error_code, nested_parameters, pose_to_x, run_node, yaw_quaternion
from .kinematics_node import RANGES as MODEL_RANGES

NODE_NAME = "trajectory"
ROBOT_PREFIXES = ("geometry.", "limits.", "dynamics.", "joint_names", "base_frame", "tool_frame")
OWN_PREFIXES = ("motion.", "cycle.", "approach.", "timing.", "tolerances.")

# The tool point's limits, for the cycles (motion.*) and the approach moves (approach.*) alike.
TOOL_LIMIT_RANGES = {"max_speed": (1e-3, 20.0), "max_acceleration": (1e-2, 2000.0), "max_jerk": (1.0, 1e7)}
RANGES = {
    **MODEL_RANGES,
    **DYNAMICS_RANGES,
    **{f"{group}.{name}": limits for group in ("motion", "approach") for name, limits in TOOL_LIMIT_RANGES.items()},
    "motion.max_yaw_rate": (1e-2, 500.0),
    "motion.max_yaw_acceleration": (1e-1, 1e6),
    "motion.max_yaw_jerk": (1.0, 1e8),
    "motion.max_time_scaling": (1.0, 100.0),
    "cycle.length": (0.0, 3.0),
    "cycle.direction": (-2 * math.pi, 2 * math.pi),
    "cycle.lift_height": (1e-4, 1.0),
    "cycle.clearance_height": (1e-4, 1.0),
    "cycle.rotation": (-2 * math.pi, 2 * math.pi),
    "cycle.dwell_time": (0.0, 60.0),
    "cycle.max_cycles": (1, 100_000_000),
    "timing.sample_period": (2e-4, 0.05),
    "timing.check_period": (1e-4, 0.01),
    "timing.start_delay": (0.01, 10.0),
    "timing.message_duration": (0.0, 60.0),
    "timing.max_playback_delay": (0.0, 1.0),
    "timing.reference_rate": (1.0, 1000.0),
    "timing.state_timeout": (0.02, 60.0),
    "tolerances.path": (1e-5, math.pi),
    "tolerances.goal": (1e-6, 1.0),
    "tolerances.goal_time": (0.0, 60.0),
    "tolerances.at_start": (1e-7, 0.5),
}
DESCRIPTIONS = {
    "motion.max_speed": "m/s of the tool point (magnitude unless motion.per_axis)",
    "motion.max_acceleration": "m/s^2 of the tool point",
    "motion.max_jerk": "m/s^3 of the tool point",
    "motion.max_yaw_rate": "rad/s of the tool yaw",
    "motion.max_yaw_acceleration": "rad/s^2 of the tool yaw",
    "motion.max_yaw_jerk": "rad/s^3 of the tool yaw",
    "motion.per_axis": "false: limits bound |v|, |a|, |j| of the tool point; true: each of x, y, z",
    "motion.torque_scaling": "slow plans down to the torque limits instead of refusing them",
    "motion.max_time_scaling": "largest slow-down factor accepted to meet the limits",
    "cycle.center": "m, [x, y, z] midpoint of the Adept cycle's end points (frame par4_base)",
    "cycle.length": "m between the end points (0.305 standard)",
    "cycle.direction": "rad from x of the horizontal move",
    "cycle.lift_height": "m of the arch above the higher end point",
    "cycle.clearance_height": "m above the higher end point where corners are rounded (<= lift_height)",
    "cycle.rotation": "rad of tool yaw from pick to place",
    "cycle.dwell_time": "s at rest at each end point",
    "cycle.max_cycles": "largest cycle count of one run_cycles goal",
    "approach.max_speed": "m/s of the straight move to a cycle's start point",
    "approach.max_acceleration": "m/s^2 of that move",
    "approach.max_jerk": "m/s^3 of that move",
    "timing.sample_period": "s between JointTrajectory points",
    "timing.check_period": "s between samples checked against the limits",
    "timing.start_delay": "s from sending a trajectory to its start",
    "timing.message_duration": "s of cycles per JointTrajectory message (at least one cycle)",
    "timing.max_playback_delay": "s: largest bridge playback delay (paused trajectory clock) the node follows",
    "timing.reference_rate": "Hz of reference_pose (and of the execution monitor)",
    "timing.state_timeout": "s without joint_states while executing before aborting",
    "tolerances.path": "rad of joint tracking error that aborts a goal",
    "tolerances.goal": "rad of joint error allowed at the end",
    "tolerances.goal_time": "s after the planned end to reach the goal tolerance",
    "tolerances.at_start": "rad: this close to a cycle's start point needs no approach move",
}


# ------------------------------------------------------------------------------------------------
# Settings: everything a plan depends on, rebuilt as a whole from the parameters (last good kept)

@dataclass(frozen=True)
class Settings:
    model: Par4Model
    kinematics: Par4Kinematics
    dynamics: Par4Dynamics
    checker: MotionChecker
    limits: ToolLimits
    approach: ToolLimits
    torque_scaling: bool
    cycle: dict
    timing: dict
    tolerances: dict

    @classmethod
    def from_parameters(cls, params: dict) -> "Settings":
        model = Par4Model.from_parameters(params)
        kinematics = Par4Kinematics(model)
        dynamics = Par4Dynamics(model, DynamicParameters.from_parameters(params), kinematics)
        motion = dict(params.get("motion", {}))
        timing = {k: float(v) for k, v in dict(params.get("timing", {})).items()}
        limits = ToolLimits(**{k: motion[k] for k in ("max_speed", "max_acceleration", "max_jerk",
                                                      "max_yaw_rate", "max_yaw_acceleration",
                                                      "max_yaw_jerk")},
                            per_axis=bool(motion.get("per_axis", False)))
        approach_params = dict(params.get("approach", {}))
        approach = ToolLimits(approach_params["max_speed"], approach_params["max_acceleration"],
                              approach_params["max_jerk"], limits.max_yaw_rate / 4,
                              limits.max_yaw_acceleration / 16, limits.max_yaw_jerk / 64)
        try:
            limits.validate()
            approach.validate()
        except PlanningError as error:
            raise ConfigError(error.message) from error
        cycle = dict(params.get("cycle", {}))
        center = cycle.get("center")
        if not isinstance(center, (list, tuple)) or len(center) != 3 or not all(
                isinstance(v, (int, float)) and math.isfinite(v) for v in center):
            raise ConfigError(f"cycle.center: expected 3 finite numbers (m), got {center!r}")
        if not 0 < cycle["clearance_height"] <= cycle["lift_height"]:
            raise ConfigError(f"cycle.clearance_height ({cycle['clearance_height']}) must be in "
                              f"(0, lift_height = {cycle['lift_height']}]")
        if timing["check_period"] > timing["sample_period"]:
            raise ConfigError("timing.check_period must not exceed timing.sample_period")
        checker = MotionChecker(dynamics, timing["check_period"], float(motion.get("max_time_scaling", 4.0)))
        tolerances = {k: float(v) for k, v in dict(params.get("tolerances", {})).items()}
        return cls(model, kinematics, dynamics, checker, limits, approach,
                   bool(motion.get("torque_scaling", True)), cycle, timing, tolerances)


def default_parameters() -> dict:
    """par4.yaml (robot) merged with trajectory.yaml (this node); a source tree's config is the fallback
    for trajectory.yaml when an older install tree lacks it."""
    params = load_parameters(name="par4.yaml")
    path = config_path("trajectory.yaml")
    if not path.exists():
        from .. import config as config_module

        path = config_module._SOURCE_CONFIG / "trajectory.yaml"  # noqa: SLF001
    own = load_parameters(path)
    for key, value in own.items():
        params[key] = value
    return params


# ------------------------------------------------------------------------------------------------
# Execution timeline

@dataclass
class Piece:
    """One JointTrajectory message: a checked plan placed at an absolute start time (s, ROS clock)."""

    kind: str                     # "approach", "cycle", "move", "stop"
    start: float
    trajectory: Any               # Cartesian (evaluate/sample/duration)
    plan: JointPlan               # checked joint samples (check period)
    out_t: np.ndarray             # output samples (sample period)
    out_q: np.ndarray
    out_qd: np.ndarray
    out_qdd: np.ndarray
    cycle_index: int | None = None
    sent: bool = False

    @property
    def duration(self) -> float:
        return float(self.trajectory.duration)

    @property
    def end(self) -> float:
        return self.start + self.duration


@dataclass(frozen=True)
class CycleWindow:
    """Where one cycle of a run sits on the timeline (pieces may carry several cycles)."""

    cycle_index: int
    start: float
    end: float
    trajectory: Any   # the single cycle's Cartesian trajectory (local time 0..end - start)


class _RepeatedPlan:
    """A checked cycle plan played `count` times in a row (joint positions for the tracking error)."""

    def __init__(self, plan: JointPlan, count: int, period: float):
        self.plan, self.count, self.period = plan, count, period

    def joint_state_at(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        local = t - np.floor(np.clip(t, 0.0, None) / self.period).clip(0, self.count - 1) * self.period
        return self.plan.joint_state_at(local)


def _repeat_piece(single: Piece, count: int, period: float) -> Piece:
    """count copies of a one-cycle piece back to back (the shared junction sample once)."""
    if count == 1:
        return single
    trajectory = CartesianTrajectory(list(single.trajectory.segments) * count, single.trajectory.limits,
                                     single.trajectory.time_scaling)
    tail = slice(1, None)
    out_t = np.concatenate([single.out_t] + [single.out_t[tail] + k * period for k in range(1, count)])
    stack = lambda a: np.concatenate([a] + [a[tail]] * (count - 1))  # noqa: E731
    return Piece(single.kind, single.start, trajectory, _RepeatedPlan(single.plan, count, period), out_t,
                 stack(single.out_q), stack(single.out_qd), stack(single.out_qdd), single.cycle_index)


class Timeline:
    """Contiguous pieces; commanded joint positions at any time (rest before and after)."""

    def __init__(self):
        self.pieces: list[Piece] = []
        # Piece times are plan times; the bridge plays plan time p at wall time p + delay. It pauses its
        # trajectory clock when it misses SYNC periods, so the delay grows; the node estimates it from
        # drive_states (DelayEstimator) to compare measured against plan; the bridge itself shifts the
        # later pieces of a stream by its delay.
        self.delay = 0.0

    def add(self, piece: Piece) -> Piece:
        self.pieces.append(piece)
        return piece

    def truncate(self, t: float) -> None:
        """A new piece takes over at t: later pieces go, the one playing ends at t."""
        self.pieces = [p for p in self.pieces if p.start < t]

    def piece_at(self, t: float) -> Piece | None:
        for piece in reversed(self.pieces):
            if piece.start <= t:
                return piece
        return None

    def commanded(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        out = np.empty((len(t), 4))
        if not self.pieces:
            out[:] = np.nan
            return out
        starts = np.array([p.start for p in self.pieces])
        index = np.clip(np.searchsorted(starts, t, side="right") - 1, 0, len(self.pieces) - 1)
        for k in np.unique(index):
            mask = index == k
            piece = self.pieces[k]
            local = np.clip(t[mask] - piece.start, 0.0, None)
            # a piece cut short by a later one (stop) is only valid until the next start
            out[mask] = piece.plan.joint_state_at(local)
        return out

    def reference(self, t: float) -> np.ndarray | None:
        piece = self.piece_at(t)
        if piece is None:
            piece = self.pieces[0] if self.pieces else None
            if piece is None:
                return None
            return piece.trajectory.evaluate(np.array([0.0]))[0, 0]
        return piece.trajectory.evaluate(np.array([min(t - piece.start, piece.duration)]))[0, 0]

    @property
    def end(self) -> float:
        return self.pieces[-1].end if self.pieces else 0.0


class _Tail:
    """The rest of a trajectory from local time t0 on (a stop that lets the plan come to rest itself)."""

    def __init__(self, base, t0: float):
        self.base, self.t0 = base, float(t0)
        self.duration = max(0.0, base.duration - self.t0)
        self.limits = base.limits

    def evaluate(self, t):
        return self.base.evaluate(np.asarray(t, dtype=float) + self.t0)

    def sample(self, period):
        from ..trajectory import Samples, sample_times

        t = sample_times(self.duration, period)
        out = self.evaluate(t)
        return Samples(t, out[0], out[1], out[2], out[3])


class DelayEstimator:
    """The bridge's playback delay: how much later than stamped it plays the plan, because it pauses
    its trajectory clock when it misses SYNC periods.

    Estimated from drive_states, whose position + following_error is each drive's commanded position
    (DriveState.msg): the time shift that best maps the plan onto those commands over the last
    `window` s, searched around the current value within [0, maximum]. The servos' own lag does not
    enter it (it is in the following error), so it stays in the tracking error where it belongs.
    Without drive_states the delay stays 0.
    """

    OFFSETS = np.array([-0.002, -0.001, 0.0, 0.001, 0.002, 0.004, 0.008, 0.016, 0.032, 0.064])

    def __init__(self, maximum: float, window: float = 1.0):
        self.maximum, self.window = maximum, window
        self.lock = threading.Lock()
        self.samples: list[tuple[float, int, float]] = []   # (stamp, joint index, commanded)
        self.recording = False

    def add(self, stamp: float, joint: int, commanded: float) -> None:
        with self.lock:
            if self.recording:
                self.samples.append((stamp, joint, commanded))

    def start(self) -> None:
        with self.lock:
            self.samples, self.recording = [], True

    def stop(self) -> None:
        with self.lock:
            self.samples, self.recording = [], False

    def update(self, timeline: "Timeline", now: float) -> float:
        with self.lock:
            self.samples = [x for x in self.samples if x[0] >= now - self.window]
            samples = np.array(self.samples) if self.samples else np.empty((0, 3))
        if self.maximum <= 0 or len(samples) < 4:
            return timeline.delay
        t, joint, commanded = samples[:, 0], samples[:, 1].astype(int), samples[:, 2]
        reference = timeline.commanded(t - timeline.delay)[np.arange(len(t)), joint]
        if np.max(reference) - np.min(reference) < 1e-3:  # the plan rests here: nothing to learn
            return timeline.delay
        candidates = np.clip(timeline.delay + self.OFFSETS, 0.0, self.maximum)
        costs = np.array([np.mean((timeline.commanded(t - c)[np.arange(len(t)), joint] - commanded) ** 2)
                          for c in candidates])
        best = int(np.argmin(costs))
        current = float(costs[int(np.argmin(np.abs(candidates - timeline.delay)))])
        if costs[best] < 0.8 * current:
            timeline.delay = float(candidates[best])
        return timeline.delay


class GoalFailure(Exception):
    def __init__(self, code: Code, message: str):
        super().__init__(message)
        self.code, self.message = Code(code), message


# ------------------------------------------------------------------------------------------------
# Measured joint states

class SilenceWatch:
    """How long joint_states have been silent, counting only time in which this node itself ran.

    A stall of this process (a loaded machine, a long garbage collection) leaves joint_states waiting
    in DDS, not missing: judged on wall time it would abort a goal that is going well. So a tick of the
    monitor that comes late counts as at most `stall_credit` periods of silence; the messages taken
    after it reset the count. A bus that is really silent is still found within the timeout of the
    node's own running time.
    """

    def __init__(self, timeout: float, period: float, stall_credit: float = 3.0):
        self.timeout, self.max_step = timeout, stall_credit * period
        self.last_wall: float | None = None
        self.last_receive = -math.inf
        self.silent_for = 0.0

    def update(self, wall: float, latest_receive: float) -> bool:
        """True when joint_states have been silent for longer than the timeout."""
        step = 0.0 if self.last_wall is None else min(max(wall - self.last_wall, 0.0), self.max_step)
        self.last_wall = wall
        if latest_receive != self.last_receive:
            self.last_receive = latest_receive
            self.silent_for = min(max(wall - latest_receive, 0.0), self.max_step)
        else:
            self.silent_for += step
        return self.silent_for > self.timeout


class StateBuffer:
    """Latest joint state, plus every sample while a goal records."""

    def __init__(self):
        self.lock = threading.Lock()
        self.latest: tuple[float, np.ndarray] | None = None
        self.latest_receive = -math.inf
        self._recording: list | None = None

    def add(self, stamp: float, q: np.ndarray, receive: float) -> None:
        with self.lock:
            self.latest = (stamp, q)
            self.latest_receive = receive
            if self._recording is not None:
                self._recording.append((stamp, q))

    def start(self) -> None:
        with self.lock:
            self._recording = []

    def take(self) -> tuple[np.ndarray, np.ndarray]:
        with self.lock:
            batch, self._recording = (self._recording or []), ([] if self._recording is not None else None)
        if not batch:
            return np.empty(0), np.empty((0, 4))
        return np.array([b[0] for b in batch]), np.array([b[1] for b in batch])

    def stop(self) -> None:
        with self.lock:
            self._recording = None


# ------------------------------------------------------------------------------------------------

def _finite_nonnegative(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value) or value < 0:
        raise GoalFailure(Code.INVALID_INPUT, f"{name}: must be a finite number >= 0, got {value}")
    return value


def pose_as_x(position, orientation, name: str) -> np.ndarray:
    """(x, y, z, yaw) of a position + quaternion; GoalFailure for NaN, non-unit and tilted orientations."""
    X, code, message = pose_to_x(position, orientation)
    if X is None:
        raise GoalFailure(code, f"{name}: {message}")
    return np.array(X)


def stamp_to_seconds(stamp) -> float:
    return stamp.sec + stamp.nanosec * 1e-9


def seconds_to_stamp(t: float) -> TimeMsg:
    sec = math.floor(t)
    nanosec = int(round((t - sec) * 1e9))
    if nanosec >= 1_000_000_000:
        sec, nanosec = sec + 1, nanosec - 1_000_000_000
    return TimeMsg(sec=int(sec), nanosec=nanosec)


def seconds_to_duration(t: float) -> DurationMsg:
    sec = math.floor(t)
    nanosec = int(round((t - sec) * 1e9))
    if nanosec >= 1_000_000_000:
        sec, nanosec = sec + 1, nanosec - 1_000_000_000
    return DurationMsg(sec=int(sec), nanosec=nanosec)


def yaw_orientation(phi: float):
    from geometry_msgs.msg import Quaternion

    x, y, z, w = yaw_quaternion(phi)
    return Quaternion(x=x, y=y, z=z, w=w)


# ------------------------------------------------------------------------------------------------

class TrajectoryNode(Node):
    def __init__(self, **kwargs: Any):
        super().__init__(NODE_NAME, **kwargs)
        params = default_parameters()
        robot = {k: v for k, v in params.items() if k.startswith(tuple(p.rstrip(".") for p in ROBOT_PREFIXES))}
        own = {k: params[k] for k in ("motion", "cycle", "approach", "timing", "tolerances")}
        try:
            declare_config_parameters(self, {**robot, **own}, ranges=RANGES, descriptions=DESCRIPTIONS)
        except InvalidParameterValueException as error:  # an override outside its declared range
            raise SystemExit(f"trajectory: invalid parameters: {error}") from error
        try:
            self._settings = Settings.from_parameters(self._current_parameters())
        except (ConfigError, TypeError, ValueError, KeyError) as error:
            raise SystemExit(f"trajectory: invalid parameters: {error}") from error
        self.add_on_set_parameters_callback(self._on_set_parameters)

        self._busy_lock = threading.Lock()
        self._busy = False
        self._states = StateBuffer()
        self._last_command: np.ndarray | None = None  # q where the last goal left the command at rest
        self._closing = False

        group = ReentrantCallbackGroup()
        reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self._trajectory_pub = self.create_publisher(JointTrajectory, "joint_trajectory", reliable)
        self._reference_pub = self.create_publisher(PoseStamped, "reference_pose", QoSProfile(depth=10))
        self._event_pub = self.create_publisher(CycleEvent, "cycle_events", reliable)
        self._metrics_pub = self.create_publisher(CycleMetrics, "cycle_metrics", reliable)
        self.create_subscription(JointState, "joint_states", self._on_joint_states, qos_profile_sensor_data,
                                 callback_group=MutuallyExclusiveCallbackGroup())
        # Drive states are optional (a bridge that does not publish them is trusted); when they come,
        # a drive that is not OPERATION_ENABLED refuses goals and aborts a running one.
        self._drive_states: dict[str, tuple[float, int, str]] = {}
        self._following: dict[int, tuple[float, float]] = {}  # joint index -> (received, following error)
        self._reported_delay = (-math.inf, 0.0)  # (received, the bridge's playback delay)
        self._delay = DelayEstimator(self._settings.timing["max_playback_delay"])
        self.create_subscription(DriveState, "drive_states", self._on_drive_state, QoSProfile(depth=20),
                                 callback_group=MutuallyExclusiveCallbackGroup())
        self.create_service(PlanCycle, "plan_cycle", self._plan_cycle_service, callback_group=group)
        self._run_server = ActionServer(self, RunCycles, "run_cycles", self._execute_run_cycles,
                                        callback_group=group, goal_callback=lambda _: GoalResponse.ACCEPT,
                                        cancel_callback=lambda _: CancelResponse.ACCEPT)
        self._move_server = ActionServer(self, MoveTo, "move_to", self._execute_move_to,
                                         callback_group=group, goal_callback=lambda _: GoalResponse.ACCEPT,
                                         cancel_callback=lambda _: CancelResponse.ACCEPT)
        self.get_logger().info("trajectory ready (plan_cycle, run_cycles, move_to; joint_states -> "
                               "joint_trajectory, reference_pose, cycle_events, cycle_metrics)")

    def close(self) -> None:
        self._closing = True

    # ------------------------------------------------------------------------------ parameters
    def _current_parameters(self, updates: dict | None = None) -> dict:
        flat = flatten(nested_parameters(self, ROBOT_PREFIXES + OWN_PREFIXES))
        for name, value in (updates or {}).items():
            flat[name] = list(value) if isinstance(value, (list, tuple)) or hasattr(value, "tolist") else value
        return unflatten(flat)

    def _on_set_parameters(self, parameters) -> SetParametersResult:
        updates = {p.name: p.value for p in parameters}
        try:
            settings = Settings.from_parameters(self._current_parameters(updates))
        except (ConfigError, PlanningError, TypeError, ValueError, KeyError) as error:
            message = getattr(error, "message", str(error))
            return SetParametersResult(successful=False, reason=f"rejected, keeping the last good settings: {message}")
        self._settings = settings
        self.get_logger().info(f"settings updated: {', '.join(sorted(updates))}")
        return SetParametersResult(successful=True)

    # ------------------------------------------------------------------------------ joint states
    def _now(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def _on_joint_states(self, msg: JointState) -> None:
        names = self._settings.model.joint_names
        positions = list(msg.position)
        if msg.name:
            if len(msg.name) != len(positions):
                return
            index = {name: k for k, name in enumerate(msg.name)}
            if not all(name in index for name in names):
                return
            q = np.array([positions[index[name]] for name in names], dtype=float)
        elif len(positions) == 4:
            q = np.array(positions, dtype=float)
        else:
            return
        if not np.all(np.isfinite(q)):
            return
        now = self._now()
        stamp = stamp_to_seconds(msg.header.stamp)
        self._states.add(stamp if stamp > 0 else now, q, now)

    def _on_drive_state(self, msg: DriveState) -> None:
        now = self._now()
        self._drive_states[msg.joint_name] = (now, int(msg.state), msg.state_name)
        names = self._settings.model.joint_names
        commanded = msg.position + msg.following_error
        if msg.joint_name in names and math.isfinite(msg.following_error):
            self._following[names.index(msg.joint_name)] = (now, msg.following_error)
        if math.isfinite(msg.playback_delay) and msg.playback_delay >= 0:
            self._reported_delay = (now, msg.playback_delay)
        if msg.joint_name in names and math.isfinite(commanded):
            stamp = stamp_to_seconds(msg.header.stamp)
            self._delay.add(stamp if stamp > 0 else now, names.index(msg.joint_name), commanded)

    def _following_errors(self, now: float, max_age: float = 0.1) -> np.ndarray | None:
        """The drives' following errors (commanded on the bridge's clock minus actual), NaN where one is
        older than max_age; None if the bridge has not reported all four (it publishes no drive_states).

        The bridge plays the trajectory on its own clock, as a trajectory controller does, so this is the
        path error FollowJointTrajectory checks; comparing joint_states with the plan instead would count
        the bridge's playback delay (paused for missed SYNC periods) as error.
        """
        entries = [self._following.get(k) for k in range(4)]
        if any(entry is None for entry in entries):
            return None
        return np.array([entry[1] if now - entry[0] <= max_age else math.nan for entry in entries])

    def _drive_problem(self) -> str:
        """Why the drives cannot move now ('' if they can or if no drive states are published)."""
        now = self._now()
        problems = [f"{name} is {state_name or state}" for name, (stamp, state, state_name)
                    in sorted(self._drive_states.items())
                    if now - stamp < 2.0 and state != DriveState.OPERATION_ENABLED]
        return "; ".join(problems)

    # ------------------------------------------------------------------------------ requests
    def _limits_from_msg(self, msg, settings: Settings) -> tuple[ToolLimits, bool]:
        base = settings.limits
        values = {}
        for name in ("max_speed", "max_acceleration", "max_jerk", "max_yaw_rate", "max_yaw_acceleration",
                     "max_yaw_jerk"):
            value = float(getattr(msg, name))
            if not math.isfinite(value) or value < 0:
                raise GoalFailure(Code.INVALID_INPUT, f"limits.{name}: must be finite and >= 0 (0 = configured), "
                                  f"got {value}")
            values[name] = value if value > 0 else getattr(base, name)
        per_axis = bool(msg.per_axis) or base.per_axis
        scaling = settings.torque_scaling and not msg.no_torque_scaling
        return ToolLimits(**values, per_axis=per_axis), scaling

    def _cycle_from_msg(self, spec: CycleSpec, settings: Settings) -> CycleGeometry:
        cfg = settings.cycle
        is_default = (spec.type == CycleSpec.TYPE_ADEPT and spec.center.x == spec.center.y == spec.center.z == 0
                      and spec.length == spec.direction == spec.lift_height == spec.clearance_height
                      == spec.rotation == spec.dwell_time == 0)
        for name in ("length", "direction", "lift_height", "clearance_height", "rotation", "dwell_time"):
            if not math.isfinite(getattr(spec, name)):
                raise GoalFailure(Code.INVALID_INPUT, f"cycle.{name}: NaN or infinity")
        for name in ("length", "lift_height", "clearance_height", "dwell_time"):
            if getattr(spec, name) < 0:
                raise GoalFailure(Code.INVALID_INPUT, f"cycle.{name}: must not be negative, got {getattr(spec, name)}")
        lift = spec.lift_height or cfg["lift_height"]
        clearance = spec.clearance_height or min(cfg["clearance_height"], lift)
        if clearance > lift:
            raise GoalFailure(Code.INVALID_INPUT, f"cycle.clearance_height ({clearance}) exceeds lift_height ({lift})")
        if is_default:
            return CycleGeometry.adept(cfg["center"], cfg["length"], cfg["direction"], cfg["lift_height"],
                                       cfg["clearance_height"], cfg["rotation"], cfg["dwell_time"])
        if spec.type == CycleSpec.TYPE_ADEPT:
            center = (spec.center.x, spec.center.y, spec.center.z)
            if not all(math.isfinite(v) for v in center):
                raise GoalFailure(Code.INVALID_INPUT, "cycle.center: NaN or infinity")
            if center == (0.0, 0.0, 0.0):
                center = tuple(cfg["center"])  # the base origin is never a cycle centre: "configured"
            try:
                return CycleGeometry.adept(center, spec.length or cfg["length"], spec.direction, lift, clearance,
                                           spec.rotation, spec.dwell_time)
            except PlanningError as error:
                raise GoalFailure(error.code, error.message) from error
        if spec.type == CycleSpec.TYPE_PICK_PLACE:
            pick = pose_as_x(spec.pick.position, spec.pick.orientation, "cycle.pick")
            place = pose_as_x(spec.place.position, spec.place.orientation, "cycle.place")
            return CycleGeometry(pick, place, lift, clearance, spec.dwell_time)
        raise GoalFailure(Code.INVALID_INPUT, f"cycle.type: unknown type {spec.type} (0 Adept, 1 pick/place)")

    def _check_endpoints(self, settings: Settings, poses: list[np.ndarray], names: list[str]) -> None:
        """Reachability of the end points first: a clearer message than a failed sample mid-plan."""
        ik = settings.kinematics.inverse(np.array(poses))
        for k, code in enumerate(np.asarray(ik.code)):
            if int(code) != Code.SUCCESS:
                raise GoalFailure(Code(int(code)), f"{names[k]} pose ({', '.join(f'{v:.4f}' for v in poses[k])}) "
                                  f"is not usable: {Code(int(code)).name}")

    def _plan_cycle(self, spec: CycleSpec, limits_msg, settings: Settings) -> tuple[JointPlan, CycleGeometry, ToolLimits]:
        geometry = self._cycle_from_msg(spec, settings)
        limits, scaling = self._limits_from_msg(limits_msg, settings)
        self._check_endpoints(settings, [geometry.pick, geometry.place], ["pick", "place"])
        try:
            plan = settings.checker.plan(lambda lim: plan_cycle(geometry, lim), limits, allow_scaling=scaling)
        except PlanningError as error:
            raise GoalFailure(error.code, error.message) from error
        return plan, geometry, limits

    # ------------------------------------------------------------------------------ plan_cycle
    def _plan_cycle_service(self, request: PlanCycle.Request, response: PlanCycle.Response):
        settings = self._settings
        try:
            plan, geometry, limits = self._plan_cycle(request.cycle, request.limits, settings)
        except GoalFailure as failure:
            response.code = error_code(failure.code, failure.message)
            response.feasible = False
            response.reason = failure.message
            response.torque_limits = [float(v) for v in settings.dynamics.torque_limits]
            response.limit_kind = "per_axis" if (request.limits.per_axis or settings.limits.per_axis) else "tool_point"
            return response
        except Exception as error:  # a service must answer, and the node must keep running
            self.get_logger().error(f"plan_cycle failed: {error!r}")
            response.code = error_code(Code.PLANNING_FAILED, f"internal error: {error!r}")
            response.reason = response.code.message
            return response
        self._fill_plan_response(response, plan, limits)
        return response

    @staticmethod
    def _fill_plan_response(response, plan: JointPlan, limits: ToolLimits) -> None:
        peaks = plan.tool_peaks
        response.feasible = plan.feasible
        response.code = error_code(plan.code, plan.message)
        if plan.feasible:
            response.reason = "; ".join(plan.adjustments)
        else:
            response.reason = plan.message
        response.duration = plan.duration
        response.peak_speed = peaks["speed"]
        response.peak_acceleration = peaks["acceleration"]
        response.peak_jerk = peaks["jerk"]
        response.peak_joint_velocities = [float(v) for v in np.nan_to_num(plan.peak_joint_velocities)]
        response.peak_joint_torques = [float(v) for v in np.nan_to_num(plan.peak_torques)]
        response.torque_limits = [float(v) for v in plan.torque_limits]
        response.time_scaling = float(plan.time_scaling)
        response.min_singularity_margin = float(np.nan_to_num(plan.min_margin))
        response.limit_kind = limits.kind

    # ------------------------------------------------------------------------------ goals
    def _acquire(self) -> bool:
        with self._busy_lock:
            if self._busy:
                return False
            self._busy = True
            return True

    def _release(self) -> None:
        with self._busy_lock:
            self._busy = False

    def _current_state(self, settings: Settings) -> tuple[np.ndarray, np.ndarray]:
        """(q, X) where the command rests now: the last goal's end if the robot is there, else measured."""
        problem = self._drive_problem()
        if problem:
            raise GoalFailure(Code.DRIVE_FAULT, f"drives not ready: {problem} (call the bridge's enable)")
        latest = self._states.latest
        if latest is None or self._now() - self._states.latest_receive > settings.timing["state_timeout"]:
            raise GoalFailure(Code.TIMED_OUT, "no recent joint_states: cannot tell where the robot is")
        q = latest[1]
        if self._last_command is not None and np.max(np.abs(self._last_command - q)) <= settings.tolerances["goal"]:
            q = self._last_command
        fk = settings.kinematics.forward(q[None, :])
        if int(fk.code[0]) != Code.SUCCESS:
            raise GoalFailure(Code(int(fk.code[0])), f"the measured joints {q.tolist()} give no usable pose "
                              f"({Code(int(fk.code[0])).name})")
        return q, np.asarray(fk.X)[0]

    def _make_piece(self, kind: str, start: float, trajectory, plan: JointPlan, settings: Settings,
                    cycle_index: int | None = None) -> Piece:
        period = settings.timing["sample_period"]
        samples = trajectory.sample(period)
        breakdown = settings.dynamics.torques(samples.X, samples.Xd, samples.Xdd)
        if not np.all(breakdown.valid) or not np.all(np.isfinite(breakdown.q)):
            raise GoalFailure(Code.PLANNING_FAILED, "output samples failed the kinematics after the check passed")
        return Piece(kind, start, trajectory, plan, samples.t, breakdown.q, breakdown.qd, breakdown.qdd,
                     cycle_index)

    def _send(self, piece: Piece) -> None:
        # Stamps are plan times: the bridge adds its own playback delay (paused clock) to a trajectory
        # that continues the one playing, so back-to-back pieces join exactly.
        msg = JointTrajectory()
        msg.header.stamp = seconds_to_stamp(piece.start)
        msg.header.frame_id = self._settings.model.base_frame
        msg.joint_names = list(self._settings.model.joint_names)
        points = []
        for k in range(len(piece.out_t)):
            points.append(JointTrajectoryPoint(positions=piece.out_q[k].tolist(),
                                               velocities=piece.out_qd[k].tolist(),
                                               accelerations=piece.out_qdd[k].tolist(),
                                               time_from_start=seconds_to_duration(float(piece.out_t[k]))))
        msg.points = points
        self._trajectory_pub.publish(msg)
        piece.sent = True

    def _event(self, event: int, t: float, index: int = 0, planned: float = 0.0,
               code: Code = Code.SUCCESS, message: str = "") -> None:
        msg = CycleEvent(event=event, cycle_index=index, planned_duration=float(planned),
                         code=error_code(code, message))
        msg.header.stamp = seconds_to_stamp(t)
        msg.header.frame_id = self._settings.model.base_frame
        self._event_pub.publish(msg)

    def _publish_reference(self, timeline: Timeline, t: float, wall: float) -> None:
        """The planned TCP pose at plan time t, stamped with the wall time it is played at."""
        X = timeline.reference(t)
        if X is None:
            return
        msg = PoseStamped()
        msg.header.stamp = seconds_to_stamp(wall)
        msg.header.frame_id = self._settings.model.base_frame
        msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (float(v) for v in X[:3])
        msg.pose.orientation = yaw_orientation(float(X[3]))
        self._reference_pub.publish(msg)

    def _stop(self, timeline: Timeline, settings: Settings, reason: str) -> Piece:
        """Jerk-limited stop along the planned path, taking over shortly from now."""
        lead = min(0.05, settings.timing["start_delay"])
        t_stop = self._now() - timeline.delay + lead  # plan time
        piece = timeline.piece_at(t_stop)
        if piece is None or t_stop >= timeline.end:
            # Not moving yet, or already done: hold where the command rests (replaces what is queued).
            rest_piece = piece if piece is not None else timeline.pieces[0]
            X = rest_piece.trajectory.evaluate(np.array([0.0 if piece is None else rest_piece.duration]))[0, 0]
            trajectory = CartesianTrajectory([hold(X, 0.0)], settings.limits)
        else:
            local = t_stop - piece.start
            state = piece.trajectory.evaluate(np.array([local]))
            at_rest = np.all(np.abs(state[1, 0]) < 1e-9) and np.all(np.abs(state[2, 0]) < 1e-6)
            trajectory = None
            if at_rest:
                trajectory = CartesianTrajectory([hold(state[0, 0], 0.0)], settings.limits)
            else:
                for gentleness in (1.0, 2.0, 4.0):
                    try:
                        candidate = plan_stop(piece.trajectory, local, gentleness) \
                            if hasattr(piece.trajectory, "segments") else None
                    except PlanningError:
                        candidate = None
                    if candidate is None:
                        break
                    if settings.checker.check(candidate).feasible:
                        trajectory = candidate
                        break
                if trajectory is None:  # the plan itself reaches rest sooner (or the stop failed): finish it
                    trajectory = _Tail(piece.trajectory, local)
        plan = settings.checker.check(trajectory)
        timeline.truncate(t_stop)
        stop = timeline.add(self._make_piece("stop", t_stop, trajectory, plan, settings))
        self._send(stop)
        self.get_logger().info(f"stopping ({reason}): {stop.duration:.3f} s from t = {t_stop:.3f}")
        return stop

    # ------------------------------------------------------------------------------ monitor
    def _monitor(self, goal_handle, timeline: Timeline, settings: Settings, path_tolerance: float,
                 on_tick=None, feedback=None) -> dict:
        """Play the timeline: send pieces one ahead, watch joint_states, stop on cancel or violations.

        Returns {'code', 'message', 'max_error', 'samples': (t, q) recorded}.
        """
        timing = settings.timing
        period = 1.0 / timing["reference_rate"]
        recorded_t: list[np.ndarray] = []
        recorded_q: list[np.ndarray] = []
        recorded_plan_t: list[np.ndarray] = []
        following_t: list[float] = []            # plan times of the drives' following errors ...
        following_e: list[np.ndarray] = []       # ... (4,), NaN where stale: the cycles' tracking errors
        estimator = self._delay
        estimator.maximum = timing["max_playback_delay"]
        estimator.start()
        max_error = 0.0
        code, message = Code.SUCCESS, ""
        stopping: Piece | None = None
        paused_logged = False
        silence = SilenceWatch(timing["state_timeout"], period)
        while not self._closing:
            wall = self._now()
            now = wall - timeline.delay  # plan time
            # Send every piece that starts before the one playing ends (one ahead).
            playing = timeline.piece_at(now)
            horizon = now + max(timing["start_delay"], playing.duration if playing else 0.0)
            for piece in timeline.pieces:
                if not piece.sent and piece.start <= horizon:
                    self._send(piece)
            t_meas, q_meas = self._states.take()
            reported_at, reported = self._reported_delay
            if wall - reported_at < 0.2:  # the bridge says how late it plays: exact, no estimate needed
                timeline.delay = delay = reported
            else:
                delay = estimator.update(timeline, wall)
            if len(t_meas):
                plan_t = t_meas - delay
                recorded_t.append(t_meas)
                recorded_q.append(q_meas)
                recorded_plan_t.append(plan_t)
                errors = np.abs(q_meas - timeline.commanded(plan_t))
                # Judged on receipt times: after a stall of this process a generous age is needed.
                following = self._following_errors(wall, max_age=timing["state_timeout"])
                current = (q_meas[-1] - timeline.commanded(plan_t[-1:])[0]) if following is None else \
                    np.nan_to_num(following)
                if following is not None and np.any(np.isfinite(following)):
                    errors = np.abs(following[np.isfinite(following)])[None, :]
                    following_t.append(now)
                    following_e.append(following)
                    if not np.all(np.isfinite(following)) and not paused_logged:
                        paused_logged = True
                        stale = [settings.model.joint_names[k] for k in range(4) if not math.isfinite(following[k])]
                        self.get_logger().warning(f"no fresh drive_states of {', '.join(stale)}: the path "
                                                  "is judged on the other joints' following errors meanwhile")
                elif following is not None:
                    # The bridge reports its following errors but none is fresh (this process stalled):
                    # no path measurement now. joint_states against the plan is no substitute at these
                    # speeds: the time a position was measured on the bridge's (paused) clock is only
                    # known to a few SYNC periods, tens of mrad at 30 rad/s. The bridge itself checks the
                    # following error at every SYNC; the path is judged again with the next drive_states.
                    errors = None
                worst = float(np.max(errors)) if errors is not None else 0.0
                max_error = max(max_error, worst)
                if stopping is None and worst > path_tolerance:
                    k = min(int(np.argmax(np.max(errors, axis=1))), len(t_meas) - 1)
                    code = Code.PATH_TOLERANCE_VIOLATED
                    message = (f"joint tracking error {worst:.4g} rad above the path tolerance "
                               f"{path_tolerance:.4g} rad at t = {t_meas[k]:.3f} (playback delay "
                               f"{delay * 1e3:.0f} ms)")
                    stopping = self._stop(timeline, settings, message)
                if feedback is not None:
                    feedback(now, plan_t[-1], current)
            if silence.update(wall, self._states.latest_receive) and stopping is None:
                code, message = Code.TIMED_OUT, f"no joint_states for {timing['state_timeout']:.3g} s"
                stopping = self._stop(timeline, settings, message)
            if stopping is None:
                problem = self._drive_problem()
                if problem:
                    code, message = Code.DRIVE_FAULT, f"drive fault while moving: {problem}"
                    stopping = self._stop(timeline, settings, message)
            if stopping is None and goal_handle.is_cancel_requested:
                code, message = Code.CANCELED, "canceled; stopped jerk-limited along the path"
                stopping = self._stop(timeline, settings, "cancel requested")
            self._publish_reference(timeline, now, wall)
            if on_tick is not None:
                on_tick(now, stopping is not None)
            if now >= timeline.end:
                break
            time.sleep(period)
        estimator.stop()
        if self._closing and code == Code.SUCCESS:
            code, message = Code.CANCELED, "node shutting down"
        if timeline.delay > 0:
            self.get_logger().info(f"bridge playback delay at the end: {timeline.delay * 1e3:.0f} ms")
        cat = lambda parts, empty: np.concatenate(parts) if parts else empty  # noqa: E731
        return {"code": code, "message": message, "max_error": max_error, "t": cat(recorded_t, np.empty(0)),
                "q": cat(recorded_q, np.empty((0, 4))), "tp": cat(recorded_plan_t, np.empty(0)),
                "following_t": np.array(following_t), "following": np.array(following_e).reshape(-1, 4)}

    def _settle(self, timeline: Timeline, settings: Settings, goal_tolerance: float, goal_time: float,
                record: dict) -> tuple[float, float | None]:
        """Wait up to goal_time after the end for every joint to be within goal_tolerance of the final
        command; returns (final error, settle time or None)."""
        target = timeline.commanded(np.array([timeline.end]))[0]
        deadline = timeline.end + timeline.delay + goal_time
        error = math.inf
        while True:
            t_meas, q_meas = self._states.take()
            if len(t_meas):
                record["t"] = np.concatenate([record["t"], t_meas])
                record["q"] = np.concatenate([record["q"], q_meas])
                record["tp"] = np.concatenate([record["tp"], t_meas - timeline.delay])
            if len(record["t"]):
                after = record["tp"] >= timeline.end - 1e-9
                errors = np.max(np.abs(record["q"] - target), axis=1)
                error = float(errors[-1])
                inside = errors <= goal_tolerance
                if after.any() and inside[-1]:
                    outside = np.flatnonzero(~inside)
                    settle = float(record["t"][outside[-1] + 1]) if outside.size else float(record["t"][0])
                    return error, settle
            if self._now() > deadline or self._closing:
                return error, None
            time.sleep(0.005)

    # ------------------------------------------------------------------------------ run_cycles
    def _execute_run_cycles(self, goal_handle):
        return self._execute_goal(goal_handle, RunCycles.Result(), self._run_cycles, "run_cycles")

    def _execute_goal(self, goal_handle, result, body, name: str):
        """One goal at a time; every failure becomes a coded, aborted result (never a dead node)."""
        if not self._acquire():
            result.code = error_code(Code.BUSY, "another goal is active; goals are rejected, not preempted")
            goal_handle.abort()
            return result
        settings = self._settings
        try:
            return body(goal_handle, settings, result)
        except GoalFailure as failure:
            result.code = error_code(failure.code, failure.message)
            self.get_logger().warn(f"{name}: {failure.code.name}: {failure.message}")
            goal_handle.abort()
            return result
        except Exception as error:  # never leave a goal hanging or the node dead
            self.get_logger().error(f"{name} failed: {error!r}")
            result.code = error_code(Code.PLANNING_FAILED, f"internal error: {error!r}")
            goal_handle.abort()
            return result
        finally:
            self._states.stop()
            self._release()

    def _tolerances(self, request, settings: Settings) -> tuple[float, float, float]:
        tol = settings.tolerances
        path = _finite_nonnegative("path_tolerance", getattr(request, "path_tolerance", 0.0)) or tol["path"]
        goal = _finite_nonnegative("goal_tolerance", request.goal_tolerance) or tol["goal"]
        goal_time = _finite_nonnegative("goal_time_tolerance", getattr(request, "goal_time_tolerance", 0.0)) \
            or tol["goal_time"]
        return path, goal, goal_time

    def _approach(self, timeline: Timeline, settings: Settings, q_now: np.ndarray, X_now: np.ndarray,
                  target: np.ndarray, start: float) -> float:
        """Add a straight move from the resting pose to the target if the robot is not there yet."""
        ik = settings.kinematics.inverse(target[None, :])
        if np.max(np.abs(np.asarray(ik.q)[0] - q_now)) <= settings.tolerances["at_start"]:
            return start
        try:
            plan = settings.checker.plan(lambda lim: CartesianTrajectory([plan_line(X_now, target, lim)], lim),
                                         settings.approach)
        except PlanningError as error:
            raise GoalFailure(error.code, f"approach move: {error.message}") from error
        if not plan.feasible:
            raise GoalFailure(plan.code, f"approach move to the cycle's start: {plan.message}")
        piece = timeline.add(self._make_piece("approach", start, plan.trajectory, plan, settings))
        return piece.end

    def _run_cycles(self, goal_handle, settings: Settings, result):
        request = goal_handle.request
        if request.cycles < 1 or request.cycles > settings.cycle["max_cycles"]:
            raise GoalFailure(Code.INVALID_INPUT, f"cycles: must be in [1, {settings.cycle['max_cycles']}], "
                              f"got {request.cycles}")
        path_tol, goal_tol, goal_time = self._tolerances(request, settings)
        plan, geometry, limits = self._plan_cycle(request.cycle, request.limits, settings)
        if not plan.feasible:
            raise GoalFailure(plan.code, plan.message)
        q_now, X_now = self._current_state(settings)
        self._states.start()
        t0 = self._now() + settings.timing["start_delay"]
        timeline = Timeline()
        cycle_start = self._approach(timeline, settings, q_now, X_now, geometry.pick, t0)
        period = plan.duration
        n = int(request.cycles)
        # Several cycles go out per message (about timing.message_duration s): fewer junctions between
        # messages, and a long run is still sent piece by piece as it goes, never built up front.
        per_block = max(1, min(n, int(settings.timing["message_duration"] // period)))
        single = self._make_piece("cycle", cycle_start, plan.trajectory, plan, settings, 0)
        blocks: dict[int, Piece] = {}
        windows: list[CycleWindow] = []
        state = {"added": 0, "started": -1, "finished": -1, "stopping": False}
        tool_peaks = plan.tool_peaks

        def add_block(start: float) -> None:
            count = min(per_block, n - state["added"])
            if count not in blocks:
                blocks[count] = _repeat_piece(single, count, period)
            template = blocks[count]
            timeline.add(Piece("cycle", start, template.trajectory, template.plan, template.out_t,
                               template.out_q, template.out_qd, template.out_qdd, state["added"]))
            for j in range(count):
                windows.append(CycleWindow(state["added"] + j, start + j * period, start + (j + 1) * period,
                                           plan.trajectory))
            state["added"] += count

        add_block(cycle_start)
        self._event(CycleEvent.RUN_START, t0, 0, cycle_start - t0 + n * period)

        def add_blocks(now: float) -> None:
            while state["added"] < n and not state["stopping"] and \
                    timeline.pieces[-1].start <= now + settings.timing["start_delay"]:
                add_block(timeline.pieces[-1].end)

        last_feedback = [-math.inf]

        def window_at(t: float) -> CycleWindow | None:
            for window in reversed(windows):
                if window.start <= t:
                    return window if t <= window.end else None
            return None

        def feedback(now: float, t_meas: float, joint_errors: np.ndarray) -> None:
            window = window_at(t_meas)
            if window is None or now - last_feedback[0] < 0.05:
                return
            last_feedback[0] = now
            msg = RunCycles.Feedback(cycle_index=window.cycle_index, time_in_cycle=float(t_meas - window.start),
                                     tracking_error=float(np.max(np.abs(joint_errors))),
                                     joint_errors=[float(v) for v in joint_errors])
            goal_handle.publish_feedback(msg)

        def on_tick(now: float, stopping: bool) -> None:
            state["stopping"] = state["stopping"] or stopping
            add_blocks(now)
            stop_start = timeline.pieces[-1].start if timeline.pieces[-1].kind == "stop" else math.inf
            for window in windows[state["finished"] + 1:]:
                k = window.cycle_index
                if k > state["started"] and now >= window.start and window.start < stop_start:
                    state["started"] = k
                    self._event(CycleEvent.CYCLE_START, window.start + timeline.delay, k, period)
                if k > state["finished"] and now >= window.end and k <= state["started"] \
                        and window.end <= stop_start + 1e-9:
                    state["finished"] = k
                    self._event(CycleEvent.CYCLE_END, window.end + timeline.delay, k, period)

        record = self._monitor(goal_handle, timeline, settings, path_tol, on_tick, feedback)
        on_tick(self._now(), True)
        code, message = record["code"], record["message"]
        final_error, settle = self._settle(timeline, settings, goal_tol, goal_time, record)
        self._last_command = timeline.commanded(np.array([timeline.end]))[0]
        if code == Code.SUCCESS and settle is None:
            code = Code.GOAL_TOLERANCE_VIOLATED
            message = (f"final joint error {final_error:.4g} rad above the goal tolerance {goal_tol:.4g} rad "
                       f"{goal_time:.3g} s after the planned end")
        stop_start = timeline.pieces[-1].start if timeline.pieces[-1].kind == "stop" else math.inf
        completed = sum(1 for w in windows if w.end <= min(stop_start, timeline.end) + 1e-9)
        times = self._cycle_times(windows, completed, record, settle if code == Code.SUCCESS else None,
                                  goal_tol, plan)
        self._publish_metrics(windows[:completed], times, record, plan, geometry, settings, tool_peaks)
        result.cycle_times = [float(t) for t in times]
        result.planned_cycle_time = float(period)
        result.max_tracking_error = float(record["max_error"])
        result.time_scaling = float(plan.time_scaling)
        result.code = error_code(code, message)
        self._event(CycleEvent.RUN_END, self._now(), max(0, completed - 1), 0.0, code, message)
        if code == Code.SUCCESS:
            goal_handle.succeed()
        elif code == Code.CANCELED and goal_handle.is_cancel_requested:
            goal_handle.canceled()
        else:
            goal_handle.abort()
        return result

    def _cycle_times(self, cycles: list["CycleWindow"], completed: int, record: dict, settle: float | None,
                     tolerance: float, plan: JointPlan) -> list[float]:
        """Measured times of the first `completed` cycles.

        Start of motion = the measured joints leave the cycle's start point by more than the goal
        tolerance. A cycle lasts from its start of motion to the next cycle's; the last one of a run ends
        when the joints have settled within the goal tolerance at the start point, plus the part of the
        plan the robot spends inside that tolerance (final approach and dwell). With perfect tracking
        (any constant delay) every measured time equals the planned one.
        """
        if not completed or not len(record["t"]):
            return [math.nan] * completed
        t, q, tp = record["t"], record["q"], record["tp"]
        q_start = plan.q[0]
        distance = np.max(np.abs(q - q_start), axis=1)
        plan_distance = np.max(np.abs(plan.q - q_start), axis=1)
        moving = np.flatnonzero(plan_distance > tolerance)
        if not moving.size:
            return [plan.duration] * completed
        depart_local = _crossing(plan.t, plan_distance, int(moving[0]), tolerance)
        last = int(moving[-1])
        arrive_local = (_crossing(plan.t[::-1], plan_distance[::-1], len(plan.t) - 1 - last, tolerance)
                        if last + 1 < len(plan.t) else float(plan.t[-1]))
        # The plan stays inside the tolerance from arrive_local of one cycle to depart_local of the
        # next; the measured joints enter that ball (late if they lag) and leave it: the departure.
        inside_before = plan.duration - arrive_local
        departures = []
        for window in cycles[:completed + 1]:
            i0 = int(np.searchsorted(tp, window.start - inside_before))
            inside = np.flatnonzero(distance[i0:] <= tolerance)
            if not inside.size:
                departures.append(math.nan)
                continue
            j = i0 + int(inside[0])
            outside = np.flatnonzero(distance[j:] > tolerance)
            departure = _crossing(t, distance, j + int(outside[0]), tolerance) if outside.size else math.nan
            if outside.size:  # the departure must fall within its own cycle (on the plan clock)
                k_out = j + int(outside[0])
                departure_plan = departure + (tp[k_out] - t[k_out])
                departure = departure if departure_plan <= window.end else math.nan
            departures.append(departure)
        times = []
        for k in range(completed):
            if k + 1 < len(departures) and math.isfinite(departures[k + 1]):
                times.append(departures[k + 1] - departures[k])
            elif k == completed - 1 and settle is not None and math.isfinite(departures[k]):
                times.append(settle - departures[k] + (plan.duration - arrive_local) + depart_local)
            else:
                times.append(math.nan)
        return times

    def _publish_metrics(self, cycles: list["CycleWindow"], times: list[float], record: dict, plan: JointPlan,
                         geometry: CycleGeometry, settings: Settings, tool_peaks: dict) -> None:
        t, q = record["tp"], record["q"]  # plan times: windows and planned poses are on the plan clock
        X_meas = None
        if len(t):
            fk = settings.kinematics.forward(q)
            X_meas = np.asarray(fk.X)
        pick, place = geometry.pick, geometry.place
        direction = place[:2] - pick[:2]
        length = float(np.linalg.norm(direction))
        unit = direction / length if length > 0 else np.zeros(2)
        z_low = min(pick[2], place[2])
        for piece, cycle_time in zip(cycles, times):
            msg = CycleMetrics(cycle_index=piece.cycle_index, cycle_time=float(cycle_time),
                               planned_cycle_time=float(plan.duration), peak_speed=tool_peaks["speed"],
                               peak_acceleration=tool_peaks["acceleration"], peak_jerk=tool_peaks["jerk"],
                               peak_torques=[float(v) for v in plan.peak_torques],
                               torque_limits=[float(v) for v in plan.torque_limits])
            msg.header.stamp = seconds_to_stamp(piece.end)
            msg.header.frame_id = settings.model.base_frame
            if X_meas is not None:
                inside = (t >= piece.start) & (t <= piece.end)
                if inside.any():
                    local = t[inside] - piece.start
                    msg.max_tracking_error = float(np.max(np.abs(q[inside] - plan.joint_state_at(local))))
                    # With the bridge's following errors, the same measure as the path check (see _monitor).
                    following_t, following = record.get("following_t"), record.get("following")
                    if following_t is not None and len(following_t):
                        judged = (following_t >= piece.start) & (following_t <= piece.end)
                        if judged.any() and np.isfinite(following[judged]).any():
                            msg.max_tracking_error = float(np.nanmax(np.abs(following[judged])))
                    planned = piece.trajectory.evaluate(local)[0]
                    valid = np.all(np.isfinite(X_meas[inside]), axis=1)
                    if valid.any():
                        measured = X_meas[inside][valid]
                        msg.max_tool_tracking_error = float(np.max(np.linalg.norm(
                            measured[:, :3] - planned[valid][:, :3], axis=1)))
                        s = (measured[:, :2] - pick[:2]) @ unit
                        msg.overshoot = float(max(0.0, np.max(-s), np.max(s - length),
                                                  np.max(z_low - measured[:, 2])))
            self._metrics_pub.publish(msg)

    # ------------------------------------------------------------------------------ move_to
    def _execute_move_to(self, goal_handle):
        return self._execute_goal(goal_handle, MoveTo.Result(), self._move_to, "move_to")

    def _move_to(self, goal_handle, settings: Settings, result):
        request = goal_handle.request
        frame = request.target.header.frame_id
        if frame not in ("", settings.model.base_frame):
            raise GoalFailure(Code.FRAME, f"unknown frame_id '{frame}' (only '{settings.model.base_frame}' or empty)")
        target = pose_as_x(request.target.pose.position, request.target.pose.orientation, "target")
        limits, scaling = self._limits_from_msg(request.limits, settings)
        lift = _finite_nonnegative("lift_height", request.lift_height) or settings.cycle["lift_height"]
        path_tol, goal_tol, goal_time = self._tolerances(request, settings)
        self._check_endpoints(settings, [target], ["target"])
        q_now, X_now = self._current_state(settings)
        clearance = min(settings.cycle["clearance_height"], lift)
        try:
            plan = settings.checker.plan(lambda lim: plan_move(X_now, target, lim, request.vertical_approach,
                                                               lift, clearance), limits, allow_scaling=scaling)
        except PlanningError as error:
            raise GoalFailure(error.code, error.message) from error
        if not plan.feasible:
            raise GoalFailure(plan.code, plan.message)
        self._states.start()
        timeline = Timeline()
        start = self._now() + settings.timing["start_delay"]
        timeline.add(self._make_piece("move", start, plan.trajectory, plan, settings))

        def feedback(now: float, t_meas: float, joint_errors: np.ndarray) -> None:
            goal_handle.publish_feedback(MoveTo.Feedback(time_from_start=float(max(0.0, t_meas - start)),
                                                         tracking_error=float(np.max(np.abs(joint_errors)))))

        record = self._monitor(goal_handle, timeline, settings, path_tol, None, feedback)
        code, message = record["code"], record["message"]
        final_error, settle = self._settle(timeline, settings, goal_tol, goal_time, record)
        self._last_command = timeline.commanded(np.array([timeline.end]))[0]
        if code == Code.SUCCESS and settle is None:
            code = Code.GOAL_TOLERANCE_VIOLATED
            message = f"final joint error {final_error:.4g} rad above the goal tolerance {goal_tol:.4g} rad"
        result.code = error_code(code, message)
        result.duration = float(plan.duration)
        result.final_error = float(final_error) if math.isfinite(final_error) else 0.0
        if code == Code.SUCCESS:
            goal_handle.succeed()
        elif code == Code.CANCELED and goal_handle.is_cancel_requested:
            goal_handle.canceled()
        else:
            goal_handle.abort()
        return result


def _crossing(t: np.ndarray, distance: np.ndarray, k: int, level: float) -> float:
    """Time where distance crosses level between samples k-1 and k (linear), or t[k]."""
    if k == 0 or distance[k] == distance[k - 1]:
        return float(t[k])
    frac = (level - distance[k - 1]) / (distance[k] - distance[k - 1])
    return float(t[k - 1] + np.clip(frac, 0.0, 1.0) * (t[k] - t[k - 1]))


def main(args: list[str] | None = None) -> int:
    return run_node(TrajectoryNode, args)


if __name__ == "__main__":
    import sys

    sys.exit(main())
