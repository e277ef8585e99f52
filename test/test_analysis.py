"""par4_ros.analysis on bags written independently (rosbags) from an analytic plan and a delayed copy."""
import json
import subprocess
import sys

import numpy as np
import pytest

from par4_ros.analysis import STANDARD_GRAVITY, AnalysisError, AnalysisSettings, analyze_bag
from par4_ros.analysis_cli import main as analyze_main
from par4_ros.bag import BagError
from par4_ros.dynamics import Par4Dynamics
from par4_ros.kinematics import Par4Kinematics
from par4_ros.model import Par4Model

from synthetic_run import measured_pose, plan_pose, write_run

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
    assert result.plan.source == "reference_pose"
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
    assert analyze_main([str(path), "--out", str(out), "--format", "json"]) == 0
    document = json.loads((out / "cycles.json").read_text())
    assert len(document["cycles"]) == 3
    assert document["summary"]["cycles"] == 3
    assert document["cycles"][1]["overshoot"] == pytest.approx(result.cycles[1].overshoot)
    for name in ("x_t", "z_t", "torques", "path_xz"):
        png = out / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    printed = capsys.readouterr().out
    assert "summary: 3 cycles" in printed and str(out / "x_t.png") in printed


def test_cli_csv_has_one_row_per_cycle(run, tmp_path):
    import csv

    path, _, _ = run
    assert analyze_main([str(path), "--out", str(tmp_path), "--no-plots"]) == 0
    with open(tmp_path / "cycles.csv") as stream:
        rows = list(csv.DictReader(stream))
    assert [int(r["index"]) for r in rows] == [0, 1, 2]
    assert {"peak_torques_0", "peak_torques_3", "max_tool_tracking_error"} <= set(rows[0])
    assert not list(tmp_path.glob("*.png"))


@pytest.mark.parametrize("damage", ["truncate", "missing"])
def test_cli_bad_bag_is_a_clear_error_without_traceback(run, tmp_path, damage):
    import shutil

    path, _, _ = run
    broken = tmp_path / "broken"
    if damage == "truncate":
        shutil.copytree(path, broken)
        storage = next(broken.glob("*.mcap"))
        storage.write_bytes(storage.read_bytes()[:5000])
    completed = subprocess.run([sys.executable, "-m", "par4_ros.analysis_cli", str(broken), "--out",
                                str(tmp_path / "out")], capture_output=True, text=True, timeout=120)
    assert completed.returncode == 2
    assert "Traceback" not in completed.stderr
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
                    "following": np.abs(truth["following_error"][drives]).max()})
    return out


def test_playback_delay_steps_are_placed_at_the_stalls(stalled):
    from par4_ros.analysis import delay_steps, load_run

    path, truth, _ = stalled
    run = load_run(path)
    steps = delay_steps(run.drives, run.measured.t)
    clock, t = truth["clock"], truth["t_meas"]
    first_after = [t[np.searchsorted(t, resume - 1e-9)] for resume in clock.resume]
    assert steps.time[1:] == pytest.approx(first_after, abs=1e-7)
    assert steps.value[1:] == pytest.approx(clock.after, abs=1e-12)
    assert steps.at(run.measured.t) == pytest.approx(clock.delay(run.measured.t), abs=1e-12)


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
    the per-sample delay equals the bridge's, and the true tracking errors and cycle times come back."""
    from par4_ros.analysis import analyze, load_run

    path = tmp_path / "playback_time_run"
    truth = write_run(path, kinematics, cycles=3, delay=LAG, stalls=STALLS,
                      topics=("cycle_events", "joint_trajectory", "joint_states", "playback_time"))
    run = load_run(path)
    assert run.drives is None and run.playback is not None
    assert run.playback.at(run.measured.t) == pytest.approx(truth["clock"].delay(run.measured.t), abs=1e-9)
    result = analyze(run)
    assert result.alignment == "playback_delay"
    for cycle, true in zip(result.cycles, _truth_per_cycle(truth, kinematics), strict=True):
        assert cycle.max_joint_tracking_error == pytest.approx(true["joint_max"], rel=1e-2)
        assert cycle.rms_tool_tracking_error == pytest.approx(true["tool_rms"], rel=1e-2)
        assert cycle.cycle_time == pytest.approx(true["cycle_time"], abs=1e-6)
        assert cycle.wall_cycle_time == pytest.approx(true["wall_cycle_time"], abs=1e-6)


def test_cycle_starts_snap_to_the_plan_despite_a_stale_estimate(stalled):
    _, truth, result = stalled
    # Cycle 1's start event was stamped without the stall just before it: mapped back with the
    # delay in force it is 12 ms early on the plan's clock; the plan's boundary corrects it.
    from par4_ros.analysis import delay_steps, load_run

    run = load_run(stalled[0])
    steps = delay_steps(run.drives, run.measured.t)
    mapped = run.cycles[1].start - float(steps.at(run.cycles[1].start))
    assert mapped == pytest.approx(truth["starts"][1] - 0.012, abs=1e-6)
    assert [c.start for c in result.cycles] == pytest.approx(np.array(truth["starts"]) - truth["starts"][0],
                                                              abs=1e-9)


def test_stalled_run_compared_on_one_clock_shows_the_artefact(stalled, kinematics):
    """Without the playback delay (as the analysis did before) the pauses look like tracking errors."""
    from par4_ros.analysis import analyze, load_run

    path, truth, aligned = stalled
    run = load_run(path)
    run.drives = None
    naive = analyze(run)
    assert naive.alignment == "constant"
    true = _truth_per_cycle(truth, kinematics)
    assert max(c.max_tool_tracking_error for c in naive.cycles) > 10 * max(t["tool_max"] for t in true)
    assert all(np.isnan(c.playback_delay_added) and np.isnan(c.max_following_error) for c in naive.cycles)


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
    png = tmp_path / "playback_delay.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
