"""Conveyor picking without ROS: intercept arches against finite differences and the part's motion,
the tool-point limits, skipping parts that cannot be reached, and a short job on a simulated robot."""
import math
import time

import numpy as np
import pytest

from par4_ros.codes import Code
from par4_ros.config import _SOURCE_CONFIG, load_parameters
from par4_ros.conveyor import ConveyorConfig, MovingPose, Part, PickPlaceJob, plan_intercept, run_pick_place
from par4_ros.conveyor.line import LineSettings, SimulatedLine
from par4_ros.execution import Execution, RobotFeedback, Settings, Timeline
from par4_ros.execution.simulated import SimulatedRobot
from par4_ros.trajectory import ToolLimits, peaks

LIMITS = ToolLimits(3.8, 130.0, 20000.0)
LIFT, CLEARANCE = 0.025, 0.005


@pytest.fixture(scope="module")
def settings():
    return Settings.load()


def conveyor_config():
    return ConveyorConfig.from_parameters(load_parameters(_SOURCE_CONFIG / "conveyor.yaml"))


def belt_part(config, x, y_offset=0.0, yaw=0.3, stamp=0.0):
    belt = config.belts["infeed"]
    return belt.carry([x, belt.origin[1] + y_offset, belt.origin[2], yaw], stamp)


@pytest.mark.parametrize("v_start", [(0.0, 0.0), (0.5, 0.0)])
def test_intercept_meets_the_part_moving_with_it_and_matches_finite_differences(v_start):
    config = conveyor_config()
    target = belt_part(config, -0.12, 0.01, 0.4)
    start = np.array([0.05, 0.1525, -0.875, -0.2])
    arch = plan_intercept(start, np.array(v_start), 2.0, target, 0.035, LIFT, CLEARANCE, LIMITS)
    # at the arrival and all through the grip dwell: at the part, with the part's velocity
    local = np.linspace(arch.arrival, arch.duration, 50)
    state = arch.evaluate(local)
    expected = target.at(2.0 + local)
    assert np.max(np.abs(state[0] - expected)) < 1e-9
    assert np.max(np.linalg.norm(state[1, :, :3] - target.velocity, axis=1)) < 1e-9
    assert np.max(np.abs(state[2, :, :3])) < 1e-6 and np.max(np.abs(state[3, 1:, :3])) < 1e-6
    # the start state is the given one
    s0 = arch.evaluate(np.array([0.0]))
    assert np.allclose(s0[0, 0], start, atol=1e-12) and np.allclose(s0[1, 0, :2], v_start, atol=1e-12)
    # derivatives against central finite differences of the order below (position -> velocity -> ...)
    h = 1e-6
    t = np.linspace(0.001, arch.duration - 0.001, 400)
    plus, minus, mid = arch.evaluate(t + h), arch.evaluate(t - h), arch.evaluate(t)
    for order, tolerance in ((1, 1e-5), (2, 2e-3)):
        fd = (plus[order - 1] - minus[order - 1]) / (2 * h)
        # skip the samples next to a jerk step (the ruckig pieces), where central differences mislead
        assert np.median(np.abs(fd - mid[order])) < tolerance
        assert np.percentile(np.abs(fd - mid[order]), 95) < 50 * tolerance
    # below the clearance the tool moves only vertically relative to the frame it leaves or meets
    z = state_z = arch.evaluate(np.linspace(0, arch.duration, 2000))
    low = z[0, :, 2] < min(start[2], target.pose[2]) + CLEARANCE - 1e-6
    tt = np.linspace(0, arch.duration, 2000)
    frame_v = np.where((tt < arch.duration / 2)[:, None], np.append(v_start, 0.0)[None, :2], target.velocity[None, :2])
    assert np.max(np.abs(state_z[1, low, :2] - frame_v[low])) < 1e-9


