"""The upper bound on the picked fraction (par4_ros.conveyor.bound): the clairvoyant queue against an
exhaustive search of tiny cases (every subset in every order), closed forms, a case by hand, the pair
floor from the planner, and the bound against the real planner on the same parts."""
import itertools
import math

import numpy as np
import pytest

from par4_ros.codes import Code
from par4_ros.config import _SOURCE_CONFIG, load_parameters
from par4_ros.conveyor import ConveyorConfig, PickPlaceJob
from par4_ros.conveyor.bound import line_bound, max_served, pair_floor, reachable_stretch
from par4_ros.conveyor.job import plan_ahead_run
from par4_ros.conveyor.line import LineSettings, SimulatedLine
from par4_ros.execution import Execution, RobotFeedback, Settings
from par4_ros.trajectory import ToolLimits, plan_arch

LIMITS = ToolLimits(3.8, 130.0, 20000.0)


def _feasible(order, entries, patience, service, free_from):
    """Serve these parts in this order, each as early as it can be: all within their windows?"""
    last = free_from - service
    for k in order:
        t = max(entries[k], last + service)
        if t > entries[k] + patience + 1e-12:
            return False
        last = t
    return True


def _exhaustive(entries, patience, service, free_from=-math.inf):
    best = 0
    n = len(entries)
    for size in range(n, 0, -1):
        for subset in itertools.combinations(range(n), size):
            if any(_feasible(order, entries, patience, service, free_from) for order in itertools.permutations(subset)):
                return size
    return best


@pytest.mark.parametrize("seed", range(40))
def test_the_queue_serves_as_many_as_any_order_of_any_subset(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 7))
    entries = np.sort(rng.uniform(0.0, 3.0, n))
    patience, service = float(rng.uniform(0.0, 1.5)), float(rng.uniform(0.1, 1.2))
    free_from = float(rng.uniform(-1.0, 1.0))
    assert max_served(entries, patience, service, free_from) == _exhaustive(entries, patience, service, free_from)
    # the order the parts are given in does not matter
    assert max_served(entries[::-1], patience, service, free_from) == _exhaustive(entries, patience, service, free_from)


def test_closed_forms_and_a_case_by_hand():
    # n parts at once, patience W, service S: floor(W / S) + 1 of them (at 0, S, 2S, ...)
    for n, W, S in ((10, 1.0, 0.3), (10, 0.29, 0.3), (2, 5.0, 1.0), (7, 2.0, 0.5)):
        assert max_served(np.zeros(n), W, S) == min(n, math.floor(W / S + 1e-12) + 1)
    # spaced at least S apart: every part, with no patience at all
    assert max_served(np.arange(20) * 0.4, 0.0, 0.4) == 20
    # infinite patience: every part
    assert max_served(np.random.default_rng(1).uniform(0, 1, 50), math.inf, 0.3) == 50
    # by hand, S = 1, W = 0.5: picks at 0 (part 0), 1.0 (part 0.6, by 1.1), part 0.9 would be due by 1.4
    # (next pick 2.0: lost; serving it instead of 0.6 needs 1.9 > 1.4 after part 0 too), 2.0 (part 2.0)
    assert max_served([0.0, 0.6, 0.9, 2.0], 0.5, 1.0) == 3
    # 0 and 0.8 (picks at 0, 1.0) or 0.8 and 1.2 (picks at 0.8, 1.8), never all three (a third pick at 2.0 > 1.8)
    assert max_served([0.0, 0.8, 1.2], 0.6, 1.0) == 2
    # the server is not free before free_from
    assert max_served([0.0, 0.5], 0.2, 0.1, free_from=0.3) == 1


def _config():
    return ConveyorConfig.from_parameters(load_parameters(_SOURCE_CONFIG / "conveyor.yaml"))


def test_the_pair_floor_is_two_planner_arches_over_the_shortest_crossing_and_the_dwells():
    config = _config()
    floor = pair_floor(config, LIMITS, spread=0.03)
    # the configured tray lies 305 mm across from the belt's centre line; a part 30 mm off it towards the tray
    assert floor.crossing == pytest.approx(0.305 - 0.03, abs=1e-9)
    z = config.belts[config.pick_belt].origin[2]
    arch = plan_arch([0.2, -0.1, z, 0.0], [0.2, -0.1 + floor.crossing, z, 0.0], config.lift_height,
                     config.clearance_height, LIMITS).duration
    assert floor.arch == pytest.approx(arch, rel=1e-9)
    assert floor.pair == pytest.approx(2 * arch + config.gripper.activation + config.gripper.release)
    assert pair_floor(config, LIMITS, spread=0.0).arch > floor.arch  # a longer crossing takes longer


def test_the_reachable_stretch_is_where_the_kinematics_reach_the_belt_line():
    settings = Settings.load()
    belt = _config().belts["infeed"]
    lo, hi = reachable_stretch(settings.kinematics, belt)
    assert lo < belt.window[0] and hi > belt.window[1]  # the configured window lies inside the reach
    for s, reachable in ((lo + 0.004, True), (hi - 0.004, True), (lo - 0.004, False), (hi + 0.004, False)):
        X = np.append(belt.origin + s * belt.unit, 0.0)
        assert (int(settings.kinematics.inverse(X).code) == Code.SUCCESS) == reachable, (s, lo, hi)


def test_the_planner_never_places_more_parts_than_the_bound_serves():
    settings = Settings.load()
    params = load_parameters(_SOURCE_CONFIG / "conveyor.yaml")
    config = ConveyorConfig.from_parameters(params)
    line_settings = LineSettings.from_parameters(params)
    line_settings.rate, line_settings.seed = 300.0, 3  # saturated: the planner loses parts
    belt = config.belts[config.pick_belt]
    execution = Execution(settings, RobotFeedback(settings.model.joint_names, 0.0), outputs=None)
    job = PickPlaceJob(config, settings, LIMITS)
    seconds = 6.0
    line = SimulatedLine(belt, line_settings, start=-2.0)
    home = belt.origin + 0.5 * sum(belt.window) * belt.unit
    plan_ahead_run(job, execution, line, np.append(home + [0, 0, config.lift_height], 0.0), 0.0, seconds)
    placed = [o for o in job.outcomes if o.status == "placed"]
    # the same parts (the line's own stream: the camera does not change it), up to the last pick
    bound = line_bound(settings.kinematics, config, line_settings, LIMITS, max(o.pick_time for o in placed))
    served = bound["served"]
    assert len(placed) >= 10
    assert len(placed) <= bound["window_served"] <= served < bound["parts"], (len(placed), bound)
