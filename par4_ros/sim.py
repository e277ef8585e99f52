"""par4_sim: the whole simulated Par4 as separate processes, running Adept cycles, with a report.

Starts kinematics, trajectory, can_bridge (simulated CiA 402 drives on a virtual CAN bus) and
cycle_recorder as the same executables `ros2 run` starts, enables the drives, runs N Adept cycles at
the paper's fast limits, stops everything cleanly, and prints the cycle analysis of the bag.
"""
from __future__ import annotations

import argparse
import datetime
import math
import os
import pathlib
import signal
import subprocess
import sys
import time

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

from .codes import Code  # noqa: E402
from .config import config_path, load_parameters  # noqa: E402
from .processes import ManagedProcess, executable_path, ros_args  # noqa: E402

PAPER_FAST_CYCLE_S = 0.28
NODES = ("kinematics", "trajectory", "can_bridge", "cycle_recorder")
RECORDED_ONLY = ("cycle_events", "cycle_metrics", "playback_time")  # topics only the recorder subscribes
CONFIG_FILES = ("par4.yaml", "trajectory.yaml", "can.yaml", "recorder.yaml")


def parse_args(argv):
    parser = argparse.ArgumentParser(prog="par4_sim", description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", type=int, default=10, help="Adept cycles to run (default 10)")
    parser.add_argument("--speed", type=float, default=3.8, help="tool-point speed limit, m/s (paper: 3.8)")
    parser.add_argument("--acceleration", type=float, default=130.0,
                        help="tool-point acceleration limit, m/s^2 (paper: 130 = 13 G)")
    parser.add_argument("--clearance", type=float, default=0.005,
                        help="corner-rounding clearance above the end points, m (default 5 mm, as adept_fast_cycle_s)")
    parser.add_argument("--namespace", default="", help="namespace of the stack")
    parser.add_argument("--out", default=None, help="output directory (default out/sim-<time>)")
    parser.add_argument("--timeout", type=float, default=60.0, help="seconds to wait for each step")
    args = parser.parse_args(argv)
    if args.cycles < 1:
        parser.error("--cycles must be at least 1")
    if not (args.speed > 0 and args.acceleration > 0):
        parser.error("--speed and --acceleration must be positive")
    if not 0 < args.clearance <= 0.025:
        parser.error("--clearance must be in (0, 0.025] m (the lift height)")
    return args


def start_stack(out: pathlib.Path, namespace: str) -> list[ManagedProcess]:
    params = [str(config_path(name)) for name in CONFIG_FILES if config_path(name).exists()]
    overrides = {
        # Real-time SYNC: the four node processes share two cores here.
        "can_bridge": {"simulate": True, "realtime_priority": 80},
        "cycle_recorder": {"output": str(out / "bag")},
    }
    processes = []
    for name in NODES:
        command = executable_path(name) + ros_args(namespace, params, overrides.get(name))
        process = ManagedProcess(name, command, out / "logs" / f"{name}.log")
        process.start()
        processes.append(process)
    return processes


def stop_stack(processes: list[ManagedProcess]) -> dict[str, int | None]:
    # The recorder first, so the bag closes while the others still publish nothing new.
    order = sorted(processes, key=lambda p: p.name != "cycle_recorder")
    return {process.name: process.stop(signal.SIGINT, timeout=10.0) for process in order}


def operate(args, namespace: str) -> dict:
    """Drive the stack as a cell controller would: enable, run cycles, disable."""
    import rclpy
    from rclpy.action import ActionClient
    from std_srvs.srv import Trigger

    from par4_msgs.action import RunCycles
    from par4_msgs.msg import CycleSpec, MotionLimits

    from rclpy.signals import SignalHandlerOptions

    # Ctrl-C must reach this code as KeyboardInterrupt with the context still alive, so the goal can
    # be canceled (a jerk-limited stop) before the stack is stopped.
    rclpy.init(args=[], signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node("par4_sim", namespace=namespace or None)
    try:
        def call(client, request, what):
            if not client.wait_for_service(timeout_sec=args.timeout):
                raise RuntimeError(f"{what}: service {client.srv_name} not available")
            future = client.call_async(request)
            rclpy.spin_until_future_complete(node, future, timeout_sec=args.timeout)
            if not future.done():
                raise RuntimeError(f"{what}: no answer in {args.timeout} s")
            return future.result()

        enable = node.create_client(Trigger, "enable")
        disable = node.create_client(Trigger, "disable")
        answer = call(enable, Trigger.Request(), "enable drives")
        print(f"enable drives: {'ok' if answer.success else 'FAILED'} {answer.message}", flush=True)
        if not answer.success:
            raise RuntimeError(f"drives not enabled: {answer.message}")

        action = ActionClient(node, RunCycles, "run_cycles")
        if not action.wait_for_server(timeout_sec=args.timeout):
            raise RuntimeError("run_cycles action server not available")
        # The run's first events are published once: start only when the recorder is listening.
        configured = load_parameters(name="recorder.yaml").get("topics", [])
        recorded = [name for name in RECORDED_ONLY if name in configured]
        deadline = time.monotonic() + args.timeout
        while not all(node.count_subscribers(name) > 0 for name in recorded):
            if time.monotonic() > deadline:
                raise RuntimeError(f"cycle_recorder not subscribed to {', '.join(recorded)}")
            time.sleep(0.05)
        goal = RunCycles.Goal(cycle=CycleSpec(type=CycleSpec.TYPE_ADEPT, clearance_height=args.clearance),
                              limits=MotionLimits(max_speed=args.speed, max_acceleration=args.acceleration),
                              cycles=args.cycles)
        last_cycle = [-1]

        def feedback(message):
            fb = message.feedback
            if fb.cycle_index != last_cycle[0]:
                last_cycle[0] = fb.cycle_index
                print(f"  cycle {fb.cycle_index + 1}/{args.cycles} running, tracking error "
                      f"{fb.tracking_error * 1e3:.2f} mrad", flush=True)

        send = action.send_goal_async(goal, feedback_callback=feedback)
        rclpy.spin_until_future_complete(node, send, timeout_sec=args.timeout)
        handle = send.result()
        if handle is None or not handle.accepted:
            raise RuntimeError("run_cycles goal rejected")
        result_future = handle.get_result_async()
        try:
            rclpy.spin_until_future_complete(node, result_future, timeout_sec=args.timeout + 2.0 * args.cycles)
        except KeyboardInterrupt:
            print("interrupted: canceling the goal (jerk-limited stop)", flush=True)
            cancel = handle.cancel_goal_async()
            rclpy.spin_until_future_complete(node, cancel, timeout_sec=5.0)
            rclpy.spin_until_future_complete(node, result_future, timeout_sec=5.0)
            raise
        if not result_future.done():
            raise RuntimeError("run_cycles did not finish in time")
        result = result_future.result().result
        call(disable, Trigger.Request(), "disable drives")
        return {"code": _code_name(result.code.val), "message": result.code.message,
                "cycle_times": list(result.cycle_times), "planned": result.planned_cycle_time,
                "max_tracking_error": result.max_tracking_error, "time_scaling": result.time_scaling}
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


def _code_name(value: int) -> str:
    try:
        return Code(value).name
    except ValueError:
        return f"code {value}"


def report(outcome: dict, analysis_output: str, out: pathlib.Path) -> None:
    print("\n=== Par4 simulated Adept cycles ===")
    print(f"result: {outcome['code']} {outcome['message']}")
    planned = outcome["planned"]
    print(f"planned cycle time: {planned:.4f} s (paper, 3.8 m/s, 130 m/s^2: {PAPER_FAST_CYCLE_S:.2f} s; "
          f"{(planned / PAPER_FAST_CYCLE_S - 1) * 100:+.1f} %)")
    if outcome["time_scaling"] > 1.0:
        print(f"slowed by {outcome['time_scaling']:.3f} to meet the torque limits")
    times = outcome["cycle_times"]
    finite = [t for t in times if math.isfinite(t)]
    if finite:
        unmeasured = f" ({len(times) - len(finite)} not measurable: gaps in joint_states)" if len(finite) < len(times) else ""
        print(f"measured by the trajectory node: {len(times)} cycles, mean {sum(finite) / len(finite):.4f} s, "
              f"min {min(finite):.4f} s, max {max(finite):.4f} s (wall clock){unmeasured}")
    print(f"max joint tracking error: {outcome['max_tracking_error'] * 1e3:.3f} mrad")
    print(analysis_output.rstrip())
    print(f"outputs: {out}")


def main(argv: list[str] | None = None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    out = pathlib.Path(args.out or f"out/sim-{stamp}").resolve()
    out.mkdir(parents=True, exist_ok=True)
    print(f"par4_sim: starting {', '.join(NODES)} (logs in {out / 'logs'})", flush=True)
    processes = start_stack(out, args.namespace)
    outcome, status = None, 1
    try:
        outcome = operate(args, args.namespace)
        status = 0 if outcome["code"] == "SUCCESS" else 1
    except KeyboardInterrupt:
        print("par4_sim: interrupted", flush=True)
        status = 130
    except RuntimeError as error:
        print(f"par4_sim: {error}", file=sys.stderr, flush=True)
        for process in processes:
            if not process.running():
                print(f"--- {process.name} exited early:\n{process.tail()}", file=sys.stderr)
    finally:
        if outcome is not None:
            time.sleep(1.0)  # let the recorder receive the run's last events and metrics before it stops
        exits = stop_stack(processes)
        unclean = {name: code for name, code in exits.items() if code not in (0, None)}
        if unclean:
            print(f"par4_sim: processes ended uncleanly: {unclean}", file=sys.stderr)
    if outcome is None:
        return status
    time.sleep(0.2)
    analysis = subprocess.run(executable_path("par4-analyze") + [str(out / "bag"), "--out", str(out / "analysis")],
                              capture_output=True, text=True)
    report(outcome, analysis.stdout + (analysis.stderr if analysis.returncode else ""), out)
    return status if analysis.returncode == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
