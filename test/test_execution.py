"""The goal execution core (par4_ros.execution) without ROS: a simulated clock, and a bridge double
that plays the sent pieces with the contract's semantics (stamp = start, a later piece replaces the
rest from its start on) and reports the joints a few ms late, like a servo that follows."""
import numpy as np
import pytest

from par4_ros.codes import Code
from par4_ros.execution import Event, Settings, Tolerances
from par4_ros.execution.simulated import SimulatedRobot
from par4_ros.trajectory import CycleGeometry

PICK = np.array([-0.1525, 0.0, -0.875, 0.0])  # the configured Adept cycle's start point


@pytest.fixture(scope="module")
def settings():
    return Settings.load()


def make_line(settings, at=PICK):
    return SimulatedRobot.at_pose(settings, at)


def run_cycles(settings, line, execution, n, tolerances=None):
    geometry = CycleGeometry.adept(*[settings.cycle[k] for k in ("center", "length", "direction", "lift_height",
                                                                 "clearance_height", "rotation", "dwell_time")])
    plan = execution.plan_cycle(geometry, settings.limits, True, settings)
    tolerances = tolerances or execution.tolerances(settings)
    feedback = []
    outcome = execution.run_cycles(settings, geometry, plan, n, tolerances, line.cancel_requested, feedback.append)
    return plan, outcome, feedback


def test_run_cycles_measures_every_cycle_at_its_planned_time(settings):
    line, execution = make_line(settings)
    plan, outcome, feedback = run_cycles(settings, line, execution, 5)
    assert outcome.code == Code.SUCCESS, outcome.message
    # a constant lag leaves every measured cycle time equal to the planned one (to the sampling)
    assert outcome.cycle_times == pytest.approx([plan.duration] * 5, abs=2 * line.period)
    kinds = [e[0] for e in line.events]
    assert kinds[0] == Event.RUN_START and kinds[-1] == Event.RUN_END
    assert kinds.count(Event.CYCLE_START) == kinds.count(Event.CYCLE_END) == 5
    assert [m.cycle_index for m in line.measured] == list(range(5))
    assert max(m.max_tool_tracking_error for m in line.measured) < 0.01  # 4 ms of lag at 2.5 m/s
    assert feedback and {f.cycle_index for f in feedback} <= set(range(5))
    # the command rests at the start point, where the next goal starts from without an approach
    assert np.allclose(execution.last_command, settings.kinematics.inverse(PICK[None, :]).q[0], atol=1e-9)


def test_a_late_start_reported_late_still_measures_every_cycle(settings):
    """The first trajectory reaches the bridge 0.6 s after its start time (the bridge starts it then and
    plays the stream 0.6 s late, its playback delay), and the drive_states that say so arrive 0.5 s
    after their stamps (a loaded machine): the cycles are measured on the delay each measurement was
    taken with, not the one known when it arrived (which put cycle 0 outside its window in CI)."""
    line, execution = make_line(settings)
    line.late_start, line.drive_state_period, line.drive_state_lag = 0.6, 0.02, 0.5
    line.sleep(0.5)  # drive_states flow (late) before the goal, as from a running bridge
    plan, outcome, _ = run_cycles(settings, line, execution, 5)
    assert outcome.code == Code.SUCCESS, outcome.message
    assert outcome.cycle_times == pytest.approx([plan.duration] * 5, abs=2 * line.period)


def test_an_unmeasured_cycle_is_explained_by_what_the_record_holds(settings):
    """joint_states that stop arriving for 0.3 s around a cycle's start leave it unmeasured, and the
    outcome says what the record holds there (the gap), so a user can tell lost samples from a robot
    that never came back to the start point."""
    line, execution = make_line(settings)
    start = line.t + settings.timing["start_delay"]
    period = 0.3752655860994599  # the configured cycle (checked below)
    original = line.robot.joint_state
    gap = (start + 2 * period - 0.15, start + 2 * period + 0.15)

    def lossy(q, stamp, now, velocity=None):
        if not gap[0] <= stamp <= gap[1]:
            original(q, stamp, now, velocity)

    line.robot.joint_state = lossy
    plan, outcome, _ = run_cycles(settings, line, execution, 4)
    assert plan.duration == pytest.approx(period, abs=0.01)
    unmeasured = [k for k, t in enumerate(outcome.cycle_times) if not np.isfinite(t)]
    assert unmeasured and set(unmeasured) <= {1, 2}, outcome.cycle_times
    # cycle 2's start fell in the gap (it ends cycle 1 and starts cycle 2): said so, and its neighbours
    # are shown with their samples in
    assert "cycle 2: no samples within 100 ms of its start" in outcome.unmeasured, outcome.unmeasured
    assert "cycle 1: " in outcome.unmeasured and "largest gap 4 ms" in outcome.unmeasured, outcome.unmeasured


