"""Segments and trajectories: splines mapped to the tool's (x, y, z, phi), sampled exactly at any times.

A Segment is origin + s_h u_h + s_v u_v with yaw phi for three splines of one duration; a
CartesianTrajectory plays segments one after another; Samples hold what sample() evaluates.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from ..codes import Code
from .limits import PlanningError, ToolLimits
from .splines import JerkSpline


@dataclass(frozen=True)
class Segment:
    """TCP = origin + s_h u_h + s_v u_v, yaw = phi, for splines s_h, s_v, phi over one duration.

    kind: "arch" (pick/place half cycle), "line" (point-to-point), "hold" (dwell).
    """

    kind: str
    origin: np.ndarray          # (3,)
    u_h: np.ndarray             # (3,)
    u_v: np.ndarray             # (3,)
    s_h: JerkSpline
    s_v: JerkSpline
    phi: JerkSpline
    info: dict = field(default_factory=dict, compare=False)

    @property
    def duration(self) -> float:
        return self.s_h.duration

    def evaluate(self, t: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """(4, N, 4): derivative order 0..3 by sample by (x, y, z, phi); written into `out` if given."""
        if out is None:
            out = np.empty((4, len(t), 4))
        return self._assemble(self.s_h.evaluate(t), self.s_v.evaluate(t), self.phi.evaluate(t), out)

    def _assemble(self, h, v, phi, out: np.ndarray) -> np.ndarray:
        """out (4, N, 4) from the evaluated splines (each 4 arrays: value and 3 derivatives)."""
        h, v = np.asarray(h), np.asarray(v)  # (4, N): CartesianTrajectory hands over rows of one array
        for axis in range(3):  # per axis: cheaper than broadcasting into the strided (4, N, 3) view
            column = h * self.u_h[axis] + v * self.u_v[axis]
            column[0] += self.origin[axis]  # the position's offset on a contiguous row (the same sum)
            out[:, :, axis] = column
        out[:, :, 3] = phi
        return out


@dataclass(frozen=True)
class Samples:
    """A sampled Cartesian trajectory: t (N,), X, Xd, Xdd, Xddd (N, 4) as (x, y, z, phi) and derivatives."""

    t: np.ndarray
    X: np.ndarray
    Xd: np.ndarray
    Xdd: np.ndarray
    Xddd: np.ndarray

    def __len__(self) -> int:
        return len(self.t)


class SampledPath:
    """What every tool path offers besides `duration` and `evaluate(t)` (an array (4, len(t), 4):
    position, velocity, acceleration and jerk of x, y, z, yaw): samples and its end points."""

    def sample(self, period: float) -> Samples:
        """Samples every `period` s from 0, plus the exact end."""
        if not (math.isfinite(period) and period > 0):
            raise PlanningError(Code.INVALID_INPUT, f"sample period must be positive, got {period}")
        return self.sample_at(sample_times(self.duration, period))

    def sample_at(self, t: np.ndarray) -> Samples:
        t = np.asarray(t, dtype=float)
        out = self.evaluate(t)
        return Samples(t, out[0], out[1], out[2], out[3])

    @property
    def start(self) -> np.ndarray:
        return self.evaluate(np.array([0.0]))[0, 0]

    @property
    def end(self) -> np.ndarray:
        return self.evaluate(np.array([self.duration]))[0, 0]


class CartesianTrajectory(SampledPath):
    """Segments played one after another. sample() evaluates exactly at any times."""

    def __init__(self, segments: Sequence[Segment], limits: ToolLimits, time_scaling: float = 1.0,
                 info: dict | None = None):
        self.segments = [s for s in segments if s.duration > 0] or list(segments[:1])
        self.limits = limits
        self.time_scaling = time_scaling
        self.info = dict(info or {})
        durations = np.array([s.duration for s in self.segments])
        self.starts = np.concatenate([[0.0], np.cumsum(durations)[:-1]])
        self.duration = float(durations.sum())

    def evaluate(self, t: np.ndarray) -> np.ndarray:
        t = np.minimum(np.maximum(np.asarray(t, dtype=float), 0.0), self.duration)
        k = self.starts.searchsorted(t, side="right") - 1
        np.maximum(k, 0, out=k)
        if len(self.segments) == 1:
            return self.segments[0].evaluate(t - self.starts[0])
        out = np.empty((4, len(t), 4))
        if len(t) and (k[1:] >= k[:-1]).all():  # times in order (sampling): each segment is one slice
            edges = k.searchsorted(np.arange(len(self.segments) + 1)).tolist()
            used = [index for index in range(len(self.segments)) if edges[index] < edges[index + 1]]
            local = {index: t[edges[index]:edges[index + 1]] - self.starts[index] for index in used}
            # A cycle's two arches share their (cached) s and z splines: one evaluation each, over the
            # local times of every segment that uses it.
            values = {index: {} for index in used}
            for name in ("s_h", "s_v", "phi"):
                users: dict[int, list[int]] = {}
                for index in used:
                    users.setdefault(id(getattr(self.segments[index], name)), []).append(index)
                for indices in users.values():
                    spline = getattr(self.segments[indices[0]], name)
                    if len(indices) == 1:
                        values[indices[0]][name] = spline.evaluate(local[indices[0]])
                        continue
                    # one (4, M) array for every user: _assemble reads column blocks of it, uncopied
                    joint = np.array(spline.evaluate(np.concatenate([local[index] for index in indices])))
                    start = 0
                    for index in indices:
                        stop = start + len(local[index])
                        values[index][name] = joint[:, start:stop]
                        start = stop
            for index in used:
                found = values[index]
                self.segments[index]._assemble(found["s_h"], found["s_v"], found["phi"],
                                               out[:, edges[index]:edges[index + 1]])
            return out
        for index in np.unique(k):
            mask = k == index
            out[:, mask] = self.segments[index].evaluate(t[mask] - self.starts[index])
        return out

    def segment_windows(self, kind: str | None = None) -> list[tuple[float, float, Segment]]:
        return [(float(s0), float(s0 + seg.duration), seg) for s0, seg in zip(self.starts, self.segments)
                if kind is None or seg.kind == kind]


def sample_times(duration: float, period: float) -> np.ndarray:
    n = int(math.floor(duration / period + 1e-9))
    t = np.arange(n + 1) * period
    if duration - t[-1] > 1e-9 * max(1.0, duration):
        t = np.append(t, duration)
    else:
        t[-1] = duration
    return t


def peaks(samples: Samples) -> dict[str, float]:
    """Tool-point magnitudes of the sampled trajectory (exact at the samples)."""
    return {"speed": float(np.max(np.linalg.norm(samples.Xd[:, :3], axis=1))),
            "acceleration": float(np.max(np.linalg.norm(samples.Xdd[:, :3], axis=1))),
            "jerk": float(np.max(np.linalg.norm(samples.Xddd[:, :3], axis=1))),
            "yaw_rate": float(np.max(np.abs(samples.Xd[:, 3]))),
            "yaw_acceleration": float(np.max(np.abs(samples.Xdd[:, 3])))}
