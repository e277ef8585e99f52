"""The trajectory node through real rclpy in-process: plan_cycle, run_cycles, move_to, cancel, bad goals.

The CAN bridge is replaced by a test double (BridgeDouble below): it plays the JointTrajectory
messages with the contract's semantics (stamp = start time, a new message replaces the old one from
its start on) and publishes joint_states delayed by a fixed lag, like a servo that follows.
"""
import math
import threading
import time

import numpy as np
import pytest

from helpers import wait_for

rclpy = pytest.importorskip("rclpy")

from geometry_msgs.msg import PoseStamped  # noqa: E402
from rclpy.action import ActionClient  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from trajectory_msgs.msg import JointTrajectory  # noqa: E402

from par4_msgs.action import MoveTo, RunCycles  # noqa: E402
from par4_msgs.msg import CycleEvent, CycleMetrics, CycleSpec, ErrorCode  # noqa: E402
from par4_msgs.srv import PlanCycle  # noqa: E402

from par4_ros.kinematics import Par4Kinematics  # noqa: E402
from par4_ros.model import Par4Model  # noqa: E402
from par4_ros.nodes.trajectory_node import TrajectoryNode  # noqa: E402

PICK = np.array([-0.1525, 0.0, -0.875, 0.0])  # the configured Adept cycle's start point


class BridgeDouble(Node):
    """Test double of can_bridge: plays JointTrajectory on its own clock, publishes joint_states."""

    def __init__(self, q0, lag=0.004, rate=250.0, offset=None):
        super().__init__("bridge_double")
        self.lock = threading.Lock()
        self.lag = lag
        self.offset = np.zeros(4) if offset is None else np.asarray(offset, float)
        self.q_rest = np.asarray(q0, float)
        self.segments = []  # (start, t (M,), q (M, 4))
        self.received = []  # every message, for the tests
        self.late = 0
        reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self.create_subscription(JointTrajectory, "joint_trajectory", self.on_trajectory, reliable)
        self.pub = self.create_publisher(JointState, "joint_states", qos_profile_sensor_data)
        self.create_timer(1.0 / rate, self.tick)

    def now(self):
        return self.get_clock().now().nanoseconds * 1e-9

    def on_trajectory(self, msg):
        now = self.now()
        start = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
        if start == 0:
            start = now
        elif start < now:
            start, self.late = now, self.late + 1
        t = np.array([p.time_from_start.sec + p.time_from_start.nanosec * 1e-9 for p in msg.points])
        q = np.array([list(p.positions) for p in msg.points])
        with self.lock:
            self.received.append(msg)
            self.segments = [s for s in self.segments if s[0] < start] + [(start, t, q)]

    def commanded(self, t):
        with self.lock:
            playing = [s for s in self.segments if s[0] <= t]
            if not playing:
                return self.q_rest.copy()
            start, ts, qs = playing[-1]
        local = t - start
        return np.array([np.interp(local, ts, qs[:, k]) for k in range(4)])

    def tick(self):
        msg = JointState()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.name = ["joint_0", "joint_1", "joint_2", "joint_3"]
        msg.position = (self.commanded(self.now() - self.lag) + self.offset).tolist()
        self.pub.publish(msg)


class Recorder(Node):
    def __init__(self):
        super().__init__("trajectory_test_recorder")
        reliable = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
        self.events, self.metrics, self.references = [], [], []
        self.create_subscription(CycleEvent, "cycle_events", self.events.append, reliable)
        self.create_subscription(CycleMetrics, "cycle_metrics", self.metrics.append, reliable)
        self.create_subscription(PoseStamped, "reference_pose", self.references.append, 10)


@pytest.fixture(scope="module")
def kinematics():
    return Par4Kinematics(Par4Model.load())


@pytest.fixture
def system(executor, kinematics):
    """trajectory node + bridge double (resting at the cycle's start point) + a recorder + clients."""
    q_pick = kinematics.inverse(PICK).q
    node = TrajectoryNode()
    bridge = BridgeDouble(q_pick)
    recorder = Recorder()
    client_node = Node("trajectory_test_client")
    for n in (node, bridge, recorder, client_node):
        executor.add_node(n)
    run = ActionClient(client_node, RunCycles, "run_cycles")
    move = ActionClient(client_node, MoveTo, "move_to")
    plan = client_node.create_client(PlanCycle, "plan_cycle")
    assert run.wait_for_server(timeout_sec=5.0) and move.wait_for_server(timeout_sec=5.0)
    assert plan.wait_for_service(timeout_sec=5.0)
    deadline = time.monotonic() + 5.0
    while node._states.latest is None and time.monotonic() < deadline:  # noqa: SLF001
        time.sleep(0.01)
    yield type("System", (), dict(node=node, bridge=bridge, recorder=recorder, run=run, move=move,
                                  plan=plan, client=client_node))
    run.destroy()
    move.destroy()


def send_goal(client, goal, timeout=10.0):
    handle = wait_for(client.send_goal_async(goal), timeout)
    return handle


def result_of(handle, timeout=20.0):
    return wait_for(handle.get_result_async(), timeout)


