"""par4_ros.analysis on bags written independently (rosbags) from an analytic plan and a delayed copy."""
import json
import subprocess
import sys

import numpy as np
import pytest

from par4_ros.analysis import STANDARD_GRAVITY, AnalysisError, AnalysisSettings, analyze_bag, analyze_stream
from par4_ros.analysis_cli import main as analyze_main
from par4_ros.bag import BagError
from par4_ros.dynamics import Par4Dynamics
from par4_ros.kinematics import Par4Kinematics
from par4_ros.model import Par4Model

from synthetic_run import measured_pose, plan_pose, reported_cycle_time, write_run

DELAY = 0.004
BUMP = 0.002


@pytest.fixture(scope="module")
def kinematics():
    return Par4Kinematics(Par4Model.load())


@pytest.fixture(scope="module")
def run(tmp_path_factory, kinematics):
    path = tmp_path_factory.mktemp("runs") / "mcap_run"
    truth = write_run(path, kinematics, cycles=3, delay=DELAY, bump=BUMP)
    return path, truth, analyze_bag(path)


def _fine(shape):
    t = np.linspace(0.0, shape.period, 40001)
    return (t, *shape.state(t))


def test_finds_every_cycle_with_its_planned_time(run):
    _, truth, result = run
    assert [c.index for c in result.cycles] == [0, 1, 2]
    assert [c.planned_cycle_time for c in result.cycles] == pytest.approx([truth["shape"].period] * 3)
    assert [c.start for c in result.cycles] == pytest.approx(np.array(truth["starts"]) - truth["starts"][0])
    assert result.namespace == "/par4"


def test_peak_speed_acceleration_jerk_match_the_analytic_path(run):
    _, truth, result = run
    _, _, Xd, Xdd, Xddd = _fine(truth["shape"])
    speed = np.linalg.norm(Xd[:, :3], axis=1).max()
    acceleration = np.linalg.norm(Xdd[:, :3], axis=1).max()
    jerk = np.linalg.norm(Xddd[:, :3], axis=1).max()
    for cycle in result.cycles:
        assert cycle.peak_speed == pytest.approx(speed, rel=1e-3)
        assert cycle.peak_acceleration == pytest.approx(acceleration, rel=2e-3)
        assert cycle.peak_acceleration_g == pytest.approx(cycle.peak_acceleration / STANDARD_GRAVITY)
        assert cycle.peak_jerk == pytest.approx(jerk, rel=2e-2)


def test_tracking_error_and_delay_of_a_delayed_copy(run, kinematics):
    _, truth, result = run
    starts, shape = truth["starts"], truth["shape"]
    for cycle, start in zip(result.cycles, starts):
        assert cycle.tracking_delay == pytest.approx(DELAY, abs=2e-4)
        t = truth["t_meas"][(truth["t_meas"] >= start) & (truth["t_meas"] <= start + shape.period)]
        q_plan = kinematics.inverse(plan_pose(t, starts, shape)).q
        q_meas = kinematics.inverse(measured_pose(t, starts, shape, DELAY, BUMP)).q
        joint_error = q_plan - q_meas
        tool_error = np.linalg.norm(plan_pose(t, starts, shape)[:, :3]
                                    - measured_pose(t, starts, shape, DELAY, BUMP)[:, :3], axis=1)
        assert cycle.max_joint_tracking_error == pytest.approx(np.abs(joint_error).max(), rel=1e-2)
        assert cycle.rms_joint_tracking_error == pytest.approx(np.sqrt(np.mean(joint_error ** 2)), rel=1e-2)
        assert cycle.max_tool_tracking_error == pytest.approx(tool_error.max(), rel=1e-2)
        assert cycle.rms_tool_tracking_error == pytest.approx(np.sqrt(np.mean(tool_error ** 2)), rel=1e-2)


def test_measured_cycle_time_is_the_return_within_tolerance(run):
    _, truth, result = run
    shape, tolerance = truth["shape"], AnalysisSettings().settle_tolerance
    t, X = truth["t_meas"], truth["X_meas"]
    for cycle, start in zip(result.cycles, truth["starts"]):
        end_point = plan_pose([start + shape.period], truth["starts"], shape)[0, :3]
        candidates = (t > start + shape.period / 2) & (np.linalg.norm(X[:, :3] - end_point, axis=1) <= tolerance)
        expected = t[np.flatnonzero(candidates)[0]] - start
        assert cycle.cycle_time == pytest.approx(expected, abs=1e-6)
        # A delayed copy arrives later than planned, but by no more than the delay.
        assert shape.period - 0.05 < cycle.cycle_time <= shape.period + DELAY + 1e-6


def test_overshoot_is_the_bump_past_the_far_end(run):
    _, _, result = run
    for cycle in result.cycles:
        assert cycle.overshoot == pytest.approx(BUMP, abs=1e-5)
        assert cycle.overshoot_axis == "x"


