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


def test_cycles_on_the_simulated_drives(executor):
    namespace = "traj_bridge"
    bridge = CanBridgeNode(namespace=namespace, parameter_overrides=[
        Parameter("channel", value=f"traj_bridge_{time.monotonic_ns()}")])
    node = TrajectoryNode(namespace=namespace)
    client = Node("traj_bridge_client", namespace=namespace)
    for n in (bridge, node, client):
        executor.add_node(n)
    try:
        run = ActionClient(client, RunCycles, "run_cycles")
        enable = client.create_client(Trigger, "enable")
        assert run.wait_for_server(timeout_sec=5.0) and enable.wait_for_service(timeout_sec=5.0)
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
