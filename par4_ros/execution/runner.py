"""Goal execution without ROS: plans placed on a timeline, sent piece by piece, watched against the
measured joints, stopped jerk-limited on cancel, path-tolerance violations, silence and drive faults.

`Execution` is shared by every job of the trajectory node (run_cycles, move_to, pick_place). What it
needs from the outside comes in as plain objects:
- `RobotFeedback` (joint states, drive states), filled by whoever listens to the robot;
- an `Outputs` (send a piece, publish the reference pose, cycle events and metrics);
- a clock (`now`, s on the clock the trajectory stamps use) and a `sleep`.
A goal is run by one call (run_cycles, move_to, or `monitor` for a job that builds its own timeline)
with a `cancel_requested` callable and a feedback callable; it returns a plain outcome (code, message,
figures) or raises GoalFailure before anything moves.
"""
from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Callable, Protocol

import numpy as np

from ..codes import Code
from ..motion_check import JointPlan
from ..trajectory import (CartesianTrajectory, CycleGeometry, PlanningError, ToolLimits, hold, plan_cycle,
                          plan_line, plan_move, plan_stop)
from .cycles import CycleMetricsData, cycle_metrics, cycle_times, unmeasured_detail
from .feedback import RobotFeedback, SilenceWatch
from .settings import Settings
from .timeline import CycleWindow, Piece, Tail, Timeline, repeat_piece


class GoalFailure(Exception):
    """A goal refused before (or while) it runs: a code and a one-line message."""

    def __init__(self, code: Code, message: str):
        super().__init__(message)
        self.code, self.message = Code(code), message


class Event(IntEnum):
    """Marks in the cycle stream (equal to par4_msgs/CycleEvent's constants)."""

    RUN_START = 0
    CYCLE_START = 1
    CYCLE_END = 2
    RUN_END = 3


class Outputs(Protocol):
    def send(self, piece: Piece) -> None:
        """Send one piece (a whole JointTrajectory message stamped piece.start)."""

    def reference(self, X: np.ndarray, wall: float) -> None:
        """The planned tool pose (x, y, z, yaw), played at wall time `wall`."""

    def event(self, event: Event, t: float, index: int, planned: float, code: Code, message: str) -> None:
        """A mark in the cycle stream."""

    def metrics(self, metrics: CycleMetricsData) -> None:
        """The figures of one executed cycle."""


@dataclass(frozen=True)
class Tolerances:
    path: float        # rad of joint tracking error that aborts a goal
    goal: float        # rad of joint error allowed at the end
    goal_time: float   # s after the planned end to reach the goal tolerance
    # rad/s of measured joint speed at most for the goal to end at rest (inf: not judged); judged only
    # where joint_states carry velocities
    stopped_velocity: float = math.inf


@dataclass(frozen=True)
class CyclesFeedback:
    cycle_index: int
    time_in_cycle: float
    tracking_error: float
    joint_errors: np.ndarray


@dataclass(frozen=True)
class MoveFeedback:
    time_from_start: float
    tracking_error: float


@dataclass
class Record:
    """What the monitor saw: the verdict and every measured sample (wall and plan times)."""

    code: Code
    message: str
    max_error: float
    t: np.ndarray            # measurement stamps
    q: np.ndarray            # (N, 4) measured joints
    tp: np.ndarray           # plan times of the measurements
    following_t: np.ndarray  # plan times of the drives' following errors ...
    following: np.ndarray    # ... (M, 4), NaN where stale

    def __getitem__(self, key):  # record["t"] as before the move into the core
        return getattr(self, key)

    def get(self, key, default=None):
        return getattr(self, key, default)


@dataclass
class CyclesOutcome:
    code: Code
    message: str
    cycle_times: list[float] = field(default_factory=list)
    planned_cycle_time: float = 0.0
    max_tracking_error: float = 0.0
    time_scaling: float = 1.0
    unmeasured: str = ""   # what the record holds around the unmeasured cycles (cycles.unmeasured_detail)


@dataclass
class MoveOutcome:
    code: Code
    message: str
    duration: float = 0.0
    final_error: float = 0.0


def finite_nonnegative(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value) or value < 0:
        raise GoalFailure(Code.INVALID_INPUT, f"{name}: must be a finite number >= 0, got {value}")
    return value


DRIVE_STATE_GRACE = 0.3     # s a new goal waits for drive_states to report the drives enabled
FIRST_STATE_WAIT = 5.0      # s a goal waits for the first joint_states after the node started
STOP_SETTLE_MARGIN = 0.5    # s after a stop's planned end that a failed or canceled goal waits to settle
STOP_REPLANS = 2            # times a cancel's stop is planned again when its planning ate half its lead


