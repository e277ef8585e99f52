"""The can_bridge node in-process with the real rclpy stack and its simulated drives."""
import threading
import time

import numpy as np
import pytest
from builtin_interfaces.msg import Duration, Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from drives_fixtures import quintic_move, wait_until
from helpers import wait_for
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState, TimeReference
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from par4_msgs.msg import DriveState
from par4_ros.drives.master import Mode, load_can_parameters
from par4_ros.drives.units import JointScaling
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
        self.clients = {name: self.node.create_client(Trigger, name) for name in ("enable", "disable", "halt", "reset_fault",
                                                                                "home", "calibrate")}
        # An executor of its own, single-threaded (rclpy's fastest): the test counts every one of some 500
        # messages a second, which the multi-threaded executor serving the bridge node as well could not
        # take in time here (its subscriptions overflowed and dropped samples).
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.node)
        self._spinner = threading.Thread(target=self.executor.spin, daemon=True)
        self._spinner.start()

    def shutdown(self):
        self.executor.shutdown(timeout_sec=2.0)
        self._spinner.join(timeout=2.0)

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
                    if status.name.endswith("/can_bridge: bus") and status.hardware_id.endswith(namespace_filter):
                        return array
        return None


@pytest.fixture
def bridge_node(request, executor):
    """(node, client, channel); parametrized indirectly, a dict of parameters that replace the defaults here."""
    overrides = dict(getattr(request, "param", {}))
    _count[0] += 1
    namespace = f"canb{_count[0]}"
    channel = f"node_test_{_count[0]}_{time.monotonic_ns()}"
    node = CanBridgeNode(namespace=namespace, parameter_overrides=[
        Parameter("channel", value=channel), Parameter("heartbeat_period", value=0.02),
        Parameter("heartbeat_timeout", value=0.1), Parameter("diagnostics_rate", value=10.0),
        Parameter("drive_state_rate", value=20.0),
        # As on a robot PC (and in par4_sim): the bus process keeps real time on this loaded machine, so
        # the stamps and the plan clock are checked, not the scheduler (normal scheduling where refused).
        Parameter("realtime_priority", value=overrides.pop("realtime_priority", 80)),
        # The test client plays the trajectory node: a configured command source of its own.
        Parameter("command_sources", value=[f"can_bridge_test_client_{namespace}"]),
        *(Parameter(name, value=value) for name, value in overrides.items())])
    executor.add_node(node)
    client = Client(executor, namespace)
    yield node, client, channel
    client.shutdown()  # stop callbacks before closing the bus and destroying
    executor.remove_node(node)
    node.close()
    client.node.destroy_node()
    node.destroy_node()