def test_intercept_stays_within_the_tool_point_limits_between_two_belts():
    config = conveyor_config()
    target = config.belts["outfeed"].carry([-0.05, 0.1525, -0.875, 0.0], 1.0)
    start = np.array([0.1, -0.1525, -0.875, 0.5])
    arch = plan_intercept(start, np.array([0.5, 0.0]), 1.0, target, 0.035, LIFT, CLEARANCE, LIMITS)
    figures = peaks(arch.sample(1e-4))
    assert figures["speed"] <= LIMITS.max_speed * (1 + 1e-9)
    assert figures["acceleration"] <= LIMITS.max_acceleration * (1 + 1e-9)
    assert figures["jerk"] <= LIMITS.max_jerk * (1 + 1e-9)
    # the jerk-limited stop from the dwell (moving with the belt) reaches rest
    stop = arch.stop_from(arch.duration - 0.005)
    end = stop.evaluate(np.array([stop.duration]))
    assert np.max(np.abs(end[1, 0])) < 1e-9


def test_job_skips_parts_it_cannot_reach_and_reports_why(settings):
    config = conveyor_config()
    belt = config.belts["infeed"]
    # a window that (wrongly) reaches beyond the workspace: the checks, not the window, refuse the part
    config.belts["infeed"] = type(belt)(belt.name, belt.origin, belt.direction, belt.speed, (0.42, 1.6), belt.width)
    job = PickPlaceJob(config, settings, LIMITS)
    robot, execution = SimulatedRobot.at_pose(settings, [0.0, -0.1525, -0.85, 0.0])
    timeline = Timeline()
    timeline.add(job._hold_piece(execution, np.array([0.0, -0.1525, -0.85, 0.0]), 10.0, 0.02))  # noqa: SLF001
    belt = config.belts["infeed"]
    t0 = timeline.end
    # one about to leave the window, one beyond the workspace, one off the belt's side, one fine
    leaving = belt.origin[:2] + (belt.window[1] - 0.01) * belt.unit[:2]
    job.add_part(Part("late", "infeed", np.array([leaving[0], leaving[1], -0.875, 0.0]), t0))
    job.add_part(Part("far", "infeed", np.array([0.75, -0.1525, -0.875, 0.0]), t0))
    job.add_part(Part("aside", "infeed", np.array([-0.05, -0.35, -0.875, 0.0]), t0))
    job.add_part(Part("good", "infeed", np.array([-0.1, -0.1525, -0.875, 0.2]), t0))
    job.extend(execution, timeline, t0)
    reasons = {o.part_id: o.reason for o in job.outcomes if o.status == "skipped"}
    assert "leaves the pick window" in reasons["late"]
    assert reasons["far"].startswith(("pick arch: out of reach", "pick arch: joint limits"))
    assert "off the belt" in reasons["aside"]
    assert job.planned == 1 and [p.outcome.part_id for p in job.pending] == ["good"]
    assert [p.kind for p in timeline.pieces][1:3] == ["pick", "place"]
    assert job.pending[0].outcome.plan_position_error < 1e-6
    assert job.pending[0].outcome.plan_relative_speed < 1e-6


def test_job_picks_from_a_simulated_line_on_a_simulated_robot(settings):
    config = conveyor_config()
    robot, execution = SimulatedRobot.at_pose(settings, [0.0, -0.1525, -0.85, 0.0], lag=0.0)
    job = PickPlaceJob(config, settings, LIMITS, max_picks=3)
    line = SimulatedLine(config.belts["infeed"], LineSettings(rate=150.0, seed=3), start=robot.t - 1.0)
    switches = []
    original_sleep = robot.sleep

    def sleep(dt):  # the camera reports while the robot moves
        original_sleep(dt)
        for part in line.advance(robot.t):
            job.add_part(part)

    robot.sleep = sleep
    execution.sleep = sleep
    outcome = run_pick_place(execution, settings, job, execution.tolerances(settings), robot.cancel_requested,
                             on_switch=switches.append)
    assert outcome.code == Code.SUCCESS, outcome.message
    placed = [o for o in outcome.outcomes if o.status == "placed"]
    assert len(placed) == 3
    for o in placed:
        assert o.measured_position_error < 0.5e-3     # FK of the measured joints against the part
        assert o.measured_relative_speed < 0.02       # finite differences of 4 ms joint states
        assert o.plan_relative_speed < 1e-6 and o.plan_position_error < 1e-6
    # grip and release once per part, grip at the dwell start, in time order
    assert [s.grip for s in switches] == [True, False] * 3
    assert [s.t for s in switches] == sorted(s.t for s in switches)
    assert math.isclose(switches[0].t, placed[0].pick_time, abs_tol=1e-9)


