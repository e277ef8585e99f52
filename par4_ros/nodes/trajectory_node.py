"""Node `trajectory`: plans Adept cycles and moves, checks them against the kinematics and dynamics,
and sends them to the CAN bridge as whole, time-stamped JointTrajectory messages.

Interfaces (relative names):
- service `plan_cycle` (par4_msgs/PlanCycle): plan and check, no motion;
- action `run_cycles` (par4_msgs/RunCycles): N cycles, feedback with the tracking error from
  `joint_states`, result with every measured cycle time;
- action `move_to` (par4_msgs/MoveTo): jerk-limited point-to-point (or pick/place arch) move;
- publishes `joint_trajectory` (trajectory_msgs/JointTrajectory, to the bridge), `reference_pose`
  (geometry_msgs/PoseStamped, the planned TCP pose while executing), `cycle_events`
  (par4_msgs/CycleEvent) and `cycle_metrics` (par4_msgs/CycleMetrics); subscribes `joint_states`,
  `drive_states` and `joint_trajectory_results` (par4_msgs/TrajectoryResult: the bridge's answer to each
  trajectory; a piece of the running goal refused aborts it with the bridge's code and reason).

One goal at a time, over both actions, as control_msgs/FollowJointTrajectory servers do: the goal
response rejects a goal that arrives while another runs (the running goal is not preempted) and a goal
invalid on its face (goal_fields' ranges, frame, orientations), with the reason logged. Cancel, a path-tolerance violation and a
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

The node is a shell: the goal execution (timeline, pieces, monitoring, stops, cycle measurements) is
par4_ros.execution, without ROS; this file turns parameters and messages into its plain inputs and
its outcomes into messages.
"""
from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
from builtin_interfaces.msg import Duration as DurationMsg
from builtin_interfaces.msg import Time as TimeMsg
from geometry_msgs.msg import PoseStamped
from rcl_interfaces.msg import SetParametersResult
from rclpy.action import CancelResponse, GoalResponse
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from rclpy.exceptions import InvalidParameterValueException
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from par4_msgs.action import MoveTo, RunCycles
from par4_msgs.msg import CycleEvent, CycleMetrics, CycleSpec, DriveState, ErrorCode, TrajectoryResult
from par4_msgs.srv import PlanCycle

from ..codes import Code
from ..command_source import CallerRules
from ..config import ConfigError, flatten, unflatten
from ..dynamics import PARAMETER_RANGES as DYNAMICS_RANGES
# The execution core's names stay importable from here (tests and tools use them).
from ..execution import (CycleMetricsData, CyclesFeedback, CycleWindow, DelayEstimator, Event,  # noqa: F401
                         Execution, GoalFailure, MoveFeedback, Piece, RobotFeedback, Settings, SilenceWatch,
                         StateBuffer, Timeline, default_parameters, finite_nonnegative, sec_nanosec)
from ..goal_fields import FieldError, validate_goal
from ..memory_probe import release_free_memory
from ..motion_check import JointPlan
from ..trajectory import CycleGeometry, PlanningError, ToolLimits
from ..poses import DEFAULT_RULES, PoseRules, frame_problem
from .common import (POSE_INPUT_DEFAULTS, declare_config_parameters, error_code, nested_parameters, pose_rules,
                     pose_to_x, run_node, update_pose_rules, yaw_quaternion)
from .direct_loop import DirectLoop, DirectLoopGroup, direct_loop_available
from .identity import IdentifiedActionServer
from .kinematics_node import RANGES as MODEL_RANGES

NODE_NAME = "trajectory"
ROBOT_PREFIXES = ("geometry.", "limits.", "dynamics.", "joint_names", "base_frame", "tool_frame")
OWN_PREFIXES = ("motion.", "cycle.", "approach.", "timing.", "tolerances.")
GUARDED_ACTIONS = ("run_cycles", "move_to", "pick_place")  # callers.<action>: who may send goals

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
    "tolerances.stopped_velocity": (1e-6, 10.0),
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
    "cycle.touch_and_go": "touch the end points with zero velocity but upward acceleration (dwell_time 0)",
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
    "tolerances.stopped_velocity": "rad/s of measured joint speed at most for a goal to end at rest (where joint_states carry velocity)",
    "tolerances.at_start": "rad: this close to a cycle's start point needs no approach move",
    "callers.run_cycles": "node names that may send run_cycles goals ('*' = anyone); read-only",
    "callers.move_to": "node names that may send move_to goals ('*' = anyone); read-only",
    "callers.pick_place": "node names that may send pick_place goals ('*' = anyone); read-only",
}