def diagnostics_for(client, channel):
    """The statuses of the bridge on `channel`, by name without the node's prefix ("bus", "drive 1 (joint_0)")."""
    array = client.bus_status(channel)
    return {s.name.split(": ", 1)[1]: s for s in array.status} if array else {}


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
    assert len(statuses) == 6
    assert statuses["command source"].level == DiagnosticStatus.OK
    assert statuses["bus"].level == DiagnosticStatus.OK
    assert "disabled" in statuses["bus"].message
    values = {v.key: v.value for v in statuses["bus"].values}
    assert values["bus_state"] == "ACTIVE" and values["error_frames"] == "0"
    # Homing and calibration services answer with what is missing (simulated drives: absolute, no file).
    response = client.call("home")
    assert not response.success and "no joint has a homing method" in response.message
    response = client.call("calibrate")
    assert not response.success and "calibration_file is not set" in response.message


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
    from rcl_interfaces.msg import Log

    logged = []
    client.node.create_subscription(Log, "/rosout", logged.append, 100)
    assert client.call("enable").success
    node.sims.inject_fault(2, 0x2310)

    def error_reported():
        statuses = diagnostics_for(client, channel)
        bus = statuses.get("bus")
        drive = statuses.get("drive 2 (joint_1)")
        return bus is not None and bus.level == DiagnosticStatus.ERROR and "over-current" in bus.message \
            and drive.level == DiagnosticStatus.ERROR

    assert wait_until(error_reported, 3.0)
    # and logged once, by the bridge, as it latched (not only at the next refused enable)
    faults = node.master.faults
    assert faults
    def lines():
        return [m.msg for m in logged if m.name.endswith("can_bridge") and m.msg.startswith("fault latched: ")]
    assert wait_until(lambda: len(lines()) == len(faults), 3.0), ([m.msg for m in logged], faults)
    assert sorted(lines()) == sorted(f"fault latched: {f} (the drives quick-stop; reset_fault clears it)"
                                     for f in faults)
    assert wait_until(lambda: client.drive_states.get(2) and client.drive_states[2].last_emcy_code == 0x2310, 2.0)
    response = client.call("enable")
    assert not response.success and "reset_fault" in response.message
    assert client.call("reset_fault").success
    response = client.call("enable")
    assert response.success, response.message
    client.diagnostics.clear()
    assert wait_until(lambda: diagnostics_for(client, channel).get("bus") is not None
                      and diagnostics_for(client, channel)["bus"].level == DiagnosticStatus.OK, 3.0)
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
    # Written to the drives at boot only (0x6085): `ros2 param set` said "successful" and the drives
    # went on stopping at the old deceleration. Read-only, as the other objects boot writes.
    results = node.set_parameters([Parameter("quick_stop_deceleration", value=100.0)])
    assert not results[0].successful and "read-only" in results[0].reason, results[0].reason
    results = node.set_parameters([Parameter("heartbeat_timeout", value=0.015)])
    assert not results[0].successful and "heartbeat_timeout" in results[0].reason  # below the heartbeat period
    assert node.master.config.following_error_limit == 0.05 and node.master.config.heartbeat_timeout == 0.1
    results = node.set_parameters([Parameter("following_error_limit", value=0.08), Parameter("feedforward", value="none")])
    assert all(r.successful for r in results)
    assert node.master.config.following_error_limit == 0.08 and node.master.config.feedforward == "none"
    # ... in the bus process too: no torque feed-forward in the RPDOs any more
    assert wait_until(lambda: not np.any(node.master.snapshot()["commanded_torque"]), 1.0)
    assert node.get_parameter("following_error_limit").value == 0.08


def test_bus_status_says_what_the_bus_does_now_under_the_nodes_full_name(bridge_node):
    """idle (disabled) -> holding (enabled, nothing to play) -> streaming (a trajectory plays) -> holding
    again once it has ended; names carry the namespace, hardware ids the node's full name."""
    node, client, channel = bridge_node
    namespace = node.get_namespace().strip("/")

    def bus():
        return diagnostics_for(client, channel).get("bus")

    def activity():
        status = bus()
        return {v.key: v.value for v in status.values}.get("activity") if status else None

    assert wait_until(lambda: activity() == "idle", 5.0)
    assert bus().message.startswith("idle")
    array = client.bus_status(channel)
    assert all(s.name.startswith(f"{namespace}/can_bridge: ") for s in array.status), [s.name for s in array.status]
    ids = [s.hardware_id for s in array.status]
    assert len(set(ids)) == 5 and all(i.startswith(f"{namespace}/can_bridge ") for i in ids), ids
    assert client.call("enable").success
    assert wait_until(lambda: activity() == "holding", 3.0), bus().message
    t, p, v, a = quintic_move(node.master.commanded.copy(), [0.3, 0.2, -0.1, 0.15], 0.6)
    client.trajectory_pub.publish(trajectory_message(["joint_0", "joint_1", "joint_2", "joint_3"], t, p, v, a,
                                                     [0, 1, 2, 3]))
    assert wait_until(lambda: activity() == "streaming", 3.0), node.last_trajectory_result
    assert bus().message == "streaming a trajectory"
    # ended (on the bridge's clock, which pauses while this loaded machine misses SYNC periods)
    assert wait_until(lambda: activity() == "holding", 20.0), bus().message
    assert bus().message.startswith("holding")


