"""The simulated line end to end: `par4_sim --job conveyor` starts kinematics, trajectory, can_bridge
(simulated drives), cycle_recorder, robot_visualizer and conveyor_sim (belt, camera, gripper) as separate
processes, runs the pick_place action and cancels it once 3 parts are placed, and `par4-analyze`
judges the bag.

Sized for CI's 2 cores: 60 parts/min (a part every second or so: the planner and the camera have little
to do), parts spread 0.1 m across a 0.15 m belt (about a quarter lie off it: skipped with that reason),
at most 6 picks, cancelled after 3 placed. One run, about 15-35 s.

What it asserts, through the real processes:
- every decided part's outcome is in the action's result, with the same status as its pick event in
  the bag; every skipped part has a reason; the parts off the belt are skipped as such;
- every placed pick met its part: from the bag (joint_states through the forward kinematics, via
  par4-analyze) the tool's position error during the grip dwell is <= 0.5 mm (the issue's bound) and
  its speed relative to the part over the dwell (Theil-Sen slope) <= 5 mm/s (not sample to sample:
  the simulated drives settle the descent's last 0.05 mm in the dwell's first ms, and the stamps
  jitter: see the assertion); on the plan the relative speed is <= 5 mm/s; at the grip the tool
  was within 1 mm of the part as the camera saw it (a pick planned off its part fails here), and the
  simulated gripper held a part;
- the gripper was switched by the bus: no gripper_command was refused by the bridge, each placed part
  got one grip then one release, and no command was stamped after the stop's start;
- the cancel stopped the robot: result CANCELED, no drive fault or quick stop, the joints at rest at
  the end.

Picks that met a pause of the bridge after they were planned (drive_states' playback delay changed:
missed SYNC periods, or a trajectory that came late) are not judged on where the tool met the part: a
belt does not pause, so the tool meets it late by the pause (the machine, not the job). Nor are picks
whose gripper command the bridge refused as late, where the trajectory node itself did not run for
longer than the commands' lead (it says so in its log; a refused command without such a stall fails).
The run is skipped, never on the core count, only when fewer than 2 picks are left to judge.
"""
import json
import math
import re
import subprocess

import numpy as np
import pytest

from par4_msgs.msg import PickEvent
from par4_ros.bag.reader import BagReader
from par4_ros.config import load_parameters
from par4_ros.kinematics import Par4Kinematics
from par4_ros.model import Par4Model
from par4_ros.nodes.pick_place import GRIPPER_LEAD
from par4_ros.processes import executable_path

from test_sim_e2e import finish

pytestmark = pytest.mark.flaky(reruns=1)  # six processes with a 500 Hz bus share the cores

PLACED = 3          # cancel once this many are placed
MAX_PICKS = 6
RELATIVE_SPEED = 5e-3   # m/s, the bound (on the plan)
POSITION_ERROR = 0.5e-3  # m, the bound
GRIPPER_ERROR = 1.0e-3   # m, tool to the part as detected at the grip (camera noise, following error)


def paused_picks(data, placed: dict, dwell: float) -> dict:
    """{part id: ms} of the placed parts whose pick may have met a pause of the bridge (drive_states' playback
    delay changed) after it was planned: between the previous placed pick's dwell (the first: the job's
    first trajectory), before which it cannot have been planned, and the end of its own dwell. The plan
    put the part where it was before the pause, the belt did not pause, so the tool meets it late."""
    states = sorted(data.get("/drive_states", []), key=lambda item: item.log_time_ns)
    times = np.array([item.log_time_ns * 1e-9 for item in states])
    delays = np.array([item.message.playback_delay for item in states])
    since = min((item.log_time_ns * 1e-9 for item in data.get("/joint_trajectory", [])), default=-math.inf)
    out = {}
    for part_id, pick_time in sorted(placed.items(), key=lambda item: item[1]):
        inside = (times >= since) & (times <= pick_time + dwell)
        seen = delays[inside]
        if (times < since).any():
            seen = np.append(seen, delays[times < since][-1])
        if seen.size and np.ptp(seen) > 1e-9:
            out[part_id] = float(np.ptp(seen)) * 1e3
        since = pick_time + dwell
    return out


