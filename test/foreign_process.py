"""A process on the same ROS domain that is not a par4_ros command source (for test_command_source_ros).

    python foreign_process.py --namespace auth --name intruder trajectory --count 5
        publishes trajectories from the measured position, +0.3 rad on every joint in 1 s (issue 17)
    python foreign_process.py --namespace auth attack BAG
        all of issue 17's ways at once (see attack()); the bag's joint_trajectory messages are
        republished as `ros2 bag play` would (read with par4_ros.bag: rosbag2 is not on this machine)

Prints one line per step; exits 0 when it did what it was asked.
"""
from __future__ import annotations

import argparse
import sys
import time

import rclpy
from builtin_interfaces.msg import Duration, Time
from rclpy.duration import Duration as RclDuration
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from par4_msgs.msg import ErrorCode, TrajectoryResult

JOINTS = ["joint_0", "joint_1", "joint_2", "joint_3"]


def spin_until(node, predicate, timeout):
    deadline = time.monotonic() + timeout
    while not predicate() and time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.02)
    return predicate()


def from_measured(node, amplitude: float, states_topic: str, duration: float = 1.0) -> JointTrajectory:
    measured = []
    node.create_subscription(JointState, states_topic, measured.append, 10)
    if not spin_until(node, lambda: measured, 10.0):
        raise SystemExit("no joint_states")
    state = measured[-1]
    start = [state.position[list(state.name).index(joint)] for joint in JOINTS]
    message = JointTrajectory(joint_names=JOINTS)
    steps = 50
    for k in range(steps + 1):
        s = k / steps
        blend = s * s * s * (10 - 15 * s + 6 * s * s)  # at rest at both ends
        t = s * duration
        message.points.append(JointTrajectoryPoint(
            positions=[q + amplitude * blend for q in start],
            time_from_start=Duration(sec=int(t), nanosec=int(round((t % 1) * 1e9)))))
    return message  # stamp 0: play it now


def from_bag(path: str, topic_suffix: str = "joint_trajectory") -> list[JointTrajectory]:
    from par4_ros.bag import BagReader

    out = []
    with BagReader(path) as bag:
        topics = [t.name for t in bag.topics() if t.name.endswith(topic_suffix)]
        for item in bag.messages(topics):
            recorded = item.message
            message = JointTrajectory(joint_names=list(recorded.joint_names))
            message.header.frame_id = recorded.header.frame_id
            message.header.stamp = Time(sec=recorded.header.stamp.sec, nanosec=recorded.header.stamp.nanosec)
            for point in recorded.points:
                message.points.append(JointTrajectoryPoint(
                    positions=list(point.positions), velocities=list(point.velocities),
                    accelerations=list(point.accelerations),
                    time_from_start=Duration(sec=point.time_from_start.sec, nanosec=point.time_from_start.nanosec)))
            out.append(message)
    return out


def publish(node, publisher, messages, period):
    for message in messages:
        publisher.publish(message)
        spin_until(node, lambda: False, period)
    publisher.wait_for_all_acked(RclDuration(seconds=2.0))  # reliable: every message delivered


def call(node, service: str) -> str:
    client = node.create_client(Trigger, service)
    if not client.wait_for_service(timeout_sec=10.0):
        return "no service"
    future = client.call_async(Trigger.Request())
    spin_until(node, future.done, 10.0)
    response = future.result()
    return f"success={response.success} message={response.message}"


def attack(args) -> int:
    """Every way issue 17 found to move the robot, from one process with several nodes: trajectories
    from the measured position (`intruder`), a replayed bag (`rosbag2_player`, and a player named like
    the stack's trajectory node), another robot's trajectory node remapped onto this robot, and a
    call of `enable`."""
    ns = "/" + args.namespace.strip("/")
    nodes = {"intruder": Node("intruder", namespace=ns), "player": Node("rosbag2_player", namespace=ns),
             "impostor": Node("trajectory", namespace=ns), "robot2": Node("trajectory", namespace="/robot2")}
    topic = f"{ns.rstrip('/')}/joint_trajectory"  # absolute: robot2's node publishes onto this robot
    publishers = {key: node.create_publisher(JointTrajectory, topic, 10) for key, node in nodes.items()}
    intruder = nodes["intruder"]
    if not spin_until(intruder, lambda: all(p.get_subscription_count() > 0 for p in publishers.values()), 10.0):
        print("no subscriber of joint_trajectory", flush=True)
        return 1
    # The bridge's answers, as a sender reads them (its NOT_A_SOURCE refusals among them): subscribed and
    # matched before anything is sent (an answer published before the match is not delivered).
    answers = []
    results = f"{ns.rstrip('/')}/joint_trajectory_results"
    intruder.create_subscription(TrajectoryResult, results, answers.append,
                                 QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
    if not spin_until(intruder, lambda: intruder.count_publishers(results) > 0, 10.0):
        print("no publisher of joint_trajectory_results", flush=True)
        return 1
    measured = from_measured(intruder, args.amplitude, f"{ns.rstrip('/')}/joint_states")
    recorded = from_bag(args.bag)
    print("publishing", flush=True)
    publish(intruder, publishers["intruder"], [measured] * args.count, 0.1)
    publish(nodes["player"], publishers["player"], recorded, 0.1)
    publish(nodes["impostor"], publishers["impostor"], recorded, 0.1)
    publish(nodes["robot2"], publishers["robot2"], [measured] * 3, 0.1)
    total = args.count + 2 * len(recorded) + 3
    print(f"published {total}", flush=True)
    refusals = lambda: [a for a in answers if a.error_code.val == ErrorCode.NOT_A_SOURCE]  # noqa: E731
    spin_until(intruder, lambda: len(refusals()) >= total, 5.0)
    for answer in refusals():
        print(f"answered NOT_A_SOURCE stamp={answer.header.stamp.sec}.{answer.header.stamp.nanosec:09d} "
              f"points={answer.points} source={answer.source!r} message={answer.error_code.message}", flush=True)
    print(call(intruder, "enable"), flush=True)
    for node in nodes.values():
        node.destroy_node()
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--namespace", default="")
    parser.add_argument("--name", default="intruder")
    sub = parser.add_subparsers(dest="mode", required=True)
    trajectory = sub.add_parser("trajectory")
    trajectory.add_argument("--count", type=int, default=5)
    trajectory.add_argument("--period", type=float, default=0.2)
    trajectory.add_argument("--amplitude", type=float, default=0.3)
    everything = sub.add_parser("attack")
    everything.add_argument("bag")
    everything.add_argument("--count", type=int, default=5)
    everything.add_argument("--amplitude", type=float, default=0.3)
    args = parser.parse_args(argv)

    rclpy.init()
    try:
        if args.mode == "attack":
            return attack(args)
        node = Node(args.name, namespace=args.namespace or None)
        publisher = node.create_publisher(JointTrajectory, "joint_trajectory", 10)
        if not spin_until(node, lambda: publisher.get_subscription_count() > 0, 10.0):
            print("no subscriber of joint_trajectory", flush=True)
            return 1
        message = from_measured(node, args.amplitude, "joint_states")
        print(f"publishing {args.count}", flush=True)
        publish(node, publisher, [message] * args.count, args.period)
        print(f"published {args.count}", flush=True)
        node.destroy_node()
        return 0
    finally:
        rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main())
