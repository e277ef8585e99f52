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
from par4_msgs.msg import CycleEvent, CycleMetrics, CycleSpec, ErrorCode, MotionLimits  # noqa: E402
from par4_msgs.srv import PlanCycle  # noqa: E402

from par4_ros.kinematics import Par4Kinematics  # noqa: E402
from par4_ros.model import Par4Model  # noqa: E402
from par4_ros.nodes.trajectory_node import TrajectoryNode  # noqa: E402

PICK = np.array([-0.1525, 0.0, -0.875, 0.0])  # the configured Adept cycle's start point
_count = [0]


class BridgeDouble(Node):
    """Test double of can_bridge: plays JointTrajectory on its own clock, publishes joint_states."""

    def __init__(self, q0, lag=0.004, rate=250.0, offset=None, namespace=""):
        super().__init__("bridge_double", namespace=namespace)
        self.lock = threading.Lock()
        self.lag = lag
        self.offset = np.zeros(4) if offset is None else np.asarray(offset, float)
        self.q_rest = np.asarray(q0, float)
        self.segments = []  # (start, t (M,), q (M, 4))
        self.received = []  # every message, for the tests
        self.late = 0
        self.published = []
        self.silent = False  # True: publish no more joint_states (a bus gone quiet)
        reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self.create_subscription(JointTrajectory, "joint_trajectory", self.on_trajectory, reliable)
        self.pub = self.create_publisher(JointState, "joint_states", qos_profile_sensor_data)
        self.create_timer(1.0 / rate, self.tick)

    def now(self):
        return self.get_clock().now().nanoseconds * 1e-9

    def on_trajectory(self, msg):
        if not msg.points:  # an aborted goal's "stop" (the real bridge quick-stops a stream still playing)
            with self.lock:
                self.stream_ends = getattr(self, "stream_ends", 0) + 1
            return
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

    def max_gap(self):
        stamps = np.array(self.published)
        return float(np.max(np.diff(stamps))) if len(stamps) > 1 else 0.0

    def tick(self):
        if self.silent:
            return
        now = self.get_clock().now()
        t = now.nanoseconds * 1e-9
        self.published.append(t)
        msg = JointState()
        msg.header.stamp = now.to_msg()  # the position is the one at this stamp (minus the lag)
        msg.name = ["joint_0", "joint_1", "joint_2", "joint_3"]
        msg.position = (self.commanded(t - self.lag) + self.offset).tolist()
        self.pub.publish(msg)


class Recorder(Node):
    def __init__(self, namespace=""):
        super().__init__("trajectory_test_recorder", namespace=namespace)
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
    # A generous transport margin: other processes may load this 2-core machine while the tests run.
    # A namespace per test: a node of the previous test still shutting down cannot take these goals.
    _count[0] += 1
    namespace = f"trajectory_test_{_count[0]}"
    node = TrajectoryNode(namespace=namespace, parameter_overrides=[Parameter("timing.start_delay", value=0.4)])
    bridge = BridgeDouble(q_pick, namespace=namespace)
    recorder = Recorder(namespace)
    client_node = Node("trajectory_test_client", namespace=namespace)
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
    # the action clients go with their node when the executor fixture destroys it (after it stops
    # spinning); destroying them here, while it spins, races the wait set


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


def test_plan_cycle_service_plans_touch_and_go_and_run_cycles_refuses_it(system):
    request = PlanCycle.Request()
    request.cycle.clearance_height = 0.005
    rest = wait_for(system.plan.call_async(request), 10.0)
    request.cycle.touch_and_go = True
    touch = wait_for(system.plan.call_async(request), 10.0)
    assert touch.code.val == ErrorCode.SUCCESS and touch.feasible, touch.code.message
    assert touch.duration < rest.duration  # the end points' acceleration shortens both rises
    assert touch.peak_acceleration <= 100 * 1.01 and touch.peak_jerk <= 20000 * 1.01
    request.cycle.dwell_time = 0.035  # holding still would need zero acceleration
    refused = wait_for(system.plan.call_async(request), 10.0)
    assert refused.code.val == ErrorCode.INVALID_INPUT and "dwell" in refused.code.message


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