def test_joint_states_that_arrive_late_do_not_fail_a_goal_that_settled_in_time(settings):
    """Every joint state reaches the node 0.7 s after its stamp (longer than the goal time tolerance):
    the goal is judged on the measurements' stamps, so it succeeds with every cycle measured (judged on
    arrival it failed GOAL_TOLERANCE_VIOLATED: the newest samples were still mid-cycle at the deadline)."""
    line, execution = make_line(settings)
    line.state_lag = 0.7
    line.sleep(1.0)  # the late stream has begun
    tolerances = Tolerances(settings.tolerances["path"], settings.tolerances["goal"], 0.5)
    plan, outcome, _ = run_cycles(settings, line, execution, 3, tolerances)
    assert outcome.code == Code.SUCCESS, outcome.message
    assert outcome.cycle_times == pytest.approx([plan.duration] * 3, abs=2 * line.period)


def test_a_robot_that_never_settles_still_fails_on_the_stamps(settings):
    """The same late stream with a joint that stays 0.02 rad off: a sample stamped after the deadline
    shows it outside the goal tolerance, and the goal fails with GOAL_TOLERANCE_VIOLATED."""
    line, execution = make_line(settings)
    line.state_lag = 0.7
    line.sleep(1.0)
    tolerances = Tolerances(1.0, settings.tolerances["goal"], 0.5)  # the path check is not the subject
    geometry = CycleGeometry.adept(*[settings.cycle[k] for k in ("center", "length", "direction", "lift_height",
                                                                 "clearance_height", "rotation", "dwell_time")])
    plan = execution.plan_cycle(geometry, settings.limits, True, settings)
    t_end = line.t + settings.timing["start_delay"] + 2 * plan.duration
    original = line.commanded
    line.commanded = lambda t: original(t) + (np.array([0.0, 0.02, 0.0, 0.0]) if t > t_end - 0.05 else 0.0)
    outcome = execution.run_cycles(settings, geometry, plan, 2, tolerances, line.cancel_requested)
    assert outcome.code == Code.GOAL_TOLERANCE_VIOLATED, outcome.message


def test_measurements_later_than_the_judging_window_say_so_not_a_goal_error(settings):
    """joint_states that reach the node 2 s after their stamps (a starved bridge at load 15 published
    them that late, seen in a fuzz pass) from a robot that settles exactly: no sample stamped after
    the deadline comes within timing.state_timeout, so the end state is unknown. The answer said
    GOAL_TOLERANCE_VIOLATED "final joint error 1.575e-06 rad above the goal tolerance 0.005 rad", a
    statement that is false; it is TIMED_OUT naming the late measurements."""
    line, execution = make_line(settings)
    line.state_lag = 2.0
    line.sleep(2.5)  # the late stream has begun
    tolerances = Tolerances(settings.tolerances["path"], settings.tolerances["goal"], 0.5)
    _, outcome, _ = run_cycles(settings, line, execution, 1, tolerances)
    assert outcome.code == Code.TIMED_OUT, (outcome.code, outcome.message)
    assert "above the goal tolerance" not in outcome.message, outcome.message
    assert "no joint_states stamped after" in outcome.message, outcome.message
    # a bridge that lags may still play the goal: its end says nothing of it may play on (a next goal's
    # trajectory was refused, starting 0.378 rad from where the lagging bridge still commanded)
    assert getattr(line, "stream_ends", 0) == 1


