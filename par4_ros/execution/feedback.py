"""What the robot reports while a goal runs: joint states (latest, and recorded while a goal runs),
their silence, the drives' states, following errors and the bridge's playback delay, and the bridge's
answers to the trajectories sent. No ROS: the node feeds plain values in from joint_states,
drive_states and joint_trajectory_results."""
from __future__ import annotations

import bisect
import math
import threading

import numpy as np

from ..codes import Code
from ..command_source import StreamOwnerWatch
from .timeline import DelayEstimator

OPERATION_ENABLED = 4  # CiA 402 state (par4_msgs/DriveState.OPERATION_ENABLED)


class SilenceWatch:
    """How long joint_states have been silent, counting only time in which this node itself ran.

    A stall of this process (a loaded machine, a long garbage collection) leaves joint_states waiting
    in DDS, not missing: judged on wall time it would abort a goal that is going well. So a tick of the
    monitor that comes late counts as at most `stall_credit` periods of silence; the messages taken
    after it reset the count. A bus that is really silent is still found within the timeout of the
    node's own running time.
    """

    def __init__(self, timeout: float, period: float, stall_credit: float = 3.0):
        self.timeout, self.max_step = timeout, stall_credit * period
        self.last_wall: float | None = None
        self.last_receive = -math.inf
        self.silent_for = 0.0

    def update(self, wall: float, latest_receive: float) -> bool:
        """True when joint_states have been silent for longer than the timeout."""
        step = 0.0 if self.last_wall is None else min(max(wall - self.last_wall, 0.0), self.max_step)
        self.last_wall = wall
        if latest_receive != self.last_receive:
            self.last_receive = latest_receive
            self.silent_for = min(max(wall - latest_receive, 0.0), self.max_step)
        else:
            self.silent_for += step
        return self.silent_for > self.timeout


class StateBuffer:
    """Latest joint state, plus every sample while a goal records."""

    def __init__(self):
        self.lock = threading.Lock()
        self.latest: tuple[float, np.ndarray] | None = None
        self.latest_receive = -math.inf
        self.latest_velocity: np.ndarray | None = None  # of the newest sample; None: not measured
        self._recording: list | None = None

    def add(self, stamp: float, q: np.ndarray, receive: float, velocity: np.ndarray | None = None) -> None:
        with self.lock:
            self.latest = (stamp, q)
            self.latest_receive = receive
            self.latest_velocity = velocity
            if self._recording is not None:
                self._recording.append((stamp, q))

    def start(self) -> None:
        with self.lock:
            self._recording = []

    def take(self) -> tuple[np.ndarray, np.ndarray]:
        with self.lock:
            batch, self._recording = (self._recording or []), ([] if self._recording is not None else None)
        if not batch:
            return np.empty(0), np.empty((0, 4))
        return np.array([b[0] for b in batch]), np.array([b[1] for b in batch])

    def stop(self) -> None:
        with self.lock:
            self._recording = None



class DelayHistory:
    """The bridge's playback delay as a function of bus time, from drive_states while a goal runs.

    The delay at receipt is not the delay of a measurement: on a loaded machine drive_states come
    late, and a trajectory that reached the bridge late (it then starts late and adds the lateness to
    its delay) would leave every joint_states sample taken meanwhile on the wrong plan time, up to
    the whole lateness (0.75 s seen in CI), and its cycle outside its window. Each drive_state says
    the delay at its own stamp (the SYNC its TPDOs answer, the clock joint_states are stamped with),
    so the plan time of a measurement is its stamp minus the delay last reported at or before it.
    Only the points where the delay changes are kept: a long run holds a handful.
    """

    def __init__(self):
        self.lock = threading.Lock()
        self.stamps: list[float] = []
        self.delays: list[float] = []
        self.recording = False

    def start(self) -> None:
        with self.lock:
            self.stamps, self.delays, self.recording = [], [], True

    def stop(self) -> None:
        with self.lock:
            self.stamps, self.delays, self.recording = [], [], False

    def add(self, stamp: float, delay: float) -> None:
        with self.lock:
            if not self.recording:
                return
            k = bisect.bisect_right(self.stamps, stamp)  # reports of the four drives arrive in any order
            if k > 0 and self.delays[k - 1] == delay:
                return
            self.stamps.insert(k, stamp)
            self.delays.insert(k, delay)

    def plan_times(self, t: np.ndarray, fallback: np.ndarray) -> np.ndarray:
        """Plan times of measurements stamped t; `fallback` where no delay was reported before t."""
        with self.lock:
            stamps, delays = np.array(self.stamps), np.array(self.delays)
        t = np.asarray(t, dtype=float)
        if not len(stamps) or not len(t):
            return np.asarray(fallback, dtype=float)
        k = np.searchsorted(stamps, t, side="right") - 1
        return np.where(k >= 0, t - delays[np.maximum(k, 0)], fallback)


def sec_nanosec(t: float) -> tuple[int, int]:
    """builtin_interfaces Time/Duration fields (sec, nanosec) of t seconds: what a piece's stamp says."""
    sec = math.floor(t)
    nanosec = int(round((t - sec) * 1e9))
    if nanosec >= 1_000_000_000:
        sec, nanosec = sec + 1, nanosec - 1_000_000_000
    return int(sec), nanosec


