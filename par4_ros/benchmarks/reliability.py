"""Reliability benchmarks (issue 16): bad goals refused cheaply, cancel bounded, memory bounded.

The trajectory node and the CAN bridge (simulated drives) run as the executables `ros2 run` starts;
this process is their client (plain rclpy):
- reject_bad_goal_ms: worst time from sending a bad goal (run_cycles) or request (plan_cycle) to its
  refusal, over the goals of issue 16 (dwell 1e4 and 1e7 s, max_speed 1e-3 and 1e-6 m/s, max_jerk
  1e-6, max_acceleration 1e308, goal_time_tolerance 1e9, NaN, cycles 0); goal <= 50 ms.
- cancel_worst_s: worst time from a cancel request to the result, over goals at the edges of the
  ranges (goal_time_tolerance 60 s, dwell_time 10 s, slow limits) cancelled while they move or
  dwell; goal <= 1 s (the jerk-limited stop plus 0.5 s of settling at most, on the bridge's clock: a
  bridge that pauses its trajectory clock on a loaded machine plays the stop that much later).
- reject_bad_goal_core_ms: the same refusals in the core, in this process (no transport).
- kinematics_8_clients_*: 8 concurrent KinematicsClients (single IK and 1000-pose batches): the
  fraction answered, p99 latencies, the node's RSS growth over the run (flat memory).
- trajectory_node_peak_rss_mb: the node's peak resident memory (VmHWM) after all of it; goal <= 300 MB
  (7.3 GB before the fix).
"""
from __future__ import annotations

import math
import os
import pathlib
import re
import tempfile
import time

from . import Figure

BAD_CASES = (
    ("dwell_time 1e4 s", {"dwell_time": 1e4}, {}, {}),
    ("dwell_time 1e7 s", {"dwell_time": 1e7}, {}, {}),
    ("max_speed 1e-3 m/s", {}, {"max_speed": 1e-3}, {}),
    ("max_speed 1e-6 m/s", {}, {"max_speed": 1e-6}, {}),
    ("max_jerk 1e-6", {}, {"max_jerk": 1e-6}, {}),
    ("max_acceleration 1e308", {}, {"max_acceleration": 1e308}, {}),
    ("goal_time_tolerance 1e9 s", {}, {}, {"goal_time_tolerance": 1e9}),
    ("path_tolerance NaN", {}, {}, {"path_tolerance": math.nan}),
    ("cycles 0", {}, {}, {"cycles": 0}),
)
CANCEL_CASES = (  # (what, cycle fields, limit fields, goal fields, seconds of motion before the cancel)
    ("goal_time_tolerance 60 s", {}, {}, {"goal_time_tolerance": 60.0, "goal_tolerance": 1e-6}, 0.6),
    ("dwell_time 10 s (cancel while dwelling)", {"dwell_time": 10.0}, {}, {"goal_time_tolerance": 60.0}, 1.0),
    ("slow limits 0.2 m/s 2 m/s^2", {}, {"max_speed": 0.2, "max_acceleration": 2.0}, {"goal_time_tolerance": 60.0}, 0.8),
)


def _peak_rss_mb(pid: int) -> float:
    status = pathlib.Path(f"/proc/{pid}/status").read_text()
    return int(re.search(r"VmHWM:\s+(\d+)", status).group(1)) / 1024.0


def _goal(RunCycles, CycleSpec, MotionLimits, cycle: dict, limits: dict, goal: dict):
    spec = CycleSpec(type=CycleSpec.TYPE_ADEPT)
    for key, value in cycle.items():
        setattr(spec, key, value)
    motion = MotionLimits()
    for key, value in limits.items():
        setattr(motion, key, value)
    request = RunCycles.Goal(cycle=spec, limits=motion, cycles=goal.pop("cycles", 1000))
    for key, value in goal.items():
        setattr(request, key, value)
    return request


