"""The whole simulated Par4 end to end: the README's main command as separate processes.

par4_sim starts kinematics, trajectory, can_bridge (simulated drives) and cycle_recorder (the same
executables `ros2 run` starts), runs Adept cycles through the run_cycles action, stops everything and
analyses the bag. These tests check what a user would: every process came up and ended cleanly, the
cycles ran, the bag holds every topic with plausible counts, and the analysis agrees with the plan.
"""
import math
import os
import pathlib
import re
import signal
import subprocess
import time

import pytest

from par4_ros.bag.reader import BagReader
from par4_ros.processes import executable_path

# Eight or four Python processes with a 500 Hz loop share two cores here: a run can still trip over a
# scheduling stall of the machine, so a failed end-to-end run is tried again (twice at most).
pytestmark = pytest.mark.flaky(reruns=2)

TOPICS = ("joint_states", "playback_time", "joint_trajectory", "joint_trajectory_results", "reference_pose",
          "tcp_pose", "drive_states", "cycle_events", "cycle_metrics", "robot_description", "robot_markers",
          "scene_markers")


def run_sim(out: pathlib.Path, cycles: int, namespace: str = "", extra=(), env=None, sigint_ignored=False):
    """sigint_ignored: started with SIGINT ignored, as a background job of a script without job control is."""
    command = executable_path("par4_sim") + ["--cycles", str(cycles), "--out", str(out)] + list(extra)
    if namespace:
        command += ["--namespace", namespace]
    ignore = (lambda: signal.signal(signal.SIGINT, signal.SIG_IGN)) if sigint_ignored else None
    return subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=env or dict(os.environ), start_new_session=True, preexec_fn=ignore)


def finish(process, timeout=150.0):
    try:
        output, _ = process.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        # Its nodes run in sessions of their own: killed with it, or they outlive the test and load
        # the machine for every test after it.
        nodes = subprocess.run(["pgrep", "-P", str(process.pid)], capture_output=True, text=True).stdout.split()
        for group in [process.pid] + [int(pid) for pid in nodes]:
            try:
                os.killpg(group, 9)
            except ProcessLookupError:
                pass
        output, _ = process.communicate()
        pytest.fail(f"par4_sim did not finish in {timeout} s:\n{output}")
    return process.returncode, output


def bag_messages(bag: pathlib.Path):
    with BagReader(bag) as reader:
        return reader.read()


def topic(messages, namespace, name):
    return messages.get(f"/{namespace}/{name}" if namespace else f"/{name}", [])


def check_isolation(messages: dict, namespace: str) -> None:
    """Nothing of another stack in this stack's bag: no topic outside its namespace, and every tcp_pose
    computed from one of this stack's own joint states (another stack's SYNCs come at other instants)."""
    other = [name for name in messages if namespace and not name.startswith(f"/{namespace}/")
             and name != "/diagnostics"]
    assert not other, f"topics of another stack in this bag: {other}"
    ns_stamp = {m.message.header.stamp.sec * 1_000_000_000 + m.message.header.stamp.nanosec
                for m in topic(messages, namespace, "joint_states")}
    poses = [m.message.header.stamp.sec * 1_000_000_000 + m.message.header.stamp.nanosec
             for m in topic(messages, namespace, "tcp_pose")]
    window = [stamp for stamp in poses if ns_stamp and min(ns_stamp) <= stamp <= max(ns_stamp)]
    assert len(window) > 0.5 * len(poses) > 0
    assert set(window) <= ns_stamp and len(window) == len(set(window))


