"""The pick-and-place job on a conveyor: which part next, its intercept and place arches checked
through the kinematics and dynamics, gripper switching times, and each pick's outcome. No ROS.

`PickPlaceJob` keeps the plan ahead of the robot: whenever less than `lookahead` s of planned motion
is left, it picks the most downstream part that can still be reached inside the pick window, plans
the intercept (pick arch + grip dwell moving with the belt) and the place arch (+ release dwell)
from where the plan ends, and appends both; with no reachable part it holds (at rest) or parks.
A part that cannot be reached before it leaves the window, or whose arches fail the checks, is
skipped and reported with the reason; it is never chased out of the window.

`run_pick_place` runs a job on an `Execution` (the trajectory node's, or a simulated one): the
monitor plays the timeline and the job extends it on every tick, until cancel, a fault, or N picks.
"""
from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from ..codes import Code
from ..execution import Execution, GoalFailure, Piece, Settings, Timeline, Tolerances
from ..trajectory import CartesianTrajectory, PlanningError, ToolLimits, hold, sample_times
from .belts import ConveyorConfig, MovingPose, Part, reason_for
from .intercept import InterceptGuess, plan_intercept

LIMIT_SLACK = 1e-6       # relative: tool-point peaks this far above a limit are sampling noise
HOLD_STEP = 0.1          # s: the longest hold added while waiting for a part
PRUNE_AGE = 3.0          # s: pieces that ended this long ago leave the timeline
MIN_MARGIN = 0.1         # s of planned motion beyond the start delay, always on the timeline (the monitor's
                         # tick and the machine's scheduling jitter; planning runs in a thread of its own)
MEASURE_WAIT = 0.5       # s after a release that a pick's outcome waits for the joint states of its grip dwell
STALL_MEMORY = 3.0       # s of the monitor's ticks whose longest gap sets the margin (a loaded machine)
LATENCY_MEMORY = 3.0     # s the planning time of a proposal counts for the next plans' start lead
PLANNER_IDLE = 0.01      # s the planner thread waits when nothing is due (a new detection wakes it)
WINDOW_START_ATTEMPTS = 4  # arches planned at most to meet a part at the window's start (from rest)
WINDOW_START_BIAS = 2e-4   # m inside the window that such a meeting aims at


@dataclass
class PickOutcome:
    """What became of one detected part."""

    part_id: str
    belt: str
    status: str                      # "placed", "skipped", "picked" (not placed: stopped), "aborted"
    reason: str = ""
    pick_time: float = math.nan      # plan time the tool meets the part (dwell start)
    place_time: float = math.nan     # plan time the release dwell ends
    pick_pose: np.ndarray = field(default_factory=lambda: np.full(4, np.nan))
    place_pose: np.ndarray = field(default_factory=lambda: np.full(4, np.nan))
    part_velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))
    plan_relative_speed: float = math.nan      # m/s, max |v_tool - v_part| in the grip dwell (plan)
    plan_position_error: float = math.nan      # m, max |tool - part| in the grip dwell (plan)
    measured_position_error: float = math.nan  # m, FK of the measured joints against the part
    measured_relative_speed: float = math.nan  # m/s, finite differences of the measured tool
    plan_ms: float = math.nan                  # planning both arches incl. the checks
    delay: float = 0.0                         # s: the bridge's playback delay as the dwell played (wall = plan + delay)
    index: int = -1                            # pick number within the run (placed parts)


@dataclass
class _Pending:
    outcome: PickOutcome
    target: MovingPose
    dwell: tuple                     # (start, end) plan times of the grip dwell
    seen: MovingPose | None = None   # the part on the wall clock (as detected): what the gripper meets
    measured_t: list = field(default_factory=list)   # wall times (plan time + the delay then)
    measured_X: list = field(default_factory=list)


@dataclass(frozen=True)
class Tail:
    """Where the plan ends: pose, horizontal velocity and plan time."""

    X: np.ndarray
    V: np.ndarray
    end: float

    @property
    def at_rest(self) -> bool:
        return float(np.linalg.norm(self.V)) < 1e-9

    @classmethod
    def of(cls, timeline: Timeline) -> "Tail":
        last = timeline.pieces[-1]
        state = last.trajectory.evaluate(np.array([last.duration]))
        return cls(state[0, 0].copy(), np.append(state[1, 0, :2], 0.0), float(last.end))


@dataclass
class Proposal:
    """A planned step, not yet on the timeline: pieces from `start` on, continuing a plan that ended at
    `base_end` (from rest: any rest at the same pose until `start` will do)."""

    base_end: float
    start: float
    from_rest: bool
    pieces: list
    record: tuple | None = None   # (part, target, pick, pick piece, place, place piece, plan ms, slot)