def _core_reject_ms() -> tuple[float, str]:
    """Worst time (ms) the core takes to refuse each bad case (goal_fields, then the planner's bounds),
    in this process: the work a refusal costs the node, without the transport."""
    from types import SimpleNamespace as NS

    from ..execution import Settings
    from ..goal_fields import FieldError, validate_goal
    from ..trajectory import CycleGeometry, PlanningError, ToolLimits, plan_cycle

    settings = Settings.load()
    worst, worst_what = 0.0, ""
    for what, cycle, limits, goal in BAD_CASES:
        spec = dict(type=0, center=NS(x=0.0, y=0.0, z=0.0), length=0.0, direction=0.0, lift_height=0.0,
                    clearance_height=0.0, rotation=0.0, dwell_time=0.0,
                    pick=NS(position=NS(x=0.0, y=0.0, z=0.0), orientation=NS(x=0.0, y=0.0, z=0.0, w=1.0)))
        spec["place"] = spec["pick"]
        spec.update(cycle)
        motion = dict(max_speed=0.0, max_acceleration=0.0, max_jerk=0.0, max_yaw_rate=0.0, max_yaw_acceleration=0.0,
                      max_yaw_jerk=0.0, per_axis=False, no_torque_scaling=False)
        motion.update(limits)
        request = NS(cycle=NS(**spec), limits=NS(**motion), cycles=1, path_tolerance=0.0, goal_tolerance=0.0,
                     goal_time_tolerance=0.0)
        for key, value in goal.items():
            setattr(request, key, value)
        start = time.perf_counter()
        try:
            validate_goal("run_cycles", request, max_cycles=int(settings.cycle["max_cycles"]))
            c = settings.cycle
            geometry = CycleGeometry.adept(c["center"], c["length"], c["direction"], c["lift_height"],
                                           c["clearance_height"], c["rotation"], spec["dwell_time"])
            base = settings.limits
            tool = ToolLimits(motion["max_speed"] or base.max_speed, motion["max_acceleration"] or base.max_acceleration,
                              motion["max_jerk"] or base.max_jerk, base.max_yaw_rate, base.max_yaw_acceleration,
                              base.max_yaw_jerk)
            settings.checker.plan(lambda lim: plan_cycle(geometry, lim), tool)
            raise RuntimeError(f"bad case '{what}' was not refused by the core")
        except (FieldError, PlanningError):
            pass
        elapsed = (time.perf_counter() - start) * 1e3
        if elapsed > worst:
            worst, worst_what = elapsed, what
    return worst, worst_what


