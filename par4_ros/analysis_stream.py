"""A bag cut into cycles as it is read (no ROS): one pass in time order, memory of a few cycles.

Inputs, by topic (relative names, under one namespace of the bag):
- cycle_events (par4_msgs/CycleEvent): RUN_START, CYCLE_START, CYCLE_END, RUN_END on the
  trajectory's clock; they split the bag into runs and cycles;
- joint_trajectory (trajectory_msgs/JointTrajectory): the plan, q, qd, qdd per point; a later
  trajectory replaces an earlier one from its start on (the bridge's semantics). reference_pose
  (PoseStamped) stands in for it when no trajectory was recorded;
- joint_states (sensor_msgs/JointState): the measured joints (effort = measured torque, if given);
- playback_time (sensor_msgs/TimeReference, optional): the plan-clock time of each joint state;
- drive_states (par4_msgs/DriveState, optional): following error, playback delay, CiA 402 state;
- cycle_metrics (par4_msgs/CycleMetrics, optional): the trajectory node's own figures.

Every message goes into a buffer ordered by its stamp. A cycle is measured once the measurements
have passed the end of its window (its end, half the next cycle, a margin; by their stamps, so a
replayed or sim-time bag whose receive times run on another clock is cut the same way), or once
the stream has gone on for STALE_AFTER s of receive time without them (a bridge that stopped
publishing), then every buffer drops what no open cycle needs any more: the work per cycle and the memory are those of one window,
whatever the length of the bag. Each trajectory's kinematics and torques are computed once, when
it arrives. The buffers, the decoders that fill them and the windows cut from them are
par4_ros.analysis_samples (StreamSamples, on par4_ros.analysis_buffers); this module cuts the
stream into runs and cycles and decides when each is measured.

What a real recording holds besides clean cycles is reported as an Incident (kind, reason, time)
and kept out of the statistics:
- interrupted: a cycle that a run's end (halt, fault, cancel) cut (CYCLE_START, then RUN_END), or
  during which a drive left OPERATION_ENABLED, or whose plan was replaced part way (a stop);
- stop: the stop that ended a run that did not succeed (from its start to RUN_END);
- cut_off: a cycle without its CYCLE_END (the next run began, the recording ended), or whose plan or
  joint_states miss more than max_gap_fraction of it (a bridge restart);
- no_plan / no_measurements: nothing of the one or the other within the cycle (a recording that
  started after the trajectory was sent);
- partial: a CYCLE_END whose CYCLE_START precedes the recording.
"""
from __future__ import annotations

import math
import weakref
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .analysis_cycle import (ALIGN_CONSTANT, AnalysisError, AnalysisSettings, CycleMark, MeasuredCycle,
                             alignment_of, coverage_problem, measure_cycle, plan_clock_mark, unplaced_delay,
                             without_replayed)
from .analysis_samples import OPERATION_ENABLED, PIECE_CACHE, StreamSamples
# OPERATION_ENABLED and PIECE_CACHE were defined here: they stay importable from this module.

RUN_START, CYCLE_START, CYCLE_END, RUN_END = 0, 1, 2, 3
SUCCESS = 1
PRE_MARGIN = 0.3     # s of samples kept before a cycle's start, beyond the largest tracking delay
POST_MARGIN = 0.3    # s after its horizon
LATENCY = 0.3        # s the stream must have passed a window's end (receive time) before it is measured
LAST_HORIZON = 0.5   # s after the end of a run's last cycle searched for its arrival, at least
BATCH = 1.5          # s of measurements gathered beyond a cycle's window before it is measured
STALE_AFTER = 5.0    # s of receive time after a cycle's end at which it is measured with what there is
SLICE = 2.0          # s of receive time decoded at once (a bag's chunk may hold far more)


@dataclass
class Incident:
    run: int
    index: int                 # cycle index within the run (-1: not a cycle, e.g. a stop)
    kind: str                  # interrupted, stop, cut_off, no_plan, no_measurements, partial
    reason: str
    time: float                # s, absolute (ROS time): the cycle's start mark, or the stop's start
    duration: float = math.nan  # s, for a stop: until the run's end
    start: float = math.nan    # s since the bag's first cycle event

    def row(self) -> dict:
        return {"run": self.run, "index": self.index, "kind": self.kind, "start": self.start,
                "time": self.time, "duration": self.duration, "reason": self.reason}