class RealTimeRobot(SimulatedRobot):
    """The simulated robot on the wall clock: sleep() sleeps, then plays up to the time it is now."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.offset_clock = self.t - time.monotonic()

    def sleep(self, dt):
        time.sleep(dt)
        SimulatedRobot.sleep(self, max(0.0, time.monotonic() + self.offset_clock - self.t))


def test_a_slow_planner_never_delays_the_monitor_and_cancel_stops_at_rest(settings):
    """The job plans in a thread of its own: with every plan taking 0.2 s more (a loaded machine), the
    monitor keeps ticking while it plans, the robot plays one gap-free stream, both picks are placed, and a
    cancel stops the robot jerk-limited, at rest, with every part's outcome in the result."""
    from par4_ros.conveyor.job import planning_time_ms

    taken = planning_time_ms(settings, conveyor_config(), LIMITS)
    if taken > 40.0:  # a few ms idle; 0.2 s on top of plans this slow leaves parts no time to be reached
        pytest.skip(f"planning one intercept arch takes {taken:.0f} ms here now: machine too loaded to plan in real time")
    config = conveyor_config()
    config.belts["infeed"] = config.belts["infeed"].with_speed(0.2)
    q0 = settings.kinematics.inverse(np.array([[0.0, -0.1525, -0.85, 0.0]])).q[0]
    robot = RealTimeRobot(settings, q0, lag=0.0)
    execution = Execution(settings, robot.robot, robot, now=robot.now, sleep=robot.sleep)
    robot.sleep(0.05)
    line = SimulatedLine(config.belts["infeed"], LineSettings(rate=120.0, seed=3), start=robot.t - 1.5)
    feed = robot.sleep

    def sleep(dt):
        feed(dt)
        for part in line.advance(robot.t):
            job.add_part(part)

    execution.sleep = sleep
    plans = []  # (start, end) of every slowed plan, on the robot's clock (it advances as the monitor ticks)

    def slow(plan_pick):
        def planned(*args, **kwargs):
            started = robot.t
            time.sleep(0.2)
            try:
                return plan_pick(*args, **kwargs)
            finally:
                plans.append((started, robot.t))
        return planned

    job = PickPlaceJob(config, settings, LIMITS, max_picks=2)
    job._plan_pick = slow(job._plan_pick)  # noqa: SLF001
    robot.cancel_at = robot.t + 30.0  # never hangs (a canceled run fails below)
    outcome = run_pick_place(execution, settings, job, execution.tolerances(settings), robot.cancel_requested,
                             planner_thread=True)
    assert outcome.code == Code.SUCCESS, outcome.message
    assert [o.index for o in outcome.outcomes if o.status == "placed"] == [0, 1]
    # the monitor ticked (published the reference) all through every plan; planning in its own tick
    # would leave none inside any plan
    ticks = np.array([wall for wall, _ in robot.references])
    assert len(plans) >= 2
    inside = [np.count_nonzero((ticks > start) & (ticks < end)) for start, end in plans]
    assert sum(inside) >= 3 * len(plans), inside  # (a loaded machine may stall the whole process at times)
    starts = np.array([p.start for p in robot.pieces])
    ends = np.array([p.end for p in robot.pieces])
    assert np.all(np.abs(starts[1:] - ends[:-1]) < 1e-9)  # one stream: every piece joins the last

    # until canceled: cancel while the first pick runs; the stop ends at rest, outcomes say what became of it
    job = PickPlaceJob(config, settings, LIMITS, max_picks=0)
    job._plan_pick = slow(job._plan_pick)  # noqa: SLF001
    decided = []

    def on_outcome(o):
        decided.append(o)
        if o.status == "placed":
            robot.cancel_at = robot.t
    robot.pieces.clear()
    robot.cancel_at = robot.t + 30.0
    outcome = run_pick_place(execution, settings, job, execution.tolerances(settings), robot.cancel_requested,
                             on_outcome=on_outcome, planner_thread=True)
    assert outcome.code == Code.CANCELED, outcome.message
    assert robot.pieces[-1].kind == "stop"
    assert np.allclose(robot.pieces[-1].out_qd[-1], 0.0, atol=1e-9)
    assert any(o.status == "placed" for o in outcome.outcomes)
    assert all(o.status in ("placed", "skipped", "picked", "aborted") for o in outcome.outcomes)
    assert [o.part_id for o in decided] == [o.part_id for o in outcome.outcomes]


