"""CAN bridge timing: streaming four simulated drives at 500 Hz and 1 kHz, and trajectory latency.

Each stream: boot, enable, one continuous trajectory played for PAR4_BENCH_CAN_SECONDS (default 60 s)
in the bus process (issue 14: master and simulated drives in a process of their own, this process in
the ROS node's part, stopped for 100 ms halfway), beside a C twin of the SYNC schedule (the machine's
floor); then the same in one process (the layout before issue 14, small sinusoids, lock-step drives)
for reference. The bus-process streams play Adept cycles as par4_sim plans them (adept_plan), to
simulated drives with physics on the wall clock, and the arms are sampled on the drives' own clocks:
the can_wallclock_* figures are what the arms felt against the plan, once with the drives
extrapolating missed periods (can.yaml extrapolation_time, the stream following the bus clock) and
once, side by side, with drives that hold (the stream pausing: the behaviour before). Lateness is how
late each served SYNC tick went out after its deadline; a tick more than a period late counts the
skipped periods as missed. Latency: JointTrajectory published -> its first RPDO on the bus, through
the real node and DDS (arrival in the node's callback -> first RPDO as well).

The machine figures and the floor (the stall probe, the C twin of the SYNC schedule): _can_floor.py.
"""
from __future__ import annotations

import math
import os
import subprocess
import sys
import threading
import time

import numpy as np

from ..drives import factory
from ..model import Par4Model
from . import Figure
from ._can_floor import PROBE_PRIORITY, FloorTwin, cpu_steal_and_total, machine_figures, steal_percent


def _seconds() -> float:
    return float(os.environ.get("PAR4_BENCH_CAN_SECONDS", "60"))


# s before its start that each piece of a bus-process stream is submitted (the trajectory node: the
# timing.start_delay a piece gets, 150 ms, and a piece a cycle of 0.28 s: about the same)
PIECE_AHEAD = 0.3


def _sinusoids(q0: np.ndarray, seconds: float):
    t = np.arange(0.0, seconds + 1.0, 0.002)
    phase = np.arange(4) * math.pi / 2
    omega = 2 * math.pi * 1.5  # 1.5 Hz, +-0.1 rad: about 1 rad/s, 9 rad/s^2
    ramp = np.minimum(t / 0.5, 1.0)[:, None]  # start from rest
    positions = q0 + 0.1 * ramp * (np.sin(omega * t[:, None] + phase) - np.sin(phase))
    velocities = np.gradient(positions, t, axis=0)
    accelerations = np.gradient(velocities, t, axis=0)
    return t, positions, velocities, accelerations