@dataclass
class GripperSwitch:
    t: float              # plan time
    grip: bool            # True: grip (vacuum on), False: release
    part_id: str


class PickPlaceJob:
    def __init__(self, config: ConveyorConfig, settings: Settings, limits: ToolLimits, max_picks: int = 0,
                 belt: str = ""):
        self.config, self.settings, self.limits = config, settings, limits.validate()
        self.belt_name = belt or config.pick_belt
        if self.belt_name not in config.belts:
            raise GoalFailure(Code.INVALID_INPUT, f"belt: unknown belt '{belt}' (configured: "
                              f"{', '.join(config.belts)})")
        self.max_picks = int(max_picks)
        self.lock = threading.Lock()
        self.parts: dict[str, Part] = {}          # detected, not yet assigned
        self.done_ids: set[str] = set()
        self.outcomes: list[PickOutcome] = []     # every part's outcome, in the order decided
        self.reported = 0                         # outcomes handed out by take_outcomes()
        self.pending: list[_Pending] = []         # planned picks, not yet placed
        self.switches: list[GripperSwitch] = []   # planned gripper switches, not yet announced
        self.planned = 0                          # picks planned so far
        self.placed = 0
        self.guess = InterceptGuess()          # lead times of the last pick arch ...
        self.place_guess = InterceptGuess()    # ... and of the last place arch (the corrections stay small)
        self.plan_times: list[float] = []     # ms of each placed pick's planning (both arches and checks)
        # (monotonic time, s) from starting a step's plan to its proposal (a threaded planner)
        self.latencies: list[tuple[float, float]] = []
        self.min_lookahead = 0.0               # s: run_pick_place sets the start delay plus a margin
        self.adaptive = False                  # real time: lookahead and start lead grow with the planning time
        self.delay = 0.0                       # s: the bridge's playback delay (wall = plan + delay)
        self.intent = -math.inf                # plan time the step being planned starts at (the monitor holds until then)
        self.failure: GoalFailure | None = None  # the planner's failure (the job then ends)
        self.measured_until = -math.inf        # plan time of the latest measured joints
        self.stall = 0.0                       # s: the longest recent gap between the monitor's ticks
        self.max_stall = 0.0                   # s: the longest gap between the monitor's ticks in the run
        self.send = None                       # sends a piece at once (run_pick_place: the execution's outputs)
        self.stats = {"accepted": 0, "late": 0, "stale": 0}   # proposals taken, dropped as late, as stale
        self.wake = threading.Event()          # set on every new part (a threaded planner waits on it)

    @property
    def belt(self):
        return self.config.belts[self.belt_name]

    # ------------------------------------------------------------------------------ inputs
    def add_part(self, part: Part) -> bool:
        """A detection (any thread). A part seen again updates its pose; one already handled is ignored."""
        if part.belt != self.belt_name:
            return False
        with self.lock:
            if part.id in self.done_ids:
                return False
            self.parts[part.id] = part
        self.wake.set()  # a threaded planner waiting for parts plans at once
        return True

    def set_belt_speed(self, name: str, speed: float) -> None:
        """A measured belt speed (encoder); parts already planned keep the speed they were planned with."""
        if name in self.config.belts and math.isfinite(speed) and speed >= 0:
            self.config.belts[name] = self.config.belts[name].with_speed(speed)

    # ------------------------------------------------------------------------------ planning
    def _target_of(self, part: Part) -> MovingPose:
        """The part's motion on the plan clock: the bridge plays plan time p at wall time p + delay (its
        paused trajectory clock), and detections are stamped in wall time."""
        belt = self.config.belts[part.belt]
        pose = np.array(part.pose, dtype=float)
        pose[2] = belt.origin[2] + self.config.part_height
        return MovingPose(pose, float(part.stamp) - self.delay, belt.velocity)

    def _skip(self, part: Part, reason: str) -> None:
        with self.lock:
            self.parts.pop(part.id, None)
            self.done_ids.add(part.id)
            self.outcomes.append(PickOutcome(part.id, part.belt, "skipped", reason))

    def _check(self, trajectory, what: str):
        plan = self.settings.checker.check(trajectory)
        if not plan.feasible:
            return None, f"{what}: {reason_for(plan.code)} ({plan.message})"
        peaks = plan.tool_peaks
        lim = self.limits
        for name, value, bound in (("speed", peaks["speed"], lim.max_speed),
                                   ("acceleration", peaks["acceleration"], lim.max_acceleration)):
            if value > bound * (1 + LIMIT_SLACK):
                return None, f"{what}: tool {name} {value:.4g} above the limit {bound:.4g}"
        return plan, ""

    def end_state(self, timeline: Timeline) -> tuple[np.ndarray, np.ndarray]:
        """(pose, horizontal velocity) where the plan ends."""
        tail = Tail.of(timeline)
        return tail.X, tail.V

    def _piece(self, execution: Execution, kind: str, start: float, trajectory, plan, index=None) -> Piece:
        """A piece whose output samples are the checked samples at the sample period when the check
        period divides it (the same poses through the same kinematics: no second pass), else made anew."""
        timing = self.settings.timing
        ratio = timing["sample_period"] / timing["check_period"]
        if abs(ratio - round(ratio)) < 1e-9 and len(plan.t) > 1:
            out_t = sample_times(trajectory.duration, timing["sample_period"])
            rows = np.minimum(np.rint(out_t / timing["check_period"]).astype(int), len(plan.t) - 1)
            rows[-1] = len(plan.t) - 1
            if np.allclose(plan.t[rows], out_t, atol=1e-9) and np.all(np.isfinite(plan.q[rows])):
                return Piece(kind, start, trajectory, plan, out_t, plan.q[rows], plan.qd[rows], plan.qdd[rows], index)
        return execution.make_piece(kind, start, trajectory, plan, self.settings, index)

    def _hold_piece(self, execution: Execution, X: np.ndarray, start: float, duration: float) -> Piece:
        trajectory = CartesianTrajectory([hold(X, duration)], self.limits)
        plan = self.settings.checker.check(trajectory)
        return execution.make_piece("hold", start, trajectory, plan, self.settings)

    # ------------------------------------------------------------------------------ timing
    @property
    def keep(self) -> float:
        """s of motion the timeline must always hold beyond now: the bridge gets a piece start_delay s
        before it plays; the margin covers the monitor's tick and scheduling jitter (twice the longest
        gap between its recent ticks: a loaded machine keeps more planned)."""
        return self.min_lookahead + 2.0 * self.stall

    def planning_latency(self) -> float:
        """s a plan may take from the moment it is started until it is on the timeline (a threaded
        planner on a real clock: 1.5 x the slowest of the last few plans of the last LATENCY_MEMORY s,
        both arches and checks). They age out: one plan slowed by a stall of the machine (a second)
        would otherwise set every later start so far ahead that each part had left the window by then,
        no plan would be made to replace it, and the job would skip every part from then on."""
        if not self.adaptive:
            return 0.0
        now = time.monotonic()
        recent = [latency for when, latency in self.latencies[-5:] if now - when < LATENCY_MEMORY]
        return 1.5 * max(recent, default=0.02) + 0.02

    @property
    def lookahead(self) -> float:
        """s of motion kept planned: the configured lookahead, or more when planning itself takes long
        (a loaded machine): a plan must be on the timeline before the robot needs it."""
        if not self.adaptive:
            return self.config.lookahead
        return max(self.config.lookahead, self.keep + self.planning_latency() + 0.05)

    @property
    def finished_planning(self) -> bool:
        return (self.max_picks > 0 and self.planned >= self.max_picks) or self.failure is not None

    # ------------------------------------------------------------------------------ planning (any thread)
    def propose(self, execution: Execution, tail: "Tail", now: float) -> "Proposal | None":
        """The next step after the plan's end `tail`, planned on the plan clock at `now`: a pick and its
        place (+ a park after the last place of a job that ends moving with a belt), or a park when
        the tool moves and no part can be reached; None when nothing is due (enough planned, no part
        yet: the monitor holds at rest meanwhile). Reads the job's parts, never the timeline: it may
        run in a thread of its own while the monitor plays what is planned."""
        if self.finished_planning or tail.end - now >= self.lookahead:
            return None
        at_rest = tail.at_rest
        t0 = max(tail.end, now + self.keep + self.planning_latency()) if at_rest else tail.end
        self.intent = t0
        proposal = self._plan_pick(execution, tail, t0)
        if proposal is None and not at_rest:
            park = self._park_piece(execution, tail.X, tail.V, tail.end)
            proposal = Proposal(tail.end, tail.end, False, [park])
        return proposal

    def _plan_pick(self, execution: Execution, tail: "Tail", t0: float) -> "Proposal | None":
        X, V, at_rest = tail.X, tail.V, tail.at_rest
        belt = self.belt
        lo, hi = belt.window
        with self.lock:
            candidates = list(self.parts.values())
        # most downstream first (FIFO on the belt)
        candidates.sort(key=lambda p: -float(belt.travel(self._target_of(p).at(t0))))
        for part in candidates:
            target = self._target_of(part)
            if belt.travel(target.at(t0)) > hi:
                self._skip(part, "left the pick window before the robot was free")
                continue
            lateral = float(belt.lateral(target.pose))
            if abs(lateral) > belt.width / 2:
                self._skip(part, f"lies off the belt ({lateral:+.3f} m from its centre line, width {belt.width:.3f} m)")
                continue
            started = time.perf_counter()
            start_time = t0
            for attempt in range(WINDOW_START_ATTEMPTS):
                try:
                    pick = plan_intercept(X, V, start_time, target, self.config.gripper.activation,
                                          self.config.lift_height, self.config.clearance_height, self.limits,
                                          self.guess)
                except PlanningError as error:
                    pick = error
                    break
                s_arrive = float(belt.travel(target.at(start_time + pick.arrival)))
                if s_arrive >= lo or not at_rest or attempt == WINDOW_START_ATTEMPTS - 1:
                    break
                # Not in the window yet: start later from rest, so the tool meets it at the window's start.
                # The later arch is a little shorter or longer (the part has moved), so its arrival moves
                # too: again until it is inside (the error shrinks tenfold each time; one shift alone
                # missed by up to 4 mm, and the robot then held HOLD_STEP longer: 14 times a minute).
                start_time += (lo + WINDOW_START_BIAS - s_arrive) / max(belt.speed, 1e-9)
                self.intent = start_time
            if isinstance(pick, PlanningError):
                self._skip(part, f"no intercept arch: {pick.message}")
                continue
            s_arrive = float(belt.travel(target.at(start_time + pick.arrival)))
            s_leave = float(belt.travel(target.at(start_time + pick.duration)))
            if s_leave > hi:
                self._skip(part, f"leaves the pick window before it can be reached (at {s_leave:.3f} m, "
                           f"window ends at {hi:.3f} m)")
                continue
            if s_arrive < lo - 1e-6:
                return None  # a moving tool parks first (the caller), then waits at rest
            pick_end = pick.evaluate(np.array([pick.duration]))
            # the place arch leaves moving with the belt: in its virtual frame it heads for the target
            # minus the belt's travel over its lead, so the nearest tray cell is the one nearest to
            # where the tool lifts off plus that travel
            near = pick_end[0, 0, :2] + pick_end[1, 0, :2] * self.place_guess.lead
            place_target, slot = self.config.place.next_target(start_time + pick.duration + 0.2, near=near)
            try:
                place = plan_intercept(pick_end[0, 0], pick_end[1, 0], start_time + pick.duration, place_target,
                                       self.config.gripper.release, self.config.lift_height,
                                       self.config.clearance_height, self.limits, self.place_guess)
            except PlanningError as error:
                self._skip(part, f"no place arch: {error.message}")
                continue
            pick_plan, problem = self._check(pick, "pick arch")
            place_plan, place_problem = self._check(place, "place arch") if pick_plan is not None else (None, "")
            if pick_plan is None or place_plan is None:
                self._skip(part, problem or place_problem)
                continue
            elapsed = (time.perf_counter() - started) * 1e3
            pick_piece = self._piece(execution, "pick", start_time, pick, pick_plan)
            place_piece = self._piece(execution, "place", pick_piece.end, place, place_plan)
            pieces = [pick_piece, place_piece]
            final = self.max_picks > 0 and self.planned + 1 >= self.max_picks
            end = place.evaluate(np.array([place.duration]))
            if final and float(np.linalg.norm(end[1, 0, :2])) > 1e-9:
                # the last place leaves the tool moving with a belt: come to rest
                pieces.append(self._park_piece(execution, end[0, 0], np.append(end[1, 0, :2], 0.0), place_piece.end))
            return Proposal(tail.end, start_time, at_rest, pieces,
                            (part, target, pick, pick_piece, place, place_piece, elapsed, slot))
        return None

    # ------------------------------------------------------------------------------ the timeline (monitor)
    def accept(self, proposal: "Proposal", execution: Execution, timeline: Timeline, now: float = -math.inf) -> bool:
        """Put a proposal on the timeline if it still continues it (the monitor may have held at rest
        meanwhile, up to the proposal's start) and reaches the bridge in time (its motion starts at
        least the start delay after `now`, plan time); else drop it (its part is planned again)."""
        if timeline.pieces and timeline.pieces[-1].kind == "stop":
            return False
        if proposal.pieces[0].start < now + self.settings.timing["start_delay"] + 2.0 * self.stall:
            self.stats["late"] += 1
            return False  # planned too slowly: the next plan starts later (planning_latency)
        if proposal.from_rest:
            tail = Tail.of(timeline)
            fits = tail.at_rest and timeline.end <= proposal.start + 1e-9 and \
                np.allclose(tail.X, proposal.pieces[0].trajectory.evaluate(np.array([0.0]))[0, 0], atol=1e-9)
        else:
            fits = abs(timeline.end - proposal.base_end) < 1e-12
        if not fits:
            self.stats["stale"] += 1
            return False
        self.stats["accepted"] += 1
        if proposal.start > timeline.end + 1e-9:
            X, _ = self.end_state(timeline)
            timeline.add(self._hold_piece(execution, X, timeline.end, proposal.start - timeline.end))
        for piece in proposal.pieces:
            piece.cycle_index = self.planned if piece.kind in ("pick", "place") else None
            timeline.add(piece)
        if self.send is not None:  # on its way now, not at the monitor's next tick
            for piece in timeline.pieces:
                if not piece.sent:
                    self.send(piece)
                    piece.sent = True
        if proposal.record is not None:
            part, target, pick, pick_piece, place, place_piece, elapsed, slot = proposal.record
            self.plan_times.append(elapsed)
            self.config.place.commit(slot)
            with self.lock:
                self.parts.pop(part.id, None)
                self.done_ids.add(part.id)
            self._record_plan(part, target, pick, pick_piece, place, place_piece, elapsed)
        return True

    def keep_alive(self, execution: Execution, timeline: Timeline, now: float) -> None:
        """Never let the timeline run dry while the job goes on: hold at rest (up to the start of the
        step being planned, if there is one) or, a moving tool whose next step is late, park."""
        if self.finished_planning or timeline.end - now >= self.keep:
            return
        tail = Tail.of(timeline)
        if tail.at_rest:
            intent = self.intent
            duration = min(intent - timeline.end, 2.0) if intent > timeline.end + 0.005 else HOLD_STEP / 2
            # at least to `keep` beyond now (a monitor that ticked late, or a playback delay that shrank,
            # finds the end already passed)
            duration = max(duration, now + self.keep - timeline.end)
            timeline.add(self._hold_piece(execution, tail.X, timeline.end, duration))
        else:
            timeline.add(self._park_piece(execution, tail.X, tail.V, timeline.end))

    def extend(self, execution: Execution, timeline: Timeline, now: float) -> None:
        """Plan ahead in this thread until `lookahead` s of motion are queued (tests, plan_ahead_run)."""
        for _ in range(8):
            proposal = self.propose(execution, Tail.of(timeline), now)
            if proposal is None:
                if self.finished_planning or timeline.end - now >= self.lookahead:
                    return
                tail = Tail.of(timeline)
                wait = HOLD_STEP if tail.at_rest else 0.0
                if tail.at_rest:
                    timeline.add(self._hold_piece(execution, tail.X, timeline.end, wait))
                continue
            if not self.accept(proposal, execution, timeline):
                return

    def _park_piece(self, execution: Execution, X, V, t0) -> Piece:
        """From a moving tool (released on a belt) to rest above where it is."""
        park = np.asarray(X, dtype=float).copy()
        V = np.asarray(V, dtype=float)
        try:
            arch = plan_intercept(park, V, t0, MovingPose.fixed(park + np.append(V[:3] * 0.15, 0.0)), 0.0,
                                  self.config.lift_height, self.config.clearance_height, self.limits)
        except PlanningError as error:
            raise GoalFailure(error.code, f"cannot park after placing: {error.message}") from error
        plan, problem = self._check(arch, "park")
        if plan is None:
            raise GoalFailure(Code.PLANNING_FAILED, problem)
        return self._piece(execution, "park", t0, arch, plan)

    def _record_plan(self, part: Part, target: MovingPose, pick, pick_piece: Piece, place, place_piece: Piece,
                     elapsed: float) -> None:
        arrival = pick_piece.start + pick.arrival
        dwell = (arrival, pick_piece.end)
        local = np.linspace(pick.arrival, pick.duration, 16)
        state = pick.evaluate(local)
        expected = target.at(pick_piece.start + local)
        relative = np.linalg.norm(state[1, :, :3] - target.velocity, axis=1)
        error = np.linalg.norm(state[0, :, :3] - expected[:, :3], axis=1)
        outcome = PickOutcome(part.id, part.belt, "planned", "", arrival, place_piece.end, target.at(arrival),
                              place.end.copy(), np.asarray(target.velocity, float),
                              float(relative.max()), float(error.max()), plan_ms=elapsed, index=self.planned)
        outcome.delay = self.delay
        seen = MovingPose(target.pose, float(part.stamp), target.velocity)
        self.pending.append(_Pending(outcome, target, dwell, seen))
        self.switches.append(GripperSwitch(arrival, True, part.id))
        self.switches.append(GripperSwitch(place_piece.start + place.arrival, False, part.id))
        self.planned += 1

    # ------------------------------------------------------------------------------ during execution
    def measured(self, t_plan: np.ndarray, q: np.ndarray) -> None:
        """Measured joints (plan times): kept for the pick dwells they fall in."""
        if not len(t_plan):
            return
        self.measured_until = max(self.measured_until, float(np.max(t_plan)))
        for pending in self.pending:
            start, end = pending.dwell
            inside = (t_plan >= start) & (t_plan <= end)
            if inside.any():
                fk = self.settings.kinematics.forward(q[inside])
                pending.outcome.delay = self.delay
                pending.measured_t.extend((t_plan[inside] + self.delay).tolist())
                pending.measured_X.extend(np.asarray(fk.X)[:, :3].tolist())

    def due_switches(self, now: float, lead: float) -> list[GripperSwitch]:
        """Gripper switches to announce now (their time is less than `lead` s away)."""
        due = [s for s in self.switches if s.t <= now + lead]
        self.switches = [s for s in self.switches if s.t > now + lead]
        return due

    def settle_outcomes(self, now: float, stopped_at: float = math.inf) -> None:
        """Picks whose release dwell ended by `now` are placed; with a stop, the rest is decided."""
        keep = []
        for pending in self.pending:
            outcome = pending.outcome
            # placed once its release dwell has ended, and the joint states of its grip dwell are in
            # (they come some ms late; at most MEASURE_WAIT s are waited for them)
            measured = pending.dwell[1] <= self.measured_until or now - outcome.place_time > MEASURE_WAIT
            if outcome.place_time <= min(now, stopped_at) and (measured or math.isfinite(stopped_at)):
                outcome.status = "placed"
                self.placed += 1
                outcome.index = self.placed - 1
            elif math.isfinite(stopped_at):
                picked = pending.dwell[1] <= stopped_at
                outcome.status = "picked" if picked else "aborted"
                outcome.reason = "stopped while carrying the part" if picked else "stopped before the pick"
            else:
                keep.append(pending)
                continue
            self._finish_measurement(pending)
            with self.lock:
                self.outcomes.append(outcome)
        self.pending = keep

    def _finish_measurement(self, pending: _Pending) -> None:
        if not pending.measured_t:
            return
        t = np.array(pending.measured_t)
        X = np.array(pending.measured_X)
        order = np.argsort(t)
        t, X = t[order], X[order]
        valid = np.all(np.isfinite(X), axis=1)
        t, X = t[valid], X[valid]
        if not len(t):
            return
        # against the part on the wall clock: a bridge that paused its trajectory clock after the plan
        # (missed SYNC periods) meets the part late, and the error shows it
        expected = (pending.seen or pending.target).at(t)[:, :3]
        pending.outcome.measured_position_error = float(np.max(np.linalg.norm(X - expected, axis=1)))
        dt = np.diff(t)
        ok = dt > 1e-4
        if ok.any():
            velocity = np.diff(X, axis=0)[ok] / dt[ok, None]
            pending.outcome.measured_relative_speed = float(np.max(np.linalg.norm(
                velocity - pending.target.velocity, axis=1)))

    def take_outcomes(self) -> list[PickOutcome]:
        with self.lock:
            new = self.outcomes[self.reported:]
            self.reported = len(self.outcomes)
        return new

    @property
    def done(self) -> bool:
        return self.max_picks > 0 and self.placed >= self.max_picks and not self.pending

    def prune(self, timeline: Timeline, now: float) -> None:
        keep = [p for p in timeline.pieces if p.end >= now - PRUNE_AGE]
        if len(keep) < len(timeline.pieces) and keep:
            timeline.pieces = keep