# Once in a CI run (2026-12-25 04:40) the bus process latched "receive thread has not caught up with the
# bus for more than 1.0 s" after the SIGCONT and stayed ERROR: the SIGSTOP had come between the SYNC loop's
# wake-up and its judgement (fixed, and made deterministic in test_drives_bus's
# test_a_process_stall_after_the_sync_loop_woke_fakes_no_blind_receive_thread). Still retried for its
# bounds on a loaded host (diagnostics within 4 s); a defect fails every attempt.
@pytest.mark.flaky(reruns=2)
def test_a_frozen_bus_process_is_an_error_in_diagnostics_while_it_lasts(bridge_node):
    """The bus process stopped (SIGSTOP): /diagnostics says so within a few of its periods, and goes on
    saying it, while every state request of the node waits (their bound is 5 s). Met on the real
    stack: an 8 s SIGSTOP of the bus process left the last "streaming a trajectory" (OK) as the bus's
    status for the whole 8 s, /diagnostics silent, one /rosout line after 5 s."""
    import os
    import signal

    node, client, channel = bridge_node
    pid = node.master.pid
    assert wait_until(lambda: diagnostics_for(client, channel).get("bus") is not None, 5.0)

    def bus_errors():
        with client.lock:
            arrays = list(client.diagnostics)
        return [(s.level, s.message) for a in arrays for s in a.status
                if s.name.endswith("/can_bridge: bus") and s.hardware_id.endswith(channel)
                and s.level == DiagnosticStatus.ERROR]

    os.kill(pid, signal.SIGSTOP)
    try:
        stopped = time.monotonic()
        with client.lock:
            client.diagnostics.clear()
        assert wait_until(lambda: bus_errors(), 4.0), "no ERROR on /diagnostics while the bus process is stopped"
        first = time.monotonic() - stopped
        errors = bus_errors()
        assert all(f"bus process {pid}" in message and "\n" not in message for _, message in errors), errors
        count = len(errors)
        assert wait_until(lambda: len(bus_errors()) >= count + 3, 3.0), "the error is not repeated while it lasts"
    finally:
        os.kill(pid, signal.SIGCONT)
    assert first < 4.0
    with client.lock:
        client.diagnostics.clear()
    assert wait_until(lambda: (diagnostics_for(client, channel).get("bus") is not None
                               and diagnostics_for(client, channel)["bus"].level != DiagnosticStatus.ERROR), 10.0), \
        diagnostics_for(client, channel).get("bus")


