"""A second command source taking over during a goal, through real rclpy: a bridge and a trajectory
node of their own in this process. A module of its own so that no other stack runs beside it (the
stack of test_command_source_ros lives until the end of its module: two bridges and two trajectory
nodes in one interpreter starved both in CI)."""
import contextlib
import threading
import time

import pytest

from helpers import wait_for

rclpy = pytest.importorskip("rclpy")

from builtin_interfaces.msg import Duration  # noqa: E402
from rclpy.action import ActionClient  # noqa: E402
from rclpy.executors import MultiThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint  # noqa: E402

from par4_msgs.action import RunCycles  # noqa: E402
from par4_msgs.msg import ErrorCode  # noqa: E402

from par4_ros.nodes.can_bridge_node import CanBridgeNode  # noqa: E402
from par4_ros.nodes.trajectory_node import TrajectoryNode  # noqa: E402
from test_command_source_ros import JOINTS, Watcher, wait_until  # noqa: E402


def continuation(streamed: list, ahead: float, keep: float = 0.4) -> JointTrajectory | None:
    """The newest streamed trajectory from its first point at least `ahead` s from now on, stamped at
    that point's time (plan clock = this machine's clock: the bridge adds its own playback delay);
    None unless at least `keep` s of it follow that point (the trajectory node's next message replaces
    the rest from its own start on: the takeover must play long enough to be reported)."""
    now = time.time()
    for message in reversed(list(streamed)):
        if not message.points:
            continue
        start = message.header.stamp.sec + message.header.stamp.nanosec * 1e-9
        times = [start + p.time_from_start.sec + p.time_from_start.nanosec * 1e-9 for p in message.points]
        later = [k for k, t in enumerate(times) if t >= now + ahead]
        if len(later) < 2 or times[-1] - times[later[0]] < keep:
            return None
        k0 = later[0]
        t0 = times[k0]
        points = []
        for k in later:
            p = message.points[k]
            dt = times[k] - t0
            points.append(JointTrajectoryPoint(positions=list(p.positions), velocities=list(p.velocities),
                                               accelerations=list(p.accelerations),
                                               time_from_start=Duration(sec=int(dt), nanosec=int(round((dt % 1) * 1e9)) % 1_000_000_000)))
        last = message.points[later[-1]]
        if not last.velocities or max(abs(v) for v in last.velocities) < 1e-6:
            # Held there for 2 s: long enough for the drives to report whose stream they play.
            dt = times[later[-1]] - t0 + 2.0
            points.append(JointTrajectoryPoint(positions=list(last.positions), velocities=[0.0] * 4,
                                               accelerations=[0.0] * 4,
                                               time_from_start=Duration(sec=int(dt), nanosec=int(round((dt % 1) * 1e9)) % 1_000_000_000)))
        out = JointTrajectory(joint_names=list(message.joint_names), points=points)
        out.header.stamp.sec = int(t0)
        out.header.stamp.nanosec = int(round((t0 % 1) * 1e9)) % 1_000_000_000
        out.header.frame_id = message.header.frame_id
        return out
    return None


@contextlib.contextmanager
def spinning(executor, nodes, operator, closing):
    """The nodes spun by the executor in a thread of its own; afterwards shut down, `closing` closed."""
    for node in nodes:
        executor.add_node(node)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    try:
        yield
    finally:
        executor.shutdown(timeout_sec=2.0)
        operator.loop.stop()
        for node in nodes:
            executor.remove_node(node)
        for node in closing:
            node.close()
        for node in reversed(nodes):
            node.destroy_node()
        thread.join(timeout=2.0)