def test_cancel_stops_jerk_limited_and_reports_the_completed_cycles(settings):
    line, execution = make_line(settings)
    line.cancel_at = line.t + settings.timing["start_delay"] + 2.5 * 0.3
    plan, outcome, _ = run_cycles(settings, line, execution, 50)
    assert outcome.code == Code.CANCELED
    assert 1 <= len(outcome.cycle_times) < 10
    # the stop ends at rest (joint velocity and acceleration zero), planned within the joint limits
    stop = line.pieces[-1]
    assert stop.kind == "stop" and stop.duration > 0.01
    assert np.max(np.abs(stop.out_qd[-1])) < 1e-6 and np.max(np.abs(stop.out_qdd[-1])) < 1e-3
    assert np.max(np.abs(stop.out_qd)) <= settings.model.limits.velocity_max
    start = stop.start
    # and it joins the motion it replaced without a jump (finite differences of the command)
    t = np.arange(start - 0.02, start + 0.02, 1e-4)
    q = np.array([line.commanded(x) for x in t])
    assert np.max(np.abs(np.diff(q, axis=0))) < 30.0 * 1e-4 * 1.5  # below the joint speed limit's step


def test_every_piece_the_stop_included_goes_out_the_transport_margin_ahead_of_its_start(settings):
    """timing.start_delay is the margin from sending a trajectory to its start: the stop gets it too.
    Met on the real stack (drive_mode ip_buffered, load 5-9): the stop, planned 50 ms ahead, reached
    the bridge 62-220 ms after it was sent (planning, DDS, a stopped-in-time check), started after the
    records already in the drives, and was refused; 5 of 6 cancels ended in a quick stop at 360-540
    rad/s^2 (the plan's joints peak at 240) instead of the jerk-limited stop."""
    line, execution = make_line(settings)
    sent = []
    send = line.send
    line.send = lambda piece: (sent.append((line.t, piece)), send(piece))
    line.cancel_at = line.t + settings.timing["start_delay"] + 2.5 * 0.3
    plan, outcome, _ = run_cycles(settings, line, execution, 50)
    assert outcome.code == Code.CANCELED
    assert sent[-1][1].kind == "stop"
    margin = settings.timing["start_delay"]
    assert all(piece.start - at >= margin - 1e-9 for at, piece in sent), \
        [(piece.kind, round(piece.start - at, 4)) for at, piece in sent]


def test_a_cancel_whose_stop_planning_ate_its_margin_is_planned_again_from_further_ahead(settings, monkeypatch):
    """On a loaded machine the stop's plans and checks can take most of the transport margin: a stop
    sent then reaches the bridge after its start, is refused, and the bridge quick-stops (seen under
    load). Here every check after the cancel takes 0.1 s of the clock: the stop planned 0.15 s ahead is
    ready 0.1 s later, so it is planned again from 0.25 s ahead and goes out with the margin left. Every
    piece before it went out before it (one sent after it would replace it)."""
    line, execution = make_line(settings)
    sent = []
    send = line.send
    line.send = lambda piece: (sent.append((line.t, piece)), send(piece))
    line.cancel_at = line.t + settings.timing["start_delay"] + 2.5 * 0.3
    check = settings.checker.check

    def slow_after_the_cancel(trajectory):
        if line.t >= line.cancel_at:
            line.sleep(0.1)
        return check(trajectory)
    monkeypatch.setattr(settings.checker, "check", slow_after_the_cancel)
    warnings = []
    monkeypatch.setattr(execution.logger, "warning", warnings.append)
    _, outcome, _ = run_cycles(settings, line, execution, 50)
    assert outcome.code == Code.CANCELED, outcome.message
    at, stop = sent[-1]
    assert stop.kind == "stop"
    assert stop.start - at >= 0.5 * settings.timing["start_delay"], stop.start - at
    assert stop.start - at <= settings.timing["start_delay"] + 1e-9, stop.start - at  # planned again once, not more
    assert sum("stop planned again" in w for w in warnings) == 1, warnings
    assert sent[-1][1] is stop  # nothing after it (a piece sent after the stop would replace it)
    assert all(piece.start < stop.start for at_, piece in sent[:-1] if at_ == at)  # those sent with it: before it
    # it joins the motion it replaced without a jump, from where it takes over
    t = np.arange(stop.start - 0.02, stop.start + 0.02, 1e-4)
    q = np.array([line.commanded(x) for x in t])
    assert np.max(np.abs(np.diff(q, axis=0))) < 30.0 * 1e-4 * 1.5