# A quarter-period bound on stamps: a loaded 2-core VM sometimes delays the SYNC thread past it (~1 run in 20).
@pytest.mark.flaky(reruns=2)
def test_joint_states_are_stamped_with_the_sync_their_positions_answer(bridge_node):
    node, client, channel = bridge_node
    assert wait_until(lambda: client.latest_position() is not None, 5.0)
    ok, message = node.master.enable()
    assert ok, message
    master, period = node.master, node.master.config.sync_period
    # The simulated drives (in the bus process) record each SYNC's time as they receive it and the
    # position counts they answer it with.
    node.sims.record_arms(True)
    with client.lock:
        client.joint_states.clear()
    t, p, v, a = quintic_move(master.commanded.copy(), [0.3, -0.2, 0.25, -0.15], 0.4)
    code, text = master.submit_trajectory(t, p, v, a)
    assert code == 1, text
    assert wait_until(lambda: client.latest_position() is not None
                      and np.allclose(client.latest_position(), p[-1], atol=2e-3), 10.0)
    sync_times, answers, _ = node.sims.arm_trace()
    node.sims.record_arms(False)
    with client.lock:
        states = list(client.joint_states)
    stamps = [m.header.stamp.sec + m.header.stamp.nanosec * 1e-9 for m in states]
    assert len(states) > 40 and all(b > a for a, b in zip(stamps, stamps[1:]))  # strictly increasing
    # SYNC times on the monotonic clock -> the node's ROS clock (the system clock: no sim time)
    offset = time.time() - time.monotonic()
    scaling = JointScaling.from_parameters(load_can_parameters()["drives"])
    measured = {k: {} for k in range(4)}  # joint -> position -> [SYNC times]
    for when, counts in zip(sync_times, answers):
        for k in range(4):  # as the master converts a TPDO (plain floats, the same operations)
            position = float(scaling.direction[k]) * (counts[k] - float(scaling.zero_offset[k])) \
                / float(scaling.counts_per_radian[k])
            measured[k].setdefault(position, []).append(when + offset)
    checked = 0
    recorded_from = sync_times[0] + offset - period  # (joint_states of earlier SYNCs may arrive after the clear)
    for message, stamp in zip(states, stamps):
        if stamp < recorded_from:
            continue  # measured before the record began: its position may recur once in the record
        sync_times = [measured[k].get(message.position[k], []) for k in range(4)]
        if not all(len(times) == 1 for times in sync_times):
            continue  # at rest (the same position answered several SYNCs) or from before the record
        checked += 1
        answered = [times[0] for times in sync_times]
        assert all(abs(stamp - sync) <= period for sync in answered), (stamp, answered, period)
        # All four answer the same SYNC, and the stamp is its time (to a thread switch: the master
        # reads its clock just before the send, the drives read theirs on receiving it).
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
    before = master.player.stream_delay
    master.player.shift(0.05)  # what a stall of 25 periods does to the trajectory clock (in the bus process)
    assert wait_until(lambda: np.allclose(client.latest_position(), p[-1], atol=2e-3), 5.0)

    def caught_up():  # the playback_time of the newest joint_states is published just after it: in flight
        with client.lock:
            if not client.joint_states or not client.playback_times:
                return False
            newest = client.joint_states[-1].header.stamp
            return any(r.header.stamp == newest for r in client.playback_times[-5:])

    assert wait_until(caught_up, 2.0)
    with client.lock:
        states, references = list(client.joint_states), list(client.playback_times)

    def ns(stamp):
        return stamp.sec * 1_000_000_000 + stamp.nanosec

    delays = {ns(r.header.stamp): (ns(r.header.stamp) - ns(r.time_ref)) * 1e-9 for r in references}
    # (the two subscriptions match the bridge's publishers one after the other: the joint_states from
    # before the first playback_time came may predate the playback_time subscription)
    first = min(delays)
    since = [m for m in states if ns(m.header.stamp) >= first]
    assert len(since) >= len(states) - 5 and all(ns(m.header.stamp) in delays for m in since)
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


# ------------------------------------------------------------------------------ issue 16: unwanted streams
def _playing_move(node, client, duration=1.5, offset=None):
    """Enable and start a slow move; returns (t, p, v, a, names, the same move shifted by `offset` rad as a
    message, or None) once the joints move. The shifted message is built before the move starts: building
    a message of 750 points takes a good part of a second here, the move would be nearly over."""
    assert wait_until(lambda: client.latest_position() is not None, 5.0)
    assert client.call("enable").success
    q0 = node.master.commanded.copy()
    # (a move by these deltas: a trajectory 0.1 rad off its start on every joint never meets it on the way)
    t, p, v, a = quintic_move(q0, [-0.2, 0.15, -0.15, 0.1], duration)
    names = ["joint_0", "joint_1", "joint_2", "joint_3"]
    shifted = trajectory_message(names, t, p + offset, v, a, [0, 1, 2, 3]) if offset is not None else None
    client.trajectory_pub.publish(trajectory_message(names, t, p, v, a, [0, 1, 2, 3]))
    assert wait_until(lambda: np.max(np.abs(client.latest_position() - q0)) > 0.01, 6.0), node.last_trajectory_result
    return t, p, v, a, names, shifted


def _at_rest_after(client, seconds):
    """The largest joint motion seen over `seconds` (rad)."""
    start = client.latest_position().copy()
    time.sleep(seconds)
    return float(np.max(np.abs(client.latest_position() - start)))


def test_a_refused_replacement_of_the_playing_stream_quick_stops(bridge_node):
    """The stop that ended a goal was refused ("starts 0.35 rad from the commanded position") and the
    old stream played on: a refused replacement now quick-stops the drives."""
    node, client, channel = bridge_node
    t, p, v, a, names, elsewhere = _playing_move(node, client, offset=0.1)  # starts 0.1 rad away
    client.trajectory_pub.publish(elsewhere)
    assert wait_until(lambda: "quick stop" in node.last_trajectory_result, 2.0), node.last_trajectory_result
    assert node.master.mode == Mode.QUICK_STOP and "start_tolerance" in node.last_trajectory_result
    assert wait_until(lambda: _at_rest_after(client, 0.1) < 1e-4, 3.0)  # after the quick stop's deceleration
    assert not np.allclose(client.latest_position(), p[-1], atol=0.05)  # it did not play on to the end