@dataclass
class JobOutcome:
    code: Code
    message: str
    outcomes: list
    picks_per_minute: float
    duration: float


class PlannerThread:
    """Plans the job's next step in a thread of its own: a slow plan (a loaded machine) never delays
    the monitor, which keeps streaming, watching and holding at rest until the plan is there. One
    proposal at a time: the next is planned from the timeline's end once the last is taken."""

    def __init__(self, job: PickPlaceJob, execution: Execution):
        self.job, self.execution = job, execution
        self.lock = threading.Lock()
        self.ready: Proposal | None = None
        self.tail: Tail | None = None          # the timeline's end, as the monitor last saw it
        self.stopped = threading.Event()
        self.wake = threading.Event()
        self.thread = threading.Thread(target=self._run, name="pick_place_planner", daemon=True)

    def start(self, tail: Tail) -> None:
        self.tail = tail
        self.thread.start()

    def stop(self) -> None:
        self.stopped.set()
        self.wake.set()
        self.thread.join(timeout=5.0)

    def take(self) -> Proposal | None:
        """The proposal planned, if any (the monitor's tick); the next is planned after handed()."""
        with self.lock:
            return self.ready

    def handed(self, tail: Tail) -> None:
        """The monitor has dealt with the proposal (accepted or dropped) and the timeline ends at tail."""
        with self.lock:
            self.tail, self.ready = tail, None
        self.wake.set()

    def _run(self) -> None:
        job = self.job
        while not self.stopped.is_set():
            with self.lock:
                busy, tail = self.ready is not None, self.tail
            proposal = None
            if not busy and tail is not None:
                now = self.execution.now() - job.delay
                started = time.monotonic()
                try:
                    proposal = job.propose(self.execution, tail, now)
                    if proposal is not None:
                        finished = time.monotonic()
                        job.latencies = job.latencies[-9:] + [(finished, finished - started)]
                except GoalFailure as failure:
                    job.failure = failure
                    return
                except Exception as error:  # noqa: BLE001 - the goal ends with the reason, the node lives
                    job.failure = GoalFailure(Code.PLANNING_FAILED, f"planner failed: {error!r}")
                    return
            if proposal is not None:
                with self.lock:
                    self.ready = proposal
                continue
            self.wake.wait(PLANNER_IDLE)
            self.wake.clear()


