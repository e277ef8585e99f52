"""gripper_command through the can_bridge node in-process (real rclpy, its bus process with simulated
drives): the switch reaches the drive's 0x60FE at the SYNC of its stamp, only from a command source,
never from a bad command or on a bridge without a gripper output (issue 15)."""
import math
import threading
import time

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from drives_fixtures import wait_until
from helpers import wait_for
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.time import Time
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from par4_msgs.msg import GripperCommand
from par4_ros.nodes.can_bridge_node import CanBridgeNode

PERIOD = 0.002
RELIABLE = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
_count = [0]


class Source:
    """A node of the bridge's namespace that publishes trajectories and gripper commands (the source
    plays the trajectory node; `name` decides whether the bridge takes it as one)."""

    def __init__(self, name, namespace):
        self.node = Node(name, namespace=namespace)
        self.lock = threading.Lock()
        self.joint_states, self.diagnostics = [], []
        self.node.create_subscription(JointState, "joint_states", lambda m: self._keep(self.joint_states, m), 50)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", lambda m: self._keep(self.diagnostics, m), 50)
        self.trajectory_pub = self.node.create_publisher(JointTrajectory, "joint_trajectory", 10)
        self.gripper_pub = self.node.create_publisher(GripperCommand, "gripper_command", RELIABLE)
        self.clients = {name: self.node.create_client(Trigger, name) for name in ("enable", "halt")}
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.node)
        self._spinner = threading.Thread(target=self.executor.spin, daemon=True)
        self._spinner.start()

    def _keep(self, into, msg):
        with self.lock:
            into.append(msg)

    def call(self, name):
        assert self.clients[name].wait_for_service(timeout_sec=5.0)
        return wait_for(self.clients[name].call_async(Trigger.Request()), 5.0)

    def hold(self, duration=4.0):
        """A trajectory that holds where the arms are (stamp 0: now): the stream plays meanwhile."""
        assert wait_until(lambda: self.joint_states, 5.0)
        with self.lock:
            last = self.joint_states[-1]
        msg = JointTrajectory(joint_names=list(last.name))
        for t in (0.0, duration):
            point = JointTrajectoryPoint(positions=list(last.position))
            point.time_from_start.sec, point.time_from_start.nanosec = int(t), int(round((t % 1) * 1e9))
            msg.points.append(point)
        self.trajectory_pub.publish(msg)

    def switch(self, grip, stamp_ns, delay=0.035, part_id="p1"):
        msg = GripperCommand(grip=grip, part_id=part_id, delay=delay)
        msg.header.stamp = Time(nanoseconds=stamp_ns).to_msg() if stamp_ns >= 0 else msg.header.stamp
        if stamp_ns < 0:
            msg.header.stamp.sec = -1
        self.gripper_pub.publish(msg)

    def command_source_status(self):
        with self.lock:
            for array in reversed(self.diagnostics):
                for status in array.status:
                    if status.name.endswith("can_bridge: command source") and self.node.get_namespace()[1:] in status.name:
                        return {v.key: v.value for v in status.values}
        return {}

    def shutdown(self):
        self.executor.shutdown(timeout_sec=2.0)
        self._spinner.join(timeout=2.0)
        self.node.destroy_node()


@pytest.fixture
def gripper_bridge(executor, request):
    """A bridge whose gripper valve is on joint_1's drive (node 2) (or none: param gripper_joint=-1),
    its command source `source` and a foreign node `stranger`."""
    joint = getattr(request, "param", 1)
    _count[0] += 1
    namespace = f"grip{_count[0]}"
    node = CanBridgeNode(namespace=namespace, parameter_overrides=[
        Parameter("channel", value=f"gripper_test_{_count[0]}_{time.monotonic_ns()}"),
        Parameter("heartbeat_period", value=0.02), Parameter("heartbeat_timeout", value=0.1),
        Parameter("diagnostics_rate", value=10.0), Parameter("realtime_priority", value=80),
        Parameter("gripper_output.joint", value=joint),
        Parameter("command_sources", value=["gripper_test_source"])])
    executor.add_node(node)
    source, stranger = Source("gripper_test_source", namespace), Source("gripper_test_stranger", namespace)
    yield node, source, stranger
    for each in (source, stranger):
        each.shutdown()
    executor.remove_node(node)
    node.close()
    node.destroy_node()


def _plan_time_ns(source, seconds_ahead):
    """A stamp `seconds_ahead` from now on the ROS clock (the plan clock while the bridge has no delay)."""
    return source.node.get_clock().now().nanoseconds + int(seconds_ahead * 1e9)