def test_par4_analyze_reports_the_conveyor_figures_of_a_pick_bag(tmp_path, capsys, settings):
    """A bag of two picks (joint_states from the IK of a tool that rides 1 mm beside the part through
    the second dwell) and a skipped part: par4-analyze prints the conveyor figures, and the position
    error it measures is the 1 mm put in."""
    pytest.importorskip("rclpy")
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import JointState

    from par4_msgs.msg import GripperCommand, PickEvent
    from par4_ros.analysis_cli import main
    from par4_ros.bag import BagWriter

    def stamp(msg_time, t):
        msg_time.sec, msg_time.nanosec = int(t), int(round((t - int(t)) * 1e9))

    velocity = np.array([0.5, 0.0, 0.0])
    # (id, pick time, pose, lateral offset, the tool's speed along the belt beyond the part's, stamp jitter):
    # p3 drifts 4 mm/s ahead of its part with its joint states stamped 40 us off every other sample (as
    # the simulated drives' lockstep physics against late SYNCs)
    picks = [("p1", 100.0, np.array([-0.1, -0.1525, -0.875]), 0.0, 0.0, 0.0),
             ("p2", 100.4, np.array([-0.05, -0.1525, -0.875]), 1e-3, 0.0, 0.0),
             ("p3", 100.8, np.array([0.0, -0.1525, -0.875]), 0.0, 0.004, 4e-5)]
    bag = tmp_path / "bag"
    messages = []
    for part_id, t, position, offset, drift, jitter in picks:
        event = PickEvent(part_id=part_id, belt="infeed", status=PickEvent.PLACED, pick_index=len(messages))
        stamp(event.header.stamp, t)
        stamp(event.pick_time, t)
        stamp(event.place_time, t + 0.25)
        event.pick_pose.position.x, event.pick_pose.position.y, event.pick_pose.position.z = position
        event.part_velocity.x = velocity[0]
        messages.append(("/pick_events", "par4_msgs/msg/PickEvent", t + 0.3, event))
        command = GripperCommand(grip=True, part_id=part_id, delay=0.035)
        stamp(command.header.stamp, t)
        messages.append(("/gripper_command", "par4_msgs/msg/GripperCommand", t - 0.05, command))
        for k, tt in enumerate(np.arange(t - 0.05, t + 0.08, 0.004)):
            X = np.append(position + velocity * (tt - t) + [drift * (tt - t), offset, 0.0], 0.0)
            state = JointState(name=list(settings.model.joint_names),
                               position=settings.kinematics.inverse(X[None, :]).q[0].tolist())
            stamp(state.header.stamp, tt + jitter * (k % 2))
            messages.append(("/joint_states", "sensor_msgs/msg/JointState", tt, state))
    skipped = PickEvent(part_id="p3", belt="infeed", status=PickEvent.SKIPPED,
                        reason="leaves the pick window before it can be reached (at 0.9 m)")
    messages.append(("/pick_events", "par4_msgs/msg/PickEvent", 101.0, skipped))
    with BagWriter(bag) as writer:
        channels = {}
        for topic, type_name, t, msg in sorted(messages, key=lambda m: m[2]):
            if topic not in channels:
                channels[topic] = writer.add_topic(topic, type_name)
            writer.write(channels[topic], int(t * 1e9), serialize_message(msg))
    assert main([str(bag), "--out", str(tmp_path / "out"), "--no-plots"]) == 0
    text = capsys.readouterr().out
    assert "conveyor picking:" in text and "3 placed" in text and "1 skipped" in text, text
    assert "1 leaves the pick window before it can be reached" in text, text
    report = __import__("json").loads((tmp_path / "out" / "conveyor.json").read_text())
    errors = {p["part_id"]: p["position_error"] for p in report["picks"]}
    assert errors["p1"] < 1e-6 and abs(errors["p2"] - 1e-3) < 1e-5, errors
    # the relative speed sample to sample, and over the dwell (Theil-Sen slope): the jitter of the
    # stamps shows in the first (0.5 m/s x 40 us over 4 ms: ~5 mm/s more), hardly in the second
    figures = {p["part_id"]: p for p in report["picks"]}
    assert figures["p1"]["relative_speed"] < 1e-6 and figures["p1"]["dwell_relative_speed"] < 1e-6, figures["p1"]
    assert figures["p3"]["relative_speed"] > 8e-3, figures["p3"]
    assert abs(figures["p3"]["dwell_relative_speed"] - 4e-3) < 0.5e-3, figures["p3"]