def test_an_empty_trajectory_stops_the_stream_and_is_harmless_when_idle(bridge_node):
    node, client, channel = bridge_node
    assert wait_until(lambda: client.latest_position() is not None, 5.0)
    client.trajectory_pub.publish(JointTrajectory(joint_names=["joint_0", "joint_1", "joint_2", "joint_3"]))
    assert wait_until(lambda: node.last_trajectory_result.startswith("SUCCESS: empty"), 2.0), node.last_trajectory_result
    assert node.master.mode != Mode.QUICK_STOP
    t, p, v, a, names, _ = _playing_move(node, client)
    client.trajectory_pub.publish(JointTrajectory(joint_names=names))
    assert wait_until(lambda: node.master.mode == Mode.QUICK_STOP, 2.0), node.last_trajectory_result
    assert wait_until(lambda: _at_rest_after(client, 0.1) < 1e-4, 3.0)


def test_a_stream_sent_back_to_back_plays_in_the_order_it_was_sent(bridge_node):
    """The conveyor job sends a long piece and the short ones that continue it within a millisecond: the
    bridge handled them concurrently, a short one reached the bus first, the long one then replaced it
    (a trajectory replaces what starts at or after its own start) and the next was refused as starting
    0.24 rad from the commanded position: a quick stop (par4_sim --job conveyor on 2 cores). The first
    piece here is long (3 s, 1500 points: reading it takes longer than the short ones); the bridge with
    its joint_trajectory callbacks in a reentrant group failed this 2 times of 2."""
    node, client, channel = bridge_node
    assert wait_until(lambda: client.latest_position() is not None, 5.0)
    assert client.call("enable").success
    q0 = node.master.commanded.copy()
    names = ["joint_0", "joint_1", "joint_2", "joint_3"]
    pieces, q, durations = [], q0, (3.0, 0.06, 0.06, 0.06)
    for k, duration in enumerate(durations):
        t, p, v, a = quintic_move(q, [0.05 * (-1) ** k, 0.04, -0.03, 0.02], duration)
        pieces.append(trajectory_message(names, t, p, v, a, [0, 1, 2, 3]))
        q = p[-1]
    start = node.get_clock().now().nanoseconds * 1e-9 + 0.3
    for message, offset in zip(pieces, np.cumsum((0.0,) + durations[:-1])):
        seconds = start + float(offset)
        message.header.stamp = Time(sec=int(seconds), nanosec=int(round((seconds % 1) * 1e9)))
    for message in pieces:
        client.trajectory_pub.publish(message)
    assert wait_until(lambda: np.allclose(client.latest_position(), q, atol=2e-3), 9.0), \
        (client.latest_position(), q, node.last_trajectory_result)
    assert node.rejected_trajectories == 0 and node.master.mode != Mode.QUICK_STOP, node.last_trajectory_result
    assert node.last_trajectory_result == "SUCCESS"


def test_a_trajectory_is_taken_while_every_executor_thread_is_busy(bridge_node, executor):
    """joint_trajectory is served by a thread of its own (a DirectLoop), not by the executor: with all four
    threads of the executor the bridge shares held by other callbacks, a trajectory still reaches the bus
    at once and plays to its end (served by the executor, it waited for a free thread: the latency path)."""
    node, client, channel = bridge_node
    assert wait_until(lambda: client.latest_position() is not None, 5.0)
    ok, message = node.master.enable()  # (not the service: its executor is about to be busy)
    assert ok, message
    release, busy = threading.Event(), []

    def hold():
        busy.append(threading.get_ident())
        release.wait(20.0)

    from rclpy.callback_groups import ReentrantCallbackGroup
    blocker = Node(f"can_bridge_test_blocker_{channel}")
    blocker.create_timer(0.01, hold, callback_group=ReentrantCallbackGroup())
    executor.add_node(blocker)
    try:
        assert wait_until(lambda: len(set(busy)) >= 4, 5.0), busy  # every worker thread held
        accepted = node.master.stats.trajectories_accepted
        q0 = node.master.commanded.copy()
        t, p, v, a = quintic_move(q0, [0.1, -0.1, 0.05, 0.08], 0.3)
        client.trajectory_pub.publish(trajectory_message(["joint_0", "joint_1", "joint_2", "joint_3"], t, p, v, a,
                                                         [0, 1, 2, 3]))
        assert wait_until(lambda: node.master.stats.trajectories_accepted > accepted, 3.0), node.last_trajectory_result
        assert wait_until(lambda: np.allclose(node.master.commanded, p[-1], atol=1e-6), 3.0)
        assert not release.is_set() and node.last_trajectory_result == "SUCCESS"
    finally:
        release.set()
        executor.remove_node(blocker)
        blocker.destroy_node()


