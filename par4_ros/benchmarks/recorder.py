"""Recorder throughput: JointState at stepped rates into a cycle_recorder process, counted in the bag.

Two processes, as in use: the recorder (`python -m par4_ros.nodes.cycle_recorder_node`, recording
joint_states only) and a publisher (this module with --publish) that sends JointState in bursts at
each rate, tagging every message with its burst (header.frame_id) and sequence number. The bag is
then read back: a rate is sustained when every message of its burst is in the bag.
recorder_msgs_per_s is the highest sustained rate, recorder_dropped the messages missing at the goal
rate of 10^4 msg/s. Both processes share this 2-core machine.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time

from . import Figure

RATES = (5_000, 10_000, 15_000, 20_000, 30_000, 40_000)   # msg/s
GOAL_RATE = 10_000
BURST_SECONDS = 2.0
PUBLISHER_DEPTH = 1000


def _publish(rates: list[int], seconds: float, namespace: str) -> None:
    """The publisher process: one burst per rate, paced in 1 ms batches; prints {rate: sent} as JSON."""
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    rclpy.init()
    node = rclpy.create_node("recorder_bench_publisher", namespace=namespace)
    publisher = node.create_publisher(JointState, "joint_states",
                                      QoSProfile(depth=PUBLISHER_DEPTH, reliability=ReliabilityPolicy.RELIABLE))
    deadline = time.monotonic() + 30
    while publisher.get_subscription_count() == 0:
        if time.monotonic() > deadline:
            raise SystemExit("no recorder subscription within 30 s")
        time.sleep(0.05)
    time.sleep(1.0)  # let reliable matching settle on both ends
    msg = JointState(name=["joint_0", "joint_1", "joint_2", "joint_3"], position=[0.0] * 4,
                     velocity=[0.0] * 4, effort=[0.0] * 4)
    sent, achieved = {}, {}
    for rate in rates:
        msg.header.frame_id = str(rate)
        count = int(rate * seconds)
        start = time.perf_counter()
        for index in range(count):
            # Paced by sleeping between 1 ms batches, not by spinning: the recorder needs the CPU.
            ahead = index / rate - (time.perf_counter() - start)
            if ahead > 0.001:
                time.sleep(ahead)
            msg.header.stamp.sec = index
            msg.position[0] = float(index)
            publisher.publish(msg)
        elapsed = time.perf_counter() - start
        sent[rate], achieved[rate] = count, count / elapsed
        time.sleep(1.0)  # the recorder drains before the next burst
    print(json.dumps({"sent": sent, "achieved": achieved}), flush=True)
    node.destroy_node()
    rclpy.shutdown()


def run() -> list[Figure]:
    from ..bag import BagReader

    env = dict(os.environ)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["ROS_DOMAIN_ID"] = str(150 + os.getpid() % 50)
    namespace = f"/bench{os.getpid()}"
    with tempfile.TemporaryDirectory(prefix="par4_recorder_bench_") as workdir:
        bag = os.path.join(workdir, "bag")
        recorder = subprocess.Popen(
            [sys.executable, "-m", "par4_ros.nodes.cycle_recorder_node", "--ros-args", "-r", f"__ns:={namespace}",
             "-p", f"output:={bag}", "-p", "topics:=[joint_states]", "-p", "topic_types:=[sensor_msgs/msg/JointState]"],
            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        try:
            publisher = subprocess.run(
                [sys.executable, "-m", "par4_ros.benchmarks.recorder", "--publish", "--namespace", namespace,
                 "--seconds", str(BURST_SECONDS), *map(str, RATES)],
                env=env, capture_output=True, text=True, timeout=180)
            if publisher.returncode != 0:
                raise RuntimeError(f"benchmark publisher failed: {publisher.stderr[-2000:]}")
            report = json.loads(publisher.stdout.strip().splitlines()[-1])
        finally:
            recorder.send_signal(signal.SIGINT)
            try:
                _, recorder_err = recorder.communicate(timeout=60)
            except subprocess.TimeoutExpired:
                recorder.kill()
                _, recorder_err = recorder.communicate()
        if recorder.returncode != 0:
            raise RuntimeError(f"recorder exited with {recorder.returncode}: {recorder_err[-2000:]}")
        received: dict[int, int] = {}
        with BagReader(bag) as reader:
            for item in reader.messages([f"{namespace}/joint_states"]):
                rate = int(item.message.header.frame_id)
                received[rate] = received.get(rate, 0) + 1
    sent = {int(k): v for k, v in report["sent"].items()}
    achieved = {int(k): v for k, v in report["achieved"].items()}
    # Sustained: every message of the burst recorded and the publisher really kept the rate.
    # The figure is the top of the run of sustained rates from the lowest up (a lucky burst above a
    # failed one does not count).
    best = 0
    for rate in RATES:
        if received.get(rate, 0) != sent[rate] or achieved[rate] < 0.97 * rate:
            break
        best = rate
    per_rate = ", ".join(f"{rate}/s: {received.get(rate, 0)}/{sent[rate]} (sent at {achieved[rate]:.0f}/s)"
                         for rate in RATES)
    return [
        Figure("recorder_msgs_per_s", float(best if best else 0), "msg/s",
               f"highest JointState rate with every message in the bag, all lower rates too; bursts of {BURST_SECONDS:.0f} s, "
               f"reliable keep_last {PUBLISHER_DEPTH} publisher in another process; recorded/sent: {per_rate}"),
        Figure("recorder_dropped", float(sent[GOAL_RATE] - received.get(GOAL_RATE, 0)), "messages",
               f"missing from the bag at {GOAL_RATE} msg/s ({sent[GOAL_RATE]} sent)"),
    ]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="recorder benchmark (publisher side)")
    parser.add_argument("--publish", action="store_true")
    parser.add_argument("--namespace", default="/bench")
    parser.add_argument("--seconds", type=float, default=BURST_SECONDS)
    parser.add_argument("rates", nargs="*", type=int, default=list(RATES))
    args = parser.parse_args(argv)
    if args.publish:
        _publish(args.rates, args.seconds, args.namespace)
        return 0
    for figure in run():
        print(f"{figure.name}: {figure.value:.6g} {figure.unit}  ({figure.note})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