def test_intercepts_use_the_limits_left_by_the_drift_and_stay_within_them():
    """Across the tray -> belt and belt -> tray arches of random poses (the drift along the arch, across
    it and in between): sampled at 50 us the summed tool point stays within every limit, and the arch
    gets more than the triangle inequality would leave it (the drift across it adds as squares)."""
    from par4_ros.conveyor.intercept import _directional_cap

    config = conveyor_config()
    belt = config.belts["infeed"]
    rng = np.random.default_rng(4)
    speeds = []
    for _ in range(12):
        x = rng.uniform(belt.origin[0] + belt.window[0], belt.origin[0] + belt.window[1])
        target = belt_part(config, x, rng.uniform(-0.03, 0.03), rng.uniform(-0.5, 0.5))
        start = np.array([rng.uniform(-0.1, 0.1), 0.1525, -0.875, 0.0])
        pick = plan_intercept(start, np.zeros(2), 0.0, target, 0.035, LIFT, CLEARANCE, LIMITS)
        end = pick.evaluate(np.array([pick.duration]))
        tray = MovingPose.fixed([rng.uniform(-0.1, 0.1), 0.1525, -0.875, 0.0])
        place = plan_intercept(end[0, 0], end[1, 0], pick.duration, tray, 0.035, LIFT, CLEARANCE, LIMITS)
        for arch in (pick, place):
            figures = peaks(arch.sample(5e-5))
            assert figures["speed"] <= LIMITS.max_speed * (1 + 1e-9)
            assert figures["acceleration"] <= LIMITS.max_acceleration * (1 + 1e-9)
            assert figures["jerk"] <= LIMITS.max_jerk * (1 + 1e-9)
            speeds.append(arch.info["reserve"][0])
    # belt speed 0.5 m/s: the triangle inequality would leave every arch 3.3 m/s; only arches that run
    # mostly along the belt get about that little
    assert min(speeds) >= LIMITS.max_speed - 0.5 and np.median(speeds) > LIMITS.max_speed - 0.1
    # the bound itself: triangle along the drift, squares across it
    assert math.isclose(_directional_cap(3.8, 0.5, 0.5), 3.3)
    assert math.isclose(_directional_cap(3.8, 0.0, 0.5), math.sqrt(3.8**2 - 0.25))