def run_pick_place(execution: Execution, settings: Settings, job: PickPlaceJob, tolerances: Tolerances,
                   cancel_requested, on_outcome=None, on_switch=None, gripper_lead: float = 0.05,
                   planner_thread: bool = False) -> JobOutcome:
    """Run a job until cancel, a fault, or its N picks are placed; on_outcome(PickOutcome) for each part
    as it is decided, on_switch(GripperSwitch) shortly (gripper_lead s) before each planned switch.

    planner_thread: plan in a thread of its own (a real clock: the node); without it the job plans in
    the monitor's ticks (a simulated clock, where planning takes no time)."""
    # Plans must reach the bridge before they start: keep more planned than the transport margin.
    job.min_lookahead = settings.timing["start_delay"] + MIN_MARGIN
    q_now, X_now = execution.current_state(settings)
    execution.feedback.states.start()
    # the approach to the job's start is planned first and placed after: its planning time (a loaded
    # machine) must not eat the start delay
    approach = Timeline()
    execution.approach(approach, settings, q_now, X_now, _home(job, X_now), 0.0)
    timeline = Timeline()
    t_start = execution.now() + settings.timing["start_delay"]
    timeline.add(job._hold_piece(execution, X_now, t_start, 0.02))  # noqa: SLF001
    for piece in approach.pieces:
        piece.start += timeline.end
        timeline.add(piece)
    state = {"stop": math.inf, "end": math.nan}
    planner = PlannerThread(job, execution) if planner_thread else None
    job.send = execution.send if planner is not None else None  # (stamps noted: RefusalWatch)
    job.adaptive = planner is not None  # on a simulated clock (no planner thread) planning takes no time
    if planner is not None:
        job.wake = planner.wake
        planner.start(Tail.of(timeline))

    def report() -> None:
        for outcome in job.take_outcomes():
            if on_outcome is not None:
                on_outcome(outcome)

    ticks: list[float] = []

    def on_tick(now: float, stopping: bool) -> None:
        job.delay = timeline.delay
        wall = time.monotonic()
        ticks.append(wall)
        while ticks[0] < wall - STALL_MEMORY:
            ticks.pop(0)
        job.stall = float(np.max(np.diff(ticks))) if len(ticks) > 1 and planner is not None else 0.0
        job.max_stall = max(job.max_stall, job.stall)
        if stopping and not math.isfinite(state["stop"]):
            state["stop"] = timeline.pieces[-1].start if timeline.pieces[-1].kind == "stop" else now
            job.switches = [s for s in job.switches if s.t < state["stop"]]
            if planner is not None:
                planner.stopped.set()
        if not stopping:
            if planner is None:
                job.extend(execution, timeline, now)
            else:
                proposal = planner.take()
                if proposal is not None:
                    job.accept(proposal, execution, timeline, now)
                job.keep_alive(execution, timeline, now)
                if proposal is not None:
                    state["end"] = timeline.end
                    planner.handed(Tail.of(timeline))
                elif timeline.end != state["end"]:
                    state["end"] = timeline.end
                    with planner.lock:
                        planner.tail = Tail.of(timeline)
        for switch in job.due_switches(now, gripper_lead):
            if on_switch is not None:
                on_switch(switch)
        job.settle_outcomes(now, state["stop"] if stopping else math.inf)
        report()
        job.prune(timeline, now)

    def on_measurements(t_plan: np.ndarray, q: np.ndarray) -> None:
        job.measured(t_plan, q)

    # A stop starts gripper_lead after it is decided: the switches already announced (gripper_lead ahead)
    # all come before it, none plays during the stop (a release mid-air).
    stop_lead, execution.stop_lead = execution.stop_lead, gripper_lead
    try:
        record = execution.monitor(timeline, settings, tolerances.path, cancel_requested, on_tick, None,
                                   on_measurements=on_measurements, send_all=True)
    finally:
        execution.stop_lead = stop_lead
        if planner is not None:
            planner.stop()
    code, message, _, _ = execution.finish(timeline, tolerances, record)
    if code == Code.SUCCESS and job.failure is not None:
        code, message = job.failure.code, job.failure.message
    stop = timeline.pieces[-1].start if timeline.pieces[-1].kind == "stop" else math.inf
    job.settle_outcomes(execution.now(), stop if code != Code.SUCCESS else math.inf)
    if job.pending:  # the run ended before these were placed
        job.settle_outcomes(execution.now(), min(stop, execution.now()))
    report()
    placed = [o for o in job.outcomes if o.status == "placed"]
    duration = (placed[-1].place_time - t_start) if placed else 0.0
    rate = 60.0 * len(placed) / duration if duration > 0 else 0.0
    return JobOutcome(code, message, list(job.outcomes), rate, duration)