def test_a_fault_stop_takes_over_with_the_short_lead_a_cancel_with_the_transport_margin(settings):
    """A tracking fault (a joint that stops following mid-run) stops min(50 ms, start_delay) ahead of when
    it is decided: following the plan the whole transport margin longer after a fault is the wrong
    direction (a late stop ends in the bridge's quick stop, the safe result). A cancel takes over
    start_delay ahead, so that it reaches the bridge before the records already in the drives."""
    start_delay = settings.timing["start_delay"]
    short = min(0.05, start_delay)
    assert short < start_delay  # the configured margin tells the two apart

    def stop_lead(fault):
        line, execution = make_line(settings)
        sent = []
        send = line.send
        line.send = lambda piece: (sent.append((line.t, piece)), send(piece))
        if fault:
            t_fault = line.t + start_delay + 2.5 * 0.3
            commanded = line.commanded
            line.commanded = lambda t: commanded(t) + (np.array([0.0, 0.08, 0.0, 0.0]) if t > t_fault else 0.0)
        else:
            line.cancel_at = line.t + start_delay + 2.5 * 0.3
        _, outcome, _ = run_cycles(settings, line, execution, 50)
        assert outcome.code == (Code.PATH_TOLERANCE_VIOLATED if fault else Code.CANCELED), outcome.message
        at, stop = sent[-1]
        assert stop.kind == "stop"
        return stop.start - at

    assert stop_lead(True) == pytest.approx(short, abs=1e-6)
    assert stop_lead(False) == pytest.approx(start_delay, abs=1e-6)


def test_move_to_reaches_the_target_and_the_path_tolerance_aborts(settings):
    line, execution = make_line(settings)
    target = np.array([0.1, 0.05, -0.9, 0.3])
    outcome = execution.move_to(settings, target, settings.limits, True, True, 0.025,
                                execution.tolerances(settings), line.cancel_requested)
    assert outcome.code == Code.SUCCESS, outcome.message
    assert np.allclose(execution.last_command, settings.kinematics.inverse(target[None, :]).q[0], atol=1e-9)
    line.offset = np.array([0.0, 0.08, 0.0, 0.0])  # a joint that does not follow
    outcome = execution.move_to(settings, PICK, settings.limits, True, True, 0.025,
                                execution.tolerances(settings), line.cancel_requested)
    assert outcome.code == Code.PATH_TOLERANCE_VIOLATED and "path tolerance" in outcome.message


def test_a_goal_ends_only_when_the_measured_joint_speeds_are_at_rest(settings):
    """Where joint_states carry velocities, a goal ends when the joints are within the goal tolerance
    and every measured speed is at most tolerances.stopped_velocity: a servo whose tail still creeps
    (0.05 rad/s, positions already within the tolerance) holds the result back until it stops, and one
    that never stops fails GOAL_TOLERANCE_VIOLATED saying so. Without velocities, positions only."""
    target = np.array([0.1, 0.05, -0.9, 0.3])
    stopped = settings.tolerances["stopped_velocity"]
    assert 0 < stopped < 0.05

    def move(line, execution):
        start = line.t
        outcome = execution.move_to(settings, target, settings.limits, True, True, 0.025,
                                    execution.tolerances(settings), line.cancel_requested)
        return outcome, line.t - start

    line, execution = make_line(settings)
    outcome, plain = move(line, execution)  # no velocities: settles on positions a few samples after the end
    assert outcome.code == Code.SUCCESS, outcome.message

    line, execution = make_line(settings)
    creep_until = line.t + plain + 0.2
    line.velocity = lambda t: [0.05 if t < creep_until else 0.2 * stopped, 0.0, 0.0, 0.0]
    outcome, creeping = move(line, execution)
    assert outcome.code == Code.SUCCESS, outcome.message
    assert plain + 0.2 <= creeping <= plain + 0.2 + 4 * line.period, (plain, creeping)

    line, execution = make_line(settings)
    line.velocity = lambda t: [0.0, 0.0, -0.05, 0.0]
    outcome, _ = move(line, execution)
    assert outcome.code == Code.GOAL_TOLERANCE_VIOLATED and "still moving" in outcome.message, outcome.message


def test_silence_aborts_with_timed_out_and_a_busy_execution_refuses(settings):
    line, execution = make_line(settings)
    line.silent_after = line.t + 0.4
    tolerances = Tolerances(settings.tolerances["path"], settings.tolerances["goal"], 0.2)
    _, outcome, _ = run_cycles(settings, line, execution, 20, tolerances)
    assert outcome.code == Code.TIMED_OUT
    assert execution.acquire() and not execution.acquire()
    execution.release()
    assert execution.acquire()