def test_plan_cycle_service_reports_a_feasible_plan(system):
    request = PlanCycle.Request()
    response = wait_for(system.plan.call_async(request), 10.0)
    assert response.code.val == ErrorCode.SUCCESS, response.code.message
    assert response.feasible
    assert response.limit_kind == "tool_point"
    # the configured limits hold for the tool point (magnitudes), with 1 % for sampling
    assert response.peak_speed <= 2.5 * 1.01 and response.peak_acceleration <= 100 * 1.01
    assert response.peak_jerk <= 20000 * 1.01
    assert 0.25 < response.duration < 0.6
    assert all(p <= lim for p, lim in zip(response.peak_joint_torques, response.torque_limits))
    assert response.min_singularity_margin > 0.1


@pytest.mark.parametrize("field,value,code", [
    ("max_speed", -1.0, ErrorCode.INVALID_INPUT),
    ("max_acceleration", float("nan"), ErrorCode.INVALID_INPUT),
])
def test_plan_cycle_service_rejects_bad_limits(system, field, value, code):
    request = PlanCycle.Request()
    setattr(request.limits, field, value)
    response = wait_for(system.plan.call_async(request), 10.0)
    assert response.code.val == code and not response.feasible
    assert response.code.message


def test_plan_cycle_service_rejects_unreachable_and_bad_geometry(system):
    request = PlanCycle.Request()
    request.cycle.center.z = -2.0  # far below the workspace
    response = wait_for(system.plan.call_async(request), 10.0)
    assert response.code.val == ErrorCode.UNREACHABLE and not response.feasible
    request = PlanCycle.Request()
    request.cycle.center.z = -0.875
    request.cycle.lift_height = 0.02
    request.cycle.clearance_height = 0.03  # above the lift
    response = wait_for(system.plan.call_async(request), 10.0)
    assert response.code.val == ErrorCode.INVALID_INPUT
    request.cycle.clearance_height = -0.01
    response = wait_for(system.plan.call_async(request), 10.0)
    assert response.code.val == ErrorCode.INVALID_INPUT


def test_plan_cycle_service_slows_down_to_low_torque_limits(system):
    node = system.node
    result = node.set_parameters([Parameter("dynamics.torque_limits", value=[20.0, 20.0, 20.0, 20.0])])
    assert result[0].successful, result[0].reason
    request = PlanCycle.Request()
    response = wait_for(system.plan.call_async(request), 10.0)
    assert response.feasible and response.time_scaling > 1.0
    assert max(response.peak_joint_torques) <= 20.0
    request.limits.no_torque_scaling = True
    response = wait_for(system.plan.call_async(request), 10.0)
    assert not response.feasible and response.code.val == ErrorCode.TORQUE_LIMITS


def test_invalid_parameter_updates_are_rejected_and_the_node_keeps_working(system):
    node = system.node
    for name, value in (("motion.max_speed", -2.0), ("cycle.clearance_height", 0.5),
                        ("geometry.forearm_length", 0.01), ("cycle.center", [0.0, float("nan"), -0.9])):
        result = node.set_parameters([Parameter(name, value=value)])
        assert not result[0].successful, name
        assert result[0].reason
    response = wait_for(system.plan.call_async(PlanCycle.Request()), 10.0)
    assert response.feasible


def test_run_cycles_completes_and_reports_every_cycle(system):
    goal = RunCycles.Goal(cycles=3)
    feedback = []
    handle = wait_for(system.run.send_goal_async(goal, feedback_callback=feedback.append), 10.0)
    assert handle.accepted
    outcome = result_of(handle)
    result = outcome.result
    assert result.code.val == ErrorCode.SUCCESS, result.code.message
    assert len(result.cycle_times) == 3
    # a follower with a constant lag reproduces the planned cycle time (to the joint_states period)
    for measured in result.cycle_times:
        assert measured == pytest.approx(result.planned_cycle_time, abs=0.01)
    assert result.time_scaling == 1.0
    assert result.max_tracking_error < 0.05
    assert {f.feedback.cycle_index for f in feedback} >= {0, 1, 2}
    deadline = time.monotonic() + 2.0
    while len(system.recorder.metrics) < 3 and time.monotonic() < deadline:
        time.sleep(0.01)
    events = [e.event for e in system.recorder.events]
    assert events[0] == CycleEvent.RUN_START and events[-1] == CycleEvent.RUN_END
    assert events.count(CycleEvent.CYCLE_START) == 3 and events.count(CycleEvent.CYCLE_END) == 3
    assert [m.cycle_index for m in system.recorder.metrics] == [0, 1, 2]
    assert system.recorder.references, "reference_pose published while executing"
    assert all(m.max_tool_tracking_error < 0.02 for m in system.recorder.metrics)
    # every message the bridge got is whole and dense, with velocities and accelerations
    for msg in system.bridge.received:
        assert msg.joint_names == ["joint_0", "joint_1", "joint_2", "joint_3"]
        assert len(msg.points) >= 2 and msg.header.stamp.sec > 0
        assert all(len(p.velocities) == 4 and len(p.accelerations) == 4 for p in msg.points)


