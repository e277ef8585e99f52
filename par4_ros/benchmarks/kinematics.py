"""Kinematics benchmarks: core IK/FK (single and batch) and the solve_ik service of a kinematics node
running in another process, called through a real rclpy client.

Goals (issue 3): ik batch >= 2e6 poses/s, ik single <= 20 us, fk single <= 100 us, fk batch >= 1e5/s,
service p50 <= 0.5 ms and p99 <= 2 ms for one pose, 1000-pose batch <= 10 ms. The service goals are
judged with a plain rclpy client (call_async + spin_once); the figures of par4_ros's own
KinematicsClient and of a service that does nothing are given beside them.
"""
from __future__ import annotations

import array
import math
import os
import pathlib
import statistics
import sys
import tempfile
import time

import numpy as np

from . import Figure

def _machine() -> str:
    return f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f} at the start"


def _workspace_poses(n: int, seed: int = 0) -> np.ndarray:
    """Poses around the Adept cycle's working volume, every yaw in range."""
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(-0.3, 0.3, (n, 2)), rng.uniform(-1.0, -0.75, n),
                            rng.uniform(-math.pi, math.pi, n)])


def _best_rate(function, n: int, repeats: int) -> float:
    function()
    best = math.inf
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        best = min(best, time.perf_counter() - start)
    return n / best


def _per_call_us(function, arguments, rounds: int = 5) -> float:
    """Best over rounds of the mean time per call across `arguments` (varied inputs, no caching); the
    best round is the one least disturbed by other processes on this shared machine."""
    for a in arguments[:50]:
        function(a)
    means = []
    for _ in range(rounds):
        start = time.perf_counter()
        for a in arguments:
            function(a)
        means.append((time.perf_counter() - start) / len(arguments))
    return min(means) * 1e6


def core_figures() -> list[Figure]:
    from ..kinematics import Par4Kinematics
    from ..model import Par4Model

    machine = _machine()
    kin = Par4Kinematics(Par4Model.load())
    X = _workspace_poses(1_000_000)
    ik = kin.inverse(X)
    solved = ik.code == 1
    q = ik.q[solved]
    figures = [
        Figure("ik_batch_poses_per_s", _best_rate(lambda: kin.inverse(X), len(X), 3), "poses/s",
               f"1e6 poses incl. codes, margin and J_x conditioning, best of 3; {machine}"),
    ]
    singles_X = list(X[solved][:4000])
    figures.append(Figure("ik_single_us", _per_call_us(kin.inverse, singles_X), "us",
                          "one pose shaped (4,) incl. codes, margin and conditioning"))
    singles_q = list(q[:1000])
    fk_one = [kin.forward(v) for v in singles_q[:200]]
    iterations = statistics.mean(float(r.iterations) for r in fk_one)
    figures.append(Figure("fk_single_us", _per_call_us(kin.forward, singles_q), "us",
                          f"one joint set, cold start (no X_guess), mean {iterations:.1f} Newton iterations, "
                          "incl. the working-mode check"))
    q_batch = q[:100_000]
    figures.append(Figure("fk_batch_poses_per_s", _best_rate(lambda: kin.forward(q_batch), len(q_batch), 3),
                          "poses/s", "1e5 joint sets, cold start, incl. the working-mode check, best of 3"))
    return figures


