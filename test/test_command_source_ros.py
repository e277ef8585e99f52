"""Who may move the robot, through real rclpy: the bridge and the trajectory node in-process, foreign
processes (test/foreign_process.py) on the same domain publishing trajectories and calling services."""
import os
import pathlib
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from helpers import direct_group, wait_for

rclpy = pytest.importorskip("rclpy")

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus  # noqa: E402
from rcl_interfaces.msg import Log  # noqa: E402
from rclpy.action import ActionClient  # noqa: E402
from rclpy.executors import MultiThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402

from par4_msgs.action import RunCycles  # noqa: E402
from par4_msgs.msg import DriveState, ErrorCode  # noqa: E402

from par4_ros.bag import BagWriter  # noqa: E402
from par4_ros.nodes.can_bridge_node import CanBridgeNode  # noqa: E402
from par4_ros.nodes.trajectory_node import TrajectoryNode  # noqa: E402

HERE = pathlib.Path(__file__).resolve().parent
NAMESPACE = "auth"
JOINTS = ["joint_0", "joint_1", "joint_2", "joint_3"]
# Above this a joint moved: the simulated arms at rest hold within encoder counts (2 pi / 2^20 / 10
# = 6e-7 rad) once settled; the foreign trajectories ask for 0.3 rad.
MOVED = 1e-4


