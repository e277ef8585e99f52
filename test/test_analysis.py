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