def test_pick_and_place_poses_as_tf2_and_hand_typing_write_them(system):
    """CycleSpec's pick/place go through par4_ros.poses: the identity as (0, 0, 0, -1) and a hand-typed
    yaw 0.3 with w < 0 plan the same cycle as the canonical quaternions."""
    def request(pick_q, place_q):
        req = PlanCycle.Request()
        req.cycle.type = CycleSpec.TYPE_PICK_PLACE
        for pose, (x, q) in ((req.cycle.pick, (-0.15, pick_q)), (req.cycle.place, (0.15, place_q))):
            pose.position.x, pose.position.z = x, -0.875
            pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w = q
        return req

    canonical = wait_for(system.plan.call_async(request((0, 0, 0, 1.0), (0, 0, math.sin(0.15), math.cos(0.15)))), 10.0)
    written = wait_for(system.plan.call_async(request((0, 0, 0, -1.0), (0, 0, -0.1494, -0.9888))), 10.0)
    assert canonical.feasible and written.feasible, (canonical.reason, written.reason)
    assert written.duration == pytest.approx(canonical.duration, abs=2e-3)


def test_plan_cycle_service_slows_down_to_low_torque_limits(ros):
    # The model (dynamics included) is read-only at run time: low torque limits are given at start-up.
    node = TrajectoryNode(namespace="low_torque", parameter_overrides=[
        Parameter("dynamics.torque_limits", value=[20.0, 20.0, 20.0, 20.0])])
    try:
        assert not node.set_parameters([Parameter("dynamics.torque_limits", value=[70.0] * 4)])[0].successful
        request = PlanCycle.Request()
        response = node._plan_cycle_service(request, PlanCycle.Response())  # noqa: SLF001 (the service's callback)
        assert response.feasible and response.time_scaling > 1.0
        assert max(response.peak_joint_torques) <= 20.0
        request.limits.no_torque_scaling = True
        response = node._plan_cycle_service(request, PlanCycle.Response())  # noqa: SLF001
        assert not response.feasible and response.code.val == ErrorCode.TORQUE_LIMITS
    finally:
        node.destroy_node()


def test_invalid_parameter_updates_are_rejected_and_the_node_keeps_working(system):
    node = system.node
    for name, value in (("motion.max_speed", -2.0), ("cycle.clearance_height", 0.5),
                        ("geometry.forearm_length", 0.01), ("cycle.center", [0.0, float("nan"), -0.9])):
        result = node.set_parameters([Parameter(name, value=value)])
        assert not result[0].successful, name
        assert result[0].reason
    response = wait_for(system.plan.call_async(PlanCycle.Request()), 10.0)
    assert response.feasible


@pytest.mark.flaky(reruns=2)  # timing of a bridge double and the action on a loaded 2-core machine
def test_run_cycles_completes_and_reports_every_cycle(system):
    goal = RunCycles.Goal(cycles=3)
    feedback = []
    handle = wait_for(system.run.send_goal_async(goal, feedback_callback=feedback.append), 10.0)
    assert handle.accepted
    outcome = result_of(handle)
    result = outcome.result
    assert result.code.val == ErrorCode.SUCCESS, result.code.message
    # every completed cycle is measured or said to be unmeasured, with the reason: never NaN
    assert all(math.isfinite(t) for t in result.cycle_times)
    unmeasured = 3 - len(result.cycle_times)
    # a follower with a constant lag reproduces the planned cycle time, to the resolution of its
    # joint_states (a loaded machine delays some of them: allow the largest gap seen, twice)
    gap = system.bridge.max_gap()
    resolution = 2 * gap + 0.002
    if unmeasured:  # no joint_states around a start of motion: only on a stalled machine
        assert gap > 0.05
        assert f"{unmeasured} of 3 cycles could not be measured" in result.code.message, result.code.message
    else:
        assert "could not be measured" not in result.code.message
    for measured in result.cycle_times:
        assert measured == pytest.approx(result.planned_cycle_time, abs=resolution)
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