def test_no_overshoot_without_one(tmp_path, kinematics):
    write_run(tmp_path / "clean", kinematics, cycles=1, delay=0.002, bump=0.0)
    (cycle,) = analyze_bag(tmp_path / "clean").cycles
    assert cycle.overshoot < 1e-6


@pytest.mark.parametrize("delay", [0.0, 0.064])
def test_tracking_delay_across_its_range(tmp_path, kinematics, delay):
    write_run(tmp_path / "late", kinematics, cycles=2, delay=delay)
    result = analyze_bag(tmp_path / "late")
    for cycle in result.cycles:
        assert cycle.tracking_delay == pytest.approx(delay, abs=2e-4)
        assert cycle.cycle_time <= cycle.planned_cycle_time + delay + 1e-6


def test_peak_torques_match_the_model_along_the_analytic_path(run):
    _, truth, result = run
    dynamics = Par4Dynamics.load()
    _, X, Xd, Xdd, _ = _fine(truth["shape"])
    expected = np.abs(dynamics.torques(X[::20], Xd[::20], Xdd[::20]).total).max(axis=0)
    for cycle in result.cycles:
        assert cycle.peak_torques == pytest.approx(expected, rel=1e-2)
        assert cycle.torque_limits == pytest.approx(dynamics.torque_limits)
        assert cycle.torque_ratio == pytest.approx(np.max(expected / dynamics.torque_limits), rel=1e-2)
    assert result.summary["torques_within_limits"] == bool(np.all(expected <= dynamics.torque_limits))


def test_summary_over_cycles(run):
    _, _, result = run
    summary = result.summary
    assert summary["cycles"] == 3
    assert summary["cycle_time_mean"] == pytest.approx(np.mean([c.cycle_time for c in result.cycles]))
    assert summary["overshoot_max"] == max(c.overshoot for c in result.cycles)
    assert summary["max_joint_tracking_error"] == max(c.max_joint_tracking_error for c in result.cycles)


def test_sqlite3_bag_gives_the_same_report(tmp_path, run, kinematics):
    _, _, mcap_result = run
    write_run(tmp_path / "db_run", kinematics, cycles=3, delay=DELAY, bump=BUMP, storage="sqlite3")
    result = analyze_bag(tmp_path / "db_run")
    for ours, theirs in zip(result.cycles, mcap_result.cycles, strict=True):
        assert ours.row() == pytest.approx(theirs.row(), nan_ok=True)


def test_missing_topics_are_named(tmp_path, kinematics):
    write_run(tmp_path / "no_plan", kinematics, cycles=1, topics=("cycle_events", "joint_states"))
    with pytest.raises(AnalysisError, match="joint_trajectory or reference_pose"):
        analyze_bag(tmp_path / "no_plan")
    write_run(tmp_path / "no_events", kinematics, cycles=1, topics=("joint_trajectory", "joint_states"))
    with pytest.raises(AnalysisError, match="cycle_events"):
        analyze_bag(tmp_path / "no_events")


def test_reference_pose_stands_in_for_a_missing_trajectory(tmp_path, run, kinematics):
    _, truth, from_joints = run
    write_run(tmp_path / "poses", kinematics, cycles=3, delay=DELAY, bump=BUMP,
              topics=("cycle_events", "reference_pose", "joint_states"))
    result = analyze_bag(tmp_path / "poses")
    assert result.plan_source == "reference_pose"
    for ours, theirs in zip(result.cycles, from_joints.cycles, strict=True):
        # Derivatives now come from differencing 2 ms poses: close to, not equal to, the exact ones.
        assert ours.peak_speed == pytest.approx(theirs.peak_speed, rel=5e-3)
        assert ours.peak_acceleration == pytest.approx(theirs.peak_acceleration, rel=2e-2)
        assert ours.tracking_delay == pytest.approx(DELAY, abs=2e-4)
        assert ours.max_tool_tracking_error == pytest.approx(theirs.max_tool_tracking_error, rel=1e-2)
        assert ours.overshoot == pytest.approx(BUMP, abs=1e-5)
        assert ours.peak_torques == pytest.approx(theirs.peak_torques, rel=3e-2)


def test_several_robots_in_one_bag_need_a_namespace(tmp_path, kinematics):
    write_run(tmp_path / "two", kinematics, cycles=2, namespace="/left", extra_namespaces=("/right",))
    with pytest.raises(AnalysisError, match="--namespace"):
        analyze_bag(tmp_path / "two")
    result = analyze_bag(tmp_path / "two", namespace="right")
    assert result.namespace == "/right" and len(result.cycles) == 2
    with pytest.raises(AnalysisError, match="missing topics"):
        analyze_bag(tmp_path / "two", namespace="/nobody")


def test_bad_settings_are_rejected():
    with pytest.raises(AnalysisError, match="settle_tolerance"):
        AnalysisSettings(settle_tolerance=float("nan"))


