"""Bad goals are cheap to refuse (issue 16 §1), in the core without ROS: every field's range, plan
bounds checked from the duration before any sample exists, every ruckig result named."""
import math
import tracemalloc
from types import SimpleNamespace as NS

import numpy as np
import pytest
import ruckig

from par4_ros import ruckig_results
from par4_ros.codes import Code
from par4_ros.dynamics import DynamicParameters, Par4Dynamics
from par4_ros.goal_fields import FieldError, validate_goal
from par4_ros.kinematics import Par4Kinematics
from par4_ros.model import Par4Model
from par4_ros.motion_check import MotionChecker
from par4_ros.trajectory import CycleGeometry, PlanningError, ToolLimits, plan_cycle, ruckig_profiles

LIMITS = ToolLimits(2.5, 100.0, 20000.0)


@pytest.fixture(scope="module")
def checker():
    model = Par4Model.load()
    return MotionChecker(Par4Dynamics(model, DynamicParameters(), Par4Kinematics(model)), 1e-3)


# ------------------------------------------------------------------------------------------- ruckig
def test_a_result_code_missing_from_ruckigs_python_enum_gets_a_clear_message():
    # max_speed 1e-6 m/s: ruckig's C++ answers -101 (ErrorTrajectoryDuration), which its Python enum
    # lacks; the binding raised ValueError('-101 is not a valid Result.') into the node's answer.
    assert -101 not in {int(r) for r in ruckig.Result}  # the premise: if this fails, ruckig grew it
    with pytest.raises(PlanningError) as error:
        ruckig_profiles([[0, 0, 0], [0, 0, 0]], [[0.3, 0, 0], [1e-3, 0, 0]], [[1e-6, 1.0, 1.0], [1.0, 1.0, 1.0]])
    assert error.value.code == Code.PLANNING_FAILED
    assert "-101 ErrorTrajectoryDuration" in error.value.message and "numerical limits" in error.value.message
    assert "not a valid" not in error.value.message


def test_every_ruckig_result_code_is_described():
    for result in ruckig.Result:  # every code the binding knows, and those of result.hpp it does not
        assert ruckig_results.describe(int(result)).startswith(f"ruckig failed ({int(result)} ")
    for code in (-1, -100, -101, -102, -103, -104, -110, -111):
        text = ruckig_results.describe(code)
        assert "unknown" not in text and "\n" not in text
    assert "does not know" in ruckig_results.describe(-999)
    assert ruckig_results.ok(0) and ruckig_results.ok(1) and not ruckig_results.ok(-101)


def test_ruckig_raising_becomes_a_code_with_the_first_line_of_its_text():
    otg, inp, trajectory = ruckig.Ruckig(1), ruckig.InputParameter(1), ruckig.Trajectory(1)
    inp.current_position, inp.target_position = [0.0], [0.3]
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = [0.0], [1.0], [1.0]  # "error in step 1"
    code, detail = ruckig_results.calculate(otg, inp, trajectory)
    assert code == -110 and "ruckig" in detail and "\n" not in detail


# ------------------------------------------------------------------------------------------- plan bounds
@pytest.mark.parametrize("geometry, limits, what", [
    (CycleGeometry.adept(dwell_time=1e4), LIMITS, "lasts"),          # 7.3 GB before the fix
    (CycleGeometry.adept(dwell_time=1e7), LIMITS, "lasts"),
    (CycleGeometry.adept(), ToolLimits(1e-3, 100.0, 20000.0), "would last"),   # a 653 s cycle
    (CycleGeometry.adept(), ToolLimits(2.5, 100.0, 1e-6), "would last"),  # 612 s, 1.1 GB before
    (CycleGeometry.adept(lift_height=0.5, clearance_height=0.5), ToolLimits(1e-2, 1e-2, 1.0), "would last"),
])
def test_a_plan_beyond_the_bounds_is_refused_before_it_is_sampled(checker, geometry, limits, what):
    tracemalloc.start()
    try:
        with pytest.raises(PlanningError) as error:
            checker.plan(lambda lim: plan_cycle(geometry, lim), limits)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert error.value.code == Code.INVALID_INPUT and what in error.value.message
    assert peak < 5e6, f"{peak / 1e6:.1f} MB allocated to refuse it"


