"""The samples of one analysed stream (par4_ros.analysis_stream): each topic's messages decoded into
time-ordered buffers, the plan's trajectories with their kinematics and torques, and the window of
one cycle cut from them (plan, measurements, playback delays, drive states).

Decoded samples come back as (positions in the batch, stamps, the buffer they go into, columns):
the stream puts them into their buffers in receive order. No ROS.
"""
from __future__ import annotations

import bisect
import math
import re
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .analysis_buffers import TimeColumns, TimeRows
from .analysis_cycle import AnalysisError, CycleMark, DelaySteps, Window
from .bag import fastcdr

_PLAYBACK_DELAY_FIELD = re.compile(r"^\s*float64\s+playback_delay\b", re.MULTILINE)

OPERATION_ENABLED = 4   # DriveState.state (CiA 402) of a drive that follows the plan
PIECE_CACHE = 8      # distinct trajectories whose kinematics and torques are kept (a run repeats its blocks)


@dataclass
class PlanPiece:
    """One trajectory of the plan, in force from its start until the next one starts: its points'
    times, joints, tool pose and rates, and joint torques."""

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


class StreamSamples:
    """The buffers of one stream's samples and plan, filled by the decoders, read by window()."""

    def __init__(self, joint_names: Sequence[str], kinematics, dynamics) -> None:
        self.joint_names = list(joint_names)
        self.kinematics = kinematics
        self.dynamics = dynamics
        self.pieces: list[PlanPiece] = []
        self.poses = TimeRows()
        n = len(self.joint_names)
        self.measured = TimeColumns(q=n, effort=n, X=4, has_X=0)
        self.playback = TimeColumns(delay=0)
        self.drives = TimeColumns(state=0, following=0, delay=0, layout=0)
        self.max_delay_seen = 0.0    # s, the largest |playback delay| decoded (playback_time, drive_states)
        self._drive_layouts: list[dict] = []           # joint_name, state_name, EMCY of drive_states
        self._drive_layout_ids: dict[tuple, int] = {}
        self._drive_has_delay = True
        self._drive_fast_path: dict[str, bool] = {}   # message definition -> fastcdr.drive_state fits it
        self._orders: dict[tuple, list[int]] = {}
        self._piece_cache: dict[tuple, tuple] = {}

    def held(self) -> int:
        """Samples held in all buffers (plan included)."""
        return len(self.measured) + len(self.playback) + len(self.drives) + len(self.poses) \
            + sum(piece.t.size for piece in self.pieces)

    def drop_before(self, keep: float) -> None:
        """Drop the samples before keep, and the trajectories that ended before it and have a successor
        that started before it."""
        for rows in (self.measured, self.playback, self.drives, self.poses):
            rows.trim(keep)
        while len(self.pieces) > 1 and self.pieces[1].start < keep and self.pieces[0].end < keep:
            self.pieces.pop(0)

    # -- decoding ------------------------------------------------------------------------------
    def stamp(self, sec_nanosec_or_float, item) -> float:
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

    def joint_states(self, batch, members: np.ndarray) -> tuple | None:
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
        return which[order], stamps, self.measured, {
            "q": np.concatenate([p[2] for p in parts])[order], "effort": np.concatenate([p[3] for p in parts])[order],
            "X": np.full((count, 4), np.nan), "has_X": np.zeros(count, dtype=bool)}

    def playback_times(self, batch, members: np.ndarray) -> tuple | None:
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
        self.max_delay_seen = max(self.max_delay_seen, float(np.abs(delay).max()))
        return members[which[order]], stamps, self.playback, {"delay": delay}

    def _drive_layout(self, fields: dict) -> int:
        key = (fields["joint_name"], fields["state"], fields["state_name"], fields["last_emcy_code"],
               fields["last_emcy_text"])
        layout = self._drive_layout_ids.get(key)
        if layout is None:
            layout = self._drive_layout_ids[key] = len(self._drive_layouts)
            self._drive_layouts.append(dict(zip(("joint_name", "state", "state_name", "last_emcy_code",
                                                 "last_emcy_text"), key)))
        return layout

    def drive_states(self, batch, members: np.ndarray) -> tuple | None:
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
            self.max_delay_seen = max(self.max_delay_seen, float(np.abs(finite).max()))
        stamps = self._stamps(column(1), batch, members[which[order]])
        return members[which[order]], stamps, self.drives, {"state": column(2), "following": column(3), "delay": delay,
                                                             "layout": column(5)}

    def _fast_drive_path(self, definition: str) -> bool:
        fast = self._drive_fast_path.get(definition)
        if fast is None:
            # fastcdr reads the current layout (playback_delay after following_error). An older
            # DriveState without that field would have its next bytes read as the delay.
            fast = self._drive_fast_path[definition] = not definition or bool(_PLAYBACK_DELAY_FIELD.search(definition))
        return fast

    def trajectory(self, item) -> None:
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
        start = self.stamp(stamp, item)
        relative = np.asarray(times, dtype=float)
        t = start + relative
        qd, qdd = column(velocities), column(accelerations)
        key = (q.tobytes(), relative.tobytes(), b"" if qd is None else qd.tobytes(),
               b"" if qdd is None else qdd.tobytes())
        cached = self._piece_cache.get(key)
        if cached is not None:   # the same points as an earlier trajectory (a repeated block of cycles)
            self._add_piece(PlanPiece(start, t, *cached))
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
        self._add_piece(PlanPiece(start, t, q, X, Xd, Xdd, torques))

    def _add_piece(self, piece: PlanPiece) -> None:
        index = bisect.bisect_right([p.start for p in self.pieces], piece.start)
        self.pieces.insert(index, piece)

    def pose(self, item) -> None:
        msg = item.message
        o, p = msg.pose.orientation, msg.pose.position
        yaw = math.atan2(2.0 * (o.w * o.z + o.x * o.y), 1.0 - 2.0 * (o.y * o.y + o.z * o.z))
        stamp = int(msg.header.stamp.sec) + int(msg.header.stamp.nanosec) * 1e-9
        self.poses.add(self.stamp(stamp, item), (p.x, p.y, p.z, yaw))

    # -- windows -------------------------------------------------------------------------------
    def drive_trouble(self, mark: CycleMark) -> str:
        """Why the drives were not all in OPERATION_ENABLED during the cycle ('' if they were)."""
        span = self.drives.span(mark.start, mark.end)
        trouble = np.flatnonzero(self.drives["state"][span] != OPERATION_ENABLED)
        if not trouble.size:
            return ""
        first = span.start + int(trouble[0])
        fields = self._drive_layouts[int(self.drives["layout"][first])]
        text = f"drive {fields['joint_name'] or '?'} {fields['state_name'] or fields['state']}"
        if fields["last_emcy_code"]:
            text += f" (EMCY 0x{fields['last_emcy_code']:04X} {fields['last_emcy_text']})".rstrip()
        return f"{text} {self.drives.keys[first] - mark.start:.3f} s into the cycle"

    def window(self, run, mark, horizon, lo, hi) -> Window | None:
        plan = self._plan_window(lo, hi)
        if plan is None:
            return None
        t, q, X, Xd, Xdd, torques, pieces = plan
        span = self.measured.span(lo, hi)
        self.forward_missing(span)
        meas_t = self.measured.keys[span]
        if meas_t.size:
            meas_q, meas_X = self.measured["q"][span], self.measured["X"][span]
            meas_effort = self.measured["effort"][span]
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
        span = self.playback.span(lo, hi)
        if span.stop - span.start >= 2:
            playback = DelaySteps(self.playback.keys[span], self.playback["delay"][span])
        span = self.drives.span(lo, hi)
        drive_t = drive_following = drive_delay = None
        if span.stop > span.start:
            drive_t = self.drives.keys[span]
            drive_following = self.drives["following"][span]
            if self._drive_has_delay:
                drive_delay = self.drives["delay"][span]
        return Window(run, mark, horizon, t, q, X, Xd, Xdd, torques, pieces, meas_t, meas_q, meas_X, meas_effort,
                      playback, drive_t, drive_following, drive_delay)

    def forward_missing(self, span: slice) -> None:
        """FK of the measured samples in span that do not have it yet (all at once: one batch)."""
        missing = np.flatnonzero(~self.measured["has_X"][span].astype(bool))
        if not missing.size:
            return
        rows = missing + (span.start or 0)
        self.measured["X"][rows] = np.array(self.kinematics.forward(self.measured["q"][rows]).X, dtype=float)
        self.measured["has_X"][rows] = True

    def _plan_window(self, lo: float, hi: float):
        """The plan in force over [lo, hi]: each trajectory until the next one starts."""
        if self.pieces:
            parts, pieces = [], []
            last = -math.inf
            for k, piece in enumerate(self.pieces):
                if piece.end < lo or piece.start > hi:
                    continue
                until = self.pieces[k + 1].start if k + 1 < len(self.pieces) else math.inf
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
        keys, rows = self.poses.window_keys(lo, hi)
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


__all__ = ["PIECE_CACHE", "PlanPiece", "StreamSamples"]