def test_the_trajectory_thread_runs_real_time_beside_a_real_time_bus(bridge_node):
    """With realtime_priority (the fixture's 80) the thread that takes joint_trajectory runs SCHED_FIFO 1:
    above every normal process (on a loaded machine their turns delayed each trajectory by 5-10 ms), below
    every thread of the bus process. It is that thread which takes the messages."""
    import os

    node, client, channel = bridge_node
    loop = node._trajectory_loop
    if "not permitted" in loop.scheduling:
        pytest.skip(loop.scheduling)
    tid = loop._thread.native_id
    assert os.sched_getscheduler(tid) == os.SCHED_FIFO and os.sched_getparam(tid).sched_priority == 1
    # every real-time thread of the bus process above it (numpy's BLAS pool, started before the real-time
    # set-up and idle with 4x4 matrices, keeps normal scheduling)
    bus = {os.sched_getparam(int(task)).sched_priority for task in os.listdir(f"/proc/{node.master.pid}/task")}
    assert 80 in bus and min(bus - {0}) > 1, bus
    # SYNC at 80, the bus's own threads and the loop that reads requests at 79, the thread that checks
    # trajectories below them (bus_process.submission_priority), by the bus process's own names
    threads = node.master.request("server", "threads")
    fifo = {name: os.sched_getparam(tid).sched_priority for name, tid in threads.items()}
    assert fifo["can-master-sync"] == 80 and fifo["bus-submit"] == 78, fifo
    assert fifo["MainThread"] == fifo["can-master-rx"] == 79, fifo
    seen, subscription = [], node._trajectory_sub
    original = subscription.callback
    subscription.callback = lambda message, info: (seen.append(threading.get_native_id()), original(message, info))
    client.trajectory_pub.publish(JointTrajectory(joint_names=["joint_0", "joint_1", "joint_2", "joint_3"]))
    assert wait_until(lambda: seen, 3.0) and seen == [tid]


@pytest.mark.parametrize("bridge_node", [{"realtime_priority": 2}], indirect=True)
def test_the_trajectory_thread_stays_normal_where_the_bus_threads_would_not_be_above_it(bridge_node):
    """realtime_priority 2 puts the bus process's other threads at SCHED_FIFO 1 (max(1, 2 - 1)): a
    real-time intake at 1 would be their equal, and take its turns from them. It stays at normal priority,
    and says why; trajectories are still taken by it."""
    import os

    node, client, channel = bridge_node
    if not node.master.realtime_fifo:  # the intake stays normal then for that reason, not this one
        pytest.skip(f"the bus process got no SCHED_FIFO here: {'; '.join(node.master.realtime)}")
    loop = node._trajectory_loop
    tid = loop._thread.native_id
    assert os.sched_getscheduler(tid) == os.SCHED_OTHER, os.sched_getparam(tid).sched_priority
    assert "normal scheduling (realtime_priority 2 runs the bus process's other threads at 1" in loop.scheduling, \
        loop.scheduling
    seen, subscription = [], node._trajectory_sub
    original = subscription.callback
    subscription.callback = lambda message, info: (seen.append(threading.get_native_id()), original(message, info))
    client.trajectory_pub.publish(JointTrajectory(joint_names=["joint_0", "joint_1", "joint_2", "joint_3"]))
    assert wait_until(lambda: seen, 3.0) and seen == [tid]


