"""trajectory node + the real can_bridge node (simulated CiA 402 drives on the virtual bus), in-process."""
import time

import pytest

from helpers import wait_for

rclpy = pytest.importorskip("rclpy")

from rclpy.action import ActionClient  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402

from par4_msgs.action import RunCycles  # noqa: E402
from par4_msgs.msg import ErrorCode  # noqa: E402

from par4_ros.nodes.can_bridge_node import CanBridgeNode  # noqa: E402
from par4_ros.nodes.trajectory_node import TrajectoryNode  # noqa: E402


def start_stack(executor, namespace, *overrides):
    """The bridge (simulated drives), the trajectory node and a client node in `namespace`; the client's
    run_cycles action client and enable service client, both found."""
    bridge = CanBridgeNode(namespace=namespace, parameter_overrides=[
        Parameter("channel", value=f"{namespace}_{time.monotonic_ns()}"), *overrides])
    node = TrajectoryNode(namespace=namespace)
    client = Node(f"{namespace}_client", namespace=namespace)
    for n in (bridge, node, client):
        executor.add_node(n)
    run = ActionClient(client, RunCycles, "run_cycles")
    enable = client.create_client(Trigger, "enable")
    assert run.wait_for_server(timeout_sec=5.0) and enable.wait_for_service(timeout_sec=5.0)
    return bridge, node, client, run, enable


def test_cycles_on_the_simulated_drives(executor):
    bridge, node, client, run, enable = start_stack(executor, "traj_bridge")
    try:
        deadline = time.monotonic() + 5.0
        while node._states.latest is None and time.monotonic() < deadline:  # noqa: SLF001
            time.sleep(0.01)
        # drives disabled: the goal is refused with DRIVE_FAULT (once drive_states arrived)
        deadline = time.monotonic() + 3.0
        while not node._drive_states and time.monotonic() < deadline:  # noqa: SLF001
            time.sleep(0.01)
        refused = wait_for(wait_for(run.send_goal_async(RunCycles.Goal(cycles=1)), 5.0).get_result_async(), 10.0)
        assert refused.result.code.val == ErrorCode.DRIVE_FAULT, refused.result.code.message
        response = wait_for(enable.call_async(Trigger.Request()), 10.0)
        assert response.success, response.message
        time.sleep(0.3)  # drive_states catch up with the enabled state
        ticks0, missed0 = bridge.master.stats.ticks, bridge.master.stats.missed_periods
        handle = wait_for(run.send_goal_async(RunCycles.Goal(cycles=2)), 5.0)
        outcome = wait_for(handle.get_result_async(), 30.0)
        result = outcome.result
        ticks, missed = bridge.master.stats.ticks - ticks0, bridge.master.stats.missed_periods - missed0
        if missed > 0.05 * (ticks + missed):
            # The simulated bus, drives and bridge share this process's interpreter: on a loaded machine
            # the bridge pauses its trajectory clock for missed SYNC periods and falls behind the plan.
            # The node then aborts with a path-tolerance stop, which is its job; the timing check needs
            # a bridge that keeps real time.
            assert result.code.val in (ErrorCode.SUCCESS, ErrorCode.PATH_TOLERANCE_VIOLATED), \
                (result.code.message, list(bridge.master.fault_log))
            pytest.skip(f"bridge missed {missed} of {ticks + missed} SYNC periods: machine too loaded")
        assert result.code.val == ErrorCode.SUCCESS, result.code.message
        assert len(result.cycle_times) == 2
        assert all(abs(t - result.planned_cycle_time) < 0.02 for t in result.cycle_times), result.cycle_times
        assert result.max_tracking_error < 0.05
        assert bridge.rejected_trajectories == 0, bridge.last_trajectory_result
    finally:
        bridge.close()


def test_a_goal_whose_trajectory_the_bridge_refuses_aborts_with_the_bridges_reason(executor):
    """The bridge refuses every trajectory until the joints are homed (require_homing, simulated drives
    never homed): it answers on joint_trajectory_results with the trajectory's stamp, its sender and
    NOT_HOMED, and the goal ends with that code and the bridge's words (it used to follow its plan
    against drives that did not move and fail on the tracking error)."""
    from par4_msgs.msg import TrajectoryResult
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    bridge, node, client, run, enable = start_stack(executor, "traj_refused", Parameter("require_homing", value=True))
    answers = []
    client.create_subscription(TrajectoryResult, "joint_trajectory_results", answers.append,
                               QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
    try:
        response = wait_for(enable.call_async(Trigger.Request()), 10.0)
        assert response.success, response.message
        deadline = time.monotonic() + 5.0
        while (node._states.latest is None or not node._drive_states) and time.monotonic() < deadline:  # noqa: SLF001
            time.sleep(0.01)
        time.sleep(0.3)  # drive_states catch up with the enabled state
        handle = wait_for(run.send_goal_async(RunCycles.Goal(cycles=20)), 5.0)
        result = wait_for(handle.get_result_async(), 30.0).result
        assert result.code.val == ErrorCode.NOT_HOMED, result.code.message
        assert "refused" in result.code.message and "not homed" in result.code.message, result.code.message
        assert wait_for_answers(answers, 5.0)
        refused = answers[0]
        assert refused.error_code.val == ErrorCode.NOT_HOMED and refused.points > 0
        assert refused.source == node.get_fully_qualified_name(), refused.source
        assert refused.header.stamp.sec > 0  # the trajectory's own stamp, which the node matched
        assert bridge.rejected_trajectories >= 1
    finally:
        bridge.close()


def wait_for_answers(answers, timeout):
    deadline = time.monotonic() + timeout
    while not answers and time.monotonic() < deadline:
        time.sleep(0.01)
    return bool(answers)
