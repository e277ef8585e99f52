"""The trajectory node's conveyor job: the `pick_place` action, part detections in, pick events and
gripper commands out. Attached to the trajectory node (one goal at a time with run_cycles and move_to,
one stream of joint_trajectory to the bridge); the job itself is par4_ros.conveyor (no ROS).

Interfaces (relative names):
- action `pick_place` (par4_msgs/PickPlace): run until canceled or N picks; feedback per decided part,
  result with every part's outcome;
- subscribes `part_detections` (par4_msgs/PartDetection) and `conveyor/<belt>/speed` (std_msgs/Float64,
  m/s: an encoder's measured speed; without it the configured speed holds);
- publishes `pick_events` (par4_msgs/PickEvent) and `gripper_command` (par4_msgs/GripperCommand,
  stamped with the planned switch time, sent `gripper_lead` s before it).
Parameters: `conveyor.*` (config/conveyor.yaml).
"""
from __future__ import annotations

import math
import threading
import time

import numpy as np
from geometry_msgs.msg import Pose, Vector3
from rcl_interfaces.msg import SetParametersResult
from rclpy.action import CancelResponse, GoalResponse
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64

from par4_msgs.action import PickPlace
from par4_msgs.msg import GripperCommand, PartDetection, PickEvent

from ..codes import Code
from ..poses import frame_problem
from ..config import _SOURCE_CONFIG, ConfigError, config_path, load_parameters
from ..conveyor import ConveyorConfig, GripperSwitch, Part, PickOutcome, PickPlaceJob, run_pick_place
from .common import declare_config_parameters, error_code, nested_parameters, pose_to_x, yaw_quaternion
from .identity import IdentifiedActionServer

STATUS = {"placed": PickEvent.PLACED, "skipped": PickEvent.SKIPPED, "picked": PickEvent.PICKED,
          "aborted": PickEvent.ABORTED}
DETECTION_MEMORY = 5.0   # s: detections kept for a goal that starts after they came
# s: gripper commands go out this long before their planned time: the trajectories' own transport margin
# (timing.start_delay, 0.15 s), since a command that reaches the bridge late is not switched; a stop of
# the job then starts as long after it is decided, so no switch already sent plays during it
GRIPPER_LEAD = 0.15


def conveyor_parameters() -> dict:
    path = config_path("conveyor.yaml")
    return load_parameters(path if path.exists() else _SOURCE_CONFIG / "conveyor.yaml")


def _pose(X) -> Pose:
    pose = Pose()
    if not np.all(np.isfinite(X)):
        return pose
    pose.position.x, pose.position.y, pose.position.z = (float(v) for v in X[:3])
    x, y, z, w = yaw_quaternion(float(X[3]))
    pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w = x, y, z, w
    return pose


def _nan_to(value: float) -> float:
    return float(value) if math.isfinite(value) else math.nan


# What each conveyor.* parameter means (by its last name part: belts repeat them) and its range.
_CONVEYOR_DOCS = {
    "belts": ("names of the belts; each has a section conveyor.<name>", None),
    "pick_belt": ("the belt parts are picked from", None),
    "origin": ("m, par4_base: a point of the belt's centre line at the height the tool meets a part", None),
    "direction": ("rad from x: the direction parts travel", (-3.1416, 3.1416)),
    "speed": ("m/s of the belt (conveyor/<belt>/speed overrides it)", (0.0, 5.0)),
    "window": ("m of travel coordinate (from the origin) the robot may pick in", None),
    "width": ("m: the belt's width", (0.0, 2.0)),
    "kind": ("place targets: tray, poses or belt", None),
    "rows": ("tray rows", (1, 1000)),
    "columns": ("tray columns", (1, 1000)),
    "pitch": ("m between tray columns (x) and rows (y)", None),
    "yaw": ("rad of the tool at the place", (-3.1416, 3.1416)),
    "belt": ("kind belt: the belt whose slots take the parts", None),
    "poses": ("kind poses: x, y, z, yaw of each place target, flattened", None),
    "activation_time": ("s from the grip command until the part is held (the grip dwell)", (0.0, 2.0)),
    "release_time": ("s from the release command until the part is free (the release dwell)", (0.0, 2.0)),
    "lift_height": ("m of the arches above the higher end point", (0.001, 0.5)),
    "clearance_height": ("m above the end points where corners are rounded", (0.0, 0.5)),
    "part_height": ("m above the belt's origin height where the tool meets a part", (-0.5, 0.5)),
    "lookahead": ("s of planned motion kept ahead of the robot", (0.05, 10.0)),
}


def conveyor_parameter_docs(params: dict) -> tuple[dict, dict]:
    """(ranges, descriptions) for every flattened conveyor.* parameter, from its last name part."""
    from .common import flatten

    ranges, descriptions = {}, {}
    for name in flatten(params):
        leaf = name.rsplit(".", 1)[-1]
        text, bounds = _CONVEYOR_DOCS.get(leaf, (f"conveyor job setting {name} (config/conveyor.yaml)", None))
        descriptions[name] = text
        if bounds is not None:
            ranges[name] = bounds
    return ranges, descriptions


