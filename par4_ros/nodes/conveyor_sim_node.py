"""Node `conveyor_sim`: a simulated line for the pick_place job. Parts arrive on the pick belt at random
spacing (config/conveyor.yaml, conveyor_sim.*); a camera reports them with latency and position noise;
the gripper switches at the commanded times after its activation/release delay and holds the part
that is under the tool then (forward kinematics of joint_states against the parts' true positions).

Publishes `part_detections` (par4_msgs/PartDetection), `conveyor/<belt>/speed` (std_msgs/Float64, the
encoder) and `gripper_state` (par4_msgs/GripperState); subscribes `gripper_command`, `joint_states` and
`playback_time`. A command's stamp is on the plan clock (as JointTrajectory stamps, and as the bridge
switches a drive's output with it): playback_time (each joint_states' plan-clock time) puts it on the
ROS clock, with the bridge's delay at that time.
"""
from __future__ import annotations

import math
import threading
from collections import deque

import numpy as np
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import JointState, TimeReference
from std_msgs.msg import Float64

from par4_msgs.msg import GripperCommand, GripperState, PartDetection

from ..config import ConfigError
from ..conveyor import ConveyorConfig
from ..conveyor.line import LineSettings, SimulatedLine
from ..kinematics import Par4Kinematics
from ..model import Par4Model
from .common import declare_config_parameters, nested_parameters, run_node, yaw_quaternion
from .direct_loop import DirectLoop, DirectLoopGroup, direct_loop_available
from .pick_place import conveyor_parameters

GRIP_RADIUS = 0.003  # m: a part this close to the tool (3D) when the vacuum builds up is held
TOOL_WAIT = 0.5      # s a switch waits for the joint states of its time before it is decided anyway
# s: the tool is known at a time only between joint states at most this far apart around it (200 Hz:
# 5 ms; best-effort samples a starved process missed leave gaps, across which the tool, lifting off or
# still coming down, is not where a straight line puts it)
TOOL_GAP = 0.012