def _home(job: PickPlaceJob, X_now: np.ndarray) -> np.ndarray:
    """Where the job starts: above the middle of the pick window, at pick height (yaw 0)."""
    belt = job.belt
    lo, hi = belt.window
    xy = belt.origin[:2] + 0.5 * (lo + hi) * belt.unit[:2]
    return np.array([xy[0], xy[1], belt.origin[2] + job.config.part_height + job.config.lift_height, 0.0])


def plan_ahead_run(job: PickPlaceJob, execution: Execution, line, start_pose: np.ndarray, t_start: float,
                   t_end: float) -> Timeline:
    """The job's plans alone (no execution): the planner runs `lookahead` s ahead of the motion, as
    it does on the robot, and sees the detections the camera has delivered by then. For figures
    (picks per minute, parts missed) and tests; returns the timeline (pruned to the last seconds)."""
    timeline = Timeline()
    job.adaptive = False  # no real time here: the planner is as far ahead as configured, however slow
    timeline.add(job._hold_piece(execution, np.asarray(start_pose, float), t_start, 0.02))  # noqa: SLF001
    while timeline.end < t_end and not job.finished_planning:
        now = timeline.end - job.lookahead + 1e-6
        for part in line.advance(now):
            job.add_part(part)
        job.extend(execution, timeline, now)
        job.settle_outcomes(now)
        job.prune(timeline, now)
        line.forget_before(now, job.belt.window[1] + 0.5)
    job.settle_outcomes(timeline.end)
    return timeline


def planning_time_ms(settings: Settings, config: ConveyorConfig, limits: ToolLimits, repeats: int = 3) -> float:
    """ms this machine takes now to plan and check one intercept arch (the least of a few): tests that
    run the job in real time skip when it is far above the few ms it takes on an idle core."""
    belt = config.belts[config.pick_belt]
    xy = belt.origin[:2] + 0.5 * (belt.window[0] + belt.window[1]) * belt.unit[:2]
    target = belt.carry([xy[0], xy[1], belt.origin[2], 0.2], 0.0)
    best = math.inf
    for _ in range(repeats + 1):
        started = time.perf_counter()
        arch = plan_intercept(np.array([0.0, -xy[1], belt.origin[2], 0.0]), np.zeros(3), 0.0, target,
                              config.gripper.activation, config.lift_height, config.clearance_height, limits)
        settings.checker.check(arch)
        best = min(best, (time.perf_counter() - started) * 1e3)
    return best