def test_second_goal_is_rejected_with_busy(system):
    first = wait_for(system.run.send_goal_async(RunCycles.Goal(cycles=4)), 10.0)
    assert first.accepted
    time.sleep(0.1)
    second = wait_for(system.run.send_goal_async(RunCycles.Goal(cycles=1)), 10.0)
    busy = result_of(second).result
    assert busy.code.val == ErrorCode.BUSY
    move = wait_for(system.move.send_goal_async(MoveTo.Goal()), 10.0)
    assert result_of(move).result.code.val == ErrorCode.BUSY
    assert result_of(first).result.code.val == ErrorCode.SUCCESS  # not preempted


def test_cancel_stops_smoothly(system):
    handle = wait_for(system.run.send_goal_async(RunCycles.Goal(cycles=20)), 10.0)
    time.sleep(0.6)
    wait_for(handle.cancel_goal_async(), 5.0)
    outcome = result_of(handle)
    assert outcome.result.code.val == ErrorCode.CANCELED
    # the stop message continues the command without a jump and ends at rest
    stop = system.bridge.received[-1]
    t_stop = stop.header.stamp.sec + stop.header.stamp.nanosec * 1e-9
    q = np.array([p.positions for p in stop.points])
    qd = np.array([p.velocities for p in stop.points])
    qdd = np.array([p.accelerations for p in stop.points])
    assert np.allclose(qd[-1], 0, atol=1e-6) and np.allclose(qdd[-1], 0, atol=1e-3)
    # continuity: the stop starts where the previous plan was at that time
    previous = [m for m in system.bridge.received[:-1]
                if m.header.stamp.sec + m.header.stamp.nanosec * 1e-9 <= t_stop]
    prev = previous[-1]
    t_prev = prev.header.stamp.sec + prev.header.stamp.nanosec * 1e-9
    ts = np.array([p.time_from_start.sec + p.time_from_start.nanosec * 1e-9 for p in prev.points])
    qp = np.array([p.positions for p in prev.points])
    q_then = np.array([np.interp(t_stop - t_prev, ts, qp[:, k]) for k in range(4)])
    assert np.max(np.abs(q[0] - q_then)) < 2e-3
    # never abrupt: joint accelerations of the stop stay within the joint limit
    assert np.max(np.abs(qdd)) <= system.node._settings.model.limits.acceleration_max  # noqa: SLF001


def test_bad_goals_are_refused_with_a_code(system):
    cases = [
        (RunCycles.Goal(cycles=0), ErrorCode.INVALID_INPUT),
        (RunCycles.Goal(cycles=1, path_tolerance=float("nan")), ErrorCode.INVALID_INPUT),
    ]
    unreachable = RunCycles.Goal(cycles=1)
    unreachable.cycle.center.z = -1.6
    cases.append((unreachable, ErrorCode.UNREACHABLE))
    pick_place = RunCycles.Goal(cycles=1)
    pick_place.cycle.type = CycleSpec.TYPE_PICK_PLACE
    pick_place.cycle.pick.position.z = -0.875
    pick_place.cycle.pick.orientation.w = 1.0
    pick_place.cycle.place.position.z = -0.875
    pick_place.cycle.place.orientation.x = 0.7  # tilted
    pick_place.cycle.place.orientation.w = 0.7141428
    cases.append((pick_place, ErrorCode.TILTED_ORIENTATION))
    for goal, code in cases:
        outcome = result_of(wait_for(system.run.send_goal_async(goal), 10.0))
        assert outcome.result.code.val == code, outcome.result.code.message
    move = MoveTo.Goal()
    move.target.header.frame_id = "world"
    move.target.pose.orientation.w = 1.0
    assert result_of(wait_for(system.move.send_goal_async(move), 10.0)).result.code.val == ErrorCode.FRAME
    # still serving afterwards
    assert wait_for(system.plan.call_async(PlanCycle.Request()), 10.0).feasible


def test_move_to_reaches_the_target(system, kinematics):
    goal = MoveTo.Goal()
    goal.target.pose.position.x, goal.target.pose.position.y, goal.target.pose.position.z = 0.05, 0.08, -0.9
    goal.target.pose.orientation.z, goal.target.pose.orientation.w = math.sin(0.25), math.cos(0.25)
    outcome = result_of(wait_for(system.move.send_goal_async(goal), 10.0))
    assert outcome.result.code.val == ErrorCode.SUCCESS, outcome.result.code.message
    q_target = kinematics.inverse(np.array([0.05, 0.08, -0.9, 0.5])).q
    final = system.bridge.commanded(system.bridge.now() + 1.0)
    assert np.max(np.abs(final - q_target)) < 1e-6
    assert outcome.result.final_error < 0.005


def test_path_tolerance_violation_aborts(system):
    system.bridge.offset = np.array([0.0, 0.08, 0.0, 0.0])  # a drive that lags far behind
    outcome = result_of(wait_for(system.run.send_goal_async(RunCycles.Goal(cycles=2)), 10.0))
    assert outcome.result.code.val in (ErrorCode.PATH_TOLERANCE_VIOLATED,)