def test_cli_writes_json_and_plots(run, tmp_path, capsys):
    path, _, result = run
    out = tmp_path / "report"
    assert analyze_main([str(path), "--out", str(out), "--format", "json", "--plot-cycle", "1"]) == 0
    document = json.loads((out / "cycles.json").read_text())
    assert len(document["cycles"]) == 3
    assert document["summary"]["cycles"] == 3 and document["runs"][0]["cycles"] == 3
    assert document["cycles"][1]["overshoot"] == pytest.approx(result.cycles[1].overshoot)
    # The overview, the first and last cycles and the chosen one (the worst are among them here).
    for name in ("overview", "cycle_first", "cycle_last", "cycle_run0_cycle1"):
        png = out / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    printed = capsys.readouterr().out
    assert "summary: 3 cycles" in printed and str(out / "cycle_first.png") in printed


def test_cli_csv_has_one_row_per_cycle(run, tmp_path):
    import csv

    path, _, _ = run
    assert analyze_main([str(path), "--out", str(tmp_path), "--no-plots"]) == 0
    with open(tmp_path / "cycles.csv") as stream:
        rows = list(csv.DictReader(stream))
    assert [int(r["index"]) for r in rows] == [0, 1, 2] and [int(r["run"]) for r in rows] == [0, 0, 0]
    assert {"peak_torques_0", "peak_torques_3", "max_tool_tracking_error"} <= set(rows[0])
    assert not list(tmp_path.glob("*.png"))


@pytest.mark.parametrize("damage", ["truncate", "missing", "garbage"])
def test_cli_bad_bag_is_a_clear_error_without_traceback(run, tmp_path, damage):
    import shutil

    path, _, _ = run
    broken = tmp_path / "broken"
    if damage in ("truncate", "garbage"):
        shutil.copytree(path, broken)
        storage = next(broken.glob("*.mcap"))
        storage.write_bytes(storage.read_bytes()[:5000] if damage == "truncate" else b"not an mcap" * 100)
    completed = subprocess.run([sys.executable, "-m", "par4_ros.analysis_cli", str(broken), "--out",
                                str(tmp_path / "out"), "--no-plots"], capture_output=True, text=True, timeout=120)
    assert "Traceback" not in completed.stderr
    if damage == "truncate":   # read up to where it ends: nothing measurable in its first 5000 bytes
        assert completed.returncode == 1
        assert "unfinished bag: " in completed.stdout and "summary: 0 cycles" in completed.stdout
        return
    assert completed.returncode == 2
    assert completed.stderr.startswith("par4-analyze: ") and str(broken) in completed.stderr