def test_second_goal_is_rejected_in_the_goal_response(system):
    # as control_msgs/FollowJointTrajectory servers do: refused at once, the running goal not preempted
    first = wait_for(system.run.send_goal_async(RunCycles.Goal(cycles=4)), 10.0)
    assert first.accepted
    second = wait_for(system.run.send_goal_async(RunCycles.Goal(cycles=1)), 10.0)
    assert not second.accepted
    move = MoveTo.Goal()
    move.target.pose.position.z, move.target.pose.orientation.w = -0.9, 1.0
    assert not wait_for(system.move.send_goal_async(move), 10.0).accepted
    assert result_of(first).result.code.val == ErrorCode.SUCCESS  # not preempted
    # once it has ended, the next goal is taken
    again = wait_for(system.move.send_goal_async(move), 10.0)
    assert again.accepted
    result_of(again)


def test_joint_states_that_stop_abort_the_goal_with_timed_out(system):
    handle = wait_for(system.run.send_goal_async(RunCycles.Goal(cycles=20)), 10.0)
    deadline = time.monotonic() + 10.0
    while not system.bridge.received and time.monotonic() < deadline:  # moving
        time.sleep(0.01)
    time.sleep(0.3)
    system.bridge.silent = True
    silent_at = time.monotonic()
    outcome = result_of(handle)
    assert outcome.result.code.val == ErrorCode.TIMED_OUT, outcome.result.code.message
    assert "no joint_states" in outcome.result.code.message
    timeout = system.node.get_parameter("timing.state_timeout").value
    # found after the timeout of the node's own running time, then the jerk-limited stop is played
    assert timeout <= time.monotonic() - silent_at < timeout + 3.0
    assert len(outcome.result.cycle_times) < 20


def test_silence_watch_counts_only_the_time_the_node_ran():
    from par4_ros.nodes.trajectory_node import SilenceWatch

    period = 0.01
    watch = SilenceWatch(timeout=0.5, period=period)
    # messages every tick: never silent
    assert not any(watch.update(k * period, k * period - 0.002) for k in range(100))
    # the bus goes quiet at t = 1.0: found after 0.5 s of ticks, not before
    t, tripped_at = 1.0, None
    while tripped_at is None and t < 3.0:
        t += period
        if watch.update(t, 0.998):
            tripped_at = t
    assert tripped_at == pytest.approx(1.5, abs=2 * period)
    # this process stalls for 1.2 s while messages keep coming (taken only after the stall): no timeout
    watch = SilenceWatch(timeout=0.5, period=period)
    for k in range(100):
        watch.update(k * period, k * period)
    assert not watch.update(0.99 + 1.2, 0.99)  # the late tick itself counts as 3 periods
    assert not watch.update(2.2, 2.195)        # then the waiting messages are taken
    # stalls during a real silence still add up, 3 periods each, to the timeout
    watch = SilenceWatch(timeout=0.5, period=period)
    watch.update(0.0, 0.0)
    assert [watch.update(k * 1.0, 0.0) for k in range(1, 18)].index(True) == 16  # 17 x 0.03 s > 0.5 s