def test_a_second_source_taking_over_aborts_the_goal_with_foreign_stream(ros):
    """A bridge told to accept a second source (`planner`) plays its trajectory when it sends one
    during a goal: the trajectory node sees the drives play a stream that is not its own and aborts
    with FOREIGN_STREAM at once (not GOAL_TOLERANCE_VIOLATED at the end). Its goals are for the
    operator only (callers.run_cycles): another node's goal is rejected."""
    namespace = "auth_takeover"
    executor = MultiThreadedExecutor(num_threads=6)
    bridge = CanBridgeNode(namespace=namespace, parameter_overrides=[
        Parameter("channel", value=f"auth_takeover_{time.monotonic_ns()}"), Parameter("drive_state_rate", value=50.0),
        Parameter("realtime_priority", value=80),  # as above
        Parameter("command_sources", value=["trajectory", "planner"])])
    trajectory = TrajectoryNode(namespace=namespace, parameter_overrides=[
        Parameter("callers.run_cycles", value=["operator"])])
    operator = Watcher(namespace)
    planner = Node("planner", namespace=namespace)
    stranger = Node("stranger", namespace=namespace)
    takeover = planner.create_publisher(JointTrajectory, "joint_trajectory", 10)
    streamed: list[JointTrajectory] = []  # the trajectory node's messages, as a second planner sees them
    planner.create_subscription(JointTrajectory, "joint_trajectory", streamed.append, 10)
    stranger_run = ActionClient(stranger, RunCycles, "run_cycles")
    nodes = (bridge, trajectory, operator, planner, stranger)
    with spinning(executor, nodes, operator, closing=(trajectory, bridge)):
        assert wait_until(lambda: len(operator.positions) > 5, 10.0)
        assert operator.call("enable").success
        if not wait_until(operator.enabled, 10.0):
            stats = bridge.master.stats
            if stats.missed_periods > 0.05 * (stats.ticks + stats.missed_periods):
                pytest.skip(f"bridge missed {stats.missed_periods} of {stats.ticks + stats.missed_periods} SYNC "
                            "periods: machine too loaded to keep the drives enabled")
            raise AssertionError(f"drives not enabled: {list(bridge.master.fault_log)}")
        assert stranger_run.wait_for_server(timeout_sec=10.0) and operator.run.wait_for_server(timeout_sec=10.0)
        rejected = wait_for(stranger_run.send_goal_async(RunCycles.Goal(cycles=1)), 10.0)
        assert not rejected.accepted
        ticks0, missed0 = bridge.master.stats.ticks, bridge.master.stats.missed_periods
        handle = wait_for(operator.run.send_goal_async(RunCycles.Goal(cycles=20)), 10.0)
        assert handle.accepted
        result_future = handle.get_result_async()
        assert wait_until(lambda: bridge.stream_source == f"/{namespace}/trajectory", 10.0)
        time.sleep(0.5)  # the cycles run
        # The planner takes over as a second planner would: it continues the stream that plays, from a
        # point 0.3 s ahead, so its trajectory starts exactly where the drives will be commanded then
        # (start_tolerance holds whatever the machine's speed) and joins the motion without a jump.
        hold = None
        deadline = time.monotonic() + 3.0
        while hold is None and time.monotonic() < deadline:
            hold = continuation(streamed, ahead=0.3)
            time.sleep(0.01)
        assert hold is not None, "no trajectory of the trajectory node with 0.7 s still to play"
        t_takeover = time.monotonic()
        takeover.publish(hold)
        result = wait_for(result_future, 30.0).result
        aborted_after = time.monotonic() - t_takeover
        ticks, missed = bridge.master.stats.ticks - ticks0, bridge.master.stats.missed_periods - missed0
        if result.code.val != ErrorCode.FOREIGN_STREAM and operator.logged("start_tolerance"):
            # The takeover reached the bridge after its start time (this process stalled for 0.3 s), so it
            # would have started late, away from the stream's command: refused, as it must be. Nothing here
            # was about a second source.
            pytest.skip("the takeover trajectory reached the bridge after its start time: machine too slow")
        if result.code.val != ErrorCode.FOREIGN_STREAM and missed > 0.05 * (ticks + missed):
            # (a starved bridge's supervision may quick-stop the drives: DRIVE_FAULT is its trace here)
            assert result.code.val in (ErrorCode.PATH_TOLERANCE_VIOLATED, ErrorCode.GOAL_TOLERANCE_VIOLATED,
                                       ErrorCode.DRIVE_FAULT), result.code.message
            pytest.skip(f"bridge missed {missed} of {ticks + missed} SYNC periods: machine too loaded")
        assert result.code.val == ErrorCode.FOREIGN_STREAM, result.code.message
        assert f"/{namespace}/planner" in result.code.message
        assert aborted_after < 5.0  # at once, not after the 20 cycles' planned end
        assert operator.logged(f"run_cycles goal from /{namespace}/stranger rejected")
        assert operator.logged(f"run_cycles goal from /{namespace}/operator")


def test_a_trajectory_node_that_is_not_a_command_source_ends_its_goal_at_once_with_not_a_source(ros):
    """A bridge that takes trajectories only from `planner` refuses the trajectory node's, unread, and
    answers each with NOT_A_SOURCE: the goal ends at once with the bridge's reason, not at its planned
    end with a tolerance violation (the drives never moved)."""
    namespace = "auth_not_source"
    executor = MultiThreadedExecutor(num_threads=6)
    bridge = CanBridgeNode(namespace=namespace, parameter_overrides=[
        Parameter("channel", value=f"auth_not_source_{time.monotonic_ns()}"), Parameter("drive_state_rate", value=50.0),
        Parameter("realtime_priority", value=80), Parameter("command_sources", value=["planner"])])
    trajectory = TrajectoryNode(namespace=namespace)
    operator = Watcher(namespace)
    nodes = (bridge, trajectory, operator)
    with spinning(executor, nodes, operator, closing=(trajectory, bridge)):
        assert wait_until(lambda: len(operator.positions) > 5, 10.0)
        assert operator.call("enable").success
        assert wait_until(operator.enabled, 10.0), list(bridge.master.fault_log)
        assert operator.run.wait_for_server(timeout_sec=10.0)
        # The graph names the trajectory node's publisher (else its refusal names nobody: see RefusalWatch)
        assert wait_until(lambda: any(i.node_name == "trajectory" for i in
                                      bridge.get_publishers_info_by_topic(f"/{namespace}/joint_trajectory")), 10.0)
        handle = wait_for(operator.run.send_goal_async(RunCycles.Goal(cycles=20)), 10.0)
        assert handle.accepted
        t_goal = time.monotonic()
        result = wait_for(handle.get_result_async(), 30.0).result
        ended_after = time.monotonic() - t_goal
        assert result.code.val == ErrorCode.NOT_A_SOURCE, result.code.message
        assert f"/{namespace}/trajectory" in result.code.message and "not a command source" in result.code.message
        assert ended_after < 3.0  # at once, not after the 20 cycles' planned end (5.6 s)
        assert bridge.arbiter.refused.get(f"/{namespace}/trajectory", 0) >= 1 and bridge.arbiter.accepted == 0