def test_tray_cells_nearest_to_the_place_once_per_tray():
    """Each part goes to the free cell nearest where its place arch heads; a tray's cells are taken
    once each, then the next tray starts empty; without a point they are taken in turn."""
    from par4_ros.conveyor.belts import PlaceTargets

    cells = [np.array([x, 0.1525, -0.875, 0.0]) for x in (-0.1, -0.05, 0.0, 0.05, 0.1)]
    tray = PlaceTargets("tray", cells)
    taken = []
    for near_x in (0.2, 0.2, -0.3, 0.2, 0.2, 0.2):
        pose, key = tray.next_target(0.0, near=(near_x, -0.15))
        assert np.allclose(pose.pose, cells[key]) and not np.any(pose.velocity)
        tray.commit(key)
        taken.append(key)
    assert taken == [4, 3, 0, 2, 1, 4]  # the last cell of a tray is whatever is left; then a new tray
    in_turn = PlaceTargets("tray", cells)
    keys = []
    for _ in range(6):
        keys.append(in_turn.next_target(0.0)[1])
        in_turn.commit(keys[-1])
    assert keys == [0, 1, 2, 3, 4, 0]


def test_the_simulated_line_is_the_same_for_a_seed_however_it_is_polled():
    """The parts (entry times, offsets, yaws) do not depend on how often the camera is polled: plans
    that poll the line at other times are compared on the same parts."""
    config = conveyor_config()
    belt = config.belts["infeed"]
    lines = [SimulatedLine(belt, LineSettings(rate=150.0, seed=9)) for _ in range(2)]
    for t in np.arange(0.0, 6.0, 0.01):
        lines[0].advance(t)
    for t in np.arange(0.0, 6.0, 0.37):
        lines[1].advance(t)
    lines[1].advance(6.0)
    first, second = ([(p.id, p.t0, *p.pose) for p in line.parts] for line in lines)
    assert len(first) > 10 and first == second


@pytest.mark.parametrize("c", [-0.2, -0.03, 0.0, 0.01, 0.05, 0.3])
def test_the_drift_share_range_is_the_range_of_s_plus_c_s_prime(c):
    """The closed-form range of S + c S' (the drift's velocity, correction included, is V_A + that dV)
    against 100001 samples of it: the speed bound needs no samples of the arch."""
    from par4_ros.conveyor.intercept import _drift_share_range, _smoothstep

    tau = np.linspace(0.0, 1.0, 100001)
    s, d1, *_ = _smoothstep(tau)
    values = s + c * d1
    low, high = _drift_share_range(c)
    assert math.isclose(low, values.min(), abs_tol=1e-9) and math.isclose(high, values.max(), abs_tol=1e-9)


def test_a_part_upstream_of_the_window_is_met_at_the_window_start_without_holding_longer(settings):
    """From rest at the tray, a part that is not in the window yet is met right where it enters it
    (the start shifted until the arrival is inside: one shift alone missed by millimetres, and the
    robot then held 0.1 s more), with no hold in between."""
    config = conveyor_config()
    belt = config.belts["infeed"]
    lo = belt.window[0]
    for travel in (0.1, 0.2, 0.26):  # the arch takes ~0.16 s: all would arrive before the window
        job = PickPlaceJob(config, settings, LIMITS)
        robot, execution = SimulatedRobot.at_pose(settings, [-0.1, 0.1525, -0.875, 0.0])
        timeline = Timeline()
        timeline.add(job._hold_piece(execution, np.array([-0.1, 0.1525, -0.875, 0.0]), 10.0, 0.02))  # noqa: SLF001
        t0 = timeline.end
        xy = belt.origin[:2] + travel * belt.unit[:2]
        job.add_part(Part("p", "infeed", np.array([xy[0], xy[1], -0.875, 0.0]), t0))
        job.extend(execution, timeline, t0)
        assert job.planned == 1, [p.kind for p in timeline.pieces]
        kinds = [p.kind for p in timeline.pieces]
        assert set(kinds[:kinds.index("pick")]) == {"hold"} and kinds[kinds.index("pick") + 1] == "place"
        met = float(belt.travel(job.pending[0].outcome.pick_pose))
        assert lo <= met <= lo + 1e-3, met