def test_the_bridge_answer_matches_only_this_goals_pieces_by_their_exact_stamp():
    """RefusalWatch: a refusal counts for a piece sent (its stamp to the nanosecond) by this node; a
    success, another sender's refusal, an unknown stamp or one a nanosecond off do not; forget() (a goal's
    start and end) forgets its pieces."""
    from par4_ros.execution import RefusalWatch, sec_nanosec

    watch = RefusalWatch(own="/ns/trajectory")
    start = 1234.567890123
    watch.sent(start)
    sec, nanosec = sec_nanosec(start)
    assert (sec, nanosec) == (1234, 567890123)
    watch.answer(sec, nanosec, "/ns/trajectory", int(Code.SUCCESS), "")
    watch.answer(sec, nanosec + 1, "/ns/trajectory", int(Code.TIMED_OUT), "not this one")
    watch.answer(sec, nanosec, "/other/trajectory", int(Code.TIMED_OUT), "another node's")
    assert watch.refused() is None
    watch.answer(sec, nanosec, "/ns/trajectory", int(Code.NOT_HOMED), "joint_0 not homed")
    watch.answer(sec, nanosec, "/ns/trajectory", int(Code.TIMED_OUT), "a second answer")
    assert watch.refused() == (int(Code.NOT_HOMED), "joint_0 not homed", pytest.approx(start, abs=1e-9))
    watch.forget()
    assert watch.refused() is None
    watch.answer(sec, nanosec, "/ns/trajectory", int(Code.NOT_HOMED), "after the goal")
    assert watch.refused() is None
    assert sec_nanosec(2.9999999999) == (3, 0)  # (rounded up into the next second)
    # A refusal for the sender counts only where it names this node: an impostor's (its name with its GID)
    # or a nameless publisher's, with a stamp copied from ours, does not end the goal.
    watch.sent(start)
    for source in ("/ns/trajectory (010f78fd22222222)", "unnamed publisher 010f78fd", ""):
        watch.answer(sec, nanosec, source, int(Code.NOT_A_SOURCE), "copied stamp")
    assert watch.refused() is None
    watch.answer(sec, nanosec, "/ns/trajectory", int(Code.NOT_A_SOURCE), "not a command source")
    assert watch.refused() == (int(Code.NOT_A_SOURCE), "not a command source", pytest.approx(start, abs=1e-9))


def test_a_piece_the_bridge_refuses_aborts_the_goal_at_once_with_the_bridges_reason(settings):
    """The bridge refuses the third piece (its end before it arrived, say): the goal aborts with the
    bridge's code and words when the answer comes, not at the end of a plan the drives no longer follow."""
    line, execution = make_line(settings)
    sent_at = []

    def refuse(piece):
        sent_at.append(line.t)
        return (Code.TIMED_OUT, "trajectory ended 0.1 s before it arrived: not played") if len(sent_at) == 3 else None

    line.refuse = refuse
    t0 = line.t
    plan, outcome, _ = run_cycles(settings, line, execution, 40)
    assert outcome.code == Code.TIMED_OUT, outcome.message
    assert "refused" in outcome.message and "before it arrived" in outcome.message, outcome.message
    # ended within the settle margin of the answer (runner.STOP_SETTLE_MARGIN), long before the plan's end
    from par4_ros.execution.runner import STOP_SETTLE_MARGIN
    assert line.t - sent_at[2] < STOP_SETTLE_MARGIN + 0.1, (line.t, sent_at)
    assert line.t - t0 < 0.5 * 40 * plan.duration
    # and nothing was sent for the goal after the refusal (no stop planned from a path the drives left)
    assert len(line.pieces) == len(sent_at) == 3
    # the cycles played before the refused piece are reported, none of the refused one's
    assert 0 < len(outcome.cycle_times) < 40


def test_a_move_whose_only_piece_is_refused_fails_with_the_bridges_code(settings):
    line, execution = make_line(settings)
    line.refuse = lambda piece: (Code.NOT_HOMED, "joint(s) joint_2 not homed or calibrated (require_homing)")
    outcome = execution.move_to(settings, np.array([0.1, 0.05, -0.9, 0.3]), settings.limits, True, True, 0.025,
                                execution.tolerances(settings), line.cancel_requested)
    assert outcome.code == Code.NOT_HOMED and "joint_2 not homed" in outcome.message, outcome.message
