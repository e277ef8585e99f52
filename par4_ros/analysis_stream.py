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
it arrives.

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

import bisect
import math
import re
import weakref
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .analysis_cycle import (ALIGN_CONSTANT, AnalysisError, AnalysisSettings, CycleMark, DelaySteps,
                             MeasuredCycle, Window, alignment_of, coverage_problem, measure_cycle,
                             plan_clock_mark, unplaced_delay, without_replayed)
from .bag import fastcdr

_PLAYBACK_DELAY_FIELD = re.compile(r"^\s*float64\s+playback_delay\b", re.MULTILINE)

RUN_START, CYCLE_START, CYCLE_END, RUN_END = 0, 1, 2, 3
OPERATION_ENABLED = 4
SUCCESS = 1
PRE_MARGIN = 0.3     # s of samples kept before a cycle's start, beyond the largest tracking delay
POST_MARGIN = 0.3    # s after its horizon
LATENCY = 0.3        # s the stream must have passed a window's end (receive time) before it is measured
LAST_HORIZON = 0.5   # s after the end of a run's last cycle searched for its arrival, at least
PIECE_CACHE = 8      # distinct trajectories whose kinematics and torques are kept (a run repeats its blocks)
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


class _Rows:
    """Rows ordered by a time key; windows by bisection, old rows dropped from the front."""

    def __init__(self) -> None:
        self.keys: list[float] = []
        self.rows: list = []
        self.first = 0

    def add(self, key: float, row) -> None:
        if not self.keys or key >= self.keys[-1]:
            self.keys.append(key)
            self.rows.append(row)
        else:   # out of order (rare): keep the order, equal keys in arrival order
            index = bisect.bisect_right(self.keys, key, self.first)
            self.keys.insert(index, key)
            self.rows.insert(index, row)

    def window(self, lo: float, hi: float) -> list:
        return self.window_keys(lo, hi)[1]

    def window_keys(self, lo: float, hi: float) -> tuple[list[float], list]:
        i = bisect.bisect_left(self.keys, lo, self.first)
        j = bisect.bisect_right(self.keys, hi, self.first)
        return self.keys[i:j], self.rows[i:j]

    def trim(self, before: float) -> None:
        self.first = max(self.first, bisect.bisect_left(self.keys, before, self.first))
        if self.first > 4096 and self.first * 2 > len(self.keys):
            del self.keys[:self.first]
            del self.rows[:self.first]
            self.first = 0

    def __len__(self) -> int:
        return len(self.keys) - self.first


class _Columns:
    """Samples ordered by a time key, as numpy columns: batches appended (merged when they reach
    back in time; equal keys stay in arrival order), windows by bisection, old samples dropped."""

    def __init__(self, **widths: int) -> None:
        self.keys = np.zeros(0)
        self.columns = {name: np.zeros((0, width)) if width else np.zeros(0) for name, width in widths.items()}

    def extend(self, keys: np.ndarray, **columns: np.ndarray) -> None:
        if not keys.size:
            return
        merged = np.concatenate((self.keys, keys))
        order = None
        if np.any(np.diff(merged[max(self.keys.size - 1, 0):]) < 0):
            order = np.argsort(merged, kind="stable")
            merged = merged[order]
        self.keys = merged
        for name, values in columns.items():
            joined = np.concatenate((self.columns[name], values))
            self.columns[name] = joined if order is None else joined[order]

    def span(self, lo: float, hi: float) -> slice:
        return slice(int(np.searchsorted(self.keys, lo, side="left")),
                     int(np.searchsorted(self.keys, hi, side="right")))

    def trim(self, before: float) -> None:
        first = int(np.searchsorted(self.keys, before, side="left"))
        if first:
            self.keys = self.keys[first:]
            for name, values in self.columns.items():
                self.columns[name] = values[first:]

    def __getitem__(self, name: str) -> np.ndarray:
        return self.columns[name]

    def __len__(self) -> int:
        return int(self.keys.size)