def service_figures(calls: int = 2000, rounds: int = 3) -> list[Figure]:
    """Start the node as a subprocess, call it from here: round-trip latencies."""
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from par4_msgs.srv import SolveIK, SolveIKBatch
    from geometry_msgs.msg import PoseStamped

    from ..nodes.kinematics_client import KinematicsClient
    from ..processes import ManagedProcess, ros_args

    machine = _machine()
    namespace = f"/bench_kinematics_{os.getpid()}"
    log = os.path.join(tempfile.gettempdir(), f"bench_kinematics_{os.getpid()}.log")
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    node_process = ManagedProcess("kinematics", [sys.executable, "-m", "par4_ros.nodes.kinematics_node"]
                                  + ros_args(namespace), log_path=pathlib.Path(log))
    node_process.start(env=env)
    # The floor: the same round trip to a service that does nothing, in a lean node of its own.
    floor_process = ManagedProcess("echo", [sys.executable, "-m", "par4_ros.benchmarks.kinematics", "--echo-server"]
                                   + ros_args(namespace + "_floor"), log_path=pathlib.Path(log + ".floor"))
    floor_process.start(env=env)
    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        # A lean caller: no parameter services of its own, so its executor waits on the clients only.
        node = rclpy.create_node("bench_kinematics_client", namespace=namespace, context=context,
                                 start_parameter_services=False)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        single = node.create_client(SolveIK, "solve_ik")
        floor = node.create_client(SolveIK, f"{namespace}_floor/solve_ik")
        batch = node.create_client(SolveIKBatch, "solve_ik_batch")
        if not (single.wait_for_service(timeout_sec=30.0) and batch.wait_for_service(timeout_sec=10.0)):
            raise RuntimeError(f"kinematics node did not come up: {node_process.tail()}")

        def call(client, request):
            # spin_once until done: rclpy's spin_until_future_complete adds milliseconds of its own.
            future = client.call_async(request)
            deadline = time.monotonic() + 5.0
            while not future.done():
                executor.spin_once(timeout_sec=0.01)
                if time.monotonic() > deadline:
                    raise RuntimeError("service call timed out")
            return future.result()

        poses = _workspace_poses(calls, seed=3)
        requests = []
        for x, y, z, phi in poses:
            msg = PoseStamped()
            msg.header.frame_id = "par4_base"
            msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = x, y, z
            msg.pose.orientation.z, msg.pose.orientation.w = math.sin(phi / 2), math.cos(phi / 2)
            requests.append(SolveIK.Request(poses=[msg]))
        if not floor.wait_for_service(timeout_sec=10.0):
            raise RuntimeError(f"echo server did not come up: {floor_process.tail()}")
        for request in requests[:100]:  # warm-up: discovery, first-call allocations
            call(single, request)
            call(floor, request)

        def round_ms(call_one, codes: int = 1) -> np.ndarray:
            latencies = []
            for request in requests:
                start = time.perf_counter()
                response = call_one(request)
                latencies.append(time.perf_counter() - start)
                if len(response.codes) != codes:
                    raise RuntimeError(f"solve_ik answered {len(response.codes)} codes, not {codes}")
            return np.array(latencies) * 1e3

        def plain(client):
            return lambda request: call(client, request)

        # par4_ros's own client (no executor: a wait set of its own) against the same node.
        direct = KinematicsClient(namespace=namespace, context=context, timeout=5.0)
        if not direct.wait_for_services(timeout=10.0):
            raise RuntimeError("KinematicsClient found no services")
        for request in requests[:100]:
            direct.call(request)

        # The rounds alternate, so every kind sees the same minutes of this shared VM.
        rounds_ms, floor_rounds_ms, direct_rounds_ms = [], [], []
        for _ in range(rounds):
            rounds_ms.append(round_ms(plain(single)))
            floor_rounds_ms.append(round_ms(plain(floor), codes=0))  # its empty answer
            direct_rounds_ms.append(round_ms(direct.call))
        direct.close()
        direct_ms = min(direct_rounds_ms, key=lambda r: float(np.percentile(r, 50)))
        direct_rounds = ", ".join(f"{np.percentile(r, 50):.3f}/{np.percentile(r, 99):.3f}" for r in direct_rounds_ms)
        # As for the core figures: the round least disturbed by other processes on this shared VM
        # (lowest median) gives both percentiles; every round is listed in the note.
        latencies_ms = min(rounds_ms, key=lambda r: float(np.percentile(r, 50)))
        all_rounds = ", ".join(f"{np.percentile(r, 50):.3f}/{np.percentile(r, 99):.3f}" for r in rounds_ms)
        floor_p50 = min(float(np.percentile(r, 50)) for r in floor_rounds_ms)
        floor_rounds = ", ".join(f"{np.percentile(r, 50):.3f}" for r in floor_rounds_ms)
        # While the robot moves: joint_states at 500 Hz into the node (FK and tcp_pose for each).
        streamer = ManagedProcess("joint_states", [sys.executable, "-m", "par4_ros.benchmarks.kinematics",
                                                   "--joint-states", str(JOINT_STATES_HZ)] + ros_args(namespace),
                                  log_path=pathlib.Path(log + ".joint_states"))
        streamer.start(env=env)
        try:
            tcp_poses = []  # proof the node is busy with the stream; this client then stops listening
            tcp_subscription = node.create_subscription(PoseStamped, "tcp_pose", tcp_poses.append, 10)
            deadline = time.monotonic() + 10.0
            while len(tcp_poses) < 50 and time.monotonic() < deadline:
                executor.spin_once(timeout_sec=0.05)
            if len(tcp_poses) < 50:
                raise RuntimeError(f"no tcp_pose from the joint_states stream: {streamer.tail()}")
            node.destroy_subscription(tcp_subscription)
            loaded_ms = round_ms(plain(single))
        finally:
            streamer.stop()
        flat = array.array("d", _workspace_poses(1000, seed=4).ravel().tobytes())
        batch_request = SolveIKBatch.Request(poses=flat)
        for _ in range(5):
            call(batch, batch_request)
        batch_ms = []
        for _ in range(100):
            start = time.perf_counter()
            response = call(batch, batch_request)
            batch_ms.append((time.perf_counter() - start) * 1e3)
            if len(response.codes) != 1000:
                raise RuntimeError("solve_ik_batch answered the wrong number of codes")
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
        node_process.stop()
        floor_process.stop()
    for suffix in ("", ".floor", ".joint_states"):  # kept only when something failed, for the traceback's hint
        os.unlink(log + suffix)
    note = (f"one pose per SolveIK call, the least disturbed of {rounds} rounds of {calls} calls (p50/p99 ms of each: "
            f"{all_rounds}), {machine}, client in the benchmark process, node in another "
            "(Fast DDS, localhost), client node without parameter services, spin_once loop; the node's services on "
            "their own node, answered by a DirectLoop")
    return [
        Figure("ik_service_p50_ms", float(np.percentile(latencies_ms, 50)), "ms", note),
        Figure("ik_service_p99_ms", float(np.percentile(latencies_ms, 99)), "ms", note),
        Figure("ik_service_floor_p50_ms", floor_p50, "ms",
               "the same client against a SolveIK service that does nothing (a lean rclpy node, the same "
               f"DirectLoop, in another process), rounds alternating with the node's (p50 ms of each: {floor_rounds}): "
               "what rclpy and Fast DDS cost here on their own"),
        Figure("ik_service_direct_client_p50_ms", float(np.percentile(direct_ms, 50)), "ms",
               "the same calls through par4_ros.nodes.kinematics_client.KinematicsClient (a wait set of its own, no "
               f"executor), rounds alternating with the others (p50/p99 ms of each: {direct_rounds})"),
        Figure("ik_service_direct_client_p99_ms", float(np.percentile(direct_ms, 99)), "ms", "same rounds"),
        Figure("ik_service_under_joint_states_p50_ms", float(np.percentile(loaded_ms, 50)), "ms",
               f"one round of {calls} calls as above while a process streams joint_states at {JOINT_STATES_HZ} Hz "
               "into the node (FK and tcp_pose for each): the latency while the robot moves"),
        Figure("ik_service_under_joint_states_p99_ms", float(np.percentile(loaded_ms, 99)), "ms", "same round"),
        Figure("ik_service_batch1000_ms", float(statistics.median(batch_ms)), "ms",
               "SolveIKBatch with 1000 poses, median of 100 calls, same set-up"),
    ]