class Execution:
    """Plans, places, sends and watches the motion of one robot; one goal at a time."""

    def __init__(self, settings: Settings, feedback: RobotFeedback, outputs: Outputs,
                 now: Callable[[], float] = time.time, sleep: Callable[[float], None] = time.sleep,
                 logger=None):
        self.settings = settings
        self.feedback = feedback
        self.outputs = outputs
        self.now = now
        self.sleep = sleep
        self.logger = logger if logger is not None else logging.getLogger("par4_ros.execution")
        self.last_command: np.ndarray | None = None  # q where the last goal left the command at rest
        self.closing = False
        # s from deciding a stop to its start (None: 50 ms, or the start delay if shorter). A job that
        # announces timed actions ahead (the conveyor's gripper switches) sets it to that lead: every
        # switch already announced then comes before the stop, none plays during it.
        self.stop_lead: float | None = None
        self._busy_lock = threading.Lock()
        self._busy = False

    def close(self) -> None:
        """Ends a running goal (CANCELED, 'node shutting down') at its next monitor tick."""
        self.closing = True

    # ------------------------------------------------------------------------------ one goal at a time
    def acquire(self) -> bool:
        with self._busy_lock:
            if self._busy:
                return False
            self._busy = True
            return True

    def release(self) -> None:
        with self._busy_lock:
            self._busy = False

    # ------------------------------------------------------------------------------ checks and plans
    def tolerances(self, settings: Settings, path: float = 0.0, goal: float = 0.0,
                   goal_time: float = 0.0) -> Tolerances:
        """A request's tolerances, 0 = configured; GoalFailure for NaN, infinite or negative ones."""
        tol = settings.tolerances
        return Tolerances(finite_nonnegative("path_tolerance", path) or tol["path"],
                          finite_nonnegative("goal_tolerance", goal) or tol["goal"],
                          finite_nonnegative("goal_time_tolerance", goal_time) or tol["goal_time"],
                          float(tol.get("stopped_velocity", math.inf)))

    @staticmethod
    def check_endpoints(settings: Settings, poses: list[np.ndarray], names: list[str]) -> None:
        """Reachability of the end points first: a clearer message than a failed sample mid-plan."""
        ik = settings.kinematics.inverse(np.array(poses))
        for k, code in enumerate(np.asarray(ik.code)):
            if int(code) != Code.SUCCESS:
                raise GoalFailure(Code(int(code)), f"{names[k]} pose ({', '.join(f'{v:.4f}' for v in poses[k])}) "
                                  f"is not usable: {Code(int(code)).name}")

    def plan_cycle(self, geometry: CycleGeometry, limits: ToolLimits, scaling: bool,
                   settings: Settings) -> JointPlan:
        """The checked plan of one cycle (infeasible plans are returned with their code, not raised)."""
        self.check_endpoints(settings, [geometry.pick, geometry.place], ["pick", "place"])
        try:
            return settings.checker.plan(lambda lim: plan_cycle(geometry, lim), limits, allow_scaling=scaling)
        except PlanningError as error:
            raise GoalFailure(error.code, error.message) from error

    def _wait_while(self, condition: Callable[[], object], seconds: float) -> None:
        """Poll `condition` every 10 ms while it holds, for at most `seconds` (or until closing)."""
        deadline = self.now() + seconds
        while condition() and self.now() < deadline and not self.closing:
            self.sleep(0.01)

    def current_state(self, settings: Settings) -> tuple[np.ndarray, np.ndarray]:
        """(q, X) where the command rests now: the last goal's end if the robot is there, else measured."""
        problem = self.feedback.drive_problem(self.now())
        # The bridge's enable answers once the drives are OPERATION_ENABLED and publishes drive_states
        # first; the two may still arrive here in either order: wait briefly for that news.
        if problem:
            self._wait_while(lambda: self.feedback.drive_problem(self.now()), DRIVE_STATE_GRACE)
            problem = self.feedback.drive_problem(self.now())
        if problem:
            raise GoalFailure(Code.DRIVE_FAULT, f"drives not ready: {problem} (call the bridge's enable)")
        states = self.feedback.states
        timeout = settings.timing["state_timeout"]

        def stale() -> bool:
            return states.latest is None or self.now() - states.latest_receive > timeout

        # A goal that comes just after the bridge started (its joint_states publisher not discovered and
        # matched yet: DDS takes a second or more on a busy machine) waits up to FIRST_STATE_WAIT for the
        # first measurement; after a pause of the bridge, up to state_timeout for a fresh one.
        self._wait_while(stale, FIRST_STATE_WAIT if states.latest is None else timeout)
        latest = states.latest
        if stale():
            waited = f"{FIRST_STATE_WAIT} s (none since the node started)" if states.latest is None else \
                f"{timeout} s (timing.state_timeout)"
            raise GoalFailure(Code.TIMED_OUT, f"no joint_states within {waited}: cannot tell where the robot is")
        q = latest[1]
        if self.last_command is not None and np.max(np.abs(self.last_command - q)) <= settings.tolerances["goal"]:
            q = self.last_command
        fk = settings.kinematics.forward(q[None, :])
        if int(fk.code[0]) != Code.SUCCESS:
            raise GoalFailure(Code(int(fk.code[0])), f"the measured joints {q.tolist()} give no usable pose "
                              f"({Code(int(fk.code[0])).name})")
        return q, np.asarray(fk.X)[0]

    @staticmethod
    def make_piece(kind: str, start: float, trajectory, plan: JointPlan, settings: Settings,
                   cycle_index: int | None = None) -> Piece:
        """A checked plan at an absolute start time, with its output samples (sample period)."""
        period = settings.timing["sample_period"]
        samples = trajectory.sample(period)
        breakdown = settings.dynamics.torques(samples.X, samples.Xd, samples.Xdd)
        if not np.all(breakdown.valid) or not np.all(np.isfinite(breakdown.q)):
            raise GoalFailure(Code.PLANNING_FAILED, "output samples failed the kinematics after the check passed")
        return Piece(kind, start, trajectory, plan, samples.t, breakdown.q, breakdown.qd, breakdown.qdd,
                     cycle_index)

    def approach(self, timeline: Timeline, settings: Settings, q_now: np.ndarray, X_now: np.ndarray,
                 target: np.ndarray, start: float) -> float:
        """Add a straight move from the resting pose to the target if the robot is not there yet;
        returns the time the robot is there."""
        ik = settings.kinematics.inverse(target[None, :])
        if np.max(np.abs(np.asarray(ik.q)[0] - q_now)) <= settings.tolerances["at_start"]:
            return start
        try:
            plan = settings.checker.plan(lambda lim: CartesianTrajectory([plan_line(X_now, target, lim)], lim),
                                         settings.approach)
        except PlanningError as error:
            raise GoalFailure(error.code, f"approach move: {error.message}") from error
        if not plan.feasible:
            raise GoalFailure(plan.code, f"approach move to the cycle's start: {plan.message}")
        piece = timeline.add(self.make_piece("approach", start, plan.trajectory, plan, settings))
        return piece.end

    # ------------------------------------------------------------------------------ stop
    def stop(self, timeline: Timeline, settings: Settings, reason: str, fault: bool = False) -> Piece:
        """Jerk-limited stop along the planned path, taking over shortly from now.

        fault: a tracking or drive fault (path tolerance, no joint_states, drive fault) rather than a cancel."""
        # A cancel gets the transport margin every piece gets (start_delay): a stop that reaches the bridge
        # after its start is refused (it no longer starts where the stream is; in ip_buffered, not before the
        # records already in the drives), and the bridge quick-stops. 50 ms ahead, 5 of 6 cancels here came
        # 62-220 ms late. A fault stop keeps the short lead: following the plan longer after a fault is the
        # wrong direction, and a late one ending in the bridge's quick stop is the safe result.
        if self.stop_lead is not None:
            lead = self.stop_lead
        elif fault:
            lead = min(0.05, settings.timing["start_delay"])
        else:
            lead = settings.timing["start_delay"]
        # Planned from `lead` ahead. A cancel's stop that is ready with less than half of the configured
        # lead left (a loaded machine: up to three plans and checks) is planned again from that lead plus
        # what the planning took, so it still reaches the bridge before its start; STOP_REPLANS times at
        # most, then it goes as it is (late: the bridge quick-stops, the safe result). A fault's stop is
        # never moved later.
        replans, base = (0 if fault else STOP_REPLANS), lead
        for attempt in range(replans + 1):
            planning_started = self.now()
            t_stop = planning_started - timeline.delay + lead  # plan time
            trajectory, plan = self._stop_trajectory(timeline, settings, t_stop)
            spent = self.now() - planning_started
            if lead - spent >= 0.5 * base or attempt == replans:
                break
            self.logger.warning(f"stop planned again from further ahead: its planning took {spent:.3f} s of "
                                f"its {lead:.3f} s lead")
            lead = base + spent
        timeline.truncate(t_stop)
        # Pieces before the stop that have not gone out yet go first, in order: sent after it, one would
        # replace it (the bridge's rule: a trajectory replaces what starts at or after its start). Only a
        # re-planned stop reaches beyond what the monitor has sent.
        for earlier in list(timeline.pieces):
            if not earlier.sent:
                self.send(earlier)
        stop = timeline.add(self.make_piece("stop", t_stop, trajectory, plan, settings))
        self.send(stop)
        self.logger.info(f"stopping ({reason}): {stop.duration:.3f} s from t = {t_stop:.3f}")
        return stop

    def _stop_trajectory(self, timeline: Timeline, settings: Settings, t_stop: float):
        """(trajectory, its check): the jerk-limited stop of the timeline from plan time t_stop (a hold
        where it is not moving). A stop chosen by its check keeps that check (checked once)."""
        plan = None
        piece = timeline.piece_at(t_stop)
        if piece is None or t_stop >= timeline.end:
            # Not moving yet, or already done: hold where the command rests (replaces what is queued).
            rest_piece = piece if piece is not None else timeline.pieces[0]
            X = rest_piece.trajectory.evaluate(np.array([0.0 if piece is None else rest_piece.duration]))[0, 0]
            trajectory = CartesianTrajectory([hold(X, 0.0)], settings.limits)
        else:
            local = t_stop - piece.start
            state = piece.trajectory.evaluate(np.array([local]))
            at_rest = np.all(np.abs(state[1, 0]) < 1e-9) and np.all(np.abs(state[2, 0]) < 1e-6)
            trajectory = None
            if at_rest:
                trajectory = CartesianTrajectory([hold(state[0, 0], 0.0)], settings.limits)
            else:
                # A trajectory may know how to stop itself (one that ends moving with a belt does).
                stop_from = getattr(piece.trajectory, "stop_from", None)
                for gentleness in (1.0, 2.0, 4.0):
                    try:
                        if stop_from is not None:
                            candidate = stop_from(local, gentleness)
                        else:
                            candidate = plan_stop(piece.trajectory, local, gentleness) \
                                if hasattr(piece.trajectory, "segments") else None
                    except PlanningError:
                        candidate = None
                    if candidate is None:
                        break
                    checked = settings.checker.check(candidate)
                    if checked.feasible:
                        trajectory, plan = candidate, checked
                        break
                if trajectory is None:  # the plan itself reaches rest sooner (or the stop failed): finish it
                    trajectory = Tail(piece.trajectory, local)
        return trajectory, plan if plan is not None else settings.checker.check(trajectory)

    def abandon(self, timeline: Timeline, settings: Settings, now: float) -> None:
        """The drives no longer play this timeline (the bridge refused a piece of it and quick-stopped a
        stream that was playing): it ends at plan time `now`, holding where the plan was then, so the goal's
        end waits for no plan the drives do not follow (finish: at most STOP_SETTLE_MARGIN). The hold is
        never sent (marked sent: a planner thread that sends what is unsent leaves it). Pieces after the
        refused one may be on their way already and be accepted where nothing was playing (the bridge
        quick-stops only a stream the refused piece was to continue): the empty trajectory now ends
        whatever plays of them."""
        self.end_stream()
        X = timeline.reference(now)
        timeline.truncate(now)
        if X is None:
            return
        trajectory = CartesianTrajectory([hold(X, 0.0)], settings.limits)
        piece = timeline.add(self.make_piece("stop", now, trajectory, settings.checker.check(trajectory), settings))
        piece.sent = True

    def end_stream(self) -> None:
        """The empty trajectory (the bridge quick-stops a stream still playing), where the outputs have one."""
        end_stream = getattr(self.outputs, "end_stream", None)
        if end_stream is not None:
            end_stream()

    def send(self, piece: Piece) -> None:
        """A piece on its way to the bridge, its stamp noted first so that the bridge's refusal of it is
        recognised (feedback.RefusalWatch)."""
        self.feedback.refusals.sent(piece.start)
        self.outputs.send(piece)
        piece.sent = True

    # ------------------------------------------------------------------------------ monitor
    def monitor(self, timeline: Timeline, settings: Settings, path_tolerance: float,
                cancel_requested: Callable[[], bool], on_tick=None, feedback=None,
                on_measurements=None, send_all: bool = False) -> Record:
        """Play the timeline: send pieces one ahead, watch joint_states, stop on cancel or violations.

        on_tick(now, stopping) runs every tick (plan time; it may add pieces); feedback(now, t_meas,
        joint_errors) and on_measurements(plan times, q) with every batch of measurements. send_all:
        send every piece as soon as it is on the timeline (a job whose short pieces join moving, and
        whose planning may stall this loop), instead of one ahead.
        """
        timing = settings.timing
        period = 1.0 / timing["reference_rate"]
        robot = self.feedback
        recorded_t: list[np.ndarray] = []
        recorded_q: list[np.ndarray] = []
        recorded_plan_t: list[np.ndarray] = []
        following_t: list[float] = []            # plan times of the drives' following errors ...
        following_e: list[np.ndarray] = []       # ... (4,), NaN where stale: the cycles' tracking errors
        estimator = robot.delay
        estimator.maximum = timing["max_playback_delay"]
        estimator.start()
        robot.delay_history.start()
        robot.owner.start(self.now())
        robot.refusals.forget()  # (an answer to an earlier goal's piece that came after it ended)
        max_error = 0.0
        code, message = Code.SUCCESS, ""
        stopping: Piece | None = None
        paused_logged = False
        silence = SilenceWatch(timing["state_timeout"], period)
        while not self.closing:
            wall = self.now()
            now = wall - timeline.delay  # plan time
            # Send every piece that starts before the one playing ends (one ahead).
            playing = timeline.piece_at(now)
            horizon = math.inf if send_all else now + max(timing["start_delay"], playing.duration if playing else 0.0)
            for piece in timeline.pieces:
                if not piece.sent and piece.start <= horizon:
                    self.send(piece)
            t_meas, q_meas = robot.states.take()
            reported_at, reported = robot.reported_delay
            if wall - reported_at < 0.2:  # the bridge says how late it plays: exact, no estimate needed
                timeline.delay = delay = reported
            else:
                delay = estimator.update(timeline, wall)
            if len(t_meas):
                plan_t = t_meas - delay
                recorded_t.append(t_meas)
                recorded_q.append(q_meas)
                recorded_plan_t.append(plan_t)
                if on_measurements is not None:
                    on_measurements(plan_t, q_meas)
                errors = np.abs(q_meas - timeline.commanded(plan_t))
                # Judged on receipt times: after a stall of this process a generous age is needed.
                following = robot.following_errors(wall, max_age=timing["state_timeout"])
                current = (q_meas[-1] - timeline.commanded(plan_t[-1:])[0]) if following is None else \
                    np.nan_to_num(following)
                if following is not None and np.any(np.isfinite(following)):
                    errors = np.abs(following[np.isfinite(following)])[None, :]
                    following_t.append(now)
                    following_e.append(following)
                    if not np.all(np.isfinite(following)) and not paused_logged:
                        paused_logged = True
                        stale = [settings.model.joint_names[k] for k in range(4) if not math.isfinite(following[k])]
                        self.logger.warning(f"no fresh drive_states of {', '.join(stale)}: the path "
                                            "is judged on the other joints' following errors meanwhile")
                elif following is not None:
                    # The bridge reports its following errors but none is fresh (this process stalled):
                    # no path measurement now. joint_states against the plan is no substitute at these
                    # speeds: the time a position was measured on the bridge's (paused) clock is only
                    # known to a few SYNC periods, tens of mrad at 30 rad/s. The bridge itself checks the
                    # following error at every SYNC; the path is judged again with the next drive_states.
                    errors = None
                worst = float(np.max(errors)) if errors is not None else 0.0
                max_error = max(max_error, worst)
                if stopping is None and worst > path_tolerance:
                    k = min(int(np.argmax(np.max(errors, axis=1))), len(t_meas) - 1)
                    code = Code.PATH_TOLERANCE_VIOLATED
                    message = (f"joint tracking error {worst:.4g} rad above the path tolerance "
                               f"{path_tolerance:.4g} rad at t = {t_meas[k]:.3f} (playback delay "
                               f"{delay * 1e3:.0f} ms)")
                    stopping = self.stop(timeline, settings, message, fault=True)
                if feedback is not None:
                    feedback(now, plan_t[-1], current)
            if silence.update(wall, robot.states.latest_receive) and stopping is None:
                code, message = Code.TIMED_OUT, f"no joint_states for {timing['state_timeout']:.3g} s"
                stopping = self.stop(timeline, settings, message, fault=True)
            if stopping is None:
                problem = robot.drive_problem(self.now())
                if problem:
                    code, message = Code.DRIVE_FAULT, f"drive fault while moving: {problem}"
                    stopping = self.stop(timeline, settings, message, fault=True)
            if stopping is None and cancel_requested():
                code, message = Code.CANCELED, "canceled; stopped jerk-limited along the path"
                stopping = self.stop(timeline, settings, "cancel requested")
            refused = robot.refusals.refused()
            if refused is not None:
                # Nothing of that piece plays (and a stream it was to continue was quick-stopped by the
                # bridge): a stop planned from the path would start where the drives are not. Abort now
                # with the bridge's own reason (after the cause of a stop already under way, if any).
                bridge_code, bridge_message, at = refused
                said = f"the bridge refused the trajectory from t = {at:.3f}: {bridge_message}"
                if code == Code.SUCCESS:
                    code = Code(bridge_code) if bridge_code in Code._value2member_map_ else Code.DRIVE_FAULT
                    message = said
                else:
                    message = f"{message}; then {said}"
                self.logger.error(said)
                self.abandon(timeline, settings, now)
                break
            other = robot.owner.taken_over_by()
            if other is not None:
                # The drives play another node's trajectory (a second command source): this goal no
                # longer moves the robot, and a stop planned from its path would start where the drives
                # are not. Abort now; the goal's end ends the stream (finish).
                code = Code.FOREIGN_STREAM
                message = f"the drives play a trajectory of {other}, not of this node: goal aborted"
                self.logger.error(message)
                break
            X = timeline.reference(now)
            if X is not None:
                self.outputs.reference(X, wall)
            if on_tick is not None:
                on_tick(now, stopping is not None)
            if now >= timeline.end:
                break
            self.sleep(period)
        estimator.stop()
        robot.owner.stop()
        robot.refusals.forget()
        if self.closing and code == Code.SUCCESS:
            code, message = Code.CANCELED, "node shutting down"
        if timeline.delay > 0:
            self.logger.info(f"bridge playback delay at the end: {timeline.delay * 1e3:.0f} ms")
        cat = lambda parts, empty: np.concatenate(parts) if parts else empty  # noqa: E731
        return Record(code, message, max_error, cat(recorded_t, np.empty(0)), cat(recorded_q, np.empty((0, 4))),
                      cat(recorded_plan_t, np.empty(0)), np.array(following_t),
                      np.array(following_e).reshape(-1, 4))

    def settle(self, timeline: Timeline, goal_tolerance: float, goal_time: float,
               record: Record, on_stamps: bool = True,
               stopped_velocity: float = math.inf) -> tuple[float, float | None, bool]:
        """Wait up to goal_time after the end for every joint to be within goal_tolerance of the final
        command, and (where joint_states carry velocities) every measured joint speed at most
        stopped_velocity: a goal's result means the robot is at rest, not passing through the tolerance
        (a servo's tail after a stop crept at 0.02 rad/s when its result came); returns (final error,
        settle time or None, whether a measurement stamped after the planned end was judged: False
        when none came in time, so the end state is unknown, not outside the tolerance).

        The deadline is judged on the measurements' own stamps: a stall of this process (or of DDS)
        leaves the newest joint_states behind the clock, and judged on arrival a robot that settled in
        time would fail because its last samples were late (seen in a soak at load 18 on 2 cores). The
        goal fails once a sample stamped after the deadline is still outside the tolerance, or when none
        has come state_timeout after it (of this node's running time, as the silence watch counts it).
        The deadline moves with the playback delay the bridge reports meanwhile. on_stamps=False (a goal
        already aborted or cancelled, whose end must come within a bound): the deadline on this node's
        clock, as before."""
        target = timeline.commanded(np.array([timeline.end]))[0]
        stale_margin = float(self.settings.timing["state_timeout"])
        error = math.inf
        waited = 0.0
        last_wall = self.now()
        history = self.feedback.delay_history
        record.tp = history.plan_times(record.t, record.tp)  # the delays reported late are in by now
        judged = False  # a sample stamped after the planned end is in
        while True:
            t_meas, q_meas = self.feedback.states.take()
            if len(t_meas):
                record.t = np.concatenate([record.t, t_meas])
                record.q = np.concatenate([record.q, q_meas])
                record.tp = np.concatenate([record.tp, history.plan_times(t_meas, t_meas - timeline.delay)])
            deadline = timeline.end + max(timeline.delay, self.feedback.reported_delay[1]) + goal_time
            if len(record.t):
                judged = bool((record.tp >= timeline.end - 1e-9).any())
                errors = np.max(np.abs(record.q - target), axis=1)
                error = float(errors[-1])
                inside = errors <= goal_tolerance
                if judged and inside[-1]:
                    speed = self.feedback.speed()
                    if speed is None or speed <= stopped_velocity:
                        outside = np.flatnonzero(~inside)
                        settle = float(record.t[outside[-1] + 1]) if outside.size else float(record.t[0])
                        return error, settle, True
                if record.t[-1] > deadline:  # measured after the deadline, still outside: the verdict
                    return error, None, True
            now = self.now()
            if now > deadline:  # past it with nothing measured after it: count this node's own time
                waited += min(max(now - last_wall, 0.0), 0.015)
            last_wall = now
            if (waited > stale_margin if on_stamps else now > deadline) or self.closing:
                return error, None, judged
            self.sleep(0.005)

    def finish(self, timeline: Timeline, tolerances: Tolerances, record: Record,
               detail: str = "") -> tuple[Code, str, float, float | None]:
        """Settle after the monitor: (code, message, final error, settle time). A goal that played to
        its end but did not settle within the goal tolerance fails with GOAL_TOLERANCE_VIOLATED."""
        # A goal that ends otherwise than SUCCESS waits for the stop to settle at most STOP_SETTLE_MARGIN
        # after it: cancel ends any goal within the jerk-limited stop plus that margin, whatever its
        # goal_time_tolerance (1e9 s once left a goal uncancellable).
        goal_time = tolerances.goal_time if record.code == Code.SUCCESS else min(tolerances.goal_time,
                                                                                  STOP_SETTLE_MARGIN)
        final_error, settle, judged = self.settle(timeline, tolerances.goal, goal_time, record,
                                                  on_stamps=record.code == Code.SUCCESS,
                                                  stopped_velocity=tolerances.stopped_velocity)
        record.tp = self.feedback.delay_history.plan_times(record.t, record.tp)
        self.feedback.delay_history.stop()
        self.last_command = timeline.commanded(np.array([timeline.end]))[0]
        code, message = record.code, record.message
        if code == Code.SUCCESS and settle is None and not judged:
            # Nothing measured after the planned end came in time (joint_states 2 s late from a starved
            # bridge): the end state is unknown; the final error of the last sample is not a verdict.
            newest = f"{timeline.end - float(record.tp[-1]):.3g} s before the planned end" if len(record.tp) else "none"
            code = Code.TIMED_OUT
            message = (f"no joint_states stamped after the planned end arrived within "
                       f"timing.state_timeout ({self.settings.timing['state_timeout']:g} s) after the goal time "
                       f"tolerance: measurements late (newest stamped {newest}); the end state is unknown{detail}")
        elif code == Code.SUCCESS and settle is None:
            code = Code.GOAL_TOLERANCE_VIOLATED
            speed = self.feedback.speed()
            if final_error <= tolerances.goal and speed is not None and speed > tolerances.stopped_velocity:
                message = (f"still moving at the end: joint speed {speed:.4g} rad/s above the stopped velocity "
                           f"{tolerances.stopped_velocity:.4g} rad/s{detail}")
            else:
                message = (f"final joint error {final_error:.4g} rad above the goal tolerance "
                           f"{tolerances.goal:.4g} rad{detail}")
        if code not in (Code.SUCCESS, Code.CANCELED):
            # Aborted (the bridge or the joint_states stalled, a fault, a path violation) or failed at its
            # end (measurements late: a bridge that lags may still be playing the goal): the stop may not
            # have reached the bridge in time, so the goal's end says that nothing of it may play on.
            self.end_stream()
        return code, message, final_error, settle

    def event(self, event: Event, t: float, index: int = 0, planned: float = 0.0,
              code: Code = Code.SUCCESS, message: str = "") -> None:
        self.outputs.event(event, t, index, planned, code, message)

    # ------------------------------------------------------------------------------ run_cycles
    @staticmethod
    def check_cycle_count(settings: Settings, cycles: int) -> int:
        if cycles < 1 or cycles > settings.cycle["max_cycles"]:
            raise GoalFailure(Code.INVALID_INPUT, f"cycles: must be in [1, {settings.cycle['max_cycles']}], "
                              f"got {cycles}")
        return int(cycles)

    def run_cycles(self, settings: Settings, geometry: CycleGeometry, plan: JointPlan, cycles: int,
                   tolerances: Tolerances, cancel_requested: Callable[[], bool],
                   feedback: Callable[[CyclesFeedback], None] | None = None) -> CyclesOutcome:
        """N cycles of a checked plan (an approach move first if the robot is elsewhere), sent as they go."""
        if not plan.feasible:
            raise GoalFailure(plan.code, plan.message)
        q_now, X_now = self.current_state(settings)
        self.feedback.states.start()
        t0 = self.now() + settings.timing["start_delay"]
        timeline = Timeline()
        cycle_start = self.approach(timeline, settings, q_now, X_now, geometry.pick, t0)
        period = plan.duration
        n = int(cycles)
        # Several cycles go out per message (about timing.message_duration s): fewer junctions between
        # messages, and a long run is still sent piece by piece as it goes, never built up front.
        per_block = max(1, min(n, int(settings.timing["message_duration"] // period)))
        single = self.make_piece("cycle", cycle_start, plan.trajectory, plan, settings, 0)
        blocks: dict[int, Piece] = {}
        windows: list[CycleWindow] = []
        state = {"added": 0, "started": -1, "finished": -1, "stopping": False}
        tool_peaks = plan.tool_peaks

        def add_block(start: float) -> None:
            count = min(per_block, n - state["added"])
            if count not in blocks:
                blocks[count] = repeat_piece(single, count, period)
            template = blocks[count]
            timeline.add(Piece("cycle", start, template.trajectory, template.plan, template.out_t,
                               template.out_q, template.out_qd, template.out_qdd, state["added"]))
            for j in range(count):
                windows.append(CycleWindow(state["added"] + j, start + j * period, start + (j + 1) * period,
                                           plan.trajectory))
            state["added"] += count

        add_block(cycle_start)
        self.event(Event.RUN_START, t0, 0, cycle_start - t0 + n * period)

        def add_blocks(now: float) -> None:
            while state["added"] < n and not state["stopping"] and \
                    timeline.pieces[-1].start <= now + settings.timing["start_delay"]:
                add_block(timeline.pieces[-1].end)

        last_feedback = [-math.inf]

        def window_at(t: float) -> CycleWindow | None:
            for window in reversed(windows):
                if window.start <= t:
                    return window if t <= window.end else None
            return None

        def on_feedback(now: float, t_meas: float, joint_errors: np.ndarray) -> None:
            window = window_at(t_meas)
            if feedback is None or window is None or now - last_feedback[0] < 0.05:
                return
            last_feedback[0] = now
            feedback(CyclesFeedback(window.cycle_index, float(t_meas - window.start),
                                    float(np.max(np.abs(joint_errors))), joint_errors))

        def on_tick(now: float, stopping: bool) -> None:
            state["stopping"] = state["stopping"] or stopping
            add_blocks(now)
            stop_start = timeline.pieces[-1].start if timeline.pieces[-1].kind == "stop" else math.inf
            for window in windows[state["finished"] + 1:]:
                k = window.cycle_index
                if k > state["started"] and now >= window.start and window.start < stop_start:
                    state["started"] = k
                    self.event(Event.CYCLE_START, window.start + timeline.delay, k, period)
                if k > state["finished"] and now >= window.end and k <= state["started"] \
                        and window.end <= stop_start + 1e-9:
                    state["finished"] = k
                    self.event(Event.CYCLE_END, window.end + timeline.delay, k, period)

        record = self.monitor(timeline, settings, tolerances.path, cancel_requested, on_tick, on_feedback)
        on_tick(self.now(), True)
        code, message, _, settle = self.finish(timeline, tolerances, record,
                                               f" {tolerances.goal_time:.3g} s after the planned end")
        stop_start = timeline.pieces[-1].start if timeline.pieces[-1].kind == "stop" else math.inf
        completed = sum(1 for w in windows if w.end <= min(stop_start, timeline.end) + 1e-9)
        times = cycle_times(windows, completed, record, settle if code == Code.SUCCESS else None,
                            tolerances.goal, plan)
        for metrics in cycle_metrics(windows[:completed], times, record, plan, geometry, settings, tool_peaks):
            self.outputs.metrics(metrics)
        self.event(Event.RUN_END, self.now(), max(0, completed - 1), 0.0, code, message)
        return CyclesOutcome(code, message, [float(t) for t in times], float(period), float(record.max_error),
                             float(plan.time_scaling), unmeasured_detail(windows, times, record, tolerances.goal, plan))

    # ------------------------------------------------------------------------------ move_to
    def move_to(self, settings: Settings, target: np.ndarray, limits: ToolLimits, scaling: bool,
                vertical_approach: bool, lift: float, tolerances: Tolerances,
                cancel_requested: Callable[[], bool],
                feedback: Callable[[MoveFeedback], None] | None = None) -> MoveOutcome:
        """A jerk-limited point-to-point move (or pick/place arch with vertical_approach) to target."""
        self.check_endpoints(settings, [target], ["target"])
        q_now, X_now = self.current_state(settings)
        clearance = min(settings.cycle["clearance_height"], lift)
        try:
            plan = settings.checker.plan(lambda lim: plan_move(X_now, target, lim, vertical_approach,
                                                               lift, clearance), limits, allow_scaling=scaling)
        except PlanningError as error:
            raise GoalFailure(error.code, error.message) from error
        if not plan.feasible:
            raise GoalFailure(plan.code, plan.message)
        self.feedback.states.start()
        timeline = Timeline()
        start = self.now() + settings.timing["start_delay"]
        timeline.add(self.make_piece("move", start, plan.trajectory, plan, settings))

        def on_feedback(now: float, t_meas: float, joint_errors: np.ndarray) -> None:
            if feedback is not None:
                feedback(MoveFeedback(float(max(0.0, t_meas - start)), float(np.max(np.abs(joint_errors)))))

        record = self.monitor(timeline, settings, tolerances.path, cancel_requested, None, on_feedback)
        code, message, final_error, _ = self.finish(timeline, tolerances, record)
        return MoveOutcome(code, message, float(plan.duration),
                           float(final_error) if math.isfinite(final_error) else 0.0)