def machine_stall(out) -> str:
    """The trajectory node's stall longer than the gripper commands' lead (the machine, not the job), or ''."""
    log = (out / "logs" / "trajectory.log").read_text(errors="replace")
    gap = re.search(r"longest monitor gap (\d+) ms", log)
    if gap and float(gap.group(1)) * 1e-3 > GRIPPER_LEAD:
        return (f"the trajectory node did not run for {gap.group(1)} ms (machine load), longer than the gripper "
                f"commands' lead of {GRIPPER_LEAD * 1e3:.0f} ms")
    return ""


def _t(stamp) -> float:
    return stamp.sec + stamp.nanosec * 1e-9


def _stamp(header) -> float:
    return _t(header.stamp)


def test_simulated_line_picks_reports_and_cancels(tmp_path):
    out = tmp_path / "line"
    command = executable_path("par4_sim") + [
        "--job", "conveyor", "--picks", str(MAX_PICKS), "--cancel-after", str(PLACED), "--out", str(out),
        "--line", "rate=60.0", "--line", "lateral_spread=0.1", "--line", "seed=4"]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                               start_new_session=True)
    code, output = finish(process, 180.0)
    judge(out, code, output)


def judge(out, code: int, output: str, stall_skips: bool = True) -> None:
    """The assertions on a run's outputs (par4_sim's exit code and output, its --out directory)."""
    assert "Traceback" not in output, output
    assert (out / "result.json").exists(), output  # the goal ran and ended (whatever its result)
    stall = machine_stall(out)
    assert code == 0, output
    assert "result: CANCELED" in output and "ended uncleanly" not in output, output
    result = json.loads((out / "result.json").read_text())
    bridge_log = (out / "logs" / "can_bridge.log").read_text(errors="replace").splitlines()
    refused = [line for line in bridge_log if "gripper_command" in line and "refused" in line]
    # a command refused as late: only where the trajectory node itself stalled longer than the lead
    assert not refused or stall, refused
    unswitched = {match.group(1) for line in refused for match in [re.search(r"'([^']*)'", line)] if match}

    with BagReader(out / "bag") as reader:
        data = reader.read(["/pick_events", "/gripper_command", "/joint_states", "/drive_states", "/gripper_state",
                            "/joint_trajectory", "/part_detections"])
    events = {item.message.part_id: item.message for item in data.get("/pick_events", [])}
    names = {PickEvent.PLACED: "placed", PickEvent.SKIPPED: "skipped", PickEvent.PICKED: "picked",
             PickEvent.ABORTED: "aborted"}

    # every decided part's outcome in the result, as the pick events in the bag say
    outcomes = {part_id: (status, why) for part_id, status, why, _, _ in result["picks"]}
    assert set(outcomes) == set(events), (sorted(outcomes), sorted(events))
    for part_id, (status, why) in outcomes.items():
        assert status == names[events[part_id].status], (part_id, status, events[part_id])
        if status == "skipped":
            assert why, part_id
    statuses = [status for status, _ in outcomes.values()]
    assert PLACED <= statuses.count("placed") < MAX_PICKS, outcomes
    assert result["placed"] == statuses.count("placed") and result["skipped"] == statuses.count("skipped")
    assert any(why.startswith("lies off the belt") for status, why in outcomes.values() if status == "skipped"), \
        outcomes

    # the tool from the bag's joint states (forward kinematics), in time order
    joint = [item.message for item in data.get("/joint_states", [])]
    t = np.array([_stamp(m.header) for m in joint])
    order = np.argsort(t, kind="stable")
    t, joint = t[order], [joint[k] for k in order]
    q = np.array([list(m.position[:4]) for m in joint])
    tool_at = np.asarray(Par4Kinematics(Par4Model.load()).forward(q).X)[:, :3]

    # Picks that met a pause of the bridge after they were planned are not judged on where the tool met the
    # part (a belt does not pause: the machine, not the job); at least 2 must be left.
    commands: dict[str, list] = {}
    for item in data.get("/gripper_command", []):
        commands.setdefault(item.message.part_id, []).append((_stamp(item.message.header), item.message.grip))
    placed_at = {part_id: _t(events[part_id].pick_time) for part_id, (status, _) in outcomes.items()
                 if status == "placed"}
    dwell = min((item.message.delay for item in data.get("/gripper_command", []) if item.message.grip), default=0.035)
    paused = paused_picks(data, placed_at, dwell)
    # The simulated gripper decides the grips in the order of their commands (one without joint states
    # around its time says the tool was unknown: no part, no error).
    grip_order = [part_id for _, part_id in sorted((_stamp(item.message.header), item.message.part_id)
                                                  for item in data.get("/gripper_command", []) if item.message.grip)]
    grips = [item.message for item in data.get("/gripper_state", []) if item.message.gripping]
    assert len(grips) == len(grip_order), ([g.part_id for g in grips], grip_order)
    grip_of = dict(zip(grip_order, grips))
    judged = set(placed_at) - set(paused) - unswitched
    if len(judged) < 2 and stall_skips:
        why = []
        if paused:
            why.append(f"the simulated bridge paused its trajectory clock during {len(paused)} of {len(placed_at)} "
                       f"picks after they were planned ({', '.join(f'{v:.0f} ms' for v in paused.values())}: missed "
                       "SYNC periods or a trajectory that came late); a belt does not pause")
        if unswitched & set(placed_at):
            why.append(f"{stall}: the gripper commands of {len(unswitched & set(placed_at))} picks came too late")
        pytest.skip(f"machine load: {'; '.join(why)}: fewer than 2 picks can be judged")

    # the picks, from the bag through par4-analyze
    analysis = subprocess.run(executable_path("par4-analyze") + [str(out / "bag"), "--out", str(out / "report")],
                              capture_output=True, text=True, timeout=120)
    assert analysis.returncode == 0, analysis.stdout + analysis.stderr
    report = json.loads((out / "report" / "conveyor.json").read_text())
    placed = [p for p in report["picks"]]
    assert len(placed) == statuses.count("placed"), report
    for pick in placed:
        assert pick["samples"] >= 2, pick  # joint_states inside the 35 ms dwell
        if pick["part_id"] in judged:
            assert pick["position_error"] <= POSITION_ERROR, (pick, analysis.stdout)
        # The relative speed over the dwell (the Theil-Sen slope of tool minus part, measured) within the
        # issue's 5 mm/s: the tool moves with its part (one not carried with the belt: ~500 mm/s; a drift
        # 1 % off the belt's speed: 5 mm/s).
        assert pick["dwell_relative_speed"] <= RELATIVE_SPEED, (pick, analysis.stdout)
        # (Sample to sample, finite differences 4-6 ms apart, it is not, and not asserted: the simulated
        # drives' position loop (40 Hz) still settles the last 0.05 mm of the descent in the dwell's first
        # ~5 ms, up to ~20 mm/s down, and their lockstep physics runs on the ideal SYNC grid while the
        # stamps carry each SYNC's real send time: 0.44 ms late once, 0.22 mm at 0.5 m/s, 49 mm/s.)
    # on the plan, the bound (the events the job published, in the bag)
    for event in events.values():
        if event.status == PickEvent.PLACED:
            assert event.plan_relative_speed <= RELATIVE_SPEED and event.plan_position_error <= 1e-6, event
    # At each judged pick's grip (the end of its dwell) the tool was on the part as the camera saw it (its
    # detections, 0.2 mm of noise each, carried with the belt to that time; not the plan): a pick planned
    # off its part fails here. The simulated gripper saw it held, within its 3 mm, at one grip at least (its
    # own view of the tool comes from best-effort joint states: a starved process misjudges single grips).
    detections: dict[str, list] = {}
    for item in data.get("/part_detections", []):
        m = item.message
        detections.setdefault(m.id, []).append((_stamp(m.header), [m.pose.position.x, m.pose.position.y,
                                                                   m.pose.position.z]))
    for part_id in judged:
        closed = _t(events[part_id].pick_time) + dwell
        v = events[part_id].part_velocity
        seen = [np.array(p) + np.array([v.x, v.y, v.z]) * (closed - stamp) for stamp, p in detections[part_id]]
        k = int(np.searchsorted(t, closed))
        assert 0 < k < len(t) and t[k] - t[k - 1] < 0.012, (part_id, "no joint states around the grip")
        tool = tool_at[k - 1] + (closed - t[k - 1]) / (t[k] - t[k - 1]) * (tool_at[k] - tool_at[k - 1])
        assert np.linalg.norm(tool - np.mean(seen, axis=0)) < GRIPPER_ERROR, (part_id, tool, np.mean(seen, axis=0))
    known = [g for part_id, g in grip_of.items() if part_id in judged and (g.part_id or math.isfinite(g.position_error))]
    assert not known or any(g.part_id for g in known), [(g.part_id, g.position_error) for g in grips]

    # the gripper: one grip then one release per placed part; none for a part still held at the stop
    delays = {item.message.part_id: item.message.delay for item in data.get("/gripper_command", [])
              if not item.message.grip}
    for part_id, (status, _) in outcomes.items():
        switches = [grip for _, grip in sorted(commands.get(part_id, []))]
        if status == "placed":
            assert switches == [True, False], (part_id, switches)
            # each switched at its dwell's start: the grip at the pick (the tool meets the part), the
            # release one release time before the place ends, both on the plan clock the bridge plays
            # with the playback delay it reported then (drive_states); a switch stamped even one SYNC
            # period (2 ms) off its dwell fails
            (grip_at, _), (release_at, _) = sorted(commands[part_id])
            event = events[part_id]
            delay = _t(event.pick_time) - grip_at
            reported = {item.message.playback_delay for item in data.get("/drive_states", [])
                        if abs(_stamp(item.message.header) - _t(event.pick_time)) < 0.1}
            assert min(abs(delay - d) for d in reported) < 1e-6, (part_id, delay, sorted(reported))
            assert abs(_t(event.place_time) - delays[part_id] - release_at - delay) < 1e-6, \
                (part_id, _t(event.place_time) - delays[part_id] - release_at, delay)
        elif status == "skipped":
            assert not switches, (part_id, switches)

    # No switch after the stop's start (its plan time, in the trajectory node's log): a switch already sent
    # plays before the stop, none during it (a release mid-air). A part whose release came just before the
    # stop counts as picked, not placed, when its release dwell had not ended.
    log = (out / "logs" / "trajectory.log").read_text(errors="replace")
    stop = re.search(r"stopping \(cancel requested\): [\d.]+ s from t = ([\d.]+)", log)
    assert stop, log[-2000:]
    late = [(part_id, stamp) for part_id, switches in commands.items() for stamp, _ in switches
            if stamp > float(stop.group(1)) + 1e-3]  # (the log's time to the ms)
    assert not late, (float(stop.group(1)), late)

    # the cancel stopped the robot: no fault or quick stop, at rest before the drives were disabled
    states = [item.message for item in data.get("/drive_states", [])]
    bad = {s.state_name for s in states} & {"QUICK_STOP_ACTIVE", "FAULT_REACTION_ACTIVE", "FAULT"}
    assert not bad, bad
    enabled_until = max(_stamp(s.header) for s in states if s.state_name == "OPERATION_ENABLED")
    # par4_sim disables the drives as soon as the result is in: the last joint states before, at rest.
    # The node ends a goal when the newest joint speeds are at most tolerances.stopped_velocity; the
    # samples a few ms before that judgement may still show the servo's tail, so the speed is judged on
    # the last sample before the drives were disabled, the positions over the whole window.
    window = (t >= enabled_until - 0.015) & (t <= enabled_until)
    assert window.sum() >= 2, window.sum()
    assert np.ptp(q[window], axis=0).max() < 1e-4, np.ptp(q[window], axis=0)
    speeds = np.array([list(m.velocity[:4]) for m in joint]) if len(joint[0].velocity) else None
    assert speeds is not None, "joint_states without velocities"
    stopped = load_parameters(name="trajectory.yaml")["tolerances"]["stopped_velocity"]
    assert np.abs(speeds[window][-1]).max() <= stopped, (stopped, speeds[window])  # rad/s
    assert math.isfinite(result["picks_per_minute"])