class PickPlaceServer:
    def __init__(self, node, goal_callback=None, cancel_callback=None):
        """goal_callback/cancel_callback: the trajectory node's rules (callers.pick_place, a goal invalid on
        its face or sent while another runs is rejected in the goal response, with the reason logged)."""
        from .trajectory_node import seconds_to_stamp  # the node's time conversion (no cycle: lazy)

        self.node = node
        self._stamp = seconds_to_stamp
        defaults = {"conveyor": conveyor_parameters().get("conveyor", {})}
        declare_config_parameters(node, defaults, *conveyor_parameter_docs(defaults))
        try:
            self.config = ConveyorConfig.from_parameters(self._parameters())
        except ConfigError as error:
            raise SystemExit(f"trajectory: invalid conveyor parameters: {error}") from error
        node.add_on_set_parameters_callback(self._on_set_parameters)
        self.lock = threading.Lock()
        self.job: PickPlaceJob | None = None
        self.recent: dict[str, Part] = {}
        self._last_warning = -math.inf
        reliable = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
        self.event_pub = node.create_publisher(PickEvent, "pick_events", reliable)
        self.gripper_pub = node.create_publisher(GripperCommand, "gripper_command", reliable)
        group = MutuallyExclusiveCallbackGroup()
        node.create_subscription(PartDetection, "part_detections", self._on_detection, QoSProfile(depth=100),
                                 callback_group=group)
        for name in self.config.belts:
            node.create_subscription(Float64, f"conveyor/{name}/speed",
                                     lambda msg, belt=name: self._on_speed(belt, msg), 10, callback_group=group)
        self.server = IdentifiedActionServer(node, PickPlace, "pick_place", self._execute,
                                             callback_group=ReentrantCallbackGroup(),
                                             goal_callback=goal_callback or (lambda _: GoalResponse.ACCEPT),
                                             cancel_callback=cancel_callback or (lambda _: CancelResponse.ACCEPT))

    def _parameters(self, updates: dict | None = None) -> dict:
        params = nested_parameters(self.node, ("conveyor.",))
        for name, value in (updates or {}).items():
            if not name.startswith("conveyor."):
                continue
            section = params
            *parents, leaf = name.split(".")
            for part in parents:
                section = section.setdefault(part, {})
            section[leaf] = list(value) if isinstance(value, (list, tuple)) or hasattr(value, "tolist") else value
        return params

    def _on_set_parameters(self, parameters) -> SetParametersResult:
        updates = {p.name: p.value for p in parameters if p.name.startswith("conveyor.")}
        if not updates:
            return SetParametersResult(successful=True)
        try:
            config = ConveyorConfig.from_parameters(self._parameters(updates))
        except ConfigError as error:
            return SetParametersResult(successful=False, reason=f"rejected, keeping the last good settings: {error}")
        except Exception as error:  # noqa: BLE001 - raised out of a parameter callback, it ends the node
            self.node.get_logger().error(f"conveyor parameters {sorted(updates)}: {error!r}")
            return SetParametersResult(successful=False, reason=f"rejected, keeping the last good settings: "
                                                                f"internal error ({type(error).__name__})")
        self.config = config  # the next goal uses it
        return SetParametersResult(successful=True)

    # ------------------------------------------------------------------------------ inputs
    def _warn(self, text: str) -> None:
        now = time.monotonic()
        if now - self._last_warning > 1.0:  # one line a second at most, however many bad messages come
            self._last_warning = now
            self.node.get_logger().warning(text)

    def _on_detection(self, msg: PartDetection) -> None:
        base = self.node._settings.model.base_frame  # noqa: SLF001
        problem = frame_problem(msg.header.frame_id, base)
        if problem:
            self._warn(f"part_detections: {problem}: ignored")
            return
        if not msg.id:
            self._warn("part_detections: a detection without an id: ignored")
            return
        if msg.belt not in self.config.belts:
            self._warn(f"part_detections: part {msg.id} on unknown belt '{msg.belt}' (configured: "
                       f"{', '.join(self.config.belts)}): ignored")
            return
        X, code, message = pose_to_x(msg.pose.position, msg.pose.orientation)
        stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
        if X is None or stamp <= 0:
            self._warn(f"part_detections: part {msg.id}: {message or 'no stamp (the time it was seen)'}: ignored")
            return
        part = Part(msg.id, msg.belt, np.array(X, dtype=float), stamp)
        with self.lock:
            job = self.job
            self.recent[part.id] = part
            if len(self.recent) > 200:
                oldest = min(self.recent.values(), key=lambda p: p.stamp).id
                self.recent.pop(oldest, None)
        if job is not None:
            job.add_part(part)

    def _on_speed(self, belt: str, msg: Float64) -> None:
        speed = float(msg.data)
        if not math.isfinite(speed) or not 0 <= speed <= 5.0:
            self._warn(f"conveyor/{belt}/speed: {speed} m/s is not a belt speed (0..5): ignored")
            return
        self.config.belts[belt] = self.config.belts[belt].with_speed(speed)
        with self.lock:
            job = self.job
        if job is not None:
            job.set_belt_speed(belt, speed)

    # ------------------------------------------------------------------------------ the action
    def goal_problem(self, goal) -> str:
        """What the goal response refuses beyond goal_fields' ranges: a belt nobody configured."""
        if goal.belt and goal.belt not in self.config.belts:
            return (f"INVALID_INPUT: belt: unknown belt '{goal.belt}' (configured: "
                    f"{', '.join(self.config.belts)})")
        return ""

    def _execute(self, goal_handle):
        return self.node._execute_goal(goal_handle, PickPlace.Result(), self._pick_place, "pick_place")  # noqa: SLF001

    def _event(self, outcome: PickOutcome) -> PickEvent:
        msg = PickEvent(part_id=outcome.part_id, belt=outcome.belt, status=STATUS.get(outcome.status, PickEvent.SKIPPED),
                        reason=outcome.reason, pick_index=max(outcome.index, 0) if outcome.status == "placed" else 0)
        # times on the ROS clock (as joint_states): the plan's time plus the bridge's playback delay
        when = outcome.pick_time + outcome.delay if math.isfinite(outcome.pick_time) else self.node._now()  # noqa: SLF001
        msg.header.stamp = self._stamp(when)
        msg.header.frame_id = self.node._settings.model.base_frame  # noqa: SLF001
        if math.isfinite(outcome.pick_time):
            msg.pick_time = self._stamp(outcome.pick_time + outcome.delay)
        if math.isfinite(outcome.place_time):
            msg.place_time = self._stamp(outcome.place_time + outcome.delay)
        msg.pick_pose, msg.place_pose = _pose(outcome.pick_pose), _pose(outcome.place_pose)
        v = outcome.part_velocity
        msg.part_velocity = Vector3(x=float(v[0]), y=float(v[1]), z=float(v[2]))
        msg.plan_relative_speed = _nan_to(outcome.plan_relative_speed)
        msg.plan_position_error = _nan_to(outcome.plan_position_error)
        msg.measured_position_error = _nan_to(outcome.measured_position_error)
        msg.measured_relative_speed = _nan_to(outcome.measured_relative_speed)
        msg.plan_ms = _nan_to(outcome.plan_ms)
        return msg

    def _pick_place(self, goal_handle, settings, result):
        node = self.node
        request = goal_handle.request
        limits, _ = node._limits_from_msg(request.limits, settings)  # noqa: SLF001
        tolerances = node._execution.tolerances(settings, request.path_tolerance)  # noqa: SLF001
        config = ConveyorConfig.from_parameters(self._parameters())  # fresh place targets per goal
        for name, belt in self.config.belts.items():  # measured speeds carry over
            config.belts[name] = config.belts[name].with_speed(belt.speed)
        job = PickPlaceJob(config, settings, limits, int(request.max_picks), request.belt)
        events: list[PickEvent] = []
        counts = {"placed": 0, "skipped": 0}
        now = node._now()  # noqa: SLF001
        with self.lock:
            self.job = job
            recent = [p for p in self.recent.values() if now - p.stamp < DETECTION_MEMORY]
        for part in recent:
            job.add_part(part)

        def on_outcome(outcome: PickOutcome) -> None:
            msg = self._event(outcome)
            events.append(msg)
            if outcome.status in counts:
                counts[outcome.status] += 1
            self.event_pub.publish(msg)
            goal_handle.publish_feedback(PickPlace.Feedback(last=msg, placed=counts["placed"],
                                                            skipped=counts["skipped"]))

        def on_switch(switch: GripperSwitch) -> None:
            delay = config.gripper.activation if switch.grip else config.gripper.release
            msg = GripperCommand(grip=switch.grip, part_id=switch.part_id, delay=float(delay))
            # On the plan clock, as the trajectories' stamps: the bridge switches the drive's output at the SYNC
            # of that plan time (its own playback delay added), conveyor_sim maps it with playback_time.
            msg.header.stamp = self._stamp(switch.t)
            msg.header.frame_id = settings.model.base_frame
            self.gripper_pub.publish(msg)

        try:
            outcome = run_pick_place(node._execution, settings, job, tolerances,  # noqa: SLF001
                                     lambda: goal_handle.is_cancel_requested, on_outcome, on_switch, GRIPPER_LEAD,
                                     planner_thread=True)
        finally:
            with self.lock:
                self.job = None
        stats = job.stats
        node.get_logger().info(f"pick_place ended: {outcome.code.name} {outcome.message}; {counts['placed']} placed, "
                               f"{counts['skipped']} skipped; plans taken {stats['accepted']}, dropped {stats['late']} "
                               f"as too late, {stats['stale']} as stale; longest monitor gap {job.max_stall * 1e3:.0f} ms "
                               f"(gripper commands go out {GRIPPER_LEAD * 1e3:.0f} ms ahead)")
        from .trajectory_node import finish_goal

        result.code = error_code(outcome.code, outcome.message)
        result.picks = events
        result.placed = counts["placed"]
        result.skipped = counts["skipped"]
        result.picks_per_minute = float(outcome.picks_per_minute)
        finish_goal(goal_handle, outcome.code)
        return result