def test_cancel_stops_smoothly(system):
    handle = wait_for(system.run.send_goal_async(RunCycles.Goal(cycles=20)), 10.0)
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline:  # cancel once the robot is well into the cycles
        received = list(system.bridge.received)
        if received:
            first = received[0].header.stamp
            if system.bridge.now() > first.sec + first.nanosec * 1e-9 + 0.5:
                break
        time.sleep(0.01)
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
    # invalid on their face: rejected in the goal response (the reason is in the node's log)
    for goal in (RunCycles.Goal(cycles=0), RunCycles.Goal(cycles=1, path_tolerance=float("nan")),
                 RunCycles.Goal(cycles=10**6), RunCycles.Goal(cycles=1, limits=MotionLimits(max_speed=-1.0))):
        assert system.node.goal_problem("run_cycles", goal).startswith("INVALID_INPUT")
        assert not wait_for(system.run.send_goal_async(goal), 10.0).accepted
    cases = []
    # accepted (possible on its face) but not doable: aborted with the code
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
    assert system.node.goal_problem("run_cycles", pick_place).startswith("TILTED_ORIENTATION: cycle.place")
    assert not wait_for(system.run.send_goal_async(pick_place), 10.0).accepted
    for goal, code in cases:
        handle = wait_for(system.run.send_goal_async(goal), 10.0)
        assert handle.accepted
        outcome = result_of(handle)
        assert outcome.result.code.val == code, outcome.result.code.message
    move = MoveTo.Goal()
    move.target.header.frame_id = "world"
    move.target.pose.orientation.w = 1.0
    assert system.node.goal_problem("move_to", move).startswith("FRAME")
    assert not wait_for(system.move.send_goal_async(move), 10.0).accepted
    move.target.header.frame_id = ""
    move.target.pose.orientation.w = 1.01  # beyond the norm tolerance
    assert "norm 1.01" in system.node.goal_problem("move_to", move)
    # still serving afterwards
    assert wait_for(system.plan.call_async(PlanCycle.Request()), 10.0).feasible


def test_move_to_reaches_the_target(system, kinematics):
    goal = MoveTo.Goal()
    goal.target.pose.position.x, goal.target.pose.position.y, goal.target.pose.position.z = 0.05, 0.08, -0.9
    # yaw 0.5 written with w < 0 (as tf2 may): the same rotation
    goal.target.pose.orientation.z, goal.target.pose.orientation.w = -math.sin(0.25), -math.cos(0.25)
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


@pytest.mark.flaky(reruns=2)  # as run_cycles above: the double's joint_states timing on a loaded 2-core machine
def test_metrics_match_the_plan_and_a_lagging_follower_does_not_overshoot(system):
    outcome = result_of(wait_for(system.run.send_goal_async(RunCycles.Goal(cycles=2)), 10.0))
    assert outcome.result.code.val == ErrorCode.SUCCESS, outcome.result.code.message
    plan = wait_for(system.plan.call_async(PlanCycle.Request()), 10.0)
    deadline = time.monotonic() + 2.0
    while len(system.recorder.metrics) < 2 and time.monotonic() < deadline:
        time.sleep(0.01)
    for metrics in system.recorder.metrics:
        assert metrics.planned_cycle_time == pytest.approx(plan.duration)
        assert metrics.peak_speed == pytest.approx(plan.peak_speed)
        assert list(metrics.peak_torques) == pytest.approx(list(plan.peak_joint_torques))
        assert metrics.overshoot < 1e-3  # a pure delay follows the path exactly
        assert 0 < metrics.max_tracking_error < 0.05