def load_symptom(out: pathlib.Path, output: str) -> str:
    """Why a run that failed says more about this machine's load than about the stack ('' if nothing
    does): its bridge missed SYNC periods, or its recorder lost joint_states for a long stretch."""
    log = out / "logs" / "can_bridge.log"
    text = log.read_text(errors="replace") if log.exists() else ""
    summary = re.search(r"SYNC summary: (\d+) ticks, (\d+) missed periods", text)
    if summary and int(summary.group(2)) > 0.01 * int(summary.group(1)):
        return f"its bridge missed {summary.group(2)} of {summary.group(1)} SYNC periods"
    late = [int(ms) for ms in re.findall(r"late: started now, (\d+) ms after its start time", text)]
    # one that came so late that it had ended already (refused, TIMED_OUT; the next one then starts
    # elsewhere than the robot stands)
    late += [round(float(s) * 1e3) for s in re.findall(r"rejected \(TIMED_OUT\): trajectory ended [0-9.]+ s before "
                                                       r"it arrived \(its start ([0-9.]+) s ago", text)]
    if late and max(late) > 250:
        return f"a trajectory reached its bridge {max(late)} ms after its start time (the nodes fell behind)"
    gap = re.search(r"joint_states missing for ([0-9.]+) s", output)
    if gap and float(gap.group(1)) > 0.2:
        return f"joint_states missing for {gap.group(1)} s in its bag"
    return ""


def check_run(out: pathlib.Path, output: str, code: int, cycles: int, namespace: str = ""):
    assert code == 0, output
    assert "result: SUCCESS" in output, output
    assert "ended uncleanly" not in output, output
    messages = bag_messages(out / "bag")
    for name in TOPICS:
        assert topic(messages, namespace, name), f"{name} missing from the bag: {sorted(messages)}"
    check_isolation(messages, namespace)
    # The bridge answered the trajectories it played, each by its stamp (the first one may reach the bridge
    # before the recorder's reader of the answers matched)
    stamp_of = lambda m: (m.message.header.stamp.sec, m.message.header.stamp.nanosec)  # noqa: E731
    sent = {stamp_of(m) for m in topic(messages, namespace, "joint_trajectory") if m.message.points}
    answers = [m.message for m in topic(messages, namespace, "joint_trajectory_results") if m.message.points]
    assert all(a.error_code.val == 1 for a in answers), [a.error_code.message for a in answers]
    answered = {(a.header.stamp.sec, a.header.stamp.nanosec) for a in answers}
    assert answered <= sent and len(answered) >= len(sent) - 1, (sorted(answered), sorted(sent))
    events = [m.message for m in topic(messages, namespace, "cycle_events")]
    kinds = [e.event for e in events]
    assert kinds.count(1) == cycles and kinds.count(2) == cycles, kinds  # CYCLE_START, CYCLE_END
    assert kinds[0] == 0 and kinds[-1] == 3, kinds                       # RUN_START ... RUN_END
    metrics = [m.message for m in topic(messages, namespace, "cycle_metrics")]
    assert [m.cycle_index for m in metrics] == list(range(cycles))
    joint_states = topic(messages, namespace, "joint_states")
    stamps = [m.message.header.stamp.sec + m.message.header.stamp.nanosec * 1e-9 for m in joint_states]
    span = stamps[-1] - stamps[0]
    planned = metrics[0].planned_cycle_time
    assert span > cycles * planned
    # The bridge publishes joint_states at its configured rate (200 Hz) when the drives have answered a
    # newer SYNC: stalls of this machine skip some, never repeat one. Each is stamped with its SYNC's
    # time, so the stamps strictly increase (a second publisher on this topic would interleave).
    assert 0.25 * 200 * span < len(joint_states) < 1.1 * 200 * span + 10
    assert all(later > earlier for earlier, later in zip(stamps, stamps[1:]))
    return metrics