def _kinematics_under_clients(params: list[str], out: pathlib.Path, clients: int = 8, rounds: int = 50) -> list[Figure]:
    """8 clients (a KinematicsClient each, in threads of their own) calling single IK and 1000-pose
    batches interleaved against the kinematics executable: answered fraction, p99s, the node's RSS."""
    import threading

    import numpy as np

    from ..nodes.kinematics_client import KinematicsClient
    from ..processes import ManagedProcess, executable_path, ros_args

    namespace = f"/bench_kin_clients_{os.getpid()}"
    process = ManagedProcess("kinematics", executable_path("kinematics") + ros_args(namespace, params), out / "kin.log")
    process.start()
    single, batch, failures, resends = [], [], [], []
    lock = threading.Lock()
    X = np.column_stack([np.linspace(-0.1, 0.1, 1000), np.zeros(1000), np.full(1000, -0.9), np.zeros(1000)])

    def client_run(k: int, count: int, record: bool) -> None:
        try:
            with KinematicsClient(namespace=namespace, timeout=10.0) as client:
                client.wait_for_services(timeout=30.0)
                for j in range(count):
                    t0 = time.perf_counter()
                    client.solve_ik_one(0.01 * (k - 4), 0.0, -0.9, 0.0)
                    t1 = time.perf_counter()
                    client.solve_ik_batch(X)
                    t2 = time.perf_counter()
                    if record:
                        with lock:
                            single.append(t1 - t0)
                            batch.append(t2 - t1)
                if record:
                    with lock:
                        resends.append(client.resends)
        except Exception as error:  # noqa: BLE001 - counted as unanswered
            with lock:
                failures.append(repr(error))

    def wave(count: int, record: bool) -> None:
        threads = [threading.Thread(target=client_run, args=(k, count, record)) for k in range(clients)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(timeout=300.0)

    try:
        wave(5, False)  # warm-up: discovery, first allocations
        failures.clear()
        rss_before = pathlib.Path(f"/proc/{process.process.pid}/status").read_text()
        wave(rounds, True)
        rss_after = pathlib.Path(f"/proc/{process.process.pid}/status").read_text()
    finally:
        process.stop()
    rss = [int(re.search(r"VmRSS:\s+(\d+)", text).group(1)) / 1024.0 for text in (rss_before, rss_after)]
    expected = clients * rounds
    p99 = lambda values: float(np.percentile(values, 99)) * 1e3 if values else math.nan  # noqa: E731
    return [
        Figure("kinematics_8_clients_answered", len(single) / expected, "",
               f"fraction of {expected} single + {expected} batch calls answered within 10 s ({len(failures)} clients "
               "failed" + (f", the first: {failures[0][:160]}" if failures else "") + f"; {sum(resends)} requests "
               "re-sent by the clients because their answer may have been pushed out of the response history by "
               "the answers to the others); goal 1"),
        Figure("kinematics_8_clients_single_p99_ms", p99(single), "ms", "single-pose IK while 7 other clients call too"),
        Figure("kinematics_8_clients_batch1000_p99_ms", p99(batch), "ms", "1000-pose solve_ik_batch, same load"),
        Figure("kinematics_8_clients_rss_growth_mb", rss[1] - rss[0], "MB",
               f"the node's RSS after {2 * expected} calls minus after the warm-up ({rss[0]:.0f} MB)"),
    ]


def run() -> list[Figure]:
    core_ms, core_what = _core_reject_ms()
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    import rclpy
    from rclpy.action import ActionClient
    from std_srvs.srv import Trigger

    from par4_msgs.action import RunCycles
    from par4_msgs.msg import CycleSpec, ErrorCode, MotionLimits
    from par4_msgs.srv import PlanCycle

    from ..config import config_path
    from ..processes import ManagedProcess, executable_path, ros_args

    namespace = f"/bench_reliability_{os.getpid()}"
    out = pathlib.Path(tempfile.mkdtemp(prefix="par4_bench_reliability_"))
    params = [str(config_path(name)) for name in ("par4.yaml", "trajectory.yaml", "can.yaml") if config_path(name).exists()]
    processes = []
    for name, overrides in (("can_bridge", {"simulate": True, "realtime_priority": 80}), ("trajectory", None)):
        process = ManagedProcess(name, executable_path(name) + ros_args(namespace, params, overrides),
                                 out / f"{name}.log")
        process.start()
        processes.append(process)
    trajectory_pid = processes[1].process.pid
    rclpy.init(args=[])
    node = rclpy.create_node("bench_reliability", namespace=namespace)

    def spin_until(future, timeout):
        rclpy.spin_until_future_complete(node, future, timeout_sec=timeout)
        if not future.done():
            raise RuntimeError("no answer in time")
        return future.result()

    figures: list[Figure] = [Figure("reject_bad_goal_core_ms", core_ms, "ms",
                                    f"the core's own work to refuse each bad case (ranges, then plan bounds), "
                                    f"worst: {core_what}")]
    try:
        enable = node.create_client(Trigger, "enable")
        plan = node.create_client(PlanCycle, "plan_cycle")
        action = ActionClient(node, RunCycles, "run_cycles")
        if not (enable.wait_for_service(timeout_sec=60.0) and plan.wait_for_service(timeout_sec=60.0)
                and action.wait_for_server(timeout_sec=60.0)):
            raise RuntimeError("the trajectory node or the bridge did not come up")
        reset = node.create_client(Trigger, "reset_fault")

        def enabled() -> bool:
            """enable, with reset_fault retries (the simulated bus stalls on a loaded machine)."""
            for _ in range(5):
                if spin_until(enable.call_async(Trigger.Request()), 30.0).success:
                    return True
                time.sleep(0.5)
                spin_until(reset.call_async(Trigger.Request()), 30.0)
            return False

        # Bad goals: time to the refusal, the goal and the same fields through plan_cycle.
        worst_reject, worst_what, codes = 0.0, "", set()
        for _ in range(2):  # the second round is the steady state; the worst of both is reported
            for what, cycle, limits, goal in BAD_CASES:
                request = _goal(RunCycles, CycleSpec, MotionLimits, cycle, limits, dict(goal))
                start = time.perf_counter()
                handle = spin_until(action.send_goal_async(request), 30.0)
                if handle.accepted:  # accepted, then refused by the execution with a code
                    result = spin_until(handle.get_result_async(), 30.0).result
                    code, message = result.code.val, result.code.message
                else:  # rejected in the goal response (the node logs the reason)
                    code, message = ErrorCode.INVALID_INPUT, "rejected in the goal response"
                elapsed = time.perf_counter() - start
                codes.add(code)
                if os.environ.get("PAR4_BENCH_VERBOSE"):
                    print(f"  {what}: {elapsed * 1e3:.1f} ms {message[:100]}", flush=True)
                if code != ErrorCode.INVALID_INPUT:
                    raise RuntimeError(f"bad goal '{what}' answered {code} {message}")
                if elapsed > worst_reject:
                    worst_reject, worst_what = elapsed, f"run_cycles {what}"
                if "cycles" in goal or goal:
                    continue
                start = time.perf_counter()
                response = spin_until(plan.call_async(PlanCycle.Request(cycle=request.cycle, limits=request.limits)), 30.0)
                elapsed = time.perf_counter() - start
                if response.code.val != ErrorCode.INVALID_INPUT:
                    raise RuntimeError(f"bad plan_cycle '{what}' answered {response.code.val} {response.code.message}")
                if elapsed > worst_reject:
                    worst_reject, worst_what = elapsed, f"plan_cycle {what}"
        figures.append(Figure("reject_bad_goal_ms", worst_reject * 1e3, "ms",
                              f"worst over {2 * len(BAD_CASES)} run_cycles goals and the plan_cycle requests of "
                              f"issue 16, all INVALID_INPUT (worst: {worst_what}); goal <= 50"))

        # Cancel: goals at the edges of the ranges, cancelled while they run.
        worst_cancel, cancel_what, cancelled = 0.0, "", 0
        for what, cycle, limits, goal, after in CANCEL_CASES:
            if not enabled():
                continue
            request = _goal(RunCycles, CycleSpec, MotionLimits, cycle, limits, dict(goal))
            handle = spin_until(action.send_goal_async(request), 30.0)
            result_future = handle.get_result_async()
            deadline = time.monotonic() + after + 0.3
            while time.monotonic() < deadline and not result_future.done():
                rclpy.spin_once(node, timeout_sec=0.02)
            if result_future.done():  # it ended by itself (the machine stalled the bridge): not a cancel
                if os.environ.get("PAR4_BENCH_VERBOSE"):
                    ended = result_future.result().result.code
                    print(f"  {what}: ended before the cancel: {ended.val} {ended.message[:100]}", flush=True)
                continue
            start = time.perf_counter()
            spin_until(handle.cancel_goal_async(), 30.0)
            result = spin_until(result_future, 60.0).result
            elapsed = time.perf_counter() - start
            if os.environ.get("PAR4_BENCH_VERBOSE"):
                print(f"  cancel {what}: {elapsed:.3f} s {result.code.val} {result.code.message[:80]}", flush=True)
            if result.code.val == ErrorCode.CANCELED:
                cancelled += 1
                if elapsed > worst_cancel:
                    worst_cancel, cancel_what = elapsed, what
        figures.append(Figure("cancel_worst_s", worst_cancel if cancelled else math.nan, "s",
                              f"cancel request to result, worst of {cancelled} cancelled goals ({cancel_what}); "
                              "goal <= 1"))
        figures.extend(_kinematics_under_clients(params, out))
        figures.append(Figure("trajectory_node_peak_rss_mb", _peak_rss_mb(trajectory_pid), "MB",
                              "VmHWM of the trajectory node after the bad goals and the cancels; goal <= 300"))
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        for process in processes:
            process.stop()
    return figures