@pytest.mark.parametrize("priority, bus_fifo, expected", [
    (80, True, 1),
    (3, True, 1),
    (2, True, 0),  # its other threads at 1: not above
    (1, True, 0),
    (80, False, 0),  # SCHED_FIFO refused: the bus is normal
    (0, False, 0)])
def test_the_intake_goes_real_time_only_below_a_real_time_bus_process(priority, bus_fifo, expected):
    from par4_ros.drives.bus_process import trajectory_intake_priority

    intake, why = trajectory_intake_priority(priority, bus_fifo)
    assert intake == expected
    assert bool(why) == (priority > 0 and expected == 0)  # a reason whenever real time was asked for and not given


def test_a_trajectory_intake_that_died_is_an_error_in_diagnostics_and_said_once(bridge_node, executor):
    """The thread that takes joint_trajectory ends on an unexpected error: no trajectory is taken any more.
    That is an ERROR in /diagnostics while it lasts and one error on /rosout (it was a traceback on stderr
    only, with /diagnostics all OK)."""
    from rcl_interfaces.msg import Log

    node, client, channel = bridge_node
    loop = node._trajectory_loop
    logs = []
    listener = Node(f"can_bridge_test_rosout_{channel}")
    listener.create_subscription(Log, "/rosout", lambda m: logs.append(m) if m.name == node.get_logger().name else None,
                                 100)
    executor.add_node(listener)
    try:
        assert wait_until(lambda: diagnostics_for(client, channel), 5.0)
        assert diagnostics_for(client, channel)["command source"].level == DiagnosticStatus.OK

        def broken():
            raise RuntimeError("deliberate failure")

        loop._entities = broken  # what the loop does after each wake-up now fails
        loop._wake.trigger()
        assert wait_until(lambda: not loop.running(), 5.0)

        def intake_errors():
            with client.lock:
                return [s for array in client.diagnostics for s in array.status
                        if s.name.endswith(": command source") and s.level == DiagnosticStatus.ERROR]

        assert wait_until(lambda: len(intake_errors()) >= 3, 5.0)  # each report while it lasts
        assert "trajectory intake stopped" in intake_errors()[-1].message
        assert "deliberate failure" in intake_errors()[-1].message
        assert wait_until(lambda: any("trajectory intake stopped" in m.msg for m in logs), 5.0)
        said = [m for m in logs if "trajectory intake stopped" in m.msg]
        assert len(said) == 1 and said[0].level == Log.ERROR, [m.msg for m in said]
    finally:
        executor.remove_node(listener)
        listener.destroy_node()


def test_a_foreign_trajectory_is_refused_before_it_is_read(bridge_node, monkeypatch):
    """The sender is checked from the message's publisher GID before the message is deserialised (a
    425-point trajectory takes 10-19 ms to read, at SCHED_FIFO 1 in the intake thread): a foreign one is
    refused unread; a command source's is read and handled as before."""
    from par4_ros.nodes import identity

    node, client, channel = bridge_node
    read = []
    original = identity.deserialize_message
    monkeypatch.setattr(identity, "deserialize_message",
                        lambda data, kind: (read.append(kind), original(data, kind))[1])
    names = ["joint_0", "joint_1", "joint_2", "joint_3"]
    foreign = Node(f"can_bridge_test_foreign_{channel}", namespace=node.get_namespace())
    try:
        publisher = foreign.create_publisher(JointTrajectory, "joint_trajectory", 10)
        assert wait_until(lambda: publisher.get_subscription_count() > 0, 5.0)
        publisher.publish(JointTrajectory(joint_names=names))
        assert wait_until(lambda: node.last_trajectory_result.startswith("REFUSED: from"), 5.0), node.last_trajectory_result
        assert "can_bridge_test_foreign" in node.last_trajectory_result
        assert JointTrajectory not in read, read
        client.trajectory_pub.publish(JointTrajectory(joint_names=names))  # the command source's: read, handled
        assert wait_until(lambda: not node.last_trajectory_result.startswith("REFUSED"), 5.0), node.last_trajectory_result
        assert read.count(JointTrajectory) == 1
    finally:
        foreign.destroy_node()