def test_the_sample_bound_counts_at_the_finer_period(checker):
    fine = MotionChecker(checker.dynamics, 1e-3, max_duration=60.0, max_samples=1000)
    with pytest.raises(PlanningError) as error:  # a 0.38 s cycle is 380 samples at 1 ms ...
        fine.check_bounds(plan_cycle(CycleGeometry.adept(), LIMITS), period=1e-4)  # ... 3800 at 0.1 ms
    assert "samples" in error.value.message
    assert fine.plan(lambda lim: plan_cycle(CycleGeometry.adept(), lim), LIMITS).feasible


# ------------------------------------------------------------------------------------------- field ranges
def _limits(**values):
    base = dict(max_speed=0.0, max_acceleration=0.0, max_jerk=0.0, max_yaw_rate=0.0, max_yaw_acceleration=0.0,
                max_yaw_jerk=0.0, per_axis=False, no_torque_scaling=False)
    return NS(**{**base, **values})


def _pose(x=0.0, y=0.0, z=0.0):
    return NS(position=NS(x=x, y=y, z=z), orientation=NS(x=0.0, y=0.0, z=0.0, w=1.0))


def _cycle(**values):
    base = dict(type=0, center=NS(x=0.0, y=0.0, z=0.0), length=0.0, direction=0.0, pick=_pose(), place=_pose(),
                lift_height=0.0, clearance_height=0.0, rotation=0.0, dwell_time=0.0)
    return NS(**{**base, **values})


def _run(cycle=None, limits=None, **values):
    base = dict(cycle=cycle or _cycle(), limits=limits or _limits(), cycles=1, path_tolerance=0.0,
                goal_tolerance=0.0, goal_time_tolerance=0.0)
    return NS(**{**base, **values})


def test_defaults_and_sane_values_pass():
    validate_goal("run_cycles", _run(), max_cycles=10)
    validate_goal("run_cycles", _run(_cycle(dwell_time=0.035, rotation=math.pi / 2, length=0.305),
                                     _limits(max_speed=3.8, max_acceleration=130.0), cycles=10,
                                     goal_time_tolerance=60.0), max_cycles=10)
    validate_goal("plan_cycle", NS(cycle=_cycle(), limits=_limits(max_jerk=1e7)))
    validate_goal("move_to", NS(target=NS(pose=_pose(0.1, 0.0, -0.9)), limits=_limits(), vertical_approach=True,
                                lift_height=0.02, goal_tolerance=0.001))


@pytest.mark.parametrize("goal, field", [
    (_run(_cycle(dwell_time=1e4)), "cycle.dwell_time"),
    (_run(_cycle(dwell_time=-1.0)), "cycle.dwell_time"),
    (_run(_cycle(length=1e6)), "cycle.length"),
    (_run(_cycle(center=NS(x=0.0, y=float("nan"), z=-0.9))), "cycle.center.y"),
    (_run(_cycle(type=7)), "cycle.type"),
    (_run(_cycle(pick=_pose(1e300))), "cycle.pick.position.x"),
    (_run(limits=_limits(max_speed=1e-6)), "limits.max_speed"),
    (_run(limits=_limits(max_jerk=1e-6)), "limits.max_jerk"),
    (_run(limits=_limits(max_acceleration=1e308)), "limits.max_acceleration"),
    (_run(limits=_limits(max_yaw_rate=float("inf"))), "limits.max_yaw_rate"),
    (_run(goal_time_tolerance=1e9), "goal_time_tolerance"),
    (_run(path_tolerance=-1.0), "path_tolerance"),
    (_run(cycles=0), "cycles"),
    (_run(cycles=11), "cycles"),
])
def test_every_field_out_of_range_is_named(goal, field):
    with pytest.raises(FieldError) as error:
        validate_goal("run_cycles", goal, max_cycles=10)
    assert error.value.code == Code.INVALID_INPUT
    assert error.value.message.startswith(field + ":"), error.value.message
    assert "\n" not in error.value.message


