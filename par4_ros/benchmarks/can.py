"""CAN bridge timing: streaming four simulated drives at 500 Hz and 1 kHz, and trajectory latency.

Each stream: boot, enable, one continuous trajectory (small sinusoids on all four joints) played for
PAR4_BENCH_CAN_SECONDS (default 60 s), everything in this process as in `ros2 run par4_ros can_bridge`
(SYNC thread, receive thread, simulated drives' threads). Lateness is how late each served SYNC tick
went out after its deadline; a tick more than a period late counts the skipped periods as missed (the
drives hold their last target; the trajectory clock pauses for the missed time, so the drives get the
planned setpoints late, never a jump). Latency: JointTrajectory published -> its first RPDO on the
bus, through the real node and DDS (arrival in the node's callback -> first RPDO as well).

Machine figures first (machine_stall_*): a probe in a process of its own (C if gcc is there, else
Python with gc off), SCHED_FIFO if permitted, spins on the monotonic clock and records the longest
gap between two reads and how often a gap exceeds 1 ms: the time the machine takes the CPU away from
a thread that never yields. No SYNC loop here can do better. It spins in windows of 20 ms with 2 ms
sleeps: a FIFO thread that never sleeps is throttled by the kernel itself (sched_rt_runtime_us,
950 ms of each second by default), a gap of 50 ms a second that is no stall of the machine and that
the SYNC thread, asleep most of each period, never meets.
"""
from __future__ import annotations

import math
import os
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

from ..drives import factory
from ..model import Par4Model
from . import Figure


def _seconds() -> float:
    return float(os.environ.get("PAR4_BENCH_CAN_SECONDS", "60"))


PROBE_WINDOW, PROBE_SLEEP = 0.020, 0.002  # s: spin, then sleep (91 % duty, under the RT throttle)
PROBE_PRIORITY = 80  # as the SYNC thread runs in stream()

# argv: seconds, priority, window, sleep. Prints: longest gap (s), gaps > 1 ms, s spun, 1 if FIFO.
_PROBE_C = r"""
#include <sched.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
static double now(void) { struct timespec t; clock_gettime(CLOCK_MONOTONIC, &t); return t.tv_sec + t.tv_nsec * 1e-9; }
int main(int argc, char **argv) {
    if (argc < 5) return 2;
    double seconds = atof(argv[1]), window = atof(argv[3]), rest = atof(argv[4]);
    struct sched_param param = { .sched_priority = atoi(argv[2]) };
    int fifo = param.sched_priority > 0 && sched_setscheduler(0, SCHED_FIFO, &param) == 0;
    double start = now(), worst = 0.0, spun = 0.0;
    long over = 0;
    struct timespec pause = { 0, (long)(rest * 1e9) };
    while (now() - start < seconds) {
        double begin = now(), last = begin, end = begin + window, t;
        do {
            t = now();
            if (t - last > worst) worst = t - last;
            if (t - last > 1e-3) over++;
            last = t;
        } while (t < end);
        spun += last - begin;
        nanosleep(&pause, NULL);
    }
    printf("%.9f %ld %.6f %d\n", worst, over, spun, fifo);
    return 0;
}
"""

_PROBE_PY = """
import gc, os, sys, time
gc.disable()
seconds, priority, window, rest = float(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3]), float(sys.argv[4])
fifo = 0
if priority > 0:
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        fifo = 1
    except (AttributeError, OSError):
        pass
clock = time.monotonic
start = clock()
worst, over, spun = 0.0, 0, 0.0
while clock() - start < seconds:
    begin = last = clock()
    end = begin + window
    while True:
        t = clock()
        gap = t - last
        if gap > worst:
            worst = gap
        if gap > 1e-3:
            over += 1
        last = t
        if t >= end:
            break
    spun += last - begin
    time.sleep(rest)
print(worst, over, spun, fifo)
"""


def _steal_and_total() -> tuple[int, int]:
    """(steal, all) jiffies of all CPUs so far (/proc/stat): the hypervisor's share, when it says."""
    with open("/proc/stat", encoding="ascii") as stat:
        values = [int(v) for v in stat.readline().split()[1:]]
    return (values[7] if len(values) > 7 else 0), sum(values[:8])


def stall_probe(seconds: float = 10.0) -> dict | None:
    """Run the probe (see the module docstring); None if it could not run at all."""
    with tempfile.TemporaryDirectory(prefix="par4_probe_") as directory:
        command, language = [sys.executable, "-c", _PROBE_PY], "python"
        compiler = shutil.which("gcc") or shutil.which("cc")
        if compiler:
            source, binary = os.path.join(directory, "probe.c"), os.path.join(directory, "probe")
            with open(source, "w", encoding="ascii") as stream:
                stream.write(_PROBE_C)
            try:
                built = subprocess.run([compiler, "-O2", "-o", binary, source], capture_output=True, timeout=60)
                if built.returncode == 0:
                    command, language = [binary], "C"
            except (OSError, subprocess.SubprocessError):
                pass
        arguments = [str(seconds), str(PROBE_PRIORITY), str(PROBE_WINDOW), str(PROBE_SLEEP)]
        try:
            steal0, total0 = _steal_and_total()
        except (OSError, ValueError):
            steal0 = total0 = None
        try:
            done = subprocess.run(command + arguments, capture_output=True, text=True, timeout=seconds + 30)
            worst, over, spun, fifo = done.stdout.split()
            worst, over, spun, fifo = float(worst), int(over), float(spun), fifo == "1"
        except (OSError, subprocess.SubprocessError, ValueError):
            return None
        steal = None
        if steal0 is not None:
            try:
                steal1, total1 = _steal_and_total()
                steal = 100.0 * (steal1 - steal0) / max(total1 - total0, 1)
            except (OSError, ValueError):
                pass
    if spun <= 0:
        return None
    return {"max_ms": worst * 1e3, "per_min": over / spun * 60.0, "spun_s": spun, "fifo": fifo,
            "language": language, "steal_percent": steal}


def machine_figures(seconds: float) -> list[Figure]:
    try:
        probe = stall_probe(seconds)
    except Exception:  # the probe explains figures; it must never cost them
        probe = None
    if probe is None:
        return []
    scheduling = f"SCHED_FIFO {PROBE_PRIORITY}" if probe["fifo"] else "normal scheduling"
    how = (f"{probe['language']} probe, {scheduling}, "
           f"{probe['spun_s']:.1f} s spun in {PROBE_WINDOW * 1e3:.0f} ms windows (sleeping {PROBE_SLEEP * 1e3:.0f} ms "
           f"between: under the kernel's RT throttle)")
    steal = f"; hypervisor steal {probe['steal_percent']:.1f} % of CPU time meanwhile" \
        if probe["steal_percent"] is not None else ""
    return [
        Figure("machine_stall_max_ms", probe["max_ms"], "ms",
               f"longest time a loop that never yields lost the CPU ({how}){steal}: no SYNC loop on this "
               f"machine can beat it, so SYNC lateness up to this is the machine's, not the bridge's"),
        Figure("machine_stalls_over_1ms_per_min", probe["per_min"], "1/min",
               "how often that loop lost the CPU for more than 1 ms: the rate of missed-period risks "
               "at 1 kHz (and of > 0.5 ms lateness) that no SYNC loop here can avoid"),
    ]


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
    # Before the streams, alone: the probe spins a core at real-time priority.
    figures = machine_figures(float(os.environ.get("PAR4_BENCH_PROBE_SECONDS", "10")))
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