def foreign(*args, name="intruder", namespace=NAMESPACE):
    """Start test/foreign_process.py as a process of its own (a participant of its own)."""
    return subprocess.Popen([sys.executable, str(HERE / "foreign_process.py"), "--namespace", namespace,
                             "--name", name, *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=os.environ.copy())


def finish(process, timeout=60.0):
    out, _ = process.communicate(timeout=timeout)
    return process.returncode, out


class Watcher(Node):
    def __init__(self, namespace):
        super().__init__("operator", namespace=namespace)
        self.lock = threading.Lock()
        self.positions: list[tuple[float, np.ndarray]] = []
        self.drive_states: dict[int, DriveState] = {}
        self.diagnostics: list[DiagnosticArray] = []
        group, self.loop = direct_group(self)
        self.create_subscription(JointState, "joint_states", self._joint_state, 50, callback_group=group)
        self.create_subscription(DriveState, "drive_states", self._drive_state, 50, callback_group=group)
        self.create_subscription(DiagnosticArray, "/diagnostics", self._diagnostic, 50, callback_group=group)
        self.logs: list[str] = []
        self.create_subscription(Log, "/rosout", self._log, 100, callback_group=group)
        self.loop.start()
        self.triggers = {name: self.create_client(Trigger, name) for name in ("enable", "halt")}
        self.run = ActionClient(self, RunCycles, "run_cycles")

    def _joint_state(self, msg):
        with self.lock:
            self.positions.append((time.monotonic(), np.array([msg.position[list(msg.name).index(j)] for j in JOINTS])))

    def _drive_state(self, msg):
        with self.lock:
            self.drive_states[msg.node_id] = msg

    def _log(self, msg):
        if msg.name.endswith(("can_bridge", "trajectory")):
            with self.lock:
                self.logs.append(msg.msg)

    def logged(self, text):
        with self.lock:
            return any(text in line for line in self.logs)

    def _diagnostic(self, msg):
        with self.lock:
            self.diagnostics.append(msg)

    def call(self, name):
        client = self.triggers[name]
        assert client.wait_for_service(timeout_sec=10.0)
        return wait_for(client.call_async(Trigger.Request()), 10.0)

    def positions_since(self, t0):
        with self.lock:
            return np.array([q for t, q in self.positions if t >= t0])

    def settled(self, window=1.0, timeout=20.0):
        """joint_states of the last `window` s once every joint holds within MOVED / 10 (the
        simulated physics runs on the SYNC clock: after enable it settles at the machine's pace)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            time.sleep(0.2)
            recent = self.positions_since(time.monotonic() - window)
            if len(recent) > 10 and np.max(np.ptp(recent, axis=0)) < MOVED / 10:
                return recent
        return None

    def enabled(self):
        with self.lock:
            return len(self.drive_states) == 4 and all(
                s.state == DriveState.OPERATION_ENABLED for s in self.drive_states.values())

    def command_source_status(self):
        with self.lock:
            arrays = list(self.diagnostics[-5:])
        for array in reversed(arrays):
            for status in array.status:
                if status.name == f"{NAMESPACE}/can_bridge: command source":
                    return status
        return None


def wait_until(predicate, timeout):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


@pytest.fixture(scope="module")
def stack(ros):
    executor = MultiThreadedExecutor(num_threads=6)
    bridge = CanBridgeNode(namespace=NAMESPACE, parameter_overrides=[
        Parameter("channel", value=f"auth_{time.monotonic_ns()}"), Parameter("diagnostics_rate", value=10.0),
        Parameter("drive_state_rate", value=50.0),
        # As on a robot PC (and in par4_sim, test_can_bridge_node): the bus process keeps real time beside
        # this process's five nodes (normal scheduling where refused).
        Parameter("realtime_priority", value=80),
        # Only the operator (the watcher below) may power the robot; anyone may stop it.
        Parameter("callers.enable", value=["operator"]), Parameter("callers.reset_fault", value=["operator"])])
    trajectory = TrajectoryNode(namespace=NAMESPACE)
    stranger = Node("stranger", namespace=NAMESPACE)
    watcher = Watcher(NAMESPACE)
    for node in (bridge, trajectory, watcher, stranger):
        executor.add_node(node)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    try:
        assert wait_until(lambda: len(watcher.positions) > 5, 10.0), "no joint_states"
        response = watcher.call("enable")
        assert response.success, response.message
        assert wait_until(watcher.enabled, 10.0), "drives not enabled"
        yield bridge, trajectory, watcher, stranger
    finally:
        executor.shutdown(timeout_sec=2.0)
        watcher.loop.stop()
        for node in (stranger, watcher, trajectory, bridge):
            executor.remove_node(node)
        bridge.close()
        for node in (stranger, watcher, trajectory, bridge):
            node.destroy_node()
        thread.join(timeout=2.0)


def recorded_bag(path, start, amplitude=0.3):
    """A bag as cycle_recorder writes one: joint_trajectory messages of a past run, from `start`
    (serialized by rosbags, as test/synthetic_run.py does)."""
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    T = store.types
    empty = np.array([], dtype=float)
    with BagWriter(path) as bag:
        channel = bag.add_topic(f"/{NAMESPACE}/joint_trajectory", "trajectory_msgs/msg/JointTrajectory")
        for k in range(3):
            points = []
            for step in range(51):
                s = step / 50
                points.append(T["trajectory_msgs/msg/JointTrajectoryPoint"](
                    positions=np.array([q + amplitude * s * s * (3 - 2 * s) for q in start], dtype=float),
                    velocities=empty, accelerations=empty, effort=empty,
                    time_from_start=T["builtin_interfaces/msg/Duration"](sec=0, nanosec=int(s * 0.999e9))))
            header = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=1_700_000_000 + k, nanosec=0),
                                              frame_id="par4_base")  # when it was recorded
            message = T["trajectory_msgs/msg/JointTrajectory"](header=header, joint_names=JOINTS, points=points)
            bag.write(channel, (1_700_000_000 + k) * 10**9,
                      bytes(store.serialize_cdr(message, "trajectory_msgs/msg/JointTrajectory")))
    return path


def test_foreign_trajectories_and_a_bag_replay_move_no_joint(stack, tmp_path):
    bridge, _, watcher, _ = stack
    rest = watcher.settled()
    assert rest is not None, "the arms did not come to rest after enable"
    noise = float(np.max(np.abs(rest - rest[-1])))
    start = rest[-1]
    bag = recorded_bag(tmp_path / "recorded", start)
    # The bridge has pinned the trajectory node that was there first.
    assert wait_until(lambda: bridge.arbiter.summary()["recognised"] == f"/{NAMESPACE}/trajectory", 5.0)
    refused_before = bridge.arbiter.refused_total
    t_attack = time.monotonic()
    code, out = finish(foreign("attack", str(bag), "--count", "5"))
    assert code == 0 and "published 14" in out, out
    # Each refused trajectory was answered from its header alone: NOT_A_SOURCE, the bridge's reason,
    # its points, its sender's node where the graph names it.
    answers = [line for line in out.splitlines() if line.startswith("answered NOT_A_SOURCE")]
    assert len(answers) == 14, out
    assert sum(f"source='/{NAMESPACE}/intruder'" in a and "not a command source" in a and "points=51" in a
               for a in answers) == 5, answers
    assert sum("stamp=1700000001.000000000" in a for a in answers) == 2, answers  # the bag's and the impostor's
    # the impostor: its name with its GID, so the trajectory node does not take the answers for its own
    assert sum(f"source='/{NAMESPACE}/trajectory (" in a for a in answers) == 3, answers
    assert not any(f"source='/{NAMESPACE}/trajectory'" in a for a in answers), answers
    assert sum("source='/robot2/trajectory'" in a for a in answers) == 3, answers
    # It also called enable: refused (only the operator may), and said so.
    assert f"success=False message=enable refused: /{NAMESPACE}/intruder may not call it" in out, out
    time.sleep(1.5)  # longer than any of the foreign trajectories would have played
    during = watcher.positions_since(t_attack)
    assert len(during) > 50
    moved = float(np.max(np.abs(during - start)))
    assert moved <= noise + MOVED, f"a foreign trajectory moved the robot by {moved} rad"
    # Refused, counted per publisher, logged once per publisher, shown in /diagnostics.
    refused = dict(bridge.arbiter.refused)
    assert bridge.arbiter.refused_total - refused_before >= 14, refused
    assert refused.get(f"/{NAMESPACE}/intruder", 0) >= 5 and refused.get(f"/{NAMESPACE}/rosbag2_player", 0) >= 3
    assert refused.get("/robot2/trajectory", 0) >= 3
    impostor = {p: n for p, n in refused.items() if p.startswith(f"/{NAMESPACE}/trajectory (")}
    assert sum(impostor.values()) >= 3, refused
    assert wait_until(lambda: watcher.logged(f"joint_trajectory from /{NAMESPACE}/intruder refused"), 3.0)
    with watcher.lock:
        assert sum(f"from /{NAMESPACE}/intruder refused" in line for line in watcher.logs) == 1
    assert wait_until(lambda: (s := watcher.command_source_status()) is not None and s.level >= DiagnosticStatus.WARN
                      and "intruder" in s.message + str(s.values), 3.0)
    values = {v.key: v.value for v in watcher.command_source_status().values}
    assert "rosbag2_player" in values["foreign_publishers"] and values["recognised"] == f"/{NAMESPACE}/trajectory"


def test_the_trajectory_nodes_stream_runs_every_cycle_while_others_publish(stack):
    bridge, trajectory, watcher, _ = stack
    assert watcher.run.wait_for_server(timeout_sec=10.0)
    intruder = foreign("trajectory", "--count", "30", "--period", "0.1", name="intruder")
    try:
        time.sleep(1.0)  # the intruder is publishing
        accepted_before = bridge.arbiter.accepted
        ticks0, missed0 = bridge.master.stats.ticks, bridge.master.stats.missed_periods
        t_run = time.monotonic()
        handle = wait_for(watcher.run.send_goal_async(RunCycles.Goal(cycles=2)), 10.0)
        assert handle.accepted
        result = wait_for(handle.get_result_async(), 60.0).result
        ticks, missed = bridge.master.stats.ticks - ticks0, bridge.master.stats.missed_periods - missed0
    finally:
        finish(intruder)
    assert bridge.arbiter.accepted > accepted_before, (result.code.message, dict(bridge.arbiter.refused))
    assert bridge.arbiter.refused.get(f"/{NAMESPACE}/intruder", 0) >= 5  # ... and the intruder's did not
    if result.code.val != ErrorCode.SUCCESS and missed > 0.05 * (ticks + missed):
        # As test_trajectory_bridge: bus, drives and bridge share this interpreter; on a loaded machine
        # the bridge misses SYNC periods, pauses its trajectory clock and falls behind the plan, and the
        # node ends the goal on a tolerance (its job). The timing needs a bridge that keeps real time.
        assert result.code.val in (ErrorCode.PATH_TOLERANCE_VIOLATED, ErrorCode.GOAL_TOLERANCE_VIOLATED), \
            result.code.message
        pytest.skip(f"bridge missed {missed} of {ticks + missed} SYNC periods: machine too loaded")
    assert result.code.val == ErrorCode.SUCCESS, result.code.message
    assert len(result.cycle_times) == 2
    moved = watcher.positions_since(t_run)
    assert np.max(np.ptp(moved, axis=0)) > 0.1  # the cycles really ran on the drives


def test_who_may_enable_is_configured_and_every_caller_is_logged(stack):
    """Last in this module: it halts the drives."""
    bridge, _, watcher, stranger = stack
    assert watcher.logged(f"enable (called by /{NAMESPACE}/operator)")  # the fixture's enable

    def call(node, name):
        client = node.create_client(Trigger, name)
        assert client.wait_for_service(timeout_sec=10.0)
        return wait_for(client.call_async(Trigger.Request()), 10.0)

    for name in ("enable", "reset_fault"):
        refused = call(stranger, name)
        assert not refused.success and f"/{NAMESPACE}/stranger may not call it" in refused.message
    # Stop commands stay open to everyone, and the log says who called them.
    halted = call(stranger, "halt")
    assert halted.success, halted.message
    assert wait_until(lambda: watcher.logged(f"halt (called by /{NAMESPACE}/stranger)"), 3.0)
    assert wait_until(lambda: watcher.logged(f"enable refused: /{NAMESPACE}/intruder may not call it"), 3.0)