STATE_QUEUE_DEPTH = 100  # joint_states (0.5 s at 200 Hz) and drive_states kept for a late callback


def pose_as_x(position, orientation, name: str, rules: PoseRules = DEFAULT_RULES) -> np.ndarray:
    """(x, y, z, yaw) of a position + quaternion (par4_ros.poses: q or -q, normalised within the norm
    tolerance, yaw in (-pi, pi]); GoalFailure for NaN, non-unit and tilted orientations."""
    X, code, message = pose_to_x(position, orientation, rules)
    if X is None:
        raise GoalFailure(code, f"{name}: {message}")
    return np.array(X)


def stamp_to_seconds(stamp) -> float:
    return stamp.sec + stamp.nanosec * 1e-9


def seconds_to_stamp(t: float) -> TimeMsg:
    sec, nanosec = sec_nanosec(t)
    return TimeMsg(sec=sec, nanosec=nanosec)


def seconds_to_duration(t: float) -> DurationMsg:
    sec, nanosec = sec_nanosec(t)
    return DurationMsg(sec=sec, nanosec=nanosec)


def yaw_orientation(phi: float):
    from geometry_msgs.msg import Quaternion

    x, y, z, w = yaw_quaternion(phi)
    return Quaternion(x=x, y=y, z=z, w=w)


def unmeasured_note(indices: list[int], completed: int, no_states: bool) -> str:
    """Why cycle times are missing from a result, in one sentence."""
    listed = ", ".join(str(k) for k in indices[:10]) + (", ..." if len(indices) > 10 else "")
    why = ("no joint_states arrived during the run" if no_states else
           "their start of motion (the joints leaving the start point by more than the goal tolerance) is "
           "not in the recorded joint_states: measurements missing or late around it, or the last cycle "
           "did not settle")
    return f"{len(indices)} of {completed} cycles could not be measured (cycles {listed}): {why}"


def finish_goal(goal_handle, code: Code) -> None:
    """The action's terminal state for a goal's outcome code."""
    if code == Code.SUCCESS:
        goal_handle.succeed()
    elif code == Code.CANCELED and goal_handle.is_cancel_requested:
        goal_handle.canceled()
    else:
        goal_handle.abort()


# ------------------------------------------------------------------------------------------------

def validate_request(kind: str, request, settings: Settings) -> None:
    """par4_ros.goal_fields' ranges, before any work; GoalFailure(INVALID_INPUT) naming the field."""
    try:
        validate_goal(kind, request, max_cycles=int(settings.cycle["max_cycles"]))
    except FieldError as error:
        raise GoalFailure(error.code, error.message) from None