class RefusalWatch:
    """The bridge's refusals of the pieces this node sent while a goal runs.

    The bridge answers every trajectory it reads (par4_msgs/TrajectoryResult on
    joint_trajectory_results) with the trajectory's own stamp, its sender and a code. A piece refused
    plays nothing (a stream's replacement refused: the bridge quick-stops); without this answer the goal
    followed its plan to the end against drives that did not move and failed there with a tolerance
    violation, the bridge's reason only in the bridge's log. Answers are matched by stamp (exact: the
    (sec, nanosec) the piece went out with) among the pieces sent since the monitor of the goal
    started (forget()),
    and by sender where both are known, so another node's refused trajectory with the same stamp is not
    this goal's.
    """

    def __init__(self, own: str = ""):
        self.own = own  # this node's fully qualified name (set by the node; "" : any sender)
        self._lock = threading.Lock()
        self._sent: set[tuple[int, int]] = set()
        self._refused: tuple[int, str, float] | None = None  # (code, message, plan time of the piece)

    def forget(self) -> None:
        """A goal starts or has ended: the pieces sent before and their answers are forgotten."""
        with self._lock:
            self._sent.clear()
            self._refused = None

    def sent(self, start: float) -> None:
        """A piece stamped with plan time `start` is on its way (called before it is published)."""
        with self._lock:
            self._sent.add(sec_nanosec(start))

    def answer(self, sec: int, nanosec: int, source: str, code: int, message: str, success: int = 1) -> None:
        """One TrajectoryResult (any thread): its header stamp, source and error_code."""
        if code == success:
            return
        with self._lock:
            if self._refused is not None or (int(sec), int(nanosec)) not in self._sent:
                return
            if source and self.own and source != self.own:
                return
            # A refusal for the sender (NOT_A_SOURCE, answered unread) counts only where it names this
            # node: one that names nobody (a publisher the graph did not name) may be another's with a
            # stamp copied from ours, and must not end this goal.
            if code == Code.NOT_A_SOURCE and not source:
                return
            self._refused = (int(code), message, sec + nanosec * 1e-9)

    def refused(self) -> tuple[int, str, float] | None:
        """(code, the bridge's message, the refused piece's plan time) of the first refusal, or None."""
        return self._refused


class RobotFeedback:
    """Joint states and drive states as they arrive (any thread), read by the goal execution.

    Drive states are optional (a bridge that does not publish them is trusted); when they come, a
    drive that is not OPERATION_ENABLED refuses goals and aborts a running one.
    """

    def __init__(self, joint_names, max_playback_delay: float):
        self.joint_names = list(joint_names)
        self.states = StateBuffer()
        self.drive_states: dict[str, tuple[float, int, str]] = {}  # name -> (received, state, state name)
        self._drive_stamps: dict[str, float] = {}  # name -> stamp (measurement time) of the newest state
        self.following: dict[int, tuple[float, float]] = {}  # joint index -> (received, following error)
        self.reported_delay = (-math.inf, 0.0)  # (received, the bridge's playback delay)
        self.delay = DelayEstimator(max_playback_delay)
        self.delay_history = DelayHistory()
        # Whose trajectory the drives play (DriveState.trajectory_source); `own` is set by the node.
        self.owner = StreamOwnerWatch(own="")
        self.refusals = RefusalWatch(own="")  # the bridge's answers to the pieces sent (joint_trajectory_results)

    def joint_state(self, q: np.ndarray, stamp: float, now: float, velocity: np.ndarray | None = None) -> None:
        """One measurement of the four joints (in joint_names order), stamped (0 = unknown: now), with
        their measured speeds where the message has one per joint."""
        self.states.add(stamp if stamp > 0 else now, q, now, velocity)

    def speed(self) -> float | None:
        """The largest joint speed of the newest measurement, None where joint_states carry none (or a
        non-finite one)."""
        velocity = self.states.latest_velocity
        if velocity is None or not np.all(np.isfinite(velocity)):
            return None
        return float(np.max(np.abs(velocity)))

    def drive_state(self, joint_name: str, state: int, state_name: str, position: float,
                    following_error: float, playback_delay: float, stamp: float, now: float,
                    trajectory_source: str | None = None) -> None:
        newest = self._drive_stamps.get(joint_name)
        if stamp > 0 and newest is not None and stamp < newest:
            return  # measured before the newest one: handled late (executor threads), it is old news
        if stamp > 0:
            self._drive_stamps[joint_name] = stamp
        self.drive_states[joint_name] = (now, int(state), state_name)
        names = self.joint_names
        commanded = position + following_error  # the drive's commanded position (DriveState.msg)
        if joint_name in names and math.isfinite(following_error):
            self.following[names.index(joint_name)] = (now, following_error)
        if math.isfinite(playback_delay) and playback_delay >= 0:
            self.reported_delay = (now, playback_delay)
            self.delay_history.add(stamp if stamp > 0 else now, playback_delay)
        if joint_name in names and math.isfinite(commanded):
            self.delay.add(stamp if stamp > 0 else now, names.index(joint_name), commanded)
        if trajectory_source is not None:
            self.owner.report(trajectory_source, stamp if stamp > 0 else now)

    def following_errors(self, now: float, max_age: float = 0.1) -> np.ndarray | None:
        """The drives' following errors (commanded on the bridge's clock minus actual), NaN where one is
        older than max_age; None if the bridge has not reported all four (it publishes no drive_states).

        The bridge plays the trajectory on its own clock, as a trajectory controller does, so this is the
        path error FollowJointTrajectory checks; comparing joint_states with the plan instead would count
        the bridge's playback delay (paused for missed SYNC periods) as error.
        """
        entries = [self.following.get(k) for k in range(4)]
        if any(entry is None for entry in entries):
            return None
        return np.array([entry[1] if now - entry[0] <= max_age else math.nan for entry in entries])

    def drive_problem(self, now: float) -> str:
        """Why the drives cannot move now ('' if they can or if no drive states are published)."""
        problems = [f"{name} is {state_name or state}" for name, (stamp, state, state_name)
                    in sorted(self.drive_states.items())
                    if now - stamp < 2.0 and state != OPERATION_ENABLED]
        return "; ".join(problems)
