"""make soak: Adept cycles for a long time (default 30 min) with the RSS and CPU of every node sampled.

Starts the stack as par4_sim does (kinematics, trajectory, can_bridge with simulated drives,
cycle_recorder: separate processes), sends run_cycles goals of --batch cycles one after the other
until the time is up (a failed goal: reset_fault, enable, the next), samples each node process's
resident memory (VmRSS) and CPU time (utime + stime) from /proc every --period s, analyses the bag,
and prints one `name: value unit` line per figure, as par4_bench does:
  soak_<node>_rss_start_mb / _rss_end_mb / _rss_max_mb
  soak_<node>_rss_growth_mb_per_h   least-squares slope after the first --warmup s (allocator warm-up)
  soak_<node>_cpu_percent           of one core, over the run
  soak_goals / soak_goals_succeeded / soak_cycles / soak_cycles_measured / soak_bag_analysable
  soak_bag_files                    storage files of the split bag
The recorder splits its bag every --max-bag-duration s (default 300: several files in a soak; the
recorder's own default, 3600 s, would not split one of 30 minutes), which is what keeps its memory
flat; --compare-unsplit runs a second recorder (cycle_recorder_unsplit, bag_unsplit, no split) on the
same topics beside it, so the two memories are compared in the same run.
--replay BAG: no stack, only the recorder(s), fed BAG's messages (a soak's bag) at their recorded
rates by one publisher: the recorder's side of a soak at a fraction of the machine (no SCHED_FIFO
bus process, no planner), for a machine that others share.
The samples go to OUT/soak.json, each goal's outcome to OUT/goals.log.
Not part of CI (it takes the time it is asked for); `make soak SOAK_MINUTES=5` runs a shorter one.
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import re
import signal
import subprocess
import sys
import time

TICKS = os.sysconf("SC_CLK_TCK")


def sample(pid: int) -> tuple[float, float] | None:
    """(RSS in MB, CPU seconds) of one process, None once it has gone."""
    try:
        status = pathlib.Path(f"/proc/{pid}/status").read_text()
        stat = pathlib.Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    rss = re.search(r"VmRSS:\s+(\d+)", status)
    if rss is None:  # a process that has ended and not been reaped yet (a zombie) has no memory
        return None
    rss_kb = int(rss.group(1))
    fields = stat.rsplit(")", 1)[1].split()
    cpu = (int(fields[11]) + int(fields[12])) / TICKS
    return rss_kb / 1024.0, cpu


def slope_per_hour(t: list[float], y: list[float]) -> float:
    n = len(t)
    if n < 2:
        return float("nan")
    mt, my = sum(t) / n, sum(y) / n
    var = sum((a - mt) ** 2 for a in t)
    return 3600.0 * sum((a - mt) * (b - my) for a, b in zip(t, y)) / var if var > 0 else float("nan")


def operate(args, deadline: float, log) -> dict:
    """Repeated run_cycles goals of --batch cycles on one long-lived stack until the deadline; a goal
    that fails (a loaded machine stalls the bridge) is followed by reset_fault + enable and the next."""
    import rclpy
    from rclpy.action import ActionClient
    from std_srvs.srv import Trigger

    from par4_msgs.action import RunCycles
    from par4_msgs.msg import CycleSpec, MotionLimits

    rclpy.init(args=[])
    node = rclpy.create_node("par4_soak")
    counts = {"goals": 0, "succeeded": 0, "cycles": 0, "measured": 0, "codes": {}}

    def call(name):
        client = node.create_client(Trigger, name)
        client.wait_for_service(timeout_sec=30.0)
        future = client.call_async(Trigger.Request())
        rclpy.spin_until_future_complete(node, future, timeout_sec=30.0)
        node.destroy_client(client)
        return future.result()

    try:
        action = ActionClient(node, RunCycles, "run_cycles")
        if not action.wait_for_server(timeout_sec=60.0):
            raise RuntimeError("run_cycles not available")
        time.sleep(2.0)  # the recorder subscribes
        while time.monotonic() < deadline:
            answer = call("enable")
            if answer is None or not answer.success:
                call("reset_fault")
                time.sleep(1.0)
                continue
            goal = RunCycles.Goal(cycle=CycleSpec(type=CycleSpec.TYPE_ADEPT, clearance_height=0.005),
                                  limits=MotionLimits(max_speed=3.8, max_acceleration=130.0), cycles=args.batch)
            send = action.send_goal_async(goal)
            rclpy.spin_until_future_complete(node, send, timeout_sec=30.0)
            handle = send.result()
            if handle is None or not handle.accepted:
                continue
            result_future = handle.get_result_async()
            rclpy.spin_until_future_complete(node, result_future, timeout_sec=30.0 + 2.0 * args.batch)
            if not result_future.done():
                raise RuntimeError("a run_cycles goal did not finish in time")
            result = result_future.result().result
            counts["goals"] += 1
            counts["cycles"] += len(result.cycle_times)
            counts["measured"] += sum(1 for t in result.cycle_times if t == t)
            code = int(result.code.val)
            counts["codes"][code] = counts["codes"].get(code, 0) + 1
            counts["succeeded"] += code == 1
            print(f"goal {counts['goals']}: code {code} {result.code.message[:120]}; "
                  f"{len(result.cycle_times)} cycles", file=log, flush=True)
            if code != 1:
                call("reset_fault")
    except KeyboardInterrupt:  # Ctrl-C: the soak ends early with the goals counted so far
        counts["interrupted"] = 1
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return counts


def replay(bag_path: pathlib.Path, deadline: float, log) -> dict:
    """Publish a bag's messages (raw CDR) on their topics at their recorded rates, from its start,
    again from the start if it ends before the deadline."""
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    from par4_ros.bag import BagReader
    from par4_ros.nodes.cycle_recorder_node import message_class

    rclpy.init(args=[])
    node = rclpy.create_node("par4_soak_replay")
    publishers, counts = {}, {"sent": 0, "passes": 0}
    try:
        for (topic, type_name) in _bag_topics(bag_path):
            publishers[topic] = node.create_publisher(message_class(type_name), topic,
                                                      QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE))
        time.sleep(3.0)   # the recorders match the publishers
        while time.monotonic() < deadline:
            counts["passes"] += 1
            with BagReader(bag_path) as bag:
                start, first = time.monotonic(), None
                for batch in bag.batches():
                    for i in range(len(batch)):
                        log_time = int(batch.log_time_ns[i])
                        first = log_time if first is None else first
                        delay = start + (log_time - first) / 1e9 - time.monotonic()
                        if delay > 0.002:
                            time.sleep(delay)
                        publishers[batch.channels[int(batch.channel[i])][0]].publish(bytes(batch.raw(i)))
                        counts["sent"] += 1
                    if time.monotonic() >= deadline:
                        break
            print(f"replay pass {counts['passes']}: {counts['sent']} messages so far", file=log, flush=True)
    except KeyboardInterrupt:
        counts["interrupted"] = 1
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return counts


def _bag_topics(bag_path: pathlib.Path) -> list[tuple[str, str]]:
    from par4_ros.bag import BagReader

    with BagReader(bag_path) as bag:
        return [(topic.name, topic.type_name) for topic in bag.topics()]


def _recorder(name: str, bag: pathlib.Path, max_bag_duration: int, logs: pathlib.Path):
    from par4_ros.config import config_path
    from par4_ros.processes import ManagedProcess, executable_path, ros_args

    return ManagedProcess(name, executable_path("cycle_recorder") + ros_args(
        "", [str(config_path("recorder.yaml"))], {"output": str(bag), "max_bag_duration": max_bag_duration})
        + ["-r", f"__node:={name}"], logs / f"{name}.log")


def _bag_messages(bag: pathlib.Path) -> int:
    import yaml

    try:
        return int(yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]["message_count"])
    except (OSError, KeyError, TypeError, ValueError):
        return -1


def memory_figures(directory: pathlib.Path, warmup: float) -> dict:
    """Growth per hour, after the warm-up, of what each node's memory probe saw: Python's blocks (our
    objects), glibc's bytes in use (C code's allocations) and glibc's free bytes (kept by the allocator)."""
    figures = {}
    for path in sorted(directory.glob("*.jsonl")):
        rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
        if len(rows) < 2:
            continue
        t0 = rows[0]["time"]
        late = [r for r in rows if r["time"] - t0 >= warmup] or rows
        t = [r["time"] - t0 for r in late]
        name = path.stem
        blocks = [r["python_blocks"] for r in late]
        figures[f"soak_{name}_python_blocks_growth_per_h"] = (slope_per_hour(t, blocks), "")
        figures[f"soak_{name}_python_blocks_late_span"] = (max(blocks) - min(blocks), "")   # a split's sawtooth
        for field in ("malloc_in_use_mb", "malloc_free_mb"):
            if late[0][field] is not None:
                figures[f"soak_{name}_{field[:-3]}_growth_mb_per_h"] = (
                    slope_per_hour(t, [r[field] for r in late]), "MB/h")
    return figures


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="soak", description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=30.0)
    parser.add_argument("--period", type=float, default=10.0, help="s between samples")
    parser.add_argument("--warmup", type=float, default=120.0, help="s left out of the growth fit")
    parser.add_argument("--batch", type=int, default=300, help="cycles per run_cycles goal")
    parser.add_argument("--memory-period", type=float, default=60.0,
                        help="s between the nodes' own memory samples (memory_probe)")
    parser.add_argument("--max-bag-duration", type=int, default=300,
                        help="s per storage file of the recorder's bag (0: no split)")
    parser.add_argument("--compare-unsplit", action="store_true",
                        help="a second recorder without splitting beside the first (memory side by side)")
    parser.add_argument("--replay", default=None, metavar="BAG",
                        help="only the recorder(s), fed this bag's messages at their rates (no stack)")
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    import threading

    from par4_ros.sim import start_stack, stop_stack

    out = pathlib.Path(args.out or f"out/soak-{time.strftime('%Y%m%d-%H%M%S')}").resolve()
    out.mkdir(parents=True, exist_ok=True)
    print(f"soak: {args.minutes:g} min of run_cycles goals ({args.batch} Adept cycles each) on one stack, "
          f"RSS/CPU sampled every {args.period:g} s; logs in {out}", flush=True)
    # Each node writes where its memory goes (Python objects, glibc in use, glibc free) every minute:
    # par4_ros/memory_probe.py, turned on through the environment the nodes inherit.
    os.environ["PAR4_MEMORY_PROBE"] = str(out / "memory")
    os.environ["PAR4_MEMORY_PROBE_PERIOD"] = str(args.memory_period)
    if args.replay:
        processes = [_recorder("cycle_recorder", out / "bag", args.max_bag_duration, out / "logs")]
        processes[0].start()
    else:
        processes = start_stack(out, "", recorder={"max_bag_duration": args.max_bag_duration})
    unsplit = None
    if args.compare_unsplit:
        unsplit = _recorder("cycle_recorder_unsplit", out / "bag_unsplit", 0, out / "logs")
        unsplit.start()
    pids = {p.name: p.process.pid for p in processes + ([unsplit] if unsplit else [])}
    samples: dict[str, list[tuple[float, float, float]]] = {name: [] for name in pids}  # every node par4_sim starts
    t0 = time.monotonic()
    done = threading.Event()

    def sampler():
        while not done.is_set():
            now = time.monotonic() - t0
            for name, pid in pids.items():
                value = sample(pid)
                if value is not None:
                    samples[name].append((now, *value))
            done.wait(args.period)

    thread = threading.Thread(target=sampler, daemon=True)
    thread.start()
    counts, error = {}, ""
    try:
        with open(out / "goals.log", "w") as log:
            if args.replay:
                counts = replay(pathlib.Path(args.replay).resolve(), t0 + args.minutes * 60.0, log)
            else:
                counts = operate(args, t0 + args.minutes * 60.0, log)
    except (Exception, KeyboardInterrupt) as exc:  # reported with the figures (Ctrl-C: a soak ended early)
        error = repr(exc)
    finally:
        done.set()
        thread.join()
        exits = ({unsplit.name: unsplit.stop(signal.SIGINT, timeout=10.0)} if unsplit else {})
        exits.update(stop_stack(processes))
    elapsed = time.monotonic() - t0
    analysis = subprocess.run(["par4-analyze", str(out / "bag"), "--out", str(out / "analysis")],
                              capture_output=True, text=True)
    print(analysis.stdout[-3000:] + analysis.stderr[-1000:])
    bag_files = len(list((out / "bag").glob("*.mcap")))
    (out / "soak.json").write_text(json.dumps({"elapsed_s": elapsed, "counts": counts, "error": error,
                                               "exits": exits, "samples": samples}))
    figures = {"soak_minutes": (elapsed / 60.0, "min"), "soak_goals": (counts.get("goals", 0), ""),
               "soak_goals_succeeded": (counts.get("succeeded", 0), ""),
               "soak_cycles": (counts.get("cycles", 0), ""), "soak_cycles_measured": (counts.get("measured", 0), ""),
               "soak_bag_analysable": (int(analysis.returncode == 0), ""), "soak_bag_files": (bag_files, ""),
               "soak_bag_messages": (_bag_messages(out / "bag"), "")}
    if args.replay:
        figures["soak_replayed_messages"] = (counts.get("sent", 0), "")
    if unsplit is not None:   # the same recording in one file: analysed alike
        other = subprocess.run(["par4-analyze", str(out / "bag_unsplit"), "--out", str(out / "analysis_unsplit")],
                               capture_output=True, text=True)
        figures["soak_bag_unsplit_analysable"] = (int(other.returncode == 0), "")
        figures["soak_bag_unsplit_files"] = (len(list((out / "bag_unsplit").glob("*.mcap"))), "")
        figures["soak_bag_unsplit_messages"] = (_bag_messages(out / "bag_unsplit"), "")
    for name in samples:
        rows = samples[name]
        if not rows:
            continue
        late = [r for r in rows if r[0] >= args.warmup] or rows
        figures[f"soak_{name}_rss_start_mb"] = (rows[0][1], "MB")
        figures[f"soak_{name}_rss_end_mb"] = (rows[-1][1], "MB")
        figures[f"soak_{name}_rss_max_mb"] = (max(r[1] for r in rows), "MB")
        figures[f"soak_{name}_rss_growth_mb_per_h"] = (slope_per_hour([r[0] for r in late], [r[1] for r in late]),
                                                       "MB/h")
        span = rows[-1][0] - rows[0][0]
        figures[f"soak_{name}_cpu_percent"] = (100.0 * (rows[-1][2] - rows[0][2]) / span if span > 0 else 0.0, "%")
    figures.update(memory_figures(out / "memory", args.warmup))
    for name, (value, unit) in figures.items():
        print(f"{name}: {value:.4g} {unit}".rstrip())
    print(f"soak: goal codes {counts.get('codes')}, exits {exits}{'; error ' + error if error else ''}")
    (out / "soak_figures.json").write_text(json.dumps({k: v[0] for k, v in figures.items()}, indent=1))
    return 0 if not error and analysis.returncode == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