def test_move_to_fields():
    good = dict(target=NS(pose=_pose(0.1, 0.0, -0.9)), limits=_limits(), vertical_approach=False, lift_height=0.0,
                goal_tolerance=0.0)
    for change, field in ((dict(lift_height=1e4), "lift_height"), (dict(goal_tolerance=5.0), "goal_tolerance"),
                          (dict(target=NS(pose=_pose(z=float("-inf")))), "target.pose.position.z"),
                          (dict(limits=_limits(max_speed=50.0)), "limits.max_speed")):
        with pytest.raises(FieldError) as error:
            validate_goal("move_to", NS(**{**good, **change}))
        assert error.value.message.startswith(field + ":")


# ------------------------------------------------------------------------------------------- cancel bound
def _line():
    from par4_ros.execution import Settings
    from par4_ros.execution.simulated import SimulatedRobot

    settings = Settings.load()
    pick = CycleGeometry.adept(*[settings.cycle[k] for k in ("center", "length", "direction", "lift_height",
                                                             "clearance_height", "rotation")]).pick
    line, execution = SimulatedRobot.at_pose(settings, pick)
    return settings, line, execution


@pytest.mark.parametrize("dwell, cancel_after", [(0.0, 0.75), (10.0, 3.0)])
def test_cancel_ends_any_goal_within_the_stop_plus_a_margin(dwell, cancel_after):
    """goal_time_tolerance at its largest (60 s; 1e9 s is refused) and joints that never settle (an
    offset above the goal tolerance): the goal used to wait the whole goal_time after the stop."""
    from par4_ros.execution import Tolerances
    from par4_ros.execution.runner import STOP_SETTLE_MARGIN

    settings, line, execution = _line()
    c = settings.cycle
    geometry = CycleGeometry.adept(c["center"], c["length"], c["direction"], c["lift_height"],
                                   c["clearance_height"], c["rotation"], dwell)
    plan = execution.plan_cycle(geometry, settings.limits, True, settings)
    line.offset = np.full(4, 0.01)  # inside the path tolerance (0.05), outside the goal tolerance (0.005)
    line.cancel_at = line.t + settings.timing["start_delay"] + cancel_after
    outcome = execution.run_cycles(settings, geometry, plan, 5, Tolerances(0.05, 0.005, 60.0),
                                   line.cancel_requested, lambda _: None)
    assert outcome.code == Code.CANCELED
    stop = line.pieces[-1]
    assert stop.kind == "stop"
    ended = line.t - line.cancel_at
    assert ended <= stop.end - line.cancel_at + STOP_SETTLE_MARGIN + 0.05, ended
    assert ended < 1.0  # cancel_worst_s's goal


def test_an_aborted_goal_ends_its_stream():
    """joint_states stop (a frozen bridge): TIMED_OUT, a stop, and an empty trajectory after it, so a
    bridge that wakes up plays nothing more of the goal."""
    from par4_ros.execution import Tolerances

    settings, line, execution = _line()
    c = settings.cycle
    geometry = CycleGeometry.adept(c["center"], c["length"], c["direction"], c["lift_height"],
                                   c["clearance_height"], c["rotation"], c["dwell_time"])
    plan = execution.plan_cycle(geometry, settings.limits, True, settings)
    line.silent_after = line.t + settings.timing["start_delay"] + 0.5
    outcome = execution.run_cycles(settings, geometry, plan, 20, Tolerances(0.05, 0.005, 60.0),
                                   line.cancel_requested, lambda _: None)
    assert outcome.code == Code.TIMED_OUT
    assert getattr(line, "stream_ends", 0) == 1 and line.pieces[-1].kind == "stop"


@pytest.mark.parametrize("center", [[1e308, 1e308, 1e308], [0.0, -11.0, -0.9], [0.0, 0.0, float("nan")]])
def test_a_configured_cycle_centre_has_the_range_of_a_goals(center):
    """`ros2 param set /trajectory cycle.center [1e308, 1e308, 1e308]` was taken (only finiteness was
    checked): the configured centre has the range of a goal's, goal_fields.POSITION_RANGE."""
    from par4_ros.config import ConfigError
    from par4_ros.execution import Settings
    from par4_ros.execution.settings import default_parameters

    params = default_parameters()
    params["cycle"] = {**params["cycle"], "center": center}
    with pytest.raises(ConfigError, match="cycle.center"):
        Settings.from_parameters(params)
