"""The can_bridge node in-process with the real rclpy stack and its simulated drives."""
import bisect
import threading
import time

import numpy as np
import pytest
from builtin_interfaces.msg import Duration
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from drives_fixtures import quintic_move, wait_until
from helpers import wait_for
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState, TimeReference
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from par4_msgs.msg import DriveState
from par4_ros.drives.master import SYNC_COB_ID, TPDO1_FORMAT
from par4_ros.drives.sim_drive import FastVirtualBus
from par4_ros.nodes.can_bridge_node import CanBridgeNode

_count = [0]


class Client:
    """Subscribers and service clients talking to one bridge namespace."""

    def __init__(self, executor, namespace):
        self.node = Node(f"can_bridge_test_client_{namespace}", namespace=namespace)
        self.lock = threading.Lock()
        self.joint_states, self.drive_states, self.diagnostics, self.playback_times = [], {}, [], []
        self.node.create_subscription(JointState, "joint_states", self._joint_state, 50)
        self.node.create_subscription(TimeReference, "playback_time", self._playback_time, 50)
        self.node.create_subscription(DriveState, "drive_states", self._drive_state, 50)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._diagnostic, 50)
        self.trajectory_pub = self.node.create_publisher(JointTrajectory, "joint_trajectory", 10)
        self.clients = {name: self.node.create_client(Trigger, name) for name in ("enable", "disable", "halt", "reset_fault")}
        executor.add_node(self.node)

    def _joint_state(self, msg):
        with self.lock:
            self.joint_states.append(msg)

    def _playback_time(self, msg):
        with self.lock:
            self.playback_times.append(msg)

    def _drive_state(self, msg):
        with self.lock:
            self.drive_states[msg.node_id] = msg

    def _diagnostic(self, msg):
        with self.lock:
            self.diagnostics.append(msg)

    def call(self, name, timeout=5.0):
        client = self.clients[name]
        assert client.wait_for_service(timeout_sec=5.0)
        return wait_for(client.call_async(Trigger.Request()), timeout)

    def latest_position(self):
        with self.lock:
            return np.array(self.joint_states[-1].position) if self.joint_states else None

    def bus_status(self, namespace_filter=None):
        with self.lock:
            for array in reversed(self.diagnostics):
                for status in array.status:
                    if status.name == "can_bridge: bus" and status.hardware_id.endswith(namespace_filter):
                        return array
        return None


@pytest.fixture
def bridge_node(executor):
    _count[0] += 1
    namespace = f"canb{_count[0]}"
    channel = f"node_test_{_count[0]}_{time.monotonic_ns()}"
    node = CanBridgeNode(namespace=namespace, parameter_overrides=[
        Parameter("channel", value=channel), Parameter("heartbeat_period", value=0.02),
        Parameter("heartbeat_timeout", value=0.1), Parameter("diagnostics_rate", value=10.0),
        Parameter("drive_state_rate", value=20.0)])
    executor.add_node(node)
    client = Client(executor, namespace)
    yield node, client, channel
    for each in (client.node, node):  # stop callbacks before closing the bus and destroying
        executor.remove_node(each)
    node.close()
    client.node.destroy_node()
    node.destroy_node()


def diagnostics_for(client, channel):
    array = client.bus_status(channel)
    return {s.name: s for s in array.status} if array else {}


def test_starts_disabled_and_reports_every_drive(bridge_node):
    node, client, channel = bridge_node
    assert wait_until(lambda: len(client.drive_states) == 4 and client.joint_states and diagnostics_for(client, channel), 5.0)
    for node_id, state in client.drive_states.items():
        assert state.state == DriveState.SWITCH_ON_DISABLED and state.state_name == "SWITCH_ON_DISABLED"
        assert state.nmt_state == "OPERATIONAL" and state.mode_of_operation == 8 and state.heartbeat_ok
        assert state.joint_name == f"joint_{node_id - 1}"
    message = client.joint_states[-1]
    assert list(message.name) == ["joint_0", "joint_1", "joint_2", "joint_3"]
    assert np.allclose(message.position, 0.6, atol=1e-6) and len(message.effort) == 4
    statuses = diagnostics_for(client, channel)
    assert len(statuses) == 5
    assert statuses["can_bridge: bus"].level == DiagnosticStatus.OK
    assert "disabled" in statuses["can_bridge: bus"].message


def trajectory_message(names, t, p, v, a, order):
    message = JointTrajectory()
    message.joint_names = [names[k] for k in order]
    for k in range(len(t)):
        point = JointTrajectoryPoint()
        point.positions = [float(x) for x in p[k, order]]
        point.velocities = [float(x) for x in v[k, order]]
        point.accelerations = [float(x) for x in a[k, order]]
        seconds = float(t[k])
        point.time_from_start = Duration(sec=int(seconds), nanosec=int(round((seconds % 1) * 1e9)))
        message.points.append(point)
    return message