def test_errors_are_bag_errors_for_unreadable_input(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(BagError, match="metadata.yaml"):
        analyze_bag(tmp_path / "empty")


# ---------------------------------------------------------------------------------------------
# Runs played late by the bridge (its clock pauses at stalls; drive_states publish playback_delay)
LAG = 0.003
# (plan time since the first start, pause) of each stall: delays of tens of ms per cycle, one stall
# 19.5 ms before cycle 1's start (the node's estimate, 30 ms old, misses it). Half a millisecond off
# the 1 kHz grid of joint_states, so that no sample falls on a resume instant (which side it is on
# would be rounding).
STALLS = ((0.0505, 0.006), (0.1305, 0.030), (0.2105, 0.054), (0.3805, 0.012), (0.6205, 0.012),
          (0.7005, 0.040), (0.9005, 0.008), (1.1005, 0.064))


@pytest.fixture(scope="module")
def stalled(tmp_path_factory, kinematics):
    path = tmp_path_factory.mktemp("runs") / "stalled_run"
    truth = write_run(path, kinematics, cycles=3, delay=LAG, stalls=STALLS)
    return path, truth, analyze_bag(path)


def _truth_per_cycle(truth, kinematics):
    """Tracking errors, plan- and wall-clock cycle times and added delay from the ground truth."""
    starts, shape, clock = truth["starts"], truth["shape"], truth["clock"]
    t, p, X = truth["t_meas"], truth["p_meas"], truth["X_meas"]
    tolerance = AnalysisSettings().settle_tolerance
    out = []
    for start in starts:
        end = start + shape.period
        inside = (p >= start) & (p <= end)
        q_plan = kinematics.inverse(plan_pose(p[inside], starts, shape)).q
        joint_error = q_plan - truth["q_meas"][inside]
        tool_error = np.linalg.norm(plan_pose(p[inside], starts, shape)[:, :3] - X[inside, :3], axis=1)
        end_point = plan_pose([end], starts, shape)[0, :3]
        arrived = np.flatnonzero((p > start + shape.period / 2)
                                 & (np.linalg.norm(X[:, :3] - end_point, axis=1) <= tolerance))[0]
        wall_start, wall_end = float(clock.wall(start)), float(clock.wall(end))
        drives = (truth["t_drive"] >= wall_start) & (truth["t_drive"] <= wall_end)
        out.append({"joint_max": np.abs(joint_error).max(), "joint_rms": np.sqrt(np.mean(joint_error ** 2)),
                    "tool_max": tool_error.max(), "tool_rms": np.sqrt(np.mean(tool_error ** 2)),
                    "cycle_time": p[arrived] - start, "wall_cycle_time": t[arrived] - wall_start,
                    "added": clock.added(start, end),
                    "following": np.abs(truth["following_error"][drives]).max() if drives.any() else np.nan})
    return out


def _arrays(path, rel):
    """(stamps, messages) of one topic of a bag, read directly."""
    from par4_ros.bag import BagReader

    with BagReader(path) as bag:
        items = [m for m in bag.messages() if m.topic.endswith("/" + rel)]
    stamps = np.array([m.message.header.stamp.sec + m.message.header.stamp.nanosec * 1e-9 for m in items])
    return stamps, [m.message for m in items]


def test_playback_delay_steps_are_placed_at_the_stalls(stalled):
    from par4_ros.analysis import delay_steps

    path, truth, _ = stalled
    drive_t, drives = _arrays(path, "drive_states")
    joint_t, _ = _arrays(path, "joint_states")
    steps = delay_steps(drive_t, np.array([d.playback_delay for d in drives]), np.unique(joint_t))
    clock, t = truth["clock"], truth["t_meas"]
    first_after = [t[np.searchsorted(t, resume - 1e-9)] for resume in clock.resume]
    assert steps.time[1:] == pytest.approx(first_after, abs=1e-7)
    assert steps.value[1:] == pytest.approx(clock.after, abs=1e-12)
    assert steps.at(joint_t) == pytest.approx(clock.delay(joint_t), abs=1e-12)


def test_stalled_run_recovers_the_true_tracking_error_and_cycle_times(stalled, kinematics):
    _, truth, result = stalled
    assert result.alignment == "playback_delay" and result.summary["alignment"] == "playback_delay"
    assert [c.index for c in result.cycles] == [0, 1, 2]
    expected = _truth_per_cycle(truth, kinematics)
    for cycle, true in zip(result.cycles, expected, strict=True):
        assert cycle.max_joint_tracking_error == pytest.approx(true["joint_max"], rel=1e-2)
        assert cycle.rms_joint_tracking_error == pytest.approx(true["joint_rms"], rel=1e-2)
        assert cycle.max_tool_tracking_error == pytest.approx(true["tool_max"], rel=1e-2)
        assert cycle.rms_tool_tracking_error == pytest.approx(true["tool_rms"], rel=1e-2)
        assert cycle.tracking_delay == pytest.approx(LAG, abs=2e-4)   # the servos' lag, nothing else
        # Plan clock: what the robot did; wall clock: the same plus the bridge's pauses.
        assert cycle.cycle_time == pytest.approx(true["cycle_time"], abs=1e-6)
        assert cycle.cycle_time <= cycle.planned_cycle_time + LAG + 1e-6
        assert cycle.wall_cycle_time == pytest.approx(true["wall_cycle_time"], abs=1e-6)
        assert cycle.playback_delay_added == pytest.approx(true["added"], abs=1e-9)
        assert cycle.max_following_error == pytest.approx(true["following"], rel=1e-9)
        assert cycle.overshoot < 1e-6
    assert result.summary["playback_delay_added_total"] == pytest.approx(sum(p for _, p in STALLS))
    assert result.summary["wall_cycle_time_mean"] > result.summary["cycle_time_mean"] + 0.05


def test_playback_time_alone_puts_every_sample_on_the_plan_clock(tmp_path, kinematics):
    """playback_time (the bridge's plan-clock time of each joint state) aligns without drive_states:
    the true tracking errors and cycle times come back."""
    path = tmp_path / "playback_time_run"
    truth = write_run(path, kinematics, cycles=3, delay=LAG, stalls=STALLS,
                      topics=("cycle_events", "joint_trajectory", "joint_states", "playback_time"))
    result = analyze_bag(path)
    assert result.alignment == "playback_delay"
    assert all(np.isnan(c.max_following_error) for c in result.cycles)   # no drive_states in the bag
    for cycle, true in zip(result.cycles, _truth_per_cycle(truth, kinematics), strict=True):
        assert cycle.max_joint_tracking_error == pytest.approx(true["joint_max"], rel=1e-2)
        assert cycle.rms_tool_tracking_error == pytest.approx(true["tool_rms"], rel=1e-2)
        assert cycle.cycle_time == pytest.approx(true["cycle_time"], abs=1e-6)
        assert cycle.wall_cycle_time == pytest.approx(true["wall_cycle_time"], abs=1e-6)


def test_cycle_starts_snap_to_the_plan_despite_a_stale_estimate(stalled):
    from par4_ros.analysis import delay_steps

    path, truth, result = stalled
    # Cycle 1's start event was stamped without the stall just before it: mapped back with the
    # delay in force it is 12 ms early on the plan's clock; the plan's boundary corrects it.
    drive_t, drives = _arrays(path, "drive_states")
    joint_t, _ = _arrays(path, "joint_states")
    steps = delay_steps(drive_t, np.array([d.playback_delay for d in drives]), np.unique(joint_t))
    event_t, events = _arrays(path, "cycle_events")
    start_1 = next(t for t, e in zip(event_t, events) if e.event == 1 and e.cycle_index == 1)
    mapped = start_1 - float(steps.at(start_1))
    assert mapped == pytest.approx(truth["starts"][1] - 0.012, abs=1e-6)
    assert [c.start for c in result.cycles] == pytest.approx(np.array(truth["starts"]) - truth["starts"][0],
                                                              abs=1e-9)


def test_a_playback_slower_and_slower_is_measured_on_the_plan_clock(tmp_path, kinematics):
    """A starved bus process plays cycles 1 and 2 at a quarter of the speed (the delay grows by
    2.4 s over 0.8 s of plan) and the trajectory node, starved too, stamps its events with a delay
    0.3 s of plan old: mapped back with the delay in force at the stamps, the marks of cycles 1 and 2
    fall more than a quarter period off their cycles (where the analysis found cycle times of a few
    tens of ms, overshoots of centimetres and cycles that never settled). The cycles follow each
    other on the plan: what the robot did comes back, on both clocks."""
    from par4_ros.analysis import delay_steps

    path = tmp_path / "slow_run"
    truth = write_run(path, kinematics, cycles=3, delay=LAG, slow=(0.3, 1.1, 4.0), estimate_lag=0.3,
                      topics=("cycle_events", "joint_trajectory", "joint_states", "playback_time", "drive_states"))
    clock, starts, period = truth["clock"], truth["starts"], truth["shape"].period
    assert clock.total == pytest.approx(3 * 0.8, abs=0.01)
    drive_t, drives = _arrays(path, "drive_states")
    joint_t, _ = _arrays(path, "joint_states")
    steps = delay_steps(drive_t, np.array([d.playback_delay for d in drives]), np.unique(joint_t))
    event_t, events = _arrays(path, "cycle_events")
    for k in (1, 2):
        stamp = next(t for t, e in zip(event_t, events) if e.event == 1 and e.cycle_index == k)
        assert abs(stamp - float(steps.at(stamp)) - starts[k]) > period / 4
    result = analyze_bag(path)
    assert result.incidents == [] and [c.index for c in result.cycles] == [0, 1, 2]
    assert [c.start for c in result.cycles] == pytest.approx(np.array(starts) - starts[0], abs=1e-9)
    for cycle, true in zip(result.cycles, _truth_per_cycle(truth, kinematics), strict=True):
        assert cycle.cycle_time == pytest.approx(true["cycle_time"], abs=1e-6)
        assert cycle.wall_cycle_time == pytest.approx(true["wall_cycle_time"], abs=1e-6)
        assert cycle.playback_delay_added == pytest.approx(true["added"], abs=1e-6)
        assert cycle.max_tool_tracking_error == pytest.approx(true["tool_max"], rel=1e-2)
        assert cycle.overshoot < 1e-6
    assert result.cycles[1].wall_cycle_time > 3 * period


def test_a_delay_grown_without_a_pause_to_place_it_is_an_incident(tmp_path, kinematics):
    """Without playback_time (an older bridge) the delay is known at the drive states only: 2.4 s of
    growth over a slow stretch has no one pause of joint_states to place it at. Cycles 1 and 2 (all
    slow) are reported as such, not measured with a guess (337 mrad tracking errors, no arrival)."""
    path = tmp_path / "slow_drive_states"
    write_run(path, kinematics, cycles=3, delay=LAG, slow=(0.3, 1.1, 4.0), estimate_lag=0.3,
              topics=("cycle_events", "joint_trajectory", "joint_states", "drive_states"))
    result = analyze_bag(path)
    unaligned = [i for i in result.incidents if i.kind == "unaligned"]
    assert [i.index for i in unaligned] == [1, 2]
    assert all("grew by 2400.0 ms" in i.reason and "no playback_time" in i.reason for i in unaligned)
    assert 1 not in [c.index for c in result.cycles] and 2 not in [c.index for c in result.cycles]


def test_samples_whose_plan_time_the_bridge_played_again_are_left_out(tmp_path, kinematics):
    """The bridge got the first trajectory 0.45 s late: meanwhile it published the start pose with a
    plan clock that ran on, then played from the start (its clock went back). Those samples were not
    the plan being played (the analysis found 370 mrad tracking errors in a soak's cycle with them):
    the later playback of the same plan times is what the robot did."""
    path = tmp_path / "late_start"
    truth = write_run(path, kinematics, cycles=3, delay=LAG, late_start=0.45,
                      topics=("cycle_events", "joint_trajectory", "joint_states", "playback_time", "drive_states"))
    playback_t, playback = _arrays(path, "playback_time")
    plan_clock = np.array([m.time_ref.sec + m.time_ref.nanosec * 1e-9 for m in playback])
    assert np.diff(plan_clock).min() < -0.4   # the bridge's plan clock went back
    result = analyze_bag(path)
    assert result.incidents == [] and [c.index for c in result.cycles] == [0, 1, 2]
    for cycle, true in zip(result.cycles, _truth_per_cycle(truth, kinematics), strict=True):
        assert cycle.max_joint_tracking_error == pytest.approx(true["joint_max"], rel=1e-2)
        assert cycle.max_tool_tracking_error == pytest.approx(true["tool_max"], rel=1e-2)
        assert cycle.cycle_time == pytest.approx(true["cycle_time"], abs=1e-6)
        assert cycle.wall_cycle_time == pytest.approx(true["wall_cycle_time"], abs=1e-6)
        assert cycle.tracking_delay == pytest.approx(LAG, abs=2e-4)


def test_stalled_run_compared_on_one_clock_shows_the_artefact(tmp_path, kinematics):
    """Without the playback delay (drive_states of an older DriveState) the pauses look like
    tracking errors: what the analysis reported before it knew the delay."""
    path = tmp_path / "stalled_old"
    truth = write_run(path, kinematics, cycles=3, delay=LAG, stalls=STALLS, delay_field=False,
                      topics=("cycle_events", "joint_trajectory", "joint_states", "drive_states"))
    naive = analyze_bag(path)
    assert naive.alignment == "constant"
    true = _truth_per_cycle(truth, kinematics)
    assert max(c.max_tool_tracking_error for c in naive.cycles) > 10 * max(t["tool_max"] for t in true)
    assert all(np.isnan(c.playback_delay_added) for c in naive.cycles)


def test_drive_states_without_playback_delay_keep_the_constant_alignment(tmp_path, run, kinematics):
    _, _, reference = run
    write_run(tmp_path / "old", kinematics, cycles=3, delay=DELAY, bump=BUMP, delay_field=False,
              topics=("cycle_events", "joint_trajectory", "joint_states", "drive_states"))
    result = analyze_bag(tmp_path / "old")
    assert result.alignment == "constant"
    for ours, theirs in zip(result.cycles, reference.cycles, strict=True):
        assert ours.cycle_time == pytest.approx(theirs.cycle_time)
        assert ours.wall_cycle_time == pytest.approx(ours.cycle_time)
        assert ours.max_tool_tracking_error == pytest.approx(theirs.max_tool_tracking_error)
        assert ours.max_following_error > 0 and np.isnan(theirs.max_following_error)


def test_cli_reports_the_alignment_and_both_clocks(stalled, tmp_path, capsys):
    path, _, result = stalled
    assert analyze_main([str(path), "--out", str(tmp_path), "--format", "json"]) == 0
    printed = capsys.readouterr().out
    assert printed.startswith("alignment: playback_delay")
    assert f"playback delay added {result.summary['playback_delay_added_mean'] * 1e3:.1f} ms per cycle" in printed
    document = json.loads((tmp_path / "cycles.json").read_text())
    assert document["alignment"] == "playback_delay"
    assert [c["wall_cycle_time"] for c in document["cycles"]] == pytest.approx(
        [c.wall_cycle_time for c in result.cycles])
    png = tmp_path / "overview.png"   # with the playback delay added per cycle
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# ---------------------------------------------------------------------------------------------
# Imperfect recordings: what is not a clean cycle is an incident, kept out of the statistics
IMPERFECT_TOPICS = ("cycle_events", "joint_trajectory", "joint_states", "drive_states")


@pytest.fixture(scope="module")
def clean_pair(tmp_path_factory, kinematics):
    path = tmp_path_factory.mktemp("runs") / "clean_pair"
    write_run(path, kinematics, runs=[2], delay=DELAY, topics=IMPERFECT_TOPICS)
    return analyze_bag(path)


def test_halt_mid_cycle_is_reported_and_left_out_of_the_statistics(tmp_path, kinematics, clean_pair):
    """The trajectory node stops the robot 40 % into cycle 2: the interrupted cycle and the stop
    after it are incidents; the statistics are those of the two clean cycles."""
    path = tmp_path / "halted"
    truth = write_run(path, kinematics, runs=[4], halt=(2, 0.4), delay=DELAY, topics=IMPERFECT_TOPICS)
    result = analyze_bag(path)
    assert [(c.run, c.index) for c in result.cycles] == [(0, 0), (0, 1)]
    kinds = {(i.kind, i.index): i for i in result.incidents}
    assert set(kinds) == {("interrupted", 2), ("stop", -1)}
    assert "DRIVE_FAULT" in kinds[("interrupted", 2)].reason
    assert kinds[("interrupted", 2)].time == pytest.approx(truth["starts"][2])
    stop = kinds[("stop", -1)]
    assert stop.time == pytest.approx(truth["halt_time"]) and stop.duration == pytest.approx(0.2, abs=1e-6)
    for key in ("cycles", "cycle_time_mean", "cycle_time_max", "max_joint_tracking_error", "rms_tool_tracking_error"):
        assert result.summary[key] == pytest.approx(clean_pair.summary[key]), key
    assert result.summary["cycles_left_out"] == 1 and result.summary["stops"] == 1
    assert result.runs[0]["code"] == "DRIVE_FAULT" and result.runs[0]["cycles"] == 2


def test_the_trajectory_nodes_cycle_times_reach_every_cycle_though_they_come_at_the_goals_end(tmp_path, kinematics):
    """The trajectory node publishes cycle_metrics for all of a goal's cycles at its end, long after the
    first cycles were measured (a soak's bag had reported_cycle_time NaN for 6119 of 6167 cycles): each
    cycle gets its own figure, in the reports and in cycles.csv, whichever came first."""
    path = tmp_path / "metrics"
    write_run(path, kinematics, runs=[12, 3], delay=DELAY,
              topics=("cycle_events", "cycle_metrics", "joint_trajectory", "joint_states"))
    result = analyze_bag(path)
    assert [(c.run, c.index) for c in result.cycles] == [(0, k) for k in range(12)] + [(1, k) for k in range(3)]
    assert [c.reported_cycle_time for c in result.cycles] == \
        pytest.approx([reported_cycle_time(k) for k in range(15)], abs=1e-12)
    out = tmp_path / "report"
    assert analyze_main([str(path), "--out", str(out), "--no-plots"]) == 0
    rows = (out / "cycles.csv").read_text().splitlines()
    column = rows[0].split(",").index("reported_cycle_time")
    assert [float(row.split(",")[column]) for row in rows[1:]] == \
        pytest.approx([reported_cycle_time(k) for k in range(15)], abs=1e-9)


def test_halt_the_trajectory_node_did_not_notice_is_found_in_the_drive_states(tmp_path, kinematics, clean_pair):
    """The drives stop (QUICK_STOP_ACTIVE) while the cycle events go on as planned: those cycles are
    interrupted, not 'cycles' of a robot standing still with a huge tracking error."""
    path = tmp_path / "unnoticed"
    write_run(path, kinematics, runs=[4], halt=(2, 0.4), halt_unnoticed=True, delay=DELAY, topics=IMPERFECT_TOPICS)
    result = analyze_bag(path)
    assert [c.index for c in result.cycles] == [0, 1]
    interrupted = [i for i in result.incidents if i.kind == "interrupted"]
    assert [i.index for i in interrupted] == [2, 3]
    assert all("QUICK_STOP_ACTIVE" in i.reason for i in interrupted)
    assert result.summary["max_tool_tracking_error"] == pytest.approx(clean_pair.summary["max_tool_tracking_error"])


def test_a_cut_cycle_is_reported_and_the_report_goes_on(tmp_path, kinematics, capsys):
    path = tmp_path / "cut"
    truth = write_run(path, kinematics, cycles=4, delay=DELAY, cut=(1000.9, 1001.1))   # inside cycle 2
    result = analyze_bag(path)
    assert [c.index for c in result.cycles] == [0, 1, 3]
    (incident,) = result.incidents
    assert (incident.kind, incident.index) == ("cut_off", 2) and "joint_states missing for 0.2" in incident.reason
    assert incident.start == pytest.approx(truth["starts"][2] - truth["starts"][0])
    assert analyze_main([str(path), "--out", str(tmp_path / "out"), "--no-plots"]) == 0
    printed = capsys.readouterr().out
    assert "run 0 cycle 2: cut_off" in printed and "summary: 3 cycles" in printed
    import csv

    with open(tmp_path / "out" / "incidents.csv") as stream:
        assert [(r["kind"], r["index"]) for r in csv.DictReader(stream)] == [("cut_off", "2")]


def test_a_recording_started_mid_run_analyses_the_cycles_it_holds(tmp_path, kinematics):
    """Started 20 ms before cycle 1 (its trajectory already sent) and mid-cycle (cycle 1's start missed)."""
    path = tmp_path / "late_start"
    truth = write_run(path, kinematics, cycles=4, delay=DELAY, record_from=1000.38)
    result = analyze_bag(path)
    assert [c.index for c in result.cycles] == [2, 3]
    # cycle 0's end is in the recording, not its start; cycle 1's trajectory was sent before it
    assert [(i.kind, i.index) for i in result.incidents] == [("partial", 0), ("no_plan", 1)]
    assert result.cycles[0].start == pytest.approx(truth["starts"][2] - truth["starts"][1])
    later = tmp_path / "mid_cycle"
    write_run(later, kinematics, cycles=4, delay=DELAY, record_from=1000.55)
    result = analyze_bag(later)
    assert [c.index for c in result.cycles] == [2, 3]
    assert [(i.kind, i.index) for i in result.incidents] == [("partial", 1)]
    assert [i.reason for i in result.incidents] == ["its CYCLE_START precedes the recording"]


def test_runs_are_numbered_beside_the_cycles_with_a_summary_each(tmp_path, kinematics):
    path = tmp_path / "two_runs"
    write_run(path, kinematics, runs=[2, 3], delay=DELAY)
    result = analyze_bag(path)
    assert [(c.run, c.index) for c in result.cycles] == [(0, 0), (0, 1), (1, 0), (1, 1), (1, 2)]
    assert [(r["run"], r["cycles"], r["code"]) for r in result.runs] == [(0, 2, "SUCCESS"), (1, 3, "SUCCESS")]
    assert result.summary["runs"] == 2 and result.summary["cycles"] == 5
    assert result.runs[1]["cycle_time_mean"] == pytest.approx(np.mean([c.cycle_time for c in result.cycles[2:]]))


def _copy_with_our_writer(source, target, chunk_size, close=True):
    """The synthetic bag rewritten by the recorder's writer (optionally left unfinished)."""
    from par4_ros.bag import BagReader, BagWriter

    writer = BagWriter(target, chunk_size=chunk_size).open()
    channels = {}
    with BagReader(source) as bag:
        for item in bag.messages():
            if item.topic not in channels:
                channels[item.topic] = writer.add_topic(item.topic, item.type_name)
            writer.write(channels[item.topic], item.log_time_ns, bytes(item.raw))
    writer.flush()
    if close:
        writer.close()
    return writer


def test_a_bag_whose_writer_was_killed_is_analysed_up_to_its_last_complete_chunk(tmp_path, run):
    """The writer killed while writing: no footer, no summary, the last chunk cut short, no metadata."""
    path, _, complete = run
    killed = tmp_path / "killed"
    _copy_with_our_writer(path, killed, chunk_size=64 * 1024, close=False)
    storage = killed / "killed_0.mcap"
    data = storage.read_bytes()
    storage.write_bytes(data[:int(len(data) * 0.8)])   # inside the chunks of the last cycle
    (killed / "metadata.yaml").unlink()
    result = analyze_bag(killed)
    assert result.truncated and "last complete chunk" in result.truncated
    assert 1 <= len(result.cycles) < 3
    for ours, theirs in zip(result.cycles, complete.cycles):
        assert ours.row() == pytest.approx(theirs.row(), nan_ok=True)
    assert result.incidents[-1].kind == "cut_off" and "recording ends" in result.incidents[-1].reason


def test_memory_holds_a_window_not_the_recording(tmp_path, kinematics):
    """The samples held at once do not grow with the number of cycles (streaming, trimmed buffers)."""
    peaks, totals = {}, {}
    for cycles in (12, 24):
        truth = write_run(tmp_path / f"n{cycles}", kinematics, cycles=cycles, delay=DELAY,
                          topics=("cycle_events", "joint_trajectory", "joint_states", "playback_time"))
        totals[cycles] = 2 * truth["t_meas"].size + cycles * 201   # joint states, playback times, plan points
        result = analyze_stream(tmp_path / f"n{cycles}")
        assert result.summary["cycles"] == cycles and result.cycles == []   # reports not kept
        peaks[cycles] = result.peak_buffered_samples
    assert peaks[24] <= 1.05 * peaks[12]
    assert peaks[24] < 0.35 * totals[24]   # a fraction of the recording, the same for any length


def test_compare_mode_puts_two_recordings_side_by_side(tmp_path, kinematics, run, capsys):
    path, _, _ = run
    slower = tmp_path / "slower"
    write_run(slower, kinematics, cycles=2, delay=2 * DELAY)
    out = tmp_path / "compare"
    assert analyze_main([str(path), str(slower), "--out", str(out), "--plot-worst", "0"]) == 0
    import csv

    with open(out / "compare.csv") as stream:
        rows = {r["figure"]: r for r in csv.DictReader(stream)}
    assert float(rows["cycles"]["a"]) == 3 and float(rows["cycles"]["b"]) == 2
    assert float(rows["max_tool_tracking_error"]["b"]) > float(rows["max_tool_tracking_error"]["a"])
    assert (out / "compare.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "mcap_run" / "cycles.csv").is_file() and (out / "slower" / "cycles.csv").is_file()
    printed = capsys.readouterr().out
    assert "tool tracking max (mm)" in printed and "B - A" in printed