class RosOutputs:
    """The execution's outputs as messages: joint_trajectory, reference_pose, cycle_events, cycle_metrics."""

    def __init__(self, node: "TrajectoryNode"):
        self.node = node
        reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self.trajectory_pub = node.create_publisher(JointTrajectory, "joint_trajectory", reliable)
        self.reference_pub = node.create_publisher(PoseStamped, "reference_pose", QoSProfile(depth=10))
        self.event_pub = node.create_publisher(CycleEvent, "cycle_events", reliable)
        self.metrics_pub = node.create_publisher(CycleMetrics, "cycle_metrics", reliable)

    @property
    def model(self):
        return self.node._settings.model  # noqa: SLF001

    def send(self, piece: Piece) -> None:
        # Stamps are plan times: the bridge adds its own playback delay (paused clock) to a trajectory
        # that continues the one playing, so back-to-back pieces join exactly.
        msg = JointTrajectory()
        msg.header.stamp = seconds_to_stamp(piece.start)
        msg.header.frame_id = self.model.base_frame
        msg.joint_names = list(self.model.joint_names)
        points = []
        for k in range(len(piece.out_t)):
            points.append(JointTrajectoryPoint(positions=piece.out_q[k].tolist(),
                                               velocities=piece.out_qd[k].tolist(),
                                               accelerations=piece.out_qdd[k].tolist(),
                                               time_from_start=seconds_to_duration(float(piece.out_t[k]))))
        msg.points = points
        self.trajectory_pub.publish(msg)

    def end_stream(self) -> None:
        """An empty JointTrajectory (ros2_control's stop): the bridge quick-stops a stream still playing."""
        msg = JointTrajectory()
        msg.header.frame_id = self.model.base_frame
        msg.joint_names = list(self.model.joint_names)
        self.trajectory_pub.publish(msg)

    def reference(self, X: np.ndarray, wall: float) -> None:
        """The planned TCP pose, stamped with the wall time it is played at."""
        msg = PoseStamped()
        msg.header.stamp = seconds_to_stamp(wall)
        msg.header.frame_id = self.model.base_frame
        msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (float(v) for v in X[:3])
        msg.pose.orientation = yaw_orientation(float(X[3]))
        self.reference_pub.publish(msg)

    def event(self, event: Event, t: float, index: int, planned: float, code: Code, message: str) -> None:
        msg = CycleEvent(event=int(event), cycle_index=index, planned_duration=float(planned),
                         code=error_code(code, message))
        msg.header.stamp = seconds_to_stamp(t)
        msg.header.frame_id = self.model.base_frame
        self.event_pub.publish(msg)

    def metrics(self, data: CycleMetricsData) -> None:
        msg = CycleMetrics(cycle_index=data.cycle_index, cycle_time=data.cycle_time,
                           planned_cycle_time=data.planned_cycle_time, peak_speed=data.peak_speed,
                           peak_acceleration=data.peak_acceleration, peak_jerk=data.peak_jerk,
                           peak_torques=data.peak_torques, torque_limits=data.torque_limits,
                           max_tracking_error=data.max_tracking_error,
                           max_tool_tracking_error=data.max_tool_tracking_error, overshoot=data.overshoot)
        msg.header.stamp = seconds_to_stamp(data.stamp)
        msg.header.frame_id = self.model.base_frame
        self.metrics_pub.publish(msg)