@dataclass
class _Piece:
    start: float
    t: np.ndarray
    q: np.ndarray
    X: np.ndarray
    Xd: np.ndarray
    Xdd: np.ndarray
    torques: np.ndarray

    def __post_init__(self) -> None:
        self.ordered = bool(self.t.size) and bool(np.all(np.diff(self.t) >= 0))

    @property
    def end(self) -> float:
        return float(self.t[-1])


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
        self._pieces: list[_Piece] = []
        self._poses = _Rows()
        n = len(self.joint_names)
        self._measured = _Columns(q=n, effort=n, X=4, has_X=0)
        self._playback = _Columns(delay=0)
        self._drives = _Columns(state=0, following=0, delay=0, layout=0)
        self._drive_layouts: list[dict] = []           # joint_name, state_name, EMCY of drive_states
        self._drive_layout_ids: dict[tuple, int] = {}
        self._drive_has_delay = True
        self._drive_fast_path: dict[str, bool] = {}   # message definition -> fastcdr.drive_state fits it
        self._pending: list[_Pending] = []
        self._open: tuple[int, int, float, float] | None = None   # run, index, start, planned
        self._superseded: tuple[int, int, float, float] | None = None   # open when the next one started
        # The trajectory node's cycle_metrics come at the end of a goal, most after their cycles were
        # measured: figures that came first wait in _metrics, reports measured first in _awaiting (weakly:
        # a report the caller let go needs no figure).
        self._metrics: dict[tuple[int, int], dict] = {}
        self._awaiting: weakref.WeakValueDictionary = weakref.WeakValueDictionary()
        self._orders: dict[tuple, list[int]] = {}
        self._piece_cache: dict[tuple, tuple] = {}
        self._max_delay_seen = 0.0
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
            decoded = self._joint_states(batch, members)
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
        for name, handler in (("joint_states", self._joint_states), ("playback_time", self._playback_times),
                              ("drive_states", self._drive_states)):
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
        handlers = {"joint_trajectory": self._trajectory, "reference_pose": self._pose}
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

    def _stamp(self, sec_nanosec_or_float, item) -> float:
        value = sec_nanosec_or_float
        return value if value != 0.0 else item.log_time_ns * 1e-9

    def _order(self, names, topic: str) -> list[int]:
        key = tuple(names)
        order = self._orders.get(key)
        if order is None:
            if not key:
                order = list(range(len(self.joint_names)))
            else:
                try:
                    order = [key.index(name) for name in self.joint_names]
                except ValueError as error:
                    raise AnalysisError(f"{topic}: joint names {list(key)} do not include all of "
                                        f"{self.joint_names}") from error
            self._orders[key] = order
        return order

    @staticmethod
    def _stamps(stamps: np.ndarray, batch, members: np.ndarray) -> np.ndarray:
        """Header stamps, the receive time where a stamp is zero (a publisher that left it unset)."""
        return np.where(stamps != 0.0, stamps, batch.log_time_ns[members] * 1e-9)

    def _joint_states(self, batch, members: np.ndarray) -> None:
        groups, failed = fastcdr.joint_states(batch.data, batch.offset[members], batch.size[members])
        n = len(self.joint_names)
        parts = []
        for index, names, stamps, position, effort in groups:
            order = self._order(names, batch.channels[int(batch.channel[members[index[0]]])][0])
            if position.shape[1] <= max(order):
                continue   # malformed samples: skipped rather than guessed
            e = effort[:, order] if effort.shape[1] > max(order) else np.full((index.size, n), np.nan)
            parts.append((members[index], stamps, position[:, order], e))
        for i in failed:   # the generic decoder, message by message
            item = batch.message(int(members[i]))
            msg = item.message
            stamp = int(msg.header.stamp.sec) + int(msg.header.stamp.nanosec) * 1e-9
            order = self._order(list(msg.name), item.topic)
            position, effort = tuple(msg.position), tuple(msg.effort)
            if len(position) <= max(order):
                continue
            e = [effort[k] for k in order] if len(effort) > max(order) else [math.nan] * n
            parts.append((members[i:i + 1], np.array([stamp]), np.array([[position[k] for k in order]]),
                          np.array([e], dtype=float)))
        if not parts:
            return None
        which = np.concatenate([p[0] for p in parts])
        order = np.argsort(which, kind="stable")      # back to log-time order
        stamps = self._stamps(np.concatenate([p[1] for p in parts])[order], batch, which[order])
        count = stamps.size
        return which[order], stamps, self._measured, {
            "q": np.concatenate([p[2] for p in parts])[order], "effort": np.concatenate([p[3] for p in parts])[order],
            "X": np.full((count, 4), np.nan), "has_X": np.zeros(count, dtype=bool)}

    def _playback_times(self, batch, members: np.ndarray) -> None:
        index, stamps, references, failed = fastcdr.time_references(batch.data, batch.offset[members],
                                                                      batch.size[members])
        which, values = [index], [(stamps, references)]
        for i in failed:
            msg = batch.message(int(members[i])).message
            which.append(np.array([i]))
            values.append((np.array([int(msg.header.stamp.sec) + int(msg.header.stamp.nanosec) * 1e-9]),
                           np.array([int(msg.time_ref.sec) + int(msg.time_ref.nanosec) * 1e-9])))
        which = np.concatenate(which)
        if not which.size:
            return None
        order = np.argsort(which, kind="stable")
        stamps = self._stamps(np.concatenate([v[0] for v in values])[order], batch, members[which[order]])
        delay = stamps - np.concatenate([v[1] for v in values])[order]
        if not np.isfinite(delay).all():
            raise AnalysisError(f"{batch.channels[int(batch.channel[members[0]])][0]}: non-finite times")
        self._max_delay_seen = max(self._max_delay_seen, float(np.abs(delay).max()))
        return members[which[order]], stamps, self._playback, {"delay": delay}

    def _drive_layout(self, fields: dict) -> int:
        key = (fields["joint_name"], fields["state"], fields["state_name"], fields["last_emcy_code"],
               fields["last_emcy_text"])
        layout = self._drive_layout_ids.get(key)
        if layout is None:
            layout = self._drive_layout_ids[key] = len(self._drive_layouts)
            self._drive_layouts.append(dict(zip(("joint_name", "state", "state_name", "last_emcy_code",
                                                 "last_emcy_text"), key)))
        return layout

    def _drive_states(self, batch, members: np.ndarray) -> None:
        first = int(batch.channel[members[0]])
        definitions = {batch.channels[int(c)][2] for c in np.unique(batch.channel[members]).tolist()}
        fast = all(self._fast_drive_path(definition) for definition in definitions)
        if fast:
            groups, failed = fastcdr.drive_states(batch.data, batch.offset[members], batch.size[members])
        else:
            groups, failed = [], list(range(members.size))
        parts = []
        for index, fields, stamps, following, delay in groups:
            parts.append((index, stamps, np.full(index.size, fields["state"], dtype=float), following, delay,
                          np.full(index.size, self._drive_layout(fields), dtype=float)))
        for i in failed:
            msg = batch.message(int(members[i])).message
            has_delay = hasattr(msg, "playback_delay")
            self._drive_has_delay = self._drive_has_delay and has_delay
            fields = {"joint_name": str(msg.joint_name), "state": int(msg.state), "state_name": str(msg.state_name),
                      "last_emcy_code": int(msg.last_emcy_code), "last_emcy_text": str(msg.last_emcy_text)}
            parts.append((np.array([i]), np.array([int(msg.header.stamp.sec) + int(msg.header.stamp.nanosec) * 1e-9]),
                          np.array([float(msg.state)]), np.array([float(msg.following_error)]),
                          np.array([float(msg.playback_delay) if has_delay else math.nan]),
                          np.array([float(self._drive_layout(fields))])))
        which = np.concatenate([p[0] for p in parts])
        order = np.argsort(which, kind="stable")
        column = lambda k: np.concatenate([p[k] for p in parts])[order]  # noqa: E731
        delay = column(4)
        if self._drive_has_delay and not np.isfinite(delay).all():
            raise AnalysisError(f"{batch.channels[first][0]}: playback_delay holds non-finite values")
        finite = delay[np.isfinite(delay)]
        if finite.size:
            self._max_delay_seen = max(self._max_delay_seen, float(np.abs(finite).max()))
        stamps = self._stamps(column(1), batch, members[which[order]])
        return members[which[order]], stamps, self._drives, {"state": column(2), "following": column(3), "delay": delay,
                                                             "layout": column(5)}

    def _fast_drive_path(self, definition: str) -> bool:
        fast = self._drive_fast_path.get(definition)
        if fast is None:
            # fastcdr reads the current layout (playback_delay after following_error). An older
            # DriveState without that field would have its next bytes read as the delay.
            fast = self._drive_fast_path[definition] = not definition or bool(_PLAYBACK_DELAY_FIELD.search(definition))
        return fast

    def _trajectory(self, item) -> None:
        try:
            stamp, names, positions, velocities, accelerations, times = fastcdr.joint_trajectory(item.raw)
        except fastcdr.FastPathError:
            msg = item.message
            stamp = int(msg.header.stamp.sec) + int(msg.header.stamp.nanosec) * 1e-9
            names = list(msg.joint_names)
            positions = [tuple(p.positions) for p in msg.points]
            velocities = [tuple(p.velocities) for p in msg.points]
            accelerations = [tuple(p.accelerations) for p in msg.points]
            times = [int(p.time_from_start.sec) + int(p.time_from_start.nanosec) * 1e-9 for p in msg.points]
        if not len(times):
            return
        order = self._order(names, item.topic)
        need = max(order)

        def column(rows):
            if isinstance(rows, np.ndarray):
                return rows[:, order] if rows.ndim == 2 and rows.shape[1] > need else None
            if not all(len(r) > need for r in rows):
                return None
            return np.asarray(rows, dtype=float)[:, order]

        q = column(positions)
        if q is None:
            raise AnalysisError(f"{item.topic}: a trajectory point lacks positions for {self.joint_names}")
        start = self._stamp(stamp, item)
        relative = np.asarray(times, dtype=float)
        t = start + relative
        qd, qdd = column(velocities), column(accelerations)
        key = (q.tobytes(), relative.tobytes(), b"" if qd is None else qd.tobytes(),
               b"" if qdd is None else qdd.tobytes())
        cached = self._piece_cache.get(key)
        if cached is not None:   # the same points as an earlier trajectory (a repeated block of cycles)
            self._add_piece(_Piece(start, t, *cached))
            return
        kinematics = self.kinematics
        X = np.array(kinematics.forward(q).X, dtype=float)
        if not np.isfinite(X).any():
            raise AnalysisError("forward kinematics failed for every planned sample (joint names or "
                                "model mismatch?)")
        if qd is None:
            qd = _derivative(q, t)
        if qdd is None:
            qdd = _derivative(qd, t)
        with np.errstate(all="ignore"):
            Xd = kinematics.tool_velocities(q, X, qd)
            Xdd = kinematics.tool_accelerations(q, X, qd, qdd)
            torques = np.array(self.dynamics.torques(X, Xd, Xdd).total, dtype=float)
        if len(self._piece_cache) >= PIECE_CACHE:
            self._piece_cache.pop(next(iter(self._piece_cache)))
        self._piece_cache[key] = (q, X, Xd, Xdd, torques)
        self._add_piece(_Piece(start, t, q, X, Xd, Xdd, torques))

    def _add_piece(self, piece: _Piece) -> None:
        index = bisect.bisect_right([p.start for p in self._pieces], piece.start)
        self._pieces.insert(index, piece)

    def _pose(self, item) -> None:
        msg = item.message
        o, p = msg.pose.orientation, msg.pose.position
        yaw = math.atan2(2.0 * (o.w * o.z + o.x * o.y), 1.0 - 2.0 * (o.y * o.y + o.z * o.z))
        stamp = int(msg.header.stamp.sec) + int(msg.header.stamp.nanosec) * 1e-9
        self._poses.add(self._stamp(stamp, item), (p.x, p.y, p.z, yaw))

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
        stamp = self._stamp(int(msg.header.stamp.sec) + int(msg.header.stamp.nanosec) * 1e-9, item)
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
        starts = [p.start for p in self._pieces if math.isfinite(after) and after < p.start <= end]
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
        return self.settings.max_delay + PRE_MARGIN + self._max_delay_seen, POST_MARGIN

    def _ready_stamp(self, pending: _Pending, batch: bool = True) -> float:
        """The measurements' stamp from which a pending cycle is measured."""
        return pending.horizon() + POST_MARGIN + LATENCY + self._max_delay_seen + (BATCH if batch else 0.0)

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
        self._forward_missing(slice(None))
        while self._pending and (everything or self._ready(self._pending[0], batch=False)):
            pending = self._pending.pop(0)
            out.append(self._measure(pending))
        self._trim()
        return out

    def _trim(self) -> None:
        held = len(self._measured) + len(self._playback) + len(self._drives) + len(self._poses) \
            + sum(piece.t.size for piece in self._pieces)
        self.peak_buffered = max(self.peak_buffered, held)
        pre, _ = self._margins()
        starts = [p.mark.start for p in self._pending]
        if self._open is not None:
            starts.append(self._open[2])
        keep = (min(starts) if starts else self.measured_until) - pre
        for rows in (self._measured, self._playback, self._drives, self._poses):
            rows.trim(keep)
        while len(self._pieces) > 1 and self._pieces[1].start < keep and self._pieces[0].end < keep:
            self._pieces.pop(0)

    def _measure(self, pending: _Pending):
        mark, run = pending.mark, pending.run
        pre, post = self._margins()
        horizon = pending.horizon()
        lo, hi = mark.start - pre, horizon + post + self._max_delay_seen
        window = self._window(run, mark, horizon, lo, hi)
        if window is None:
            return self._incident(run, mark.index, "no_plan", "no joint_trajectory or reference_pose "
                                  "covers the cycle", mark.start)
        if window.meas_t.size < 2:
            return self._incident(run, mark.index, "no_measurements", "no joint_states within the cycle",
                                  mark.start)
        halted = self._drive_trouble(mark)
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
            start for start in (p.start for p in self._pieces)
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

    def _drive_trouble(self, mark: CycleMark) -> str:
        """Why the drives were not all in OPERATION_ENABLED during the cycle ('' if they were)."""
        span = self._drives.span(mark.start, mark.end)
        trouble = np.flatnonzero(self._drives["state"][span] != OPERATION_ENABLED)
        if not trouble.size:
            return ""
        first = span.start + int(trouble[0])
        fields = self._drive_layouts[int(self._drives["layout"][first])]
        text = f"drive {fields['joint_name'] or '?'} {fields['state_name'] or fields['state']}"
        if fields["last_emcy_code"]:
            text += f" (EMCY 0x{fields['last_emcy_code']:04X} {fields['last_emcy_text']})".rstrip()
        return f"{text} {self._drives.keys[first] - mark.start:.3f} s into the cycle"

    def _window(self, run, mark, horizon, lo, hi) -> Window | None:
        plan = self._plan_window(lo, hi)
        if plan is None:
            return None
        t, q, X, Xd, Xdd, torques, pieces = plan
        span = self._measured.span(lo, hi)
        self._forward_missing(span)
        meas_t = self._measured.keys[span]
        if meas_t.size:
            meas_q, meas_X = self._measured["q"][span], self._measured["X"][span]
            meas_effort = self._measured["effort"][span]
            if not np.isfinite(meas_effort).any():
                meas_effort = None
            if not np.all(np.diff(meas_t) > 0):   # one sample per instant
                meas_t, unique = np.unique(meas_t, return_index=True)
                meas_q, meas_X = meas_q[unique], meas_X[unique]
                meas_effort = meas_effort[unique] if meas_effort is not None else None
        else:
            meas_q = meas_X = np.zeros((0, 4))
            meas_effort = None
        playback = None
        span = self._playback.span(lo, hi)
        if span.stop - span.start >= 2:
            playback = DelaySteps(self._playback.keys[span], self._playback["delay"][span])
        span = self._drives.span(lo, hi)
        drive_t = drive_following = drive_delay = None
        if span.stop > span.start:
            drive_t = self._drives.keys[span]
            drive_following = self._drives["following"][span]
            if self._drive_has_delay:
                drive_delay = self._drives["delay"][span]
        return Window(run, mark, horizon, t, q, X, Xd, Xdd, torques, pieces, meas_t, meas_q, meas_X, meas_effort,
                      playback, drive_t, drive_following, drive_delay)

    def _forward_missing(self, span: slice) -> None:
        """FK of the measured samples in span that do not have it yet (all at once: one batch)."""
        missing = np.flatnonzero(~self._measured["has_X"][span].astype(bool))
        if not missing.size:
            return
        rows = missing + (span.start or 0)
        self._measured["X"][rows] = np.array(self.kinematics.forward(self._measured["q"][rows]).X, dtype=float)
        self._measured["has_X"][rows] = True

    def _plan_window(self, lo: float, hi: float):
        """The plan in force over [lo, hi]: each trajectory until the next one starts."""
        if self._pieces:
            parts, pieces = [], []
            last = -math.inf
            for k, piece in enumerate(self._pieces):
                if piece.end < lo or piece.start > hi:
                    continue
                until = self._pieces[k + 1].start if k + 1 < len(self._pieces) else math.inf
                pieces.append((piece.start, piece.end))
                if piece.ordered:   # the samples kept are one stretch: found by bisection
                    t = piece.t
                    first = max(int(np.searchsorted(t, last, side="right")), int(np.searchsorted(t, lo, side="left")))
                    stop = min(int(np.searchsorted(t, until, side="left")), int(np.searchsorted(t, hi, side="right")))
                    keep = slice(first, max(first, stop))
                    found = stop > first
                else:
                    keep = (piece.t < until) & (piece.t > last) & (piece.t >= lo) & (piece.t <= hi)
                    found = bool(keep.any())
                if found:
                    parts.append((piece, keep))
                    last = float(piece.t[keep][-1])
            if not parts:
                return None
            cat = lambda name: np.concatenate([getattr(p, name)[k] for p, k in parts])  # noqa: E731
            return cat("t"), cat("q"), cat("X"), cat("Xd"), cat("Xdd"), cat("torques"), pieces
        keys, rows = self._poses.window_keys(lo, hi)
        if len(rows) < 2:
            return None
        t = np.asarray(keys, dtype=float)
        X = np.asarray(rows, dtype=float)
        t, first = np.unique(t, return_index=True)   # one pose per instant (cycles share ends)
        X = X[first]
        X[:, 3] = np.unwrap(X[:, 3])
        Xd = _derivative(X, t)
        Xdd = _derivative(Xd, t)
        q = np.array(self.kinematics.inverse(X).q, dtype=float)
        with np.errstate(all="ignore"):
            torques = np.array(self.dynamics.torques(X, Xd, Xdd).total, dtype=float)
        return t, q, X, Xd, Xdd, torques, []


def _derivative(values: np.ndarray, t: np.ndarray) -> np.ndarray:
    if t.size < 3:
        return np.zeros_like(values)
    return np.gradient(values, t, axis=0)


__all__ = ["ALIGN_CONSTANT", "CycleStream", "Incident", "MeasuredCycle", "RunInfo"]