class ConveyorSimNode(Node):
    def __init__(self, **kwargs):
        super().__init__("conveyor_sim", **kwargs)
        defaults = conveyor_parameters()
        declare_config_parameters(self, {"conveyor": defaults.get("conveyor", {}),
                                         "conveyor_sim": defaults.get("conveyor_sim", {})})
        params = nested_parameters(self, ("conveyor.", "conveyor_sim."))
        try:
            self.config = ConveyorConfig.from_parameters(params)
            line_settings = LineSettings.from_parameters(params)
        except (ConfigError, TypeError, ValueError) as error:
            raise SystemExit(f"conveyor_sim: invalid parameters: {error}") from error
        self.kinematics = Par4Kinematics(Par4Model.load())
        self.belt = self.config.belts[self.config.pick_belt]
        self.line = SimulatedLine(self.belt, line_settings, start=self._now())
        self.lock = threading.Lock()
        # (stamp, tool pose) of the recent joint_states: a grip is judged with the tool where it was
        # at the grip's time (joint_states come late, tens of ms on a loaded machine)
        self.tool: deque = deque(maxlen=2000)
        self.switches: list[tuple[float, GripperCommand]] = []  # (plan-clock time it acts, command)
        # (plan-clock time, ROS time) of the recent joint_states (playback_time): plan time -> ROS time
        self.plan_clock: deque = deque(maxlen=2000)
        self.held: str = ""
        self.stats = {"entered": 0, "held": 0, "placed": 0, "missed": 0}
        reliable = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
        self.detection_pub = self.create_publisher(PartDetection, "part_detections", QoSProfile(depth=100))
        self.state_pub = self.create_publisher(GripperState, "gripper_state", reliable)
        self.speed_pubs = {name: self.create_publisher(Float64, f"conveyor/{name}/speed", 10)
                           for name in self.config.belts}
        self.create_subscription(GripperCommand, "gripper_command", self._on_command, reliable)
        # joint_states (200 Hz) on a DirectLoop of their own, not the executor (nodes/direct_loop.py)
        states_group = DirectLoopGroup() if direct_loop_available() else None
        self.create_subscription(JointState, "joint_states", self._on_joint_states, qos_profile_sensor_data,
                                 callback_group=states_group)
        self.create_subscription(TimeReference, "playback_time", self._on_playback_time, qos_profile_sensor_data,
                                 callback_group=states_group)
        self._states_loop = DirectLoop(self, group=states_group).start() if states_group is not None else None
        self.create_timer(0.005, self._tick)
        self.create_timer(0.1, self._publish_speeds)
        self.get_logger().info(f"conveyor_sim ready: {line_settings.rate:g} parts/min on '{self.belt.name}' at "
                               f"{self.belt.speed:g} m/s, camera {line_settings.camera_latency * 1e3:g} ms late")

    def _now(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def _on_joint_states(self, msg: JointState) -> None:
        names = list(msg.name)
        try:
            q = np.array([msg.position[names.index(f"joint_{k}")] for k in range(4)]) if names \
                else np.array(msg.position[:4], dtype=float)
        except (ValueError, IndexError):
            return
        fk = self.kinematics.forward(q[None, :])
        stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
        if int(fk.code[0]) == 1:
            with self.lock:
                self.tool.append((stamp if stamp > 0 else self._now(), np.asarray(fk.X)[0]))

    def _on_playback_time(self, msg: TimeReference) -> None:
        stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
        plan = msg.time_ref.sec + msg.time_ref.nanosec * 1e-9
        if stamp > 0:
            with self.lock:
                self.plan_clock.append((plan, stamp))

    @staticmethod
    def _ros_time_of(pairs: list, t_plan: float) -> float:
        """The ROS time plan-clock time t_plan played at: with the bridge's delay of the newest
        measurement at or before it (the first one known if none; no bridge delay known: none)."""
        if not pairs:
            return t_plan
        plans = [plan for plan, _ in pairs]
        k = max(0, int(np.searchsorted(plans, t_plan, side="right")) - 1)
        plan, stamp = pairs[k]
        return t_plan + (stamp - plan)

    def _on_command(self, msg: GripperCommand) -> None:
        t = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9 + max(0.0, float(msg.delay))
        with self.lock:
            self.switches.append((t, msg))
            self.switches.sort(key=lambda item: item[0])

    def _publish_speeds(self) -> None:
        for name, pub in self.speed_pubs.items():
            pub.publish(Float64(data=float(self.config.belts[name].speed)))

    def _tick(self) -> None:
        now = self._now()
        before = self.line.count
        for part in self.line.advance(now):
            msg = PartDetection(id=part.id, belt=part.belt)
            msg.header.stamp.sec = int(math.floor(part.stamp))
            msg.header.stamp.nanosec = int((part.stamp - math.floor(part.stamp)) * 1e9) % 1_000_000_000
            msg.header.frame_id = "par4_base"
            msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (float(v) for v in part.pose[:3])
            _, _, msg.pose.orientation.z, msg.pose.orientation.w = yaw_quaternion(float(part.pose[3]))
            self.detection_pub.publish(msg)
        self.stats["entered"] += self.line.count - before
        with self.lock:
            # a switch is decided once the joint states of its time are in (or TOOL_WAIT s after it)
            latest = self.tool[-1][0] if self.tool else -math.inf
            pairs = list(self.plan_clock)
            timed = [(self._ros_time_of(pairs, t_plan), (t_plan, command)) for t_plan, command in self.switches]
            ready = [t <= min(now, latest) or t <= now - TOOL_WAIT for t, _ in timed]
            due = [item for item, go in zip(timed, ready) if go]
            self.switches = [switch for (_, switch), go in zip(timed, ready) if not go]
            tools = list(self.tool)
        for t, (_, command) in due:
            self._switch(command, self._tool_at(tools, t), now)
        # parts past the window's end (plus a margin) fall off the belt's end unpicked
        end = self.belt.window[1] + 0.05
        for part in self.line.parts:
            if part.state == "on_belt" and float(self.belt.travel(self.line.pose_at(part, now))) > end:
                part.state = "missed"
                self.stats["missed"] += 1
        self.line.parts = [p for p in self.line.parts if p.state in ("on_belt", "held")]

    @staticmethod
    def _tool_at(tools: list, t: float):
        """(t, tool pose) interpolated between the measurements around t; None where the tool is not
        known then: no measurement on one side, or the two around t more than TOOL_GAP apart."""
        if not tools:
            return None
        stamps = np.array([stamp for stamp, _ in tools])
        k = int(np.searchsorted(stamps, t))
        if k == 0 or k == len(tools):
            nearest = tools[min(k, len(tools) - 1)]
            return nearest if abs(nearest[0] - t) <= 1e-6 else None
        (t0, x0), (t1, x1) = tools[k - 1], tools[k]
        if t1 - t0 > TOOL_GAP:
            return None
        w = (t - t0) / (t1 - t0) if t1 > t0 else 0.0
        return t, x0 + w * (x1 - x0)

    def _switch(self, command: GripperCommand, tool, now: float) -> None:
        state = GripperState()
        state.header.stamp = self.get_clock().now().to_msg()
        state.header.frame_id = "par4_base"
        state.position_error = math.nan
        if command.grip:
            best, error = None, math.inf
            if tool is not None:
                seen, X = tool  # the parts where they were when the tool was measured
                for part in self.line.parts:
                    if part.state != "on_belt":
                        continue
                    distance = float(np.linalg.norm(self.line.pose_at(part, seen)[:3] - X[:3]))
                    if distance < error:
                        best, error = part, distance
            if best is not None and error <= GRIP_RADIUS:
                best.state, best.held_at = "held", now
                self.held = best.id
                self.stats["held"] += 1
                state.gripping, state.part_id, state.position_error = True, best.id, error
            else:
                self.held = ""
                state.gripping = True
                if best is not None:
                    state.position_error = error
                self.get_logger().warning(f"grip for {command.part_id}: " + (
                    "the tool's position then is unknown (no joint states around that time): nothing held"
                    if tool is None else "no part under the tool"
                    + (f" (nearest {error * 1e3:.1f} mm away)" if best is not None else "")))
        else:
            for part in self.line.parts:
                if part.id == self.held:
                    part.state = "placed"
                    self.stats["placed"] += 1
            self.held = ""
            state.gripping = False
        self.state_pub.publish(state)

    def close(self) -> None:
        if self._states_loop is not None:
            self._states_loop.stop()
        self.get_logger().info("conveyor_sim: parts entered {entered}, held {held}, placed {placed}, "
                               "fell off the belt {missed}".format(**self.stats))


def main(args: list[str] | None = None) -> int:
    return run_node(ConveyorSimNode, args)


if __name__ == "__main__":
    import sys

    sys.exit(main())