def test_a_plan_slowed_by_a_stall_does_not_shut_the_job_out_for_good(settings):
    """One plan that took a second (the machine stalled) set the next starts 1.5 s further ahead: every
    part had left the window by then and was skipped, no plan was made whose time would replace it, and
    the job skipped every part until it ended (par4_sim on 2 cores: 0 placed, 88 skipped). The planning
    time of a plan now counts for LATENCY_MEMORY s only."""
    from par4_ros.conveyor.job import LATENCY_MEMORY, Tail

    config = conveyor_config()
    belt = config.belts["infeed"]
    robot, execution = SimulatedRobot.at_pose(settings, [0.0, -0.1525, -0.85, 0.0])
    timeline = Timeline()
    timeline.add(PickPlaceJob(config, settings, LIMITS)._hold_piece(  # noqa: SLF001
        execution, np.array([0.0, -0.1525, -0.85, 0.0]), 10.0, 0.02))
    middle = belt.origin[:2] + 0.45 * belt.unit[:2]  # inside the window, 0.38 m before its end

    def propose_with(latency_age: float):
        job = PickPlaceJob(config, settings, LIMITS)
        job.adaptive, job.min_lookahead = True, 0.25  # a threaded planner on a real clock (run_pick_place)
        job.latencies = [(time.monotonic() - latency_age, 1.0)]  # a plan that took 1 s
        job.add_part(Part("mid", "infeed", np.array([middle[0], middle[1], -0.875, 0.0]), 10.0))
        proposal = job.propose(execution, Tail.of(timeline), 10.0)
        return job, proposal

    job, proposal = propose_with(0.0)  # just now: starts 1.5 s ahead, the part is gone by then
    assert proposal is None and [o.reason for o in job.outcomes] == ["left the pick window before the robot was free"]
    job, proposal = propose_with(LATENCY_MEMORY + 0.5)  # long ago: planned as usual
    assert proposal is not None and proposal.record[0].id == "mid" and not job.outcomes


@pytest.mark.parametrize("section, key, value", [
    ("place", "pitch", [0.0]),                           # one number: IndexError took the trajectory node down
    ("place", "pitch", [math.nan, 0.05]),
    ("place", "pitch", [1e308, 1e308]),                  # overflowed to infinite tray cells
    ("place", "pitch", [0.05, 0.05, 0.05]),
    ("place", "origin", [math.nan, 0.1525, -0.875]),
    ("place", "origin", [1e308, 0.1525, -0.875]),
    ("place", "yaw", math.nan),
    ("place", "pitch", 0.05),                            # a number where a tray needs two
    ("infeed", "direction", math.inf),
    ("infeed", "width", math.nan),
    ("infeed", "origin", [1e308, 0.0, -0.875]),
    (None, "part_height", math.nan),
    (None, "lookahead", -1.0),
    (None, "lookahead", math.nan),
])
def test_a_bad_conveyor_setting_is_a_config_error_naming_it(section, key, value):
    """Found by `ros2 param set /trajectory conveyor.place.pitch [0.0]` (a fuzz pass of every parameter):
    the node's parameter callback only turns ConfigError into a refusal, so anything else ended the
    trajectory node. Every bad value is a ConfigError that names the setting."""
    from par4_ros.config import ConfigError

    params = load_parameters(_SOURCE_CONFIG / "conveyor.yaml")
    conveyor = params["conveyor"]
    (conveyor[section] if section else conveyor)[key] = value
    with pytest.raises(ConfigError) as error:
        ConveyorConfig.from_parameters(params)
    assert key in str(error.value) and "\n" not in str(error.value), str(error.value)