def test_main_command_runs_cycles_records_and_analyses(tmp_path):
    cycles = 3
    process = run_sim(tmp_path / "run", cycles)
    code, output = finish(process)
    metrics = check_run(tmp_path / "run", output, code, cycles)
    planned = metrics[0].planned_cycle_time
    assert 0.25 < planned < 0.35, planned  # the paper's fast limits: 0.28 s measured on the prototype
    # The analysis of the bag finds the same cycles, and times that match the plan.
    csv = (tmp_path / "run" / "analysis" / "cycles.csv").read_text().splitlines()
    header, rows = csv[0].split(","), [line.split(",") for line in csv[1:]]
    assert len(rows) == cycles
    column = {name: k for k, name in enumerate(header)}
    for row in rows:
        assert math.isclose(float(row[column["planned_cycle_time"]]), planned, rel_tol=1e-6)
    # and each row carries the trajectory node's own cycle time of that cycle (cycle_metrics, which
    # come at the goal's end, after the first cycles were measured)
    assert [float(row[column["reported_cycle_time"]]) for row in rows] == \
        pytest.approx([m.cycle_time for m in metrics], abs=1e-9)
    for name in ("overview.png", "cycle_first.png", "cycle_last.png"):   # par4-analyze's plots of a selection
        assert (tmp_path / "run" / "analysis" / name).stat().st_size > 10_000
    for metric in metrics:
        assert metric.max_tracking_error < 0.05  # the path tolerance held (else the run would abort)


@pytest.mark.flaky(reruns=0)  # two whole stacks: a rerun costs 40 s of CI; a load failure skips itself
def test_two_stacks_in_two_namespaces_do_not_cross_talk(tmp_path):
    env = dict(os.environ)
    # Slower limits and a 250 Hz bus: twelve processes share two cores here (each bus process takes most
    # of a core at 500 Hz); the test is about names, not speed.
    slow = ["--speed", "1.0", "--acceleration", "20", "--sync-period", "0.004"]
    first = run_sim(tmp_path / "r1", 1, "r1", slow, env)
    second = run_sim(tmp_path / "r2", 2, "r2", slow, env)
    runs = [(tmp_path / "r1", *finish(first, 240.0), 1, "r1"), (tmp_path / "r2", *finish(second, 240.0), 2, "r2")]
    # What this test is about holds whatever the machine's load: each bag holds its own stack alone.
    for out, code, output, _, namespace in runs:
        assert "Traceback" not in output, output
        check_isolation(bag_messages(out / "bag"), namespace)
    # Twelve processes on two cores: a run that failed because the machine could not keep up says so
    # and is not judged (a failure for any other reason fails the test).
    loaded = [f"{namespace}: {why}" for out, code, output, _, namespace in runs
              if code != 0 and (why := load_symptom(out, output))]
    if loaded:
        pytest.skip("machine too loaded for two stacks at once: " + "; ".join(loaded))
    for out, code, output, cycles, namespace in runs:
        check_run(out, output, code, cycles, namespace)


def test_interrupting_the_main_command_stops_every_process(tmp_path):
    # Started with SIGINT ignored (`par4_sim &` in a script): it must stop on SIGINT all the same.
    process = run_sim(tmp_path / "run", 50, sigint_ignored=True)
    deadline = time.monotonic() + 60.0
    log_dir = tmp_path / "run" / "logs"
    # Interrupt once the cycles run (the trajectory node has sent a trajectory to the bridge).
    while time.monotonic() < deadline:
        log = log_dir / "can_bridge.log"
        if log.exists() and "all drives OPERATION_ENABLED" in log.read_text(errors="replace"):
            break
        time.sleep(0.2)
    time.sleep(1.0)
    os.killpg(process.pid, 2)  # Ctrl-C reaches the whole foreground process group
    code, output = finish(process, 60.0)
    assert "interrupted" in output, output
    assert "ended uncleanly" not in output, output
    leftovers = subprocess.run(["pgrep", "-f", str(tmp_path)], capture_output=True, text=True).stdout.split()
    assert not [pid for pid in leftovers if int(pid) != os.getpid()], leftovers
    with BagReader(tmp_path / "run" / "bag") as reader:  # the recorder closed its bag on the way out
        assert reader.read(["/joint_states"])["/joint_states"]