class TrajectoryNode(Node):
    def __init__(self, **kwargs: Any):
        super().__init__(NODE_NAME, **kwargs)
        params = default_parameters()
        robot = {k: v for k, v in params.items() if k.startswith(tuple(p.rstrip(".") for p in ROBOT_PREFIXES))}
        own = {k: params[k] for k in ("motion", "cycle", "approach", "timing", "tolerances")}
        # The pose rules of CycleSpec's pick/place and MoveTo's target (as the kinematics node's)
        own["pose_input"] = {**POSE_INPUT_DEFAULTS, **params.get("pose_input", {})}
        callers = {"callers": {**{name: ["*"] for name in GUARDED_ACTIONS}, **dict(params.get("callers", {}))}}
        try:
            declare_config_parameters(self, {**robot, **own, **callers}, ranges=RANGES, descriptions=DESCRIPTIONS,
                                      read_only=[f"callers.{name}" for name in callers["callers"]])
            self._callers = CallerRules.from_mapping(nested_parameters(self, ("callers.",)).get("callers", {}),
                                                     self.get_namespace())
        except (InvalidParameterValueException, ValueError) as error:  # out of range, or not a list of names
            raise SystemExit(f"trajectory: invalid parameters: {error}") from error
        try:
            self._rules = pose_rules(self)
        except ValueError as error:
            raise SystemExit(f"trajectory: invalid parameters: {error}") from error
        try:
            settings = Settings.from_parameters(self._current_parameters())
        except (ConfigError, TypeError, ValueError, KeyError) as error:
            raise SystemExit(f"trajectory: invalid parameters: {error}") from error
        # Drive states are optional (a bridge that does not publish them is trusted); when they come,
        # a drive that is not OPERATION_ENABLED refuses goals and aborts a running one.
        self._robot = RobotFeedback(settings.model.joint_names, settings.timing["max_playback_delay"])
        self._robot.owner.own = self.get_fully_qualified_name()  # as the bridge names this node
        self._robot.refusals.own = self.get_fully_qualified_name()
        self._outputs = RosOutputs(self)
        self._execution = Execution(settings, self._robot, self._outputs, now=self._now, logger=self.get_logger())
        self.add_on_set_parameters_callback(self._on_set_parameters)

        group = ReentrantCallbackGroup()
        # Every joint_states sample counts (cycle times are measured from the joints passing the start
        # point, inside the goal tolerance for a few samples only): half a second of them is kept for a
        # callback that comes late (sensor data's depth of 5 lost 3 samples in 4 to a busy executor in
        # CI). Best effort, so that any publisher matches (a bag, a simulator, another bridge).
        states_qos = QoSProfile(depth=STATE_QUEUE_DEPTH, reliability=ReliabilityPolicy.BEST_EFFORT,
                                durability=qos_profile_sensor_data.durability)
        # Both are taken by a DirectLoop of their own (par4_ros.nodes.direct_loop: the executor's work per
        # message starved this node's other threads); without rclpy's wait-set binding, by the executor.
        states_group = DirectLoopGroup() if direct_loop_available() else MutuallyExclusiveCallbackGroup()
        self.create_subscription(JointState, "joint_states", self._on_joint_states, states_qos,
                                 callback_group=states_group)
        self.create_subscription(DriveState, "drive_states", self._on_drive_state,
                                 QoSProfile(depth=STATE_QUEUE_DEPTH), callback_group=states_group)
        # The bridge's answers to the pieces sent (reliable, as the pieces; a refused one aborts the goal)
        self.create_subscription(TrajectoryResult, "joint_trajectory_results", self._on_trajectory_result,
                                 QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE), callback_group=group)
        self._states_loop = (DirectLoop(self, group=states_group).start()
                             if isinstance(states_group, DirectLoopGroup) else None)
        self.create_service(PlanCycle, "plan_cycle", self._plan_cycle_service, callback_group=group)
        # The goal response refuses what cannot run (another goal active, a goal invalid on its face), as
        # control_msgs/FollowJointTrajectory servers do; an accepted goal holds the execution until it ends.
        # Goals move the robot: callers.<action> says who may send them; anyone may cancel.
        self._run_server = IdentifiedActionServer(self, RunCycles, "run_cycles", self._execute_run_cycles,
                                                  callback_group=group, goal_callback=self._goal_rule("run_cycles"),
                                                  cancel_callback=self._cancel_rule("run_cycles"))
        self._move_server = IdentifiedActionServer(self, MoveTo, "move_to", self._execute_move_to,
                                                   callback_group=group, goal_callback=self._goal_rule("move_to"),
                                                   cancel_callback=self._cancel_rule("move_to"))
        # The conveyor job (pick_place, part_detections, pick_events, gripper_command): nodes/pick_place.py.
        from .pick_place import PickPlaceServer

        try:
            self._pick_place = PickPlaceServer(self, goal_callback=self._goal_rule("pick_place"),
                                               cancel_callback=self._cancel_rule("pick_place"))
        except BaseException:  # a refused conveyor setting (SystemExit): the started loop must not outlive it
            if self._states_loop is not None:
                self._states_loop.stop()  # left running, it made the process abort at exit (134)
            raise
        self.get_logger().info("trajectory ready (plan_cycle, run_cycles, move_to, pick_place; joint_states -> "
                               "joint_trajectory, reference_pose, cycle_events, cycle_metrics)")

    def close(self) -> None:
        self._execution.close()
        if self._states_loop is not None:
            self._states_loop.stop()

    def destroy_node(self) -> None:
        if getattr(self, "_states_loop", None) is not None:
            self._states_loop.stop()  # before its subscriptions go
        super().destroy_node()

    def _server(self, action: str):
        return {"run_cycles": self._run_server, "move_to": self._move_server,
                "pick_place": getattr(getattr(self, "_pick_place", None), "server", None)}[action]

    def _goal_rule(self, action: str):
        def accept(goal) -> GoalResponse:
            server = self._server(action)
            caller, who = server.caller_of(goal)
            if not self._callers.allows(action, caller):
                self.get_logger().warning(f"{action} goal from {who} rejected: callers.{action} allows "
                                          f"{self._callers.describe(action)}")
                return GoalResponse.REJECT
            self.get_logger().info(f"{action} goal from {who}")
            return respond(goal)  # then: another goal active, or a goal invalid on its face
        respond = self._goal_response(action)
        return accept

    def _cancel_rule(self, action: str):
        def cancel(_goal_handle) -> CancelResponse:
            server = self._server(action)
            self.get_logger().info(f"{action} cancel requested by {server.last_cancel_caller or 'a client'}")
            return CancelResponse.ACCEPT  # anyone may stop the robot
        return cancel

    # The execution's state, under the names the tests know.
    @property
    def _settings(self) -> Settings:
        return self._execution.settings

    @property
    def _states(self) -> StateBuffer:
        return self._robot.states

    @property
    def _drive_states(self) -> dict:
        return self._robot.drive_states

    @property
    def _following(self) -> dict:
        return self._robot.following

    @_following.setter
    def _following(self, value: dict) -> None:
        self._robot.following = value

    def _following_errors(self, now: float, max_age: float = 0.1) -> np.ndarray | None:
        return self._robot.following_errors(now, max_age)

    # ------------------------------------------------------------------------------ parameters
    def _current_parameters(self, updates: dict | None = None) -> dict:
        flat = flatten(nested_parameters(self, ROBOT_PREFIXES + OWN_PREFIXES))
        for name, value in (updates or {}).items():
            flat[name] = list(value) if isinstance(value, (list, tuple)) or hasattr(value, "tolist") else value
        return unflatten(flat)

    def _on_set_parameters(self, parameters) -> SetParametersResult:
        updates = {p.name: p.value for p in parameters}
        self._rules, refused, others = update_pose_rules(self._rules, updates)
        if refused:
            return SetParametersResult(successful=False, reason=refused)
        if len(others) < len(updates):  # pose rules were among them: the rest is judged as before
            updates = others
            if not updates:
                return SetParametersResult(successful=True)
        if all(name.startswith("conveyor.") for name in updates):  # the pick_place job's (pick_place.py)
            return SetParametersResult(successful=True)
        try:
            settings = Settings.from_parameters(self._current_parameters(updates))
        except (ConfigError, PlanningError, TypeError, ValueError, KeyError) as error:
            message = getattr(error, "message", str(error))
            return SetParametersResult(successful=False, reason=f"rejected, keeping the last good settings: {message}")
        self._execution.settings = settings
        self._robot.joint_names = list(settings.model.joint_names)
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
            order = [index[name] for name in names]
        elif len(positions) == 4:
            order = [0, 1, 2, 3]
        else:
            return
        q = np.array([positions[k] for k in order], dtype=float)
        if not np.all(np.isfinite(q)):
            return
        # Speeds where the message has one per joint (the velocity array is optional in JointState;
        # RobotFeedback.speed ignores non-finite ones, read only at a goal's end, not per message).
        velocity = np.array([msg.velocity[k] for k in order], dtype=float) \
            if len(msg.velocity) == len(positions) else None
        self._robot.joint_state(q, stamp_to_seconds(msg.header.stamp), self._now(), velocity)

    def _on_drive_state(self, msg: DriveState) -> None:
        self._robot.drive_state(msg.joint_name, msg.state, msg.state_name, msg.position, msg.following_error,
                                msg.playback_delay, stamp_to_seconds(msg.header.stamp), self._now(),
                                msg.trajectory_source)

    def _on_trajectory_result(self, msg: TrajectoryResult) -> None:
        stamp = msg.header.stamp
        self._robot.refusals.answer(stamp.sec, stamp.nanosec, msg.source, msg.error_code.val, msg.error_code.message,
                                    success=ErrorCode.SUCCESS)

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
        touch = bool(getattr(spec, "touch_and_go", False)) or bool(cfg.get("touch_and_go", False))
        if is_default:
            return CycleGeometry.adept(cfg["center"], cfg["length"], cfg["direction"], cfg["lift_height"],
                                       cfg["clearance_height"], cfg["rotation"], cfg["dwell_time"],
                                       touch_and_go=touch)
        if spec.type == CycleSpec.TYPE_ADEPT:
            center = (spec.center.x, spec.center.y, spec.center.z)
            if not all(math.isfinite(v) for v in center):
                raise GoalFailure(Code.INVALID_INPUT, "cycle.center: NaN or infinity")
            if center == (0.0, 0.0, 0.0):
                center = tuple(cfg["center"])  # the base origin is never a cycle centre: "configured"
            try:
                return CycleGeometry.adept(center, spec.length or cfg["length"], spec.direction, lift, clearance,
                                           spec.rotation, spec.dwell_time, touch_and_go=touch)
            except PlanningError as error:
                raise GoalFailure(error.code, error.message) from error
        if spec.type == CycleSpec.TYPE_PICK_PLACE:
            pick = pose_as_x(spec.pick.position, spec.pick.orientation, "cycle.pick", self._rules)
            place = pose_as_x(spec.place.position, spec.place.orientation, "cycle.place", self._rules)
            return CycleGeometry(pick, place, lift, clearance, spec.dwell_time, touch)
        raise GoalFailure(Code.INVALID_INPUT, f"cycle.type: unknown type {spec.type} (0 Adept, 1 pick/place)")

    def _plan_cycle(self, spec: CycleSpec, limits_msg, settings: Settings) -> tuple[JointPlan, CycleGeometry, ToolLimits]:
        geometry = self._cycle_from_msg(spec, settings)
        limits, scaling = self._limits_from_msg(limits_msg, settings)
        return self._execution.plan_cycle(geometry, limits, scaling, settings), geometry, limits

    # ------------------------------------------------------------------------------ plan_cycle
    def _plan_cycle_service(self, request: PlanCycle.Request, response: PlanCycle.Response):
        settings = self._settings
        try:
            validate_request("plan_cycle", request, settings)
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
            response.code = error_code(Code.PLANNING_FAILED, f"internal error ({type(error).__name__}); "
                                       "the node's log has the details")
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
    def goal_problem(self, kind: str, goal) -> str:
        """Why a goal is invalid on its face ('' if it is not): goal_fields' ranges, the frame and the
        orientations (par4_ros.poses). What depends on the robot's state or reach is found later."""
        settings = self._settings
        try:
            validate_goal(kind, goal, max_cycles=int(settings.cycle["max_cycles"]))
        except FieldError as error:
            return f"{error.code.name}: {error.message}"
        poses = []
        if kind == "run_cycles" and goal.cycle.type == CycleSpec.TYPE_PICK_PLACE:
            poses = [("cycle.pick", goal.cycle.pick), ("cycle.place", goal.cycle.place)]
        elif kind == "pick_place":
            return self._pick_place.goal_problem(goal)
        elif kind == "move_to":
            problem = frame_problem(goal.target.header.frame_id, settings.model.base_frame)
            if problem:
                return "FRAME: " + problem
            poses = [("target", goal.target.pose)]
        for name, pose in poses:
            X, code, message = pose_to_x(pose.position, pose.orientation, self._rules)
            if X is None:
                return f"{code.name}: {name}: {message}"
        return ""

    def _goal_response(self, kind: str):
        """The goal callback of one action: REJECT (reason logged) a goal sent while another runs or one
        invalid on its face; ACCEPT takes the execution for the goal (released when it ends)."""
        def respond(goal) -> GoalResponse:
            problem = self.goal_problem(kind, goal)
            if not problem and not self._execution.acquire():
                problem = "BUSY: another goal is active (goals are rejected, never preempted)"
            if problem:
                self.get_logger().warn(f"{kind}: goal rejected: {problem}")
                return GoalResponse.REJECT
            return GoalResponse.ACCEPT
        return respond

    def _execute_goal(self, goal_handle, result, body, name: str):
        """The execution of an accepted goal (the goal response took the execution for it); every
        failure becomes a coded, aborted result (never a dead node)."""
        settings = self._settings
        try:
            validate_request(name, goal_handle.request, settings)
            return body(goal_handle, settings, result)
        except GoalFailure as failure:
            result.code = error_code(failure.code, failure.message)
            self.get_logger().warn(f"{name}: {failure.code.name}: {failure.message}")
            goal_handle.abort()
            return result
        except Exception as error:  # never leave a goal hanging or the node dead
            self.get_logger().error(f"{name} failed: {error!r}")
            result.code = error_code(Code.PLANNING_FAILED, f"internal error ({type(error).__name__}); "
                                     "the node's log has the details")
            goal_handle.abort()
            return result
        finally:
            self._robot.states.stop()
            self._execution.release()
            release_free_memory()  # the goal's plan arrays: RSS back to the node's working set (issue 16)

    # ------------------------------------------------------------------------------ run_cycles
    def _execute_run_cycles(self, goal_handle):
        return self._execute_goal(goal_handle, RunCycles.Result(), self._run_cycles, "run_cycles")

    def _run_cycles(self, goal_handle, settings: Settings, result):
        request = goal_handle.request
        execution = self._execution
        cycles = execution.check_cycle_count(settings, request.cycles)
        tolerances = execution.tolerances(settings, request.path_tolerance, request.goal_tolerance,
                                          request.goal_time_tolerance)
        started = time.monotonic()
        plan, geometry, _ = self._plan_cycle(request.cycle, request.limits, settings)
        self.get_logger().info(f"run_cycles: {cycles} cycles of {plan.duration:.4f} s planned and checked in "
                               f"{1e3 * (time.monotonic() - started):.0f} ms")
        if geometry.touch_and_go:
            # One cycle repeated from rest would jump from zero to the touch-and-go acceleration at the
            # first pick and back at the last: never sent to the drives.
            raise GoalFailure(Code.INVALID_INPUT, "touch_and_go cycles can be planned (plan_cycle service) "
                              "but not run: run_cycles repeats one cycle from rest and would jump to the "
                              "touch-and-go acceleration at the first pick; run them with touch_and_go false")

        def feedback(data: CyclesFeedback) -> None:
            goal_handle.publish_feedback(RunCycles.Feedback(
                cycle_index=data.cycle_index, time_in_cycle=data.time_in_cycle,
                tracking_error=data.tracking_error, joint_errors=[float(v) for v in data.joint_errors]))

        outcome = execution.run_cycles(settings, geometry, plan, cycles, tolerances,
                                       lambda: goal_handle.is_cancel_requested, feedback)
        times = [float(t) for t in outcome.cycle_times]
        # No NaN in a result: a cycle without a measured time is left out, and the message says so.
        result.cycle_times = [t for t in times if math.isfinite(t)]
        unmeasured = [k for k, t in enumerate(times) if not math.isfinite(t)]
        result.planned_cycle_time = outcome.planned_cycle_time
        result.max_tracking_error = outcome.max_tracking_error
        result.time_scaling = outcome.time_scaling
        message = outcome.message
        if unmeasured:
            note = unmeasured_note(unmeasured, len(times), self._robot.states.latest is None)
            if outcome.unmeasured:
                note = f"{note} ({outcome.unmeasured})"
            message = f"{message}; {note}" if message else note
        result.code = error_code(outcome.code, message)
        finish_goal(goal_handle, outcome.code)
        return result

    # ------------------------------------------------------------------------------ move_to
    def _execute_move_to(self, goal_handle):
        return self._execute_goal(goal_handle, MoveTo.Result(), self._move_to, "move_to")

    def _move_to(self, goal_handle, settings: Settings, result):
        request = goal_handle.request
        problem = frame_problem(request.target.header.frame_id, settings.model.base_frame)
        if problem:
            raise GoalFailure(Code.FRAME, problem)
        target = pose_as_x(request.target.pose.position, request.target.pose.orientation, "target", self._rules)
        limits, scaling = self._limits_from_msg(request.limits, settings)
        lift = finite_nonnegative("lift_height", request.lift_height) or settings.cycle["lift_height"]
        tolerances = self._execution.tolerances(settings, goal=request.goal_tolerance)

        def feedback(data: MoveFeedback) -> None:
            goal_handle.publish_feedback(MoveTo.Feedback(time_from_start=data.time_from_start,
                                                         tracking_error=data.tracking_error))

        outcome = self._execution.move_to(settings, target, limits, scaling, request.vertical_approach, lift,
                                          tolerances, lambda: goal_handle.is_cancel_requested, feedback)
        result.code = error_code(outcome.code, outcome.message)
        result.duration = outcome.duration
        result.final_error = outcome.final_error
        finish_goal(goal_handle, outcome.code)
        return result


def main(args: list[str] | None = None) -> int:
    return run_node(TrajectoryNode, args)


if __name__ == "__main__":
    import sys

    sys.exit(main())