@dataclass
class RunInfo:
    index: int
    start: float = math.nan      # s, RUN_START stamp (NaN: the run began before the recording)
    planned_duration: float = math.nan
    end: float = math.nan        # s, RUN_END stamp (NaN: not recorded)
    code: str = ""               # how the run ended (Code name), '' if not recorded
    message: str = ""


def _code_name(value: int) -> str:
    from .codes import Code

    try:
        return Code(value).name
    except ValueError:
        return f"code {value}"


@dataclass
class _Pending:
    run: int
    mark: CycleMark
    next_start: float | None = None
    next_planned: float | None = None
    run_over: bool = False
    closed_log: float = math.inf    # receive time of its CYCLE_END

    def horizon(self) -> float:
        if self.next_start is not None:
            return self.next_start + 0.5 * (self.next_planned or self.mark.planned_duration)
        if self.run_over:
            return self.mark.end + max(0.5 * self.mark.planned_duration, LAST_HORIZON)
        return self.mark.end + 0.5 * self.mark.planned_duration


class CycleStream:
    """Feed BagMessages in time order; get MeasuredCycle and Incident objects as they are found."""

    def __init__(self, topics: dict[str, str], joint_names: Sequence[str], kinematics, dynamics,
                 settings: AnalysisSettings) -> None:
        self.topic_of = {full: rel for rel, full in topics.items()}
        self.joint_names = list(joint_names)
        self.kinematics = kinematics
        self.dynamics = dynamics
        self.settings = settings
        self.torque_limits = np.asarray(dynamics.torque_limits, dtype=float)
        self.runs: list[RunInfo] = []
        self.t0: float | None = None
        self.now = -math.inf                 # receive time of the stream (s)
        self.measured_until = -math.inf      # latest stamp of joint_states, playback_time, drive_states
        self.samples = StreamSamples(self.joint_names, kinematics, dynamics)
        self._pending: list[_Pending] = []
        self._open: tuple[int, int, float, float] | None = None   # run, index, start, planned
        self._superseded: tuple[int, int, float, float] | None = None   # open when the next one started
        # The trajectory node's cycle_metrics come at the end of a goal, most after their cycles were
        # measured: figures that came first wait in _metrics, reports measured first in _awaiting (weakly:
        # a report the caller let go needs no figure).
        self._metrics: dict[tuple[int, int], dict] = {}
        self._awaiting: weakref.WeakValueDictionary = weakref.WeakValueDictionary()
        self._events_seen = 0
        self._cycles_in_run: dict[int, int] = {}
        self._last_start_in_run: dict[int, float] = {}
        self._previous_cycle: dict[int, tuple[CycleMark, CycleMark]] = {}   # per run: its marks, on the plan's clock
        self.messages = 0
        self.peak_buffered = 0                # most samples held at once (all buffers): a window's worth

    # -- input ---------------------------------------------------------------------------------
    def feed(self, batch) -> list:
        """A MessageBatch (par4_ros.bag) of the stream, in log-time order; returns what it completed
        (MeasuredCycle / Incident, in time order). The samples (joint_states, playback_time,
        drive_states) go into their buffers SLICE s at a time (joint_states decoded, with their FK,
        for the whole batch at once); the rest message by message, in order."""
        out: list = []
        joints = self._joint_states_with_fk(batch)
        first = 0
        for part in batch.split(SLICE):
            out.extend(self._feed(part, None if joints is None else self._part_of(joints, first, len(part))))
            first += len(part)
        return out

    def _joint_states_with_fk(self, batch):
        """The whole batch's joint_states decoded, with the FK of every sample in one call: a bag's
        chunk holds seconds of them, and FK costs ~90 us per sample in batches of 200, ~17 us in
        batches of 2000 (numpy's cost per call). Each sample's FK is the same whatever the batch.
        None if nothing to decode, or if decoding fails (then each slice decodes its own, so that
        an error comes at the message that causes it)."""
        members = np.flatnonzero(np.isin(batch.channel, self._channels_of(batch, "joint_states")))
        if not members.size:
            return None
        try:
            decoded = self.samples.joint_states(batch, members)
        except AnalysisError:
            return None
        if decoded is not None:
            columns = decoded[3]
            columns["X"] = np.array(self.kinematics.forward(columns["q"]).X, dtype=float)
            columns["has_X"] = np.ones(decoded[1].size, dtype=bool)
        return decoded

    @staticmethod
    def _part_of(decoded, first: int, size: int):
        """The samples of decoded (positions in a batch) that are in batch[first:first + size],
        with positions in that part."""
        if decoded is None:
            return ()
        positions, stamps, buffer, columns = decoded
        lo, hi = np.searchsorted(positions, [first, first + size], side="left")
        if hi <= lo:
            return ()
        return (positions[lo:hi] - first, stamps[lo:hi], buffer, {name: v[lo:hi] for name, v in columns.items()})

    def _channels_of(self, batch, rel: str) -> list[int]:
        return [i for i, (topic, _, _) in enumerate(batch.channels) if self.topic_of.get(topic) == rel]

    def _feed(self, batch, joints=None) -> list:
        """One slice; joints: its joint_states already decoded (() if it has none), or None."""
        out: list = []
        size = len(batch)
        if not size:
            return out
        self.messages += size
        rel_of_channel = [self.topic_of.get(topic) for topic, _, _ in batch.channels]
        rel = np.asarray(rel_of_channel, dtype=object)[batch.channel] if rel_of_channel else np.zeros(0, dtype=object)
        samples = []
        for name, handler in (("joint_states", self.samples.joint_states),
                              ("playback_time", self.samples.playback_times),
                              ("drive_states", self.samples.drive_states)):
            if name == "joint_states" and joints is not None:
                if joints:
                    samples.append(joints)
                continue
            members = np.flatnonzero(rel == name)
            if members.size:
                decoded = handler(batch, members)
                if decoded is not None:
                    samples.append(decoded)
        out.extend(self._take_samples(samples))
        handlers = {"joint_trajectory": self.samples.trajectory, "reference_pose": self.samples.pose}
        others = np.flatnonzero((rel != "joint_states") & (rel != "playback_time") & (rel != "drive_states")
                                & (rel != None))  # noqa: E711 (element-wise)
        for i in others.tolist():
            item = batch.message(i)
            self.now = max(self.now, item.log_time_ns * 1e-9)
            kind = rel[i]
            if kind == "cycle_events":
                out.extend(self._event(item))
            elif kind == "cycle_metrics":
                self._reported(len(self.runs) - 1, int(item.message.cycle_index), float(item.message.cycle_time))
            else:
                handlers[kind](item)
        self.now = max(self.now, int(batch.log_time_ns.max()) * 1e-9)
        if self._pending and self._ready(self._pending[0]):
            out.extend(self._flush())
        return out

    def _take_samples(self, samples) -> list:
        """Put a slice's decoded samples into their buffers in receive order, measuring pending cycles
        at the sample whose stamp makes them ready (as if the samples came one by one)."""
        if not samples:
            return []
        positions = np.concatenate([s[0] for s in samples])
        order = np.argsort(positions, kind="stable")
        source = np.concatenate([np.full(s[0].size, k) for k, s in enumerate(samples)])[order]
        running = np.maximum.accumulate(np.concatenate([s[1] for s in samples])[order])
        counts = [np.cumsum(source == k) for k in range(len(samples))]
        taken = [0] * len(samples)
        out: list = []

        def take(n: int) -> None:
            for k, (_, stamps, buffer, columns) in enumerate(samples):
                upto = int(counts[k][n - 1]) if n else 0
                if upto > taken[k]:
                    part = slice(taken[k], upto)
                    buffer.extend(stamps[part], **{name: values[part] for name, values in columns.items()})
                    taken[k] = upto
            if n:
                self.measured_until = max(self.measured_until, float(running[n - 1]))

        while self._pending:
            cut = int(np.searchsorted(running, self._ready_stamp(self._pending[0]), side="left"))
            if cut >= running.size:
                break
            take(cut + 1)
            out.extend(self._flush())
        take(running.size)
        return out

    def finish(self, truncated: str | None = None) -> list:
        """The end of the bag: measure what is pending, report what is left open."""
        out = self._flush(everything=True)
        out.extend(self._close_superseded())
        if self._open is not None:
            run, index, start, _ = self._open
            reason = f"the recording ends before its CYCLE_END ({truncated})" if truncated \
                else "the recording ends before its CYCLE_END"
            out.append(self._incident(run, index, "cut_off", reason, start))
            self._open = None
        return out

    # -- events --------------------------------------------------------------------------------
    def _run(self) -> int:
        if not self.runs:
            self.runs.append(RunInfo(0))
        return len(self.runs) - 1

    def _incident(self, run, index, kind, reason, time, duration=math.nan) -> Incident:
        start = time - self.t0 if self.t0 is not None else math.nan
        return Incident(run, index, kind, reason, time, duration, start)

    def _event(self, item) -> list:
        msg = item.message
        event = int(msg.event)
        stamp = self.samples.stamp(int(msg.header.stamp.sec) + int(msg.header.stamp.nanosec) * 1e-9, item)
        index = int(msg.cycle_index)
        first_event = self._events_seen == 0
        self._events_seen += 1
        out: list = []
        if event == RUN_START:
            out.extend(self._close_superseded())
            out.extend(self._close_open("cut_off", "no CYCLE_END before the next run started"))
            for pending in self._pending:
                pending.run_over = True
            # Cycles of the run that just ended may still be measured (and their figures still come):
            # only older runs' are let go.
            ended = len(self.runs) - 1
            for store in (self._metrics, self._awaiting):
                for key in [key for key in store.keys() if key[0] < ended]:
                    store.pop(key, None)
            self.runs.append(RunInfo(len(self.runs), start=stamp, planned_duration=float(msg.planned_duration)))
            return out
        run = self._run()
        if event in (CYCLE_START, CYCLE_END) and self.t0 is None:
            self.t0 = stamp
        if event == CYCLE_START:
            # The previous cycle's end may still come (both events stamped with the same instant,
            # written in either order): it stays closable until the next event.
            out.extend(self._close_superseded())
            self._superseded, self._open = self._open, None
            planned = float(msg.planned_duration)
            self._open = (run, index, stamp, planned)
            self._last_start_in_run[run] = stamp
            for pending in reversed(self._pending):
                if pending.run == run and pending.next_start is None and pending.mark.end <= stamp + 1e-6:
                    pending.next_start, pending.next_planned = stamp, planned
                break
        elif event == CYCLE_END:
            target = None
            if self._superseded is not None and self._superseded[:2] == (run, index):
                target, self._superseded = self._superseded, None
            else:
                out.extend(self._close_superseded())
                if self._open is not None and self._open[:2] == (run, index):
                    target, self._open = self._open, None
            if target is not None:
                _, _, start, planned = target
                if stamp > start:
                    mark = CycleMark(index, start, stamp, planned if planned > 0 else stamp - start)
                    pending = _Pending(run, mark, closed_log=self.now)
                    if self._open is not None and self._open[0] == run and self._open[2] >= stamp - 1e-6:
                        pending.next_start, pending.next_planned = self._open[2], self._open[3]
                    self._pending.append(pending)
            else:
                reason = "its CYCLE_START precedes the recording" if first_event or self._open is None \
                    and self._cycles_in_run.get(run, 0) == 0 else "no CYCLE_START recorded for it"
                out.append(self._incident(run, index, "partial", reason, stamp))
            self._cycles_in_run[run] = self._cycles_in_run.get(run, 0) + 1
        elif event == RUN_END:
            code = int(msg.code.val)
            info = self.runs[run]
            info.end, info.code, info.message = stamp, _code_name(code), str(msg.code.message)
            why = f"{info.code}" + (f": {info.message}" if info.message else "")
            for pending in self._pending:
                pending.run_over = True
            out.extend(self._close_superseded())
            if self._open is not None:
                out.extend(self._close_open("interrupted", f"the run ended with {why}"))
            if code != SUCCESS:
                begin = self._stop_start(run, stamp)
                out.append(self._incident(run, -1, "stop", f"the run ended with {why}", begin,
                                          duration=max(0.0, stamp - begin)))
        return out

    def _stop_start(self, run: int, end: float) -> float:
        """Start of the stop that ended a run: the last trajectory sent after its last cycle began."""
        after = self._last_start_in_run.get(run, self.runs[run].start)
        starts = [p.start for p in self.samples.pieces if math.isfinite(after) and after < p.start <= end]
        return starts[-1] if starts else end

    def _close_superseded(self) -> list:
        if self._superseded is None:
            return []
        run, index, start, _ = self._superseded
        self._superseded = None
        return [self._incident(run, index, "cut_off", "no CYCLE_END before the next cycle started", start)]

    def _close_open(self, kind: str, reason: str) -> list:
        if self._open is None:
            return []
        run, index, start, _ = self._open
        self._open = None
        return [self._incident(run, index, kind, reason, start)]

    # -- measuring -----------------------------------------------------------------------------
    def _margins(self) -> tuple[float, float]:
        return self.settings.max_delay + PRE_MARGIN + self.samples.max_delay_seen, POST_MARGIN

    def _ready_stamp(self, pending: _Pending, batch: bool = True) -> float:
        """The measurements' stamp from which a pending cycle is measured."""
        return pending.horizon() + POST_MARGIN + LATENCY + self.samples.max_delay_seen + (BATCH if batch else 0.0)

    def _ready(self, pending: _Pending, batch: bool = True) -> bool:
        extra = BATCH if batch else 0.0
        if self.measured_until >= self._ready_stamp(pending, batch):
            return True
        return self.now >= pending.closed_log + STALE_AFTER + extra

    def _flush(self, everything: bool = False) -> list:
        """Measure the pending cycles whose windows are complete. Cycles go a few at a time (BATCH s
        of data), so that the kinematics of the measured samples runs on batches of hundreds of
        samples, not on one cycle's few dozen (numpy's cost per call would dominate)."""
        out = []
        if not self._pending or not (everything or self._ready(self._pending[0])):
            return out
        self.samples.forward_missing(slice(None))
        while self._pending and (everything or self._ready(self._pending[0], batch=False)):
            pending = self._pending.pop(0)
            out.append(self._measure(pending))
        self._trim()
        return out

    def _trim(self) -> None:
        self.peak_buffered = max(self.peak_buffered, self.samples.held())
        pre, _ = self._margins()
        starts = [p.mark.start for p in self._pending]
        if self._open is not None:
            starts.append(self._open[2])
        keep = (min(starts) if starts else self.measured_until) - pre
        self.samples.drop_before(keep)

    def _measure(self, pending: _Pending):
        mark, run = pending.mark, pending.run
        pre, post = self._margins()
        horizon = pending.horizon()
        lo, hi = mark.start - pre, horizon + post + self.samples.max_delay_seen
        window = self.samples.window(run, mark, horizon, lo, hi)
        if window is None:
            return self._incident(run, mark.index, "no_plan", "no joint_trajectory or reference_pose "
                                  "covers the cycle", mark.start)
        if window.meas_t.size < 2:
            return self._incident(run, mark.index, "no_measurements", "no joint_states within the cycle",
                                  mark.start)
        halted = self.samples.drive_trouble(mark)
        if halted:
            return self._incident(run, mark.index, "interrupted", halted, mark.start)
        alignment, steps = alignment_of(window)
        window = without_replayed(window, steps)
        previous = self._previous_cycle.get(run)
        follows = previous[1] if previous and previous[0].index + 1 == mark.index \
            and abs(previous[0].end - mark.start) <= 1e-6 and previous[0].planned_duration == mark.planned_duration \
            else None
        plan_mark = plan_clock_mark(mark, steps, window.pieces, follows)
        self._previous_cycle[run] = (mark, plan_mark)
        # Only marks on the plan's clock can be compared with the plan's own times (constant
        # alignment: the marks are the wall-clock estimates, off by the bridge's pauses).
        replaced = [] if steps is None else [
            start for start in (p.start for p in self.samples.pieces)
            if plan_mark.start + 0.05 * mark.planned_duration < start < plan_mark.end - 0.05 * mark.planned_duration]
        if replaced:
            return self._incident(run, mark.index, "interrupted",
                                  f"the plan was replaced {replaced[0] - plan_mark.start:.3f} s into the cycle "
                                  "(a stop or another goal)", mark.start)
        p_meas = window.meas_t - (steps.at(window.meas_t) if steps is not None else 0.0)
        unplaced = unplaced_delay(window, steps, plan_mark, p_meas)
        if unplaced:
            return self._incident(run, mark.index, "unaligned", unplaced, mark.start)
        problem = coverage_problem(window, plan_mark, p_meas, self.settings, plan_gaps=steps is not None)
        if problem:
            return self._incident(run, mark.index, problem[0], problem[1], mark.start)
        window.reported = self._metrics.pop((run, mark.index), {})
        t0 = self.t0 if self.t0 is not None else plan_mark.start
        measured = measure_cycle(window, self.settings, self.torque_limits, self.kinematics, t0, alignment, steps,
                                 plan_mark)
        if not window.reported:
            self._awaiting[(run, mark.index)] = measured.report
        return measured

    def _reported(self, run: int, index: int, cycle_time: float) -> None:
        """The trajectory node's figure of a cycle: into its report if measured already, else kept for it."""
        report = self._awaiting.pop((run, index), None)
        if report is not None:
            report.reported_cycle_time = cycle_time
        else:
            self._metrics[(run, index)] = {"cycle_time": cycle_time}


__all__ = ["ALIGN_CONSTANT", "CycleStream", "Incident", "MeasuredCycle", "RunInfo"]