def run() -> list[Figure]:
    return core_figures() + service_figures()


JOINT_STATES_HZ = 500


def _joint_states_stream(rate: float) -> None:
    """Publish joint_states (a resting robot, varying slightly) at `rate` Hz until stopped."""
    import rclpy
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import JointState

    from ..kinematics import Par4Kinematics

    rclpy.init()
    node = rclpy.create_node("bench_joint_states", start_parameter_services=False)
    publisher = node.create_publisher(JointState, "joint_states", qos_profile_sensor_data)
    q = Par4Kinematics().inverse(np.array([0.05, -0.03, -0.9, 0.2])).q
    message = JointState(name=[f"joint_{k}" for k in range(4)])
    period, next_time, k = 1.0 / rate, time.monotonic(), 0
    try:
        while rclpy.ok():
            k += 1
            message.header.stamp = node.get_clock().now().to_msg()
            message.position = (q + 1e-4 * math.sin(k * 1e-2)).tolist()
            publisher.publish(message)
            next_time += period
            time.sleep(max(0.0, next_time - time.monotonic()))
    except KeyboardInterrupt:
        pass
    finally:
        rclpy.try_shutdown()


def _echo_server() -> None:
    """A SolveIK server that answers with an empty response, served as the node serves its own (a
    DirectLoop, run_node's shutdown): the floor of the service figures."""
    import rclpy

    from par4_msgs.srv import SolveIK

    from ..nodes.common import run_node

    def echo_node():
        node = rclpy.create_node("bench_echo", start_parameter_services=False)
        node.create_service(SolveIK, "solve_ik", lambda request, response: response)
        return node

    run_node(echo_node, executor="direct")


if __name__ == "__main__" and "--echo-server" in sys.argv:
    _echo_server()
elif __name__ == "__main__" and "--joint-states" in sys.argv:
    _joint_states_stream(float(sys.argv[sys.argv.index("--joint-states") + 1]))
elif __name__ == "__main__":  # the service part alone: python -m par4_ros.benchmarks.kinematics
    for figure in service_figures():
        print(f"{figure.name}: {figure.value:.6g} {figure.unit}")
