"""CAN bridge timing: streaming four simulated drives at 500 Hz and 1 kHz, and trajectory latency.

Each stream: boot, enable, one continuous trajectory (small sinusoids on all four joints) played for
PAR4_BENCH_CAN_SECONDS (default 60 s), everything in this process as in `ros2 run par4_ros can_bridge`
(SYNC thread, receive thread, simulated drives' threads). Lateness is how late each served SYNC tick
went out after its deadline; a tick more than a period late counts the skipped periods as missed (the
drives hold their last target; the trajectory clock pauses for the missed time, so the drives get the
planned setpoints late, never a jump). Latency: JointTrajectory published -> its first RPDO on the
bus, through the real node and DDS (arrival in the node's callback -> first RPDO as well).
"""
from __future__ import annotations

import math
import os
import time

import numpy as np

from ..drives import factory
from ..model import Par4Model
from . import Figure


def _seconds() -> float:
    return float(os.environ.get("PAR4_BENCH_CAN_SECONDS", "60"))


def stream(period: float, seconds: float) -> dict:
    params = factory.default_parameters()
    params["channel"] = f"bench_can_{int(1 / period)}hz_{os.getpid()}"
    params["sync_period"] = period
    params["realtime_priority"] = 80  # as par4_sim runs it (SCHED_FIFO SYNC thread)
    model = Par4Model.load()
    master, sims, _ = factory.build(params, model)
    sims.start()
    master.open()
    try:
        master.boot()
        ok, message = master.enable()
        if not ok:
            raise RuntimeError(f"enable failed: {message}")
        q0 = master.commanded.copy()
        t = np.arange(0.0, seconds + 1.0, 0.002)
        phase = np.arange(4) * math.pi / 2
        omega = 2 * math.pi * 1.5  # 1.5 Hz, +-0.1 rad: about 1 rad/s, 9 rad/s^2
        ramp = np.minimum(t / 0.5, 1.0)[:, None]  # start from rest
        positions = q0 + 0.1 * ramp * (np.sin(omega * t[:, None] + phase) - np.sin(phase))
        velocities = np.gradient(positions, t, axis=0)
        accelerations = np.gradient(velocities, t, axis=0)
        code, message = master.submit_trajectory(t, positions, velocities, accelerations)
        if code != 1:
            raise RuntimeError(f"trajectory rejected: {message}")
        master.stats.lateness.clear()
        ticks0, missed0, delay0, stalls0 = (master.stats.ticks, master.stats.missed_periods,
                                            master.stats.playback_delay, len(master.stats.stalls))
        time.sleep(seconds)
        lateness = np.array(master.stats.lateness)
        following = max(abs(d.following_error) for d in master.drives)
        stalls = list(master.stats.stalls)[stalls0:]
        return {
            "ticks": master.stats.ticks - ticks0, "missed": master.stats.missed_periods - missed0,
            "p99_ms": float(np.percentile(lateness, 99) * 1e3), "p50_ms": float(np.percentile(lateness, 50) * 1e3),
            "late_over_0_5ms": float(np.mean(lateness > 0.0005)), "max_stall_ms": max(stalls, default=0.0) * 1e3,
            "stalls": len(stalls), "delay_s": master.stats.playback_delay - delay0, "faults": list(master.faults),
            "following": following,
        }
    finally:
        master.close()
        sims.stop()


def latency(samples: int = 40) -> tuple[list[float], list[float]]:
    """(publish -> first RPDO, callback arrival -> first RPDO) in s, through the real node."""
    import threading

    import rclpy
    from rclpy.executors import MultiThreadedExecutor
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    from ..nodes.can_bridge_node import CanBridgeNode

    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    context = rclpy.Context()
    rclpy.init(context=context)
    executor = MultiThreadedExecutor(num_threads=4, context=context)
    namespace = f"bench_can_{os.getpid()}"
    bridge = CanBridgeNode(namespace=namespace, context=context,
                           parameter_overrides=[Parameter("channel", value=f"bench_latency_{os.getpid()}")])
    sender = Node("bench_can_sender", namespace=namespace, context=context)
    publisher = sender.create_publisher(JointTrajectory, "joint_trajectory", 10)
    executor.add_node(bridge)
    executor.add_node(sender)
    spin = threading.Thread(target=executor.spin, daemon=True)
    spin.start()
    published, arrived = [], []
    try:
        ok, message = bridge.master.enable()
        if not ok:
            raise RuntimeError(f"enable failed: {message}")
        deadline = time.monotonic() + 5.0
        while publisher.get_subscription_count() == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        rng = np.random.default_rng(1)
        for _ in range(samples):
            q = bridge.master.commanded.copy()
            message = JointTrajectory()
            message.joint_names = list(bridge.model.joint_names)
            for k, seconds in enumerate((0.0, 0.05)):
                point = JointTrajectoryPoint()
                point.positions = [float(v) for v in q]
                point.velocities = [0.0] * 4
                point.time_from_start.nanosec = int(seconds * 1e9)
                message.points.append(point)
            before = len(bridge.master.stats.latencies)
            time.sleep(float(rng.uniform(0.0, 0.004)))  # random phase against the SYNC ticks
            sent = time.monotonic()
            publisher.publish(message)
            end = time.monotonic() + 1.0
            while len(bridge.master.stats.latencies) == before and time.monotonic() < end:
                time.sleep(0.0005)
            if len(bridge.master.stats.latencies) > before:
                arrival_to_rpdo = bridge.master.stats.latencies[-1]
                trajectory = bridge.master.player.expected_at(time.monotonic())
                arrived.append(arrival_to_rpdo)
                if trajectory is not None:
                    published.append(trajectory.received_time + arrival_to_rpdo - sent)
            time.sleep(0.06)
    finally:
        executor.shutdown(timeout_sec=1.0)
        bridge.close()
        bridge.destroy_node()
        sender.destroy_node()
        rclpy.shutdown(context=context)
    return published, arrived


def run() -> list[Figure]:
    seconds = _seconds()
    figures = []
    for period, label in ((0.002, "500hz"), (0.001, "1khz")):
        result = stream(period, seconds)
        note = (f"{seconds:.0f} s, 4 simulated drives in-process, {result['ticks']} ticks; p50 "
                f"{result['p50_ms']:.3f} ms, {100 * result['late_over_0_5ms']:.1f} % > 0.5 ms, "
                f"{result['stalls']} stalls (max {result['max_stall_ms']:.1f} ms), trajectory delayed "
                f"{result['delay_s'] * 1e3:.0f} ms by missed periods; faults: {'; '.join(result['faults']) or 'none'}")
        figures.append(Figure(f"can_{label}_p99_late_ms", result["p99_ms"], "ms",
                              "goal <= 0.5; lateness of served SYNC ticks. " + note))
        figures.append(Figure(f"can_{label}_missed", float(result["missed"]), "periods",
                              "goal 0; SYNC periods skipped because the loop woke more than a period late"))
    published, arrived = latency()
    if published:
        figures.append(Figure("can_latency_ms", float(np.median(published) * 1e3), "ms",
                              f"median JointTrajectory publish -> first RPDO through DDS and the node, "
                              f"{len(published)} samples, p95 {np.percentile(published, 95) * 1e3:.2f} ms; "
                              f"bounded below by the wait for the next SYNC tick (mean half a period)"))
    if arrived:
        figures.append(Figure("can_latency_arrival_ms", float(np.median(arrived) * 1e3), "ms",
                              f"median node callback -> first RPDO, p95 {np.percentile(arrived, 95) * 1e3:.2f} ms"))
    return figures