def bench_cpu() -> int:
    """The CPU the bus-process streams and their twins run on: the last one this process may use."""
    return max(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else -1


def _stream_parameters(period: float, label: str, lockstep: bool = True) -> dict:
    params = factory.default_parameters()
    params["channel"] = f"bench_can_{label}_{int(1 / period)}hz_{os.getpid()}"
    params["sync_period"] = period
    params["realtime_priority"] = PROBE_PRIORITY  # as par4_sim runs it (SCHED_FIFO SYNC thread)
    params["realtime_cpu"] = bench_cpu()  # the bus process only (the in-process reference ignores it)
    params["sim"] = dict(params["sim"], lockstep=lockstep)
    return params


def stream(period: float, seconds: float) -> dict:
    """The old layout, as a reference: master and simulated drives in this process (no ROS here)."""
    params = _stream_parameters(period, "inprocess")
    model = Par4Model.load()
    master, sims, _ = factory.build(params, model)
    sims.start()
    master.open()
    try:
        master.boot()
        ok, message = master.enable()
        if not ok:
            raise RuntimeError(f"enable failed: {message}")
        code, message = master.submit_trajectory(*_sinusoids(master.commanded.copy(), seconds))
        if code != 1:
            raise RuntimeError(f"trajectory rejected: {message}")
        master.stats.lateness.clear()
        ticks0, missed0, delay0, stalls0 = (master.stats.ticks, master.stats.missed_periods,
                                            master.stats.playback_delay, len(master.stats.stalls))
        twin = FloorTwin(period, seconds, PROBE_PRIORITY)
        time.sleep(seconds)
        lateness = np.array(master.stats.lateness)
        following = max(abs(d.following_error) for d in master.drives)
        stalls = list(master.stats.stalls)[stalls0:]
        return {
            "ticks": master.stats.ticks - ticks0, "missed": master.stats.missed_periods - missed0,
            "p99_ms": float(np.percentile(lateness, 99) * 1e3), "p50_ms": float(np.percentile(lateness, 50) * 1e3),
            "late_over_0_5ms": float(np.mean(lateness > 0.0005)), "max_stall_ms": max(stalls, default=0.0) * 1e3,
            "stalls": len(stalls), "delay_s": master.stats.playback_delay - delay0, "faults": list(master.faults),
            "following": following, "floor": twin.result(),
        }
    finally:
        master.close()
        sims.stop()


def stop_this_process(seconds: float) -> tuple[float, float]:
    """SIGSTOP this process (the node's part) for `seconds`: a helper process, which waits until this
    one is stopped, sends SIGCONT (and once more 2 s later, a safety net). (stopped, resumed) times."""
    import signal

    pid = os.getpid()
    helper = subprocess.Popen(["sh", "-c", f"until grep -q '^State:.*stopped' /proc/{pid}/status; do sleep 0.002; "
                                           f"done; sleep {seconds}; kill -CONT {pid}; sleep 2; kill -CONT {pid}"])
    stopped = time.monotonic()
    os.kill(pid, signal.SIGSTOP)
    resumed = time.monotonic()
    helper.kill()
    helper.wait()
    return stopped, resumed


LEAD_IN = 1.0          # s: the quintic from where the arms rest to the first cycle's start
# par4_sim's (make run's) Adept cycle: its default goal limits and clearance (sim.py --speed,
# --acceleration, --clearance); the rest of the limits and the cycle from trajectory.yaml, as the node has them.
SIM_SPEED, SIM_ACCELERATION, SIM_CLEARANCE = 3.8, 130.0, 0.005
FELT_SPACING = 0.001   # s between the arm samples the felt acceleration and jerk are differenced at


def adept_plan(q_now: np.ndarray, seconds: float):
    """A joint trajectory as par4_sim's run_cycles goal has the trajectory node send it: the configured
    Adept cycle (config/trajectory.yaml) with par4_sim's clearance and speed and acceleration limits
    (SIM_*), planned and checked by the trajectory core (MotionChecker, torque scaling as configured),
    sampled at the node's sample period through the dynamics' inverse kinematics, repeated back to back
    for `seconds`, after a LEAD_IN quintic from q_now to the cycle's start.
    (times, q, qd, qdd, info): info has the plan's tool peaks, the cycle's duration and count."""
    import dataclasses

    from ..execution.settings import Settings
    from ..trajectory import CycleGeometry, plan_cycle

    settings = Settings.load()
    cfg = settings.cycle
    geometry = CycleGeometry.adept(cfg["center"], cfg["length"], cfg["direction"], cfg["lift_height"],
                                   min(SIM_CLEARANCE, cfg["lift_height"]), cfg["rotation"], cfg["dwell_time"],
                                   touch_and_go=bool(cfg.get("touch_and_go", False)))
    limits = dataclasses.replace(settings.limits, max_speed=SIM_SPEED, max_acceleration=SIM_ACCELERATION)
    checked = settings.checker.plan(lambda lim: plan_cycle(geometry, lim), limits,
                                    allow_scaling=settings.torque_scaling)
    if not checked.feasible:
        raise RuntimeError(f"Adept cycle infeasible: {checked.message}")
    samples = checked.trajectory.sample(settings.timing["sample_period"])
    joints = settings.dynamics.torques(samples.X, samples.Xd, samples.Xdd)
    t1, q1, qd1, qdd1 = samples.t, np.asarray(joints.q), np.asarray(joints.qd), np.asarray(joints.qdd)
    duration = float(checked.duration)
    count = max(1, int(seconds // duration))
    lead = np.arange(0.0, LEAD_IN, settings.timing["sample_period"])
    s = (lead / LEAD_IN)[:, None]
    delta = q1[0] - q_now
    parts_t, parts = [lead], [(q_now + delta * (10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5),
                               delta * (30 * s ** 2 - 60 * s ** 3 + 30 * s ** 4) / LEAD_IN,
                               delta * (60 * s - 180 * s ** 2 + 120 * s ** 3) / LEAD_IN ** 2)]
    for k in range(count):
        keep = slice(1, None) if k else slice(None)  # the shared junction sample once (repeat_piece)
        parts_t.append(LEAD_IN + k * duration + t1[keep])
        parts.append((q1[keep], qd1[keep], qdd1[keep]))
    times = np.concatenate(parts_t)
    q, qd, qdd = (np.concatenate([p[i] for p in parts]) for i in range(3))
    # where each piece (the lead-in, then each cycle) begins: the node sends one per cycle; a cycle after
    # the first begins on the junction sample, kept once, as the previous cycle's last
    firsts = np.cumsum([0] + [len(t) for t in parts_t[:-1]])
    piece_starts = [int(first) - (1 if part >= 2 else 0) for part, first in enumerate(firsts)]
    info = {"peaks": checked.tool_peaks, "duration": duration, "count": count, "time_scaling": checked.time_scaling,
            "limits": limits, "cycles_start": LEAD_IN, "cycles_end": LEAD_IN + count * duration,
            "piece_starts": piece_starts}
    return times, q, qd, qdd, info


def plan_pieces(times, q, qd, qdd, piece_starts):
    """The plan as the trajectory node sends it: one piece per cycle (and the lead-in), each from its
    first sample to the next piece's (the junction sample in both): (offset s, times from 0, q, qd, qdd)."""
    bounds = list(piece_starts) + [len(times) - 1]
    pieces = []
    for first, last in zip(bounds, bounds[1:]):
        if last <= first:
            continue
        part = slice(first, last + 1)
        pieces.append((float(times[first]), times[part] - times[first], q[part], qd[part], qdd[part]))
    return pieces


class PieceFeeder:
    """Submits a plan's pieces to the bus process from a thread of this process, each `ahead` s before
    it starts at `origin` + its offset, as the trajectory node publishes them during a goal: the bus
    process takes pieces while it streams, as it does in use. Refusals, and pieces accepted only after
    their start (played from their arrival), are kept (refused)."""

    def __init__(self, bus, pieces, origin: float, ahead: float):
        self.bus, self.pieces, self.origin, self.ahead = bus, pieces, origin, ahead
        self.refused: list[str] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="bench-pieces", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        for offset, t, q, qd, qdd in self.pieces:
            if self._stop.wait(max(0.0, self.origin + offset - self.ahead - time.monotonic())):
                return
            try:
                code, message = self.bus.submit_trajectory(t, q, qd, qdd, start_time=self.origin + offset)
            except Exception as error:  # noqa: BLE001 - reported with the figures
                code, message = None, repr(error)
            if code != 1:
                self.refused.append(f"piece at {offset:.3f} s: {message}")
            elif time.monotonic() > self.origin + offset:
                # accepted after its start: it played from its arrival, not as planned
                self.refused.append(f"piece at {offset:.3f} s: accepted {time.monotonic() - self.origin - offset:.3f} s "
                                    f"after its start")

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)


def tool_peaks_felt(model: Par4Model, times, q, spacing: float = FELT_SPACING) -> tuple[float, float, float]:
    """(peak |tool acceleration| m/s^2, peak |tool jerk| m/s^3, time of the acceleration peak) along joint
    samples q (N, 4) at evenly spaced times (N,) `spacing` apart, by FK and second and third differences."""
    from ..kinematics import Par4Kinematics

    X = np.asarray(Par4Kinematics(model).forward(np.asarray(q, float)).X, float)[:, :3]
    acceleration = np.linalg.norm(np.diff(X, 2, axis=0), axis=1) / spacing ** 2
    jerk = np.linalg.norm(np.diff(X, 3, axis=0), axis=1) / spacing ** 3
    k = int(np.argmax(acceleration))
    return float(acceleration[k]), float(np.max(jerk)), float(np.asarray(times)[k + 1])


def felt_on_drive_clock(model: Par4Model, samples, start: float, end: float) -> tuple[float, float, float]:
    """tool_peaks_felt of the arms as the drives' own loops sampled them (SimulatedDriveSet.arm_samples:
    every step of each drive's fixed-rate clock, decimated to FELT_SPACING), between monotonic start and
    end: evenly spaced in the drive's time, whatever the SYNCs did."""
    grid_times = np.asarray(samples[0][0], float)
    grid = grid_times[(grid_times >= start) & (grid_times <= end)]
    q = np.column_stack([np.interp(grid, np.asarray(t, float), np.asarray(v, float)) for t, v in samples])
    return tool_peaks_felt(model, grid, q, float(np.median(np.diff(grid))) if len(grid) > 1 else FELT_SPACING)


WALLCLOCK_EXTRAPOLATION = 0.02  # s: the simulated drives' extrapolation in the wall-clock stream


def bus_process_stream(period: float, seconds: float, stall: float = 0.1, extrapolation: float | None = None,
                       twin: bool = True, drive_mode: str = "csp") -> dict:
    """The layout of issue 14: master and simulated drives (physics on the wall clock: sim.lockstep
    false) in the bus process, this process in the node's part, streaming `seconds` of Adept cycles
    (adept_plan). Halfway, this process is stopped for `stall` s (SIGSTOP): the periods the bus misses
    meanwhile are can_node_stall_missed. The arms are recorded on the drives' own clocks (every 1 ms)
    for the peak tool acceleration and jerk they feel against the plan's. extrapolation: the
    extrapolation_time (None: can.yaml's; 0: the drives hold and the stream pauses, as before).
    drive_mode: csp, or ip_buffered (interpolated position mode, can.yaml's ip_buffer_lead ahead)."""
    from ..drives.bus_client import BusClient

    params = _stream_parameters(period, "process", lockstep=False)
    if extrapolation is not None:
        params["extrapolation_time"] = extrapolation
    params["drive_mode"] = drive_mode
    model = Par4Model.load()
    bus = BusClient(params)
    try:
        bus.wait_started()
        bus.open()
        bus.boot()
        ok, message = bus.enable()
        if not ok:
            raise RuntimeError(f"enable failed: {message}")
        *plan, info = adept_plan(bus.commanded, seconds)
        every = max(1, round(FELT_SPACING * 4000.0))  # the drives' loop runs at 4 kHz (sim_drive)
        # the drives' own samples only, their memory taken now (see record_arms)
        bus.sims.record_arms(True, every, sync_trace=False, capacity=round((seconds + LEAD_IN + 5.0) / FELT_SPACING))
        # The twin runs over the stream's own window: from just before the submission (what that costs
        # the bus is the stream's) to the end of the plan, on the SYNC loop's deadlines.
        window = 2 * PIECE_AHEAD + info["cycles_end"] + 0.2
        floor = None
        if twin:
            origin, _ = bus.sync_deadlines
            floor = FloorTwin(period, window, PROBE_PRIORITY + 1, cpu=params["realtime_cpu"], grid=origin)
        start = bus.stats
        bus.sims.backlog()  # (from now on)
        steal_before = cpu_steal_and_total(params["realtime_cpu"])  # the bus process's CPU, over the window
        twin_ends = time.monotonic() + window
        # the plan's time 0 (a little ahead: its first piece must not be late)
        began = time.monotonic() + 2 * PIECE_AHEAD
        feeder = PieceFeeder(bus, plan_pieces(*plan, info["piece_starts"]), began, PIECE_AHEAD)
        time.sleep(max(0.0, began - time.monotonic()) + seconds / 2)
        before = bus.stats
        stopped, resumed = stop_this_process(stall)
        after = bus.stats
        time.sleep(max(0.0, seconds / 2 - (resumed - stopped)))
        # The stream's count ends with the twin's (read as it exits: the same window), then the stream
        # plays out for the arms.
        time.sleep(max(0.0, twin_ends - 0.05 - time.monotonic()))
        while floor is not None and floor.running():
            time.sleep(0.001)
        end = bus.stats
        drives_lag, _ = bus.sims.backlog()  # over the same window
        steal = steal_percent(steal_before, cpu_steal_and_total(params["realtime_cpu"]))
        while time.monotonic() < began + info["cycles_end"] + 0.2 + bus.player.stream_delay:
            time.sleep(0.05)
        feeder.stop()
        floor_result = floor.result() if floor is not None else None
        refused = ""
        if feeder.refused:
            # The stream was quick-stopped (a stall beyond the drives' extrapolation, a following error): the
            # figures are still this run's, said with why and whether the machine stalled as long (the twin,
            # same CPU, same window) or the bus process alone.
            spans = sorted(((b - a) * 1e3, a - began) for a, b in bus.stall_spans())[-3:]
            refused = (f"STREAM STOPPED, {len(feeder.refused)} pieces refused (first: {feeder.refused[0]}); the bus "
                       "process's longest SYNC stalls among its last 256: "
                       + ", ".join(f"{ms:.1f} ms at {at:.2f} s" for ms, at in reversed(spans))
                       + (f"; the floor's twin beside it: longest {floor_result['max_ms']:.1f} ms, "
                          f"{floor_result['missed']} missed" if floor_result else ""))
            print(f"bench can: {1 / period:.0f} Hz {drive_mode}: {refused}", file=sys.stderr, flush=True)
        # Whatever this process asks for costs the bus process time (a percentile over a minute of
        # ticks, a minute of arm samples): only once the stream has played out.
        lateness_p99 = bus.lateness_percentile(99, last=end.ticks - start.ticks)
        lateness_p50 = bus.lateness_percentile(50, last=end.ticks - start.ticks)
        samples = bus.sims.arm_samples()
        bus.sims.record_arms(False)
        faults = bus.faults
        extrapolated = end.extrapolated_periods - start.extrapolated_periods
        buffered = end.buffered_periods - start.buffered_periods
        stalls = list(end.stalls)[len(start.stalls):]
    finally:
        bus.close()
    # The same estimator on the plan itself (its own joint samples, re-evaluated on the felt spacing).
    from ..drives.playback import JointTrajectory
    joint_plan = JointTrajectory(*plan)
    grid = np.arange(info["cycles_start"], info["cycles_end"], FELT_SPACING)
    planned_est, planned_jerk_est, _ = tool_peaks_felt(model, grid, joint_plan.evaluate(grid)[0])
    felt, felt_jerk, when = felt_on_drive_clock(model, samples, began + info["cycles_start"],
                                                began + info["cycles_end"] + end.playback_delay)
    return {"ticks": end.ticks - start.ticks, "missed": end.missed_periods - start.missed_periods,
            "p99_ms": lateness_p99 * 1e3, "p50_ms": lateness_p50 * 1e3,
            "max_stall_ms": max(stalls, default=0.0) * 1e3, "stalls": len(stalls),
            "delay_s": end.playback_delay - start.playback_delay, "faults": faults,
            "floor": floor_result,
            "stall_missed": after.missed_periods - before.missed_periods, "stall_s": resumed - stopped,
            "stall_ticks": after.ticks - before.ticks, "accel_planned": info["peaks"]["acceleration"],
            "jerk_planned": info["peaks"]["jerk"], "accel_felt": felt, "jerk_felt": felt_jerk,
            "accel_planned_estimated": planned_est, "jerk_planned_estimated": planned_jerk_est,
            "accel_peak_at": when - began, "extrapolated": extrapolated, "buffered": buffered,
            "drive_mode": drive_mode, "lead_ms": params.get("ip_buffer_lead", 0.0) * 1e3, "cycles": info["count"],
            "drives_lag_ms": drives_lag * 1e3, "refused": refused, "steal_percent": steal,
            "cycle_s": info["duration"], "limits": info["limits"]}


def boot_time(runs: int = 5) -> list[float]:
    """s from NMT reset communication to four configured, OPERATIONAL drives ready for `enable`
    (DriveMaster.boot() against the simulated drives in-process), per run."""
    params = factory.default_parameters()
    params["channel"] = f"bench_can_boot_{os.getpid()}"
    master, sims, _ = factory.build(params, Par4Model.load())
    sims.start()
    master.open()
    times = []
    try:
        for _ in range(runs):
            start = time.perf_counter()
            master.boot()
            times.append(time.perf_counter() - start)
    finally:
        master.close()
        sims.stop()
    return times


LATENCY_READ_AFTER = 0.02  # s after the publication before the bus process is asked for the first RPDO's time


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
                           parameter_overrides=[Parameter("channel", value=f"bench_latency_{os.getpid()}"),
                                                # the robot PC's set-up (par4_sim runs it so too)
                                                Parameter("realtime_priority", value=PROBE_PRIORITY),
                                                # the sender below is this bench's command source
                                                Parameter("command_sources", value=["bench_can_sender"])])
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
            # The bus process records when the first RPDO went out; it is read once that is surely past, not
            # polled: each read is a round trip through the node's process and the bus process's serving
            # thread, which at every 0.5 ms (as before) took their interpreters from the very path measured
            # (LAT5: 1.5 ms of the median, publish -> callback).
            end = time.monotonic() + 1.0
            time.sleep(LATENCY_READ_AFTER)
            while len(bridge.master.stats.latencies) == before and time.monotonic() < end:
                time.sleep(LATENCY_READ_AFTER)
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


def _floor_text(floor: dict | None) -> str:
    return "n/a (no C compiler)" if floor is None else f"{floor['missed']} missed, p99 {floor['p99_ms']:.3f} ms"


def wallclock_figures(result: dict, csp: dict, held: dict, seconds: float) -> list[Figure]:
    """can_wallclock_peak_accel_ratio (and _jerk_ratio, _csp_ and _held_peak_accel_ratio): what the arms
    felt with buffered setpoints (result), with CSP drives that extrapolate (csp) and that hold (held)."""
    def ratio(r, key):
        return r[f"{key}_felt"] / r[f"{key}_planned"] if r[f"{key}_planned"] > 0 else math.nan

    limits = result["limits"]
    how = (f"{result['cycles']} Adept cycles of {result['cycle_s']:.3f} s ({seconds:.0f} s; par4_sim's cycle, "
           f"limits v {limits.max_speed:g} m/s, a {limits.max_acceleration:g} m/s^2, j {limits.max_jerk:g} m/s^3, "
           f"clearance {SIM_CLEARANCE * 1e3:g} mm, planned and checked by the trajectory core as make run has them) streamed at 500 Hz by the bus "
           f"process to the simulated drives with physics on the wall clock (sim.lockstep false), the node's process "
           f"stopped 100 ms mid-stream; the arm angles sampled every {FELT_SPACING * 1e3:g} ms of each drive's own "
           f"loop clock (not at SYNC times), FK, second (third) differences")
    return [
        Figure("can_wallclock_peak_accel_ratio", ratio(result, "accel"), "",
               f"goal <= 1.1; peak tool acceleration felt {result['accel_felt']:.1f} m/s^2 (at "
               f"{result['accel_peak_at']:.2f} s) over the plan's {result['accel_planned']:.1f} m/s^2; {how}. "
               f"The drives run interpolated position mode with their input buffers, setpoints sent "
               f"{result['lead_ms']:.0f} ms ahead (drive_mode ip_buffered): {result['missed']} missed periods "
               f"({result['buffered']} covered by the buffers, {result['extrapolated']} beyond them extrapolated), "
               f"longest stall {result['max_stall_ms']:.1f} ms; faults: {'; '.join(result['faults']) or 'none'}. "
               f"{result['refused']}{'. ' if result['refused'] else ''}"
               f"The estimator on the plan's own joint samples gives {result['accel_planned_estimated']:.1f} m/s^2 "
               f"(its bias). Side by side, run right after: CSP drives that extrapolate (can_wallclock_csp_peak_"
               f"accel_ratio) {csp['accel_felt']:.1f} m/s^2, ratio {ratio(csp, 'accel'):.2f}, {csp['missed']} "
               f"missed; drives that hold (can_wallclock_held_peak_accel_ratio) {held['accel_felt']:.1f} m/s^2, "
               f"ratio {ratio(held, 'accel'):.2f}, {held['missed']} missed periods, longest stall "
               f"{held['max_stall_ms']:.1f} ms"),
        Figure("can_wallclock_peak_jerk_ratio", ratio(result, "jerk"), "",
               f"peak tool jerk felt {result['jerk_felt']:.0f} m/s^3 over the plan's {result['jerk_planned']:.0f} "
               f"m/s^3, same run; between 2 ms setpoints the drives' speed reference is second order (its "
               f"acceleration and the feed-forward torque step once a period), so the felt jerk exceeds the plan's "
               f"even without a miss (the estimator on the plan's own samples: "
               f"{result['jerk_planned_estimated']:.0f} m/s^3); drives that hold (linear interpolation): "
               f"{held['jerk_felt']:.0f} m/s^3, ratio {ratio(held, 'jerk'):.2f}"),
        Figure("can_wallclock_csp_peak_accel_ratio", ratio(csp, "accel"), "",
               f"the same figure for CSP drives that extrapolate missed periods ({WALLCLOCK_EXTRAPOLATION * 1e3:.0f} "
               f"ms, the stream following the bus clock; {csp['extrapolated']} bridged, {csp['missed']} missed, "
               f"longest stall {csp['max_stall_ms']:.1f} ms; faults: {'; '.join(csp['faults']) or 'none'}), run "
               f"right after the buffered one: a missed period in a jerk phase is what it cannot know"),
        Figure("can_wallclock_held_peak_accel_ratio", ratio(held, "accel"), "",
               "the same figure for drives that hold on a missed period (extrapolation_time 0, the stream pausing "
               "for missed periods: the behaviour before), run right after the other: the reference"),
    ]


def run() -> list[Figure]:
    seconds = _seconds()
    # Before the streams, alone: the probe spins a core at real-time priority.
    figures = machine_figures(float(os.environ.get("PAR4_BENCH_PROBE_SECONDS", "10")))
    for period, label in ((0.002, "500hz"), (0.001, "1khz")):
        # Drives that bridge 20 ms (10 periods at 500 Hz) by extrapolation, as an AX8000 can be set up;
        # can.yaml's default is 0 (a drive not checked holds): the held run below is that case. At 500 Hz
        # the drives run interpolated position mode with setpoints ahead (the wall-clock figure's run; the
        # same SYNC loop), the CSP runs follow it.
        result = bus_process_stream(period, seconds, extrapolation=WALLCLOCK_EXTRAPOLATION,
                                    drive_mode="ip_buffered" if label == "500hz" else "csp")
        reference = stream(period, seconds)
        floor = result["floor"]
        cpu = bench_cpu()
        where = f"all its threads on CPU {cpu}" if cpu >= 0 else "on any CPU"
        note = (f"{seconds:.0f} s of Adept cycles in the bus process (SCHED_FIFO {PROBE_PRIORITY} where permitted, "
                f"{where}), "
                f"4 simulated drives, physics on the wall clock, {result['ticks']} ticks; p50 {result['p50_ms']:.3f} ms, "
                f"{result['stalls']} stalls (max {result['max_stall_ms']:.1f} ms), drive_mode {result['drive_mode']}: "
                f"{result['buffered']} missed periods covered by the drives' input buffers, {result['extrapolated']} "
                f"bridged by the drives' extrapolation ({WALLCLOCK_EXTRAPOLATION * 1e3:.0f} ms), "
                f"trajectory delayed {result['delay_s'] * 1e3:.0f} ms "
                f"by missed periods; faults: {'; '.join(result['faults']) or 'none'}. {result['refused']}{'. ' if result['refused'] else ''}"
                f"Before (master and drives in one process with the caller, as in the node until issue 14): "
                f"{reference['missed']} missed, p99 {reference['p99_ms']:.3f} ms")
        figures.append(Figure(f"can_{label}_p99_late_ms", result["p99_ms"], "ms",
                              "goal <= floor + 0.1; lateness of served SYNC ticks. " + note))
        figures.append(Figure(f"can_{label}_missed", float(result["missed"]), "periods",
                              "goal <= floor + 2; SYNC periods skipped because the loop woke more than a period late "
                              f"(the simulated drives' own thread at most {result['drives_lag_ms']:.1f} ms behind the bus"
                              + (f"; hypervisor steal on its CPU {result['steal_percent']:.1f} % meanwhile"
                                 if result.get("steal_percent") is not None else "") + ")"
                              + (f"; {result['refused']}" if result["refused"] else "")))
        figures.append(Figure(f"can_{label}_inprocess_missed", float(reference["missed"]), "periods",
                              f"the reference layout (one process), same seconds, same priority, run after the "
                              f"bus-process stream; floor then {_floor_text(reference['floor'])}"))
        if floor is not None:
            pinned = f"on the bus process's CPU {floor['cpu']}" if floor["cpu"] >= 0 else "on any CPU"
            figures.append(Figure(f"can_{label}_floor_p99_late_ms", floor["p99_ms"], "ms",
                                  f"C twin of the SYNC schedule (clock_nanosleep to each deadline, "
                                  f"{'SCHED_FIFO ' + str(PROBE_PRIORITY + 1) if floor['fifo'] else 'normal scheduling'} "
                                  f"{pinned}: one above the SYNC thread, so it never waits behind the bus process's own "
                                  f"work, on the SYNC thread's deadlines) beside the bus-process "
                                  f"stream: what this machine allows on that CPU "
                                  f"(the host stalls each virtual CPU on its own); longest lateness {floor['max_ms']:.1f} ms"))
            figures.append(Figure(f"can_{label}_floor_missed", float(floor["missed"]), "periods",
                                  f"the C twin's missed periods beside the stream ({floor['ticks']} ticks), same CPU"))
        if label == "500hz":
            figures.append(Figure("can_node_stall_missed", float(result["stall_missed"]), "periods",
                                  f"goal 0; missed by the bus while the node's process was stopped (SIGSTOP) for "
                                  f"{result['stall_s'] * 1e3:.0f} ms mid-stream, {result['stall_ticks']} SYNCs sent "
                                  f"meanwhile (from the stats read just before and just after)"))
            # Side by side: the same stream to CSP drives that extrapolate, and to drives that hold on a
            # missed period (the stream pausing), as before the extrapolation.
            csp = bus_process_stream(period, seconds, extrapolation=WALLCLOCK_EXTRAPOLATION, twin=False)
            held = bus_process_stream(period, seconds, extrapolation=0.0, twin=False)
            figures.extend(wallclock_figures(result, csp, held, seconds))
    boots = boot_time()
    figures.append(Figure("can_boot_s", float(np.median(boots)), "s",
                          f"median of {len(boots)} boots: NMT reset communication -> 4 drives configured (about 50 "
                          f"SDO transfers each, side by side) and OPERATIONAL, ready for enable; max {max(boots):.3f} s"))
    published, arrived = latency()
    if published:
        figures.append(Figure("can_latency_ms", float(np.median(published) * 1e3), "ms",
                              f"median JointTrajectory publish -> first RPDO through DDS and the node, "
                              f"{len(published)} samples, p95 {np.percentile(published, 95) * 1e3:.2f} ms; "
                              f"bounded below by the wait for the next SYNC tick (mean half a period); bus process "
                              f"SCHED_FIFO {PROBE_PRIORITY} where permitted"))
    if arrived:
        figures.append(Figure("can_latency_arrival_ms", float(np.median(arrived) * 1e3), "ms",
                              f"median node callback -> first RPDO, p95 {np.percentile(arrived, 95) * 1e3:.2f} ms"))
    return figures