def test_enable_and_play_a_trajectory_from_the_topic(bridge_node):
    node, client, channel = bridge_node
    assert wait_until(lambda: client.latest_position() is not None, 5.0)
    response = client.call("enable")
    assert response.success, response.message
    q0 = node.master.commanded.copy()
    t, p, v, a = quintic_move(q0, [0.2, 0.1, -0.1, 0.15], 0.3)
    names = ["joint_0", "joint_1", "joint_2", "joint_3"]
    # Bad messages first: each is rejected and the node keeps running.
    bad = trajectory_message(names, t, p, v, a, [0, 1, 2, 3])
    bad.points[3].positions[1] = float("nan")
    client.trajectory_pub.publish(bad)
    short = trajectory_message(names, t, p, v, a, [0, 1, 2, 3])
    short.points[2].velocities = [0.0]
    client.trajectory_pub.publish(short)
    unknown = trajectory_message(names, t, p, v, a, [0, 1, 2, 3])
    unknown.joint_names = ["joint_0", "joint_1", "joint_2", "elbow"]
    client.trajectory_pub.publish(unknown)
    assert wait_until(lambda: node.rejected_trajectories == 3, 3.0), node.last_trajectory_result
    # A good one, joints in another order than the bridge's.
    client.trajectory_pub.publish(trajectory_message(names, t, p, v, a, [2, 0, 3, 1]))
    assert wait_until(lambda: client.latest_position() is not None and np.allclose(client.latest_position(), p[-1], atol=2e-3), 5.0), \
        (client.latest_position(), p[-1], node.last_trajectory_result)
    assert node.last_trajectory_result == "SUCCESS" and not node.master.faults
    assert all(s.state == DriveState.OPERATION_ENABLED for s in client.drive_states.values())


def test_fault_reported_in_diagnostics_and_recovered(bridge_node):
    node, client, channel = bridge_node
    assert wait_until(lambda: client.latest_position() is not None, 5.0)
    assert client.call("enable").success
    node.sims.inject_fault(2, 0x2310)

    def error_reported():
        statuses = diagnostics_for(client, channel)
        bus = statuses.get("can_bridge: bus")
        drive = statuses.get("can_bridge: drive 2 (joint_1)")
        return bus is not None and bus.level == DiagnosticStatus.ERROR and "over-current" in bus.message \
            and drive.level == DiagnosticStatus.ERROR

    assert wait_until(error_reported, 3.0)
    assert wait_until(lambda: client.drive_states.get(2) and client.drive_states[2].last_emcy_code == 0x2310, 2.0)
    response = client.call("enable")
    assert not response.success and "reset_fault" in response.message
    assert client.call("reset_fault").success
    response = client.call("enable")
    assert response.success, response.message
    client.diagnostics.clear()
    assert wait_until(lambda: diagnostics_for(client, channel).get("can_bridge: bus") is not None
                      and diagnostics_for(client, channel)["can_bridge: bus"].level == DiagnosticStatus.OK, 3.0)
    assert client.call("halt").success
    assert wait_until(lambda: all(s.state == DriveState.SWITCH_ON_DISABLED for s in client.drive_states.values()), 3.0)


def test_parameter_updates_are_validated(bridge_node):
    node, client, channel = bridge_node
    results = node.set_parameters([Parameter("following_error_limit", value=5.0)])
    assert not results[0].successful
    results = node.set_parameters([Parameter("feedforward", value="magic")])
    assert not results[0].successful and "feedforward" in results[0].reason
    results = node.set_parameters([Parameter("channel", value="elsewhere")])
    assert not results[0].successful  # read-only: needs a restart
    results = node.set_parameters([Parameter("heartbeat_timeout", value=0.015)])
    assert not results[0].successful and "heartbeat_timeout" in results[0].reason  # below the heartbeat period
    assert node.master.config.following_error_limit == 0.05 and node.master.config.heartbeat_timeout == 0.1
    results = node.set_parameters([Parameter("following_error_limit", value=0.08), Parameter("feedforward", value="none")])
    assert all(r.successful for r in results)
    assert node.master.config.following_error_limit == 0.08 and node.master.torque_model is None
    assert node.get_parameter("following_error_limit").value == 0.08