def test_a_gripper_command_switches_the_drive_output_at_the_sync_of_its_stamp(gripper_bridge):
    node, source, stranger = gripper_bridge
    assert source.call("enable").success
    source.hold()
    assert wait_until(lambda: node.master.snapshot()["streaming"], 5.0)
    stamp = _plan_time_ns(source, 0.3)
    source.switch(True, stamp)
    assert wait_until(lambda: node.sims.output_log(2), 5.0), node.gripper_result
    (when, word), = node.sims.output_log(2)
    assert word == 1 << 16  # gripper_output.bit's default
    planned = node.master.snapshot()["gripper"]["planned"]  # the stamp on the bus's clock
    tick, sent, plan = node.master.sync_plan_time(when)
    # At the first SYNC at or after the stamp, on the plan clock: within one period after it.
    assert planned - 1e-6 <= plan < planned + PERIOD + 1e-6
    # The stamp's mapping onto the bus clock is the node's: its ROS time is the stamp (to the reads of
    # two clock pairs, microseconds unless a thread switch split all three tries of one).
    assert abs(node._ros_time_at(planned).nanoseconds - stamp) < 5e6  # noqa: SLF001
    assert node.gripper_result.startswith("ACCEPTED")

    # A foreign node's switch is refused and counted like a foreign trajectory; nothing on the bus.
    stranger.switch(False, 0)
    assert wait_until(lambda: source.command_source_status().get("foreign_gripper_commands") == "1", 5.0), \
        source.command_source_status()
    assert "gripper_test_stranger" in source.command_source_status()["foreign_gripper_publishers"]

    # Bad commands from the source: a clear one-line refusal each, the node runs on, nothing on the bus.
    for bad, words in (((False, 0, math.nan), "delay nan"), ((False, -1), "negative"),
                       ((False, _plan_time_ns(source, 100.0)), "max_lead"),
                       ((False, _plan_time_ns(source, -5.0)), "too late")):
        source.switch(*bad)
        assert wait_until(lambda w=words: w in node.gripper_result, 5.0), node.gripper_result
        assert "\n" not in node.gripper_result
    # Halt with a release pending: the release is dropped and the vacuum stays on after its time.
    release = _plan_time_ns(source, 0.3)
    source.switch(False, release)
    assert wait_until(lambda: node.master.snapshot()["gripper"]["pending"] == 1, 5.0), node.gripper_result
    assert source.call("halt").success
    due = node.master.snapshot()["gripper"]["planned"]
    assert wait_until(lambda: node.master.sync_plan_time(node.master.clock())[2] > due + 20 * PERIOD, 5.0)
    assert node.sims.output_log(2) == [(when, word)]
    assert node.master.snapshot()["gripper"]["pending"] == 0


@pytest.mark.parametrize("gripper_bridge", [-1], indirect=True)
def test_a_bridge_without_a_gripper_output_refuses_gripper_commands(gripper_bridge):
    node, source, _ = gripper_bridge
    assert source.call("enable").success
    source.switch(True, 0)
    assert wait_until(lambda: "no gripper output configured" in node.gripper_result, 5.0), node.gripper_result
    assert node.master.snapshot()["gripper"] is None
    assert all(not node.sims.output_log(n) for n in (1, 2, 3, 4))


def test_conveyor_sim_puts_a_plan_clock_stamp_on_the_ros_clock_with_the_bridges_delay():
    """conveyor_sim reads a gripper_command's stamp as the bridge does (plan clock): playback_time's
    pairs (plan time, ROS time) give the delay of the bridge when that plan time played."""
    from par4_ros.nodes.conveyor_sim_node import ConveyorSimNode

    # 500 Hz SYNC on the plan clock from 10 s, the bridge's clock paused by 30 ms at plan time 10.1 s
    pairs = [(10.0 + k * PERIOD, 10.0 + k * PERIOD + (0.03 if 10.0 + k * PERIOD >= 10.1 else 0.0))
             for k in range(100)]
    assert ConveyorSimNode._ros_time_of(pairs, 10.05) == pytest.approx(10.05)  # noqa: SLF001
    assert ConveyorSimNode._ros_time_of(pairs, 10.15) == pytest.approx(10.18)  # noqa: SLF001
    assert ConveyorSimNode._ros_time_of([], 10.15) == 10.15  # no bridge heard: no delay  # noqa: SLF001


def test_conveyor_sim_decides_a_switch_with_the_tool_where_it_was_when_its_plan_time_played():
    from sensor_msgs.msg import TimeReference

    from par4_ros.nodes.conveyor_sim_node import ConveyorSimNode

    node = ConveyorSimNode(namespace="gripper_conveyor_sim")
    try:
        decided = []
        node._switch = lambda command, tool, now: decided.append((command, tool))  # noqa: SLF001
        now = node._now()  # noqa: SLF001
        delay = 0.04  # the bridge plays plan time p at ROS time p + 40 ms
        for k in range(50):  # measurements of the last 0.1 s, ROS time now - 0.1 .. now
            ros = now - 0.1 + k * PERIOD
            msg = TimeReference()
            msg.header.stamp = Time(nanoseconds=int(ros * 1e9)).to_msg()
            msg.time_ref = Time(nanoseconds=int((ros - delay) * 1e9)).to_msg()
            node._on_playback_time(msg)  # noqa: SLF001
            node.tool.append((ros, np.array([ros, 0.0, 0.0, 0.0])))  # the tool's x is its ROS time
        plan = now - 0.1 - delay + 0.05  # played at ROS time now - 0.05
        command = GripperCommand(grip=True, part_id="p1", delay=0.01)
        command.header.stamp = Time(nanoseconds=int(plan * 1e9)).to_msg()
        node._on_command(command)  # noqa: SLF001
        node._tick()  # noqa: SLF001
        (taken, (seen, tool)), = decided
        assert taken is command and seen == pytest.approx(now - 0.04, abs=1e-6)  # + the valve's 10 ms
        assert tool[0] == pytest.approx(seen, abs=1e-6)
    finally:
        node.close()
        node.destroy_node()