def test_move_to_with_vertical_approach_arrives_vertically(system, kinematics):
    goal = MoveTo.Goal(vertical_approach=True, lift_height=0.03)
    goal.target.pose.position.x, goal.target.pose.position.y, goal.target.pose.position.z = 0.1, 0.0, -0.88
    goal.target.pose.orientation.w = 1.0
    outcome = result_of(wait_for(system.move.send_goal_async(goal), 10.0))
    assert outcome.result.code.val == ErrorCode.SUCCESS, outcome.result.code.message
    message = system.bridge.received[-1]
    q = np.array([p.positions for p in message.points])
    X = kinematics.forward(q).X
    np.testing.assert_allclose(X[-1], [0.1, 0.0, -0.88, 0.0], atol=1e-7)
    # the last centimetre below the arch is straight down onto the target
    low = X[:, 2] < -0.88 + 0.005
    tail = np.flatnonzero(low)
    tail = tail[tail > len(X) // 2]
    assert np.abs(X[tail, 0] - 0.1).max() < 1e-7 and np.abs(X[tail, 1]).max() < 1e-7


def test_playback_delay_estimate_follows_a_paused_bridge(kinematics):
    from par4_ros.motion_check import MotionChecker
    from par4_ros.dynamics import Par4Dynamics
    from par4_ros.nodes.trajectory_node import DelayEstimator, Piece, Timeline
    from par4_ros.trajectory import CycleGeometry, ToolLimits, plan_cycle

    checker = MotionChecker(Par4Dynamics.load(), 1e-3)
    plan = checker.plan(lambda lim: plan_cycle(CycleGeometry.adept(), lim), ToolLimits())
    timeline = Timeline()
    timeline.add(Piece("cycle", 100.0, plan.trajectory, plan, plan.t, plan.q, plan.qd, plan.qdd, 0))
    estimator = DelayEstimator(maximum=0.1, window=1.0)
    estimator.start()
    true_delay = 0.012  # the bridge paused for 6 SYNC periods
    for t in np.arange(100.0, 100.0 + plan.duration, 0.02):  # drive_states at 50 Hz
        commanded = timeline.commanded(np.array([t - true_delay]))[0]
        for joint in range(4):
            estimator.add(t, joint, commanded[joint])
        estimator.update(timeline, t)
    assert timeline.delay == pytest.approx(true_delay, abs=0.0015)
    # and with the bridge on time it stays at zero
    timeline.delay = 0.0
    estimator.start()
    for t in np.arange(100.0, 100.0 + plan.duration, 0.02):
        commanded = timeline.commanded(np.array([t]))[0]
        for joint in range(4):
            estimator.add(t, joint, commanded[joint])
        estimator.update(timeline, t)
    assert timeline.delay == 0.0


def test_out_of_range_parameters_at_start_stop_the_node_with_a_message(ros):
    with pytest.raises(SystemExit) as error:
        TrajectoryNode(namespace="bad_start", parameter_overrides=[Parameter("cycle.clearance_height", value=0.2)])
    assert "clearance_height" in str(error.value)


def test_a_conveyor_setting_refused_at_start_leaves_no_thread_serving_the_node(ros):
    """The conveyor job is built after the node's joint_states DirectLoop has started; a bad conveyor
    setting refused there (SystemExit, exit code 2) left that loop's thread running, and the process
    aborted at exit in about 1 of 3 starts (exit 134, "terminate called without an active exception")."""
    import threading

    def serving():  # other tests' nodes of this module may be serving too
        return [t for t in threading.enumerate() if t.name == "serve trajectory" and t.is_alive()]

    before = serving()
    with pytest.raises(SystemExit) as error:
        TrajectoryNode(namespace="bad_tray", parameter_overrides=[
            Parameter("conveyor.place.pitch", value=[0.0])])
    assert "conveyor.place.pitch" in str(error.value)
    left = [t for t in serving() if t not in before]
    assert not left, left


def test_following_errors_mark_stale_joints_and_need_all_four_reported(ros):
    # The path error comes from the bridge's following errors: a joint whose drive_states are late is
    # left out (NaN) instead of replacing all four with joint_states against the plan.
    node = TrajectoryNode(namespace="following_ages")
    try:
        assert node._following_errors(10.0, max_age=0.5) is None  # noqa: SLF001 (no drive_states yet)
        node._following = {0: (9.9, 0.001), 1: (9.8, -0.002), 2: (9.7, 0.003)}  # noqa: SLF001
        assert node._following_errors(10.0, max_age=0.5) is None  # noqa: SLF001 (joint_3 never reported)
        node._following[3] = (9.4, 0.2)  # noqa: SLF001 (0.6 s old)
        errors = node._following_errors(10.0, max_age=0.5)  # noqa: SLF001
        assert errors[:3].tolist() == [0.001, -0.002, 0.003] and math.isnan(errors[3])
    finally:
        node.destroy_node()