# A quarter-period bound on stamps: a loaded 2-core VM sometimes delays the SYNC thread past it (~1 run in 20).
@pytest.mark.flaky(reruns=2)
def test_joint_states_are_stamped_with_the_sync_their_positions_answer(bridge_node):
    node, client, channel = bridge_node
    assert wait_until(lambda: client.latest_position() is not None, 5.0)
    ok, message = node.master.enable()
    assert ok, message
    master, period = node.master, node.master.config.sync_period
    monitor = FastVirtualBus(channel=channel)  # sees every SYNC and TPDO, stamped when sent
    try:
        with client.lock:
            client.joint_states.clear()
        t, p, v, a = quintic_move(master.commanded.copy(), [0.3, -0.2, 0.25, -0.15], 0.4)
        code, text = master.submit_trajectory(t, p, v, a)
        assert code == 1, text
        assert wait_until(lambda: client.latest_position() is not None
                          and np.allclose(client.latest_position(), p[-1], atol=2e-3), 3.0)
        frames = []
        while (frame := monitor.recv(timeout=0)) is not None:
            frames.append(frame)
    finally:
        monitor.shutdown()
    with client.lock:
        states = list(client.joint_states)
    stamps = [m.header.stamp.sec + m.header.stamp.nanosec * 1e-9 for m in states]
    assert len(states) > 40 and all(b > a for a, b in zip(stamps, stamps[1:]))  # strictly increasing
    # On the bus: each TPDO1 answers the newest SYNC sent before it (both stamped with the wall clock,
    # which the node's ROS clock is without sim time).
    syncs = [f.timestamp for f in frames if f.arbitration_id == SYNC_COB_ID]
    measured = {k: {} for k in range(4)}  # joint -> position -> [SYNC times]
    for frame in frames:
        k = frame.arbitration_id - 0x180 - master.config.node_ids[0]
        if 0 <= k < 4 and len(frame.data) == TPDO1_FORMAT.size:
            counts = TPDO1_FORMAT.unpack(bytes(frame.data))[1]
            index = bisect.bisect_right(syncs, frame.timestamp) - 1
            if index >= 0:
                measured[k].setdefault(master._to_position(k, counts), []).append(syncs[index])
    checked = 0
    for message, stamp in zip(states, stamps):
        sync_times = [measured[k].get(message.position[k], []) for k in range(4)]
        if not all(len(times) == 1 for times in sync_times):
            continue  # at rest (the same position answered several SYNCs) or from before the monitor
        checked += 1
        answered = [times[0] for times in sync_times]
        assert all(abs(stamp - sync) <= period for sync in answered), (stamp, answered, period)
        # All four answer the same SYNC, and the stamp is its time (to a thread switch: the master
        # reads its clock just before the send, the bus stamps the frame in it).
        assert len(set(answered)) == 1 and abs(stamp - answered[0]) <= 0.25 * period, (stamp, answered)
    assert checked > 20, checked  # the move: about 0.4 s at 200 Hz


# Its start bound (delay < 50 ms when the stream begins) fails when this VM stalls the bridge that long then.
@pytest.mark.flaky(reruns=2)
def test_playback_time_gives_each_joint_state_its_plan_clock_time(bridge_node):
    """Each joint_states has a playback_time with its stamp and time_ref = the plan time its positions
    answer: the plan clock moves one period per SYNC whatever the wall clock does (a late SYNC is as late
    against the plan), and stamp - time_ref grows by each pause of the trajectory clock (as for missed
    periods)."""
    node, client, _ = bridge_node
    assert wait_until(lambda: client.latest_position() is not None, 5.0)
    ok, message = node.master.enable()
    assert ok, message
    master = node.master
    t, p, v, a = quintic_move(master.commanded.copy(), [0.2, -0.1, 0.15, -0.1], 0.6)
    submitted = time.time()  # the node's ROS clock is the system clock (no sim time)
    code, text = master.submit_trajectory(t, p, v, a)
    assert code == 1, text
    time.sleep(0.2)
    with master.lock:
        before = master.player.stream_delay
        master.player.shift(0.05)  # what a stall of 25 periods does to the trajectory clock
    assert wait_until(lambda: np.allclose(client.latest_position(), p[-1], atol=2e-3), 5.0)
    with client.lock:
        states, references = list(client.joint_states), list(client.playback_times)

    def ns(stamp):
        return stamp.sec * 1_000_000_000 + stamp.nanosec

    delays = {ns(r.header.stamp): (ns(r.header.stamp) - ns(r.time_ref)) * 1e-9 for r in references}
    assert sum(ns(m.header.stamp) in delays for m in states) >= len(states) - 1  # the first may predate us
    during = [delays[ns(m.header.stamp)] for m in states
              if ns(m.header.stamp) in delays and ns(m.header.stamp) > (submitted + 0.01) * 1e9]
    assert len(during) > 50
    period = master.config.sync_period
    assert during[0] < 0.05 and during[-1] >= before + 0.05 - 1e-9
    plan_ns = [ns(r.time_ref) for r in references if ns(r.header.stamp) > (submitted + 0.01) * 1e9]
    steps = np.diff(plan_ns) * 1e-9 / period  # whole numbers of periods (a skipped set: two, ...)
    off = np.abs(steps - np.round(steps)) * period
    assert np.max(off) < 2e-4, (period, np.round(np.sort(off)[-5:] * 1e3, 3))
    # forward at every step but one: the injected shift holds the plan clock back 0.05 s at once (a real
    # stall moves the SYNC schedule on by as much, so it never shows as a step back)
    back = np.flatnonzero(np.round(steps) < 1)
    assert len(back) == 1 and -0.05 - 1e-6 <= steps[back[0]] * period < 0, np.round(steps, 3)
