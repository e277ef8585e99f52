"""Cartesian motion planning for the Par4 with ruckig: Adept cycles with rounded corners, pick/place
arches and straight point-to-point moves, sampled at a given rate. Pure numpy + ruckig, no ROS.

Every move is built from chained state-to-state ruckig calculations (the community edition has no
intermediate waypoints) on scalar axes: a horizontal path coordinate s along the straight line between
the end points, the height z, and the tool yaw phi. Each ruckig profile is copied into a piecewise
constant-jerk spline, so sampling is exact and vectorised and the pieces can be chained freely.

The arch (one half of an Adept cycle, par4-model.md "The Adept cycle"):
  phase 1  z alone rises from the start point to the clearance height z_clear, arriving there with an
           upward speed v_up and zero acceleration (the tool leaves vertically);
  phase 2  s travels the horizontal distance rest to rest; meanwhile z goes on to the top of the arch
           and comes back down, passing z_clear again (downwards, speed v_down, zero acceleration)
           exactly when s arrives; phi rotates inside this window, so the tool never turns in a part;
  phase 3  z alone descends from z_clear to the end point (the tool arrives vertically).
Because phases 1 and 3 are pure vertical and s moves only in phase 2, the tool is never below z_clear
while it moves horizontally.

Tool-point (Euclidean) limits: in phases 1 and 3 only z moves, so its limits are the tool's. In phase 2
both axes move; the speed, acceleration and jerk budgets are split as squares, k_z^2 + k_s^2 = 1
(v_z <= k_z v, v_s <= k_s v, and the same for a and j), so |v|, |a| and |j| of the tool point hold by
construction. The split is chosen per plan to minimise the arch time. With per_axis limits each of
x, y and z is bounded separately instead and the tool point may reach sqrt(2) (or sqrt(3)) times them.
"""
from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field, replace
from functools import cached_property, lru_cache
from typing import Sequence

import numpy as np
import ruckig

from .codes import Code

SNAP = 1e-12          # state values this small are zero (ruckig misbehaves on denormal-ish inputs)
LIMIT_SLACK = 1e-9    # relative: a state this far past a limit is clamped onto it before ruckig sees it
END_TOLERANCE = 1e-9  # m or rad: how far a ruckig end state may miss its target before we refuse it
TINY_MOVE = 1e-10     # m or rad: displacements below this are not made (the end points stay exact to 1e-9)


class PlanningError(Exception):
    """A request the planner cannot satisfy; code is a Code value, message says why."""

    def __init__(self, code: Code, message: str):
        super().__init__(message)
        self.code = Code(code)
        self.message = message


# --------------------------------------------------------------------------------------------------
# Limits

@dataclass(frozen=True)
class ToolLimits:
    """Limits of the tool point (m/s, m/s^2, m/s^3) and of its yaw (rad/s, rad/s^2, rad/s^3).

    per_axis False: the magnitudes |v|, |a|, |j| of the tool point are bounded (what the paper compares);
    True: each of x, y, z separately.
    """

    max_speed: float = 2.5
    max_acceleration: float = 100.0
    max_jerk: float = 20000.0
    max_yaw_rate: float = 40.0
    max_yaw_acceleration: float = 2000.0
    max_yaw_jerk: float = 200000.0
    per_axis: bool = False

    def validate(self) -> "ToolLimits":
        if self.__dict__.get("_valid"):  # frozen: once checked, always valid (every planner call checks)
            return self
        for name in ("max_speed", "max_acceleration", "max_jerk", "max_yaw_rate",
                     "max_yaw_acceleration", "max_yaw_jerk"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise PlanningError(Code.INVALID_INPUT, f"limits.{name}: must be a finite number, got {value!r}")
            if value <= 0:
                raise PlanningError(Code.INVALID_INPUT, f"limits.{name}: must be positive, got {value}")
        object.__setattr__(self, "_valid", True)
        return self

    @property
    def kind(self) -> str:
        return "per_axis" if self.per_axis else "tool_point"

    def slowed(self, factor: float) -> "ToolLimits":
        """Limits that make every planned motion exactly `factor` times longer (uniform time scaling)."""
        f = float(factor)
        return replace(self, max_speed=self.max_speed / f, max_acceleration=self.max_acceleration / f**2,
                       max_jerk=self.max_jerk / f**3, max_yaw_rate=self.max_yaw_rate / f,
                       max_yaw_acceleration=self.max_yaw_acceleration / f**2,
                       max_yaw_jerk=self.max_yaw_jerk / f**3)

    def translation(self) -> np.ndarray:
        return np.array([self.max_speed, self.max_acceleration, self.max_jerk])

    def yaw(self) -> np.ndarray:
        return np.array([self.max_yaw_rate, self.max_yaw_acceleration, self.max_yaw_jerk])


# --------------------------------------------------------------------------------------------------
# Piecewise constant-jerk splines

@dataclass(frozen=True)
class JerkSpline:
    """One scalar axis: pieces starting at `starts` with initial p, v, a and constant jerk j.

    Immutable, arrays included (evaluate() keeps a stacked copy of them).
    """

    starts: np.ndarray
    p: np.ndarray
    v: np.ndarray
    a: np.ndarray
    j: np.ndarray
    duration: float

    @classmethod
    def hold(cls, position: float, duration: float) -> "JerkSpline":
        return cls(np.zeros(1), np.array([float(position)]), np.zeros(1), np.zeros(1), np.zeros(1),
                   float(duration))

    @classmethod
    def from_profile(cls, profile) -> "JerkSpline":
        """Copy one DoF of a ruckig trajectory (brake pre-profile plus the 7 phases)."""
        if profile.accel.duration > 0:
            raise PlanningError(Code.PLANNING_FAILED, "ruckig returned a final acceleration sub-profile, "
                                "which this planner does not use")
        # Each attribute read converts a whole C++ array: read every one once.
        t_, p_, v_, a_, j_ = profile.t, profile.p, profile.v, profile.a, profile.j
        keep = [k for k in range(7) if t_[k] > 0]
        durations, p, v, a, j = ([values[k] for k in keep] for values in (t_, p_, v_, a_, j_))
        brake = profile.brake
        if brake.duration > 0:
            b_t = brake.t
            ahead = [k for k in range(len(b_t)) if b_t[k] > 0]
            durations, p, v, a, j = ([values[k] for k in ahead] + rest for values, rest in
                                     ((b_t, durations), (brake.p, p), (brake.v, v), (brake.a, a), (brake.j, j)))
        if not durations:  # already at the target: a zero-length hold
            return cls.hold(profile.pf, 0.0)
        starts, elapsed = [], 0.0
        for duration in durations:  # what np.cumsum gives: one addition after the other
            starts.append(elapsed)
            elapsed += duration
        table = np.array([durations, starts, p, v, a, j], dtype=float)
        durations = table[0]
        return cls(table[1], table[2], table[3], table[4], table[5], float(durations.sum()))

    def evaluate(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Position, velocity, acceleration, jerk at times t (clamped to [0, duration]; held after)."""
        # ufuncs rather than np.clip, one gather from the piece table, tau * j once: this runs for
        # every sampled segment, where numpy's per-call cost outweighs the work on a few hundred samples.
        t = np.minimum(np.maximum(np.asarray(t, dtype=float), 0.0), self.duration)
        if len(self.starts) == 1:  # holds and single pieces
            p0, v0, a0, j0 = float(self.p[0]), float(self.v[0]), float(self.a[0]), float(self.j[0])
            n = len(t)
            if v0 == 0.0 and a0 == 0.0 and j0 == 0.0:  # a hold: what the polynomial gives, directly
                return np.full(n, p0 + 0.0), np.zeros(n), np.zeros(n), np.zeros(n)
            tau = t - self.starts[0]
            j = np.full(n, j0)
        else:
            k = self.starts.searchsorted(t, side="right") - 1
            np.maximum(k, 0, out=k)  # searchsorted never passes the last piece
            start, p0, v0, a0, j = self._table[:, k]
            tau = t - start
        tj = tau * j
        pos = p0 + tau * (v0 + tau * (a0 / 2 + tj / 6))
        vel = v0 + tau * (a0 + tj / 2)
        acc = a0 + tj
        return pos, vel, acc, j

    @cached_property
    def _table(self) -> np.ndarray:
        """(5, pieces): starts, p, v, a, j, for one gather per evaluation."""
        return np.stack([self.starts, self.p, self.v, self.a, self.j])

    def end_state(self) -> tuple[float, float, float]:
        """evaluate() at the duration, in plain floats (the same arithmetic, without array overhead)."""
        k = max(int(self.starts.searchsorted(self.duration, side="right")) - 1, 0)
        tau = self.duration - float(self.starts[k])
        p0, v0, a0, j = float(self.p[k]), float(self.v[k]), float(self.a[k]), float(self.j[k])
        return p0 + tau * (v0 + tau * (a0 / 2 + tau * j / 6)), v0 + tau * (a0 + tau * j / 2), a0 + tau * j

    def then(self, other: "JerkSpline") -> "JerkSpline":
        """This spline followed by other (other's own initial state is used from the junction on)."""
        if other.duration <= 0:
            return self
        if self.duration <= 0:
            return other
        return JerkSpline(np.concatenate([self.starts, other.starts + self.duration]),
                          np.concatenate([self.p, other.p]), np.concatenate([self.v, other.v]),
                          np.concatenate([self.a, other.a]), np.concatenate([self.j, other.j]),
                          self.duration + other.duration)

    def split(self, t: float) -> tuple["JerkSpline", "JerkSpline"]:
        """The spline before and after time t (the second restarts its clock at 0)."""
        t = float(np.clip(t, 0.0, self.duration))
        k = int(np.clip(np.searchsorted(self.starts, t, side="right") - 1, 0, len(self.starts) - 1))
        p, v, a, _ = self.evaluate(np.array([t]))
        head = JerkSpline(self.starts[:k + 1].copy(), self.p[:k + 1].copy(), self.v[:k + 1].copy(),
                          self.a[:k + 1].copy(), self.j[:k + 1].copy(), t)
        tail_starts = np.concatenate([[0.0], self.starts[k + 1:] - t])
        tail = JerkSpline(tail_starts, np.concatenate([p, self.p[k + 1:]]), np.concatenate([v, self.v[k + 1:]]),
                          np.concatenate([a, self.a[k + 1:]]), self.j[k:].copy(), self.duration - t)
        return head, tail

    def first_time_at(self, position: float, descending: bool = False) -> float:
        """First time the position crosses `position` (upwards, or downwards if descending)."""
        ends = np.concatenate([self.starts, [self.duration]])
        sign = -1.0 if descending else 1.0
        for k in range(len(self.starts)):
            length = ends[k + 1] - ends[k]
            coeffs = [self.j[k] / 6, self.a[k] / 2, self.v[k], self.p[k] - position]
            while len(coeffs) > 1 and coeffs[0] == 0:
                coeffs = coeffs[1:]
            if len(coeffs) == 1:
                continue
            roots = np.roots(coeffs)
            real = sorted(r.real for r in roots if abs(r.imag) < 1e-9 and -1e-12 <= r.real <= length + 1e-12)
            for tau in real:
                _, vel, _, _ = self.evaluate(np.array([ends[k] + tau]))
                if sign * vel[0] >= 0:
                    return float(ends[k] + min(max(tau, 0.0), length))
        if abs(self.end_state()[0] - position) <= 1e-9:  # reached exactly at the end (clearance = lift)
            return self.duration
        raise PlanningError(Code.PLANNING_FAILED, f"the profile never reaches {position}")


def chain(*splines: JerkSpline) -> JerkSpline:
    """The splines one after another, concatenated once.

    A part that starts within END_TOLERANCE of where the previous one ended (ruckig's end states miss
    their targets by ~1e-11) is shifted onto it: the position stays continuous at every seam, which a
    finite-difference jerk would otherwise show as a spike.
    """
    parts, offsets, duration = [splines[0]], [0.0], splines[0].duration
    for spline in splines[1:]:
        if spline.duration <= 0:
            continue
        if duration <= 0:
            parts, offsets, duration = [spline], [0.0], spline.duration
            continue
        seam = parts[-1].end_state()[0] - float(spline.p[0])
        if 0.0 < abs(seam) <= END_TOLERANCE:
            spline = _offset(spline, seam)
        parts.append(spline)
        offsets.append(duration)
        duration = duration + spline.duration
    if len(parts) == 1:
        return parts[0]
    return JerkSpline(np.concatenate([parts[0].starts] + [part.starts + offset for part, offset
                                                          in zip(parts[1:], offsets[1:])]),
                      np.concatenate([part.p for part in parts]), np.concatenate([part.v for part in parts]),
                      np.concatenate([part.a for part in parts]), np.concatenate([part.j for part in parts]),
                      duration)


# --------------------------------------------------------------------------------------------------
# ruckig, guarded

def _snap(values: Sequence[float], limits: Sequence[float] | None = None) -> list[float]:
    out = []
    for k, value in enumerate(values):
        value = float(value)
        if not math.isfinite(value):
            raise PlanningError(Code.INVALID_INPUT, f"non-finite state value {value}")
        if abs(value) < SNAP:
            value = 0.0
        if limits is not None:
            bound = float(limits[k])
            if bound < abs(value) <= bound * (1 + LIMIT_SLACK):
                value = math.copysign(bound, value)
        out.append(value)
    return out


def ruckig_profiles(current: np.ndarray, target: np.ndarray, limits: np.ndarray,
                    minimum_duration: float | None = None, velocity_control: bool = False,
                    synchronization=ruckig.Synchronization.Time, independent: bool = False) -> list[JerkSpline]:
    """State-to-state ruckig for n DoFs: current/target (n, 3) = p, v, a; limits (n, 3) = v, a, j.

    Returns one spline per DoF, all of the same duration; with `independent`, each DoF's own
    time-optimal profile instead (unsynchronised, each its own duration: the same profiles as n
    separate 1-DoF calls, in one call). Errors become PlanningError with a code.
    """
    if independent:
        synchronization, minimum_duration = ruckig.Synchronization.No, None
    # Plain lists from here: these calls are a few DoFs each, where numpy's per-call cost dominates.
    current = _rows(current)
    target = _rows(target)
    limits = _rows(limits)
    dofs = len(current)
    if not all(math.isfinite(x) and x > 0 for row in limits for x in row):
        raise PlanningError(Code.INVALID_INPUT, f"limits must be positive and finite, got {limits}")
    current_columns, target_columns, limit_columns = (list(zip(*rows)) for rows in (current, target, limits))
    otg, inp, trajectory = _ruckig_for(dofs)
    inp.current_position = _snap(current_columns[0])
    inp.current_velocity = _snap(current_columns[1], limit_columns[0])
    inp.current_acceleration = _snap(current_columns[2], limit_columns[1])
    inp.target_velocity = _snap(target_columns[1], limit_columns[0])
    inp.target_acceleration = _snap(target_columns[2], limit_columns[1])
    if velocity_control:
        inp.control_interface = ruckig.ControlInterface.Velocity
        inp.target_position = [0.0] * dofs  # unused; as a fresh input has it
    else:
        inp.control_interface = ruckig.ControlInterface.Position
        inp.target_position = _snap(target_columns[0])
    inp.max_velocity = list(limit_columns[0])
    inp.max_acceleration = list(limit_columns[1])
    inp.max_jerk = list(limit_columns[2])
    inp.synchronization = synchronization
    inp.minimum_duration = float(minimum_duration) if minimum_duration is not None and minimum_duration > 0 \
        else None
    try:
        result = otg.calculate(inp, trajectory)
    except ruckig.RuckigError as error:
        raise PlanningError(Code.PLANNING_FAILED, f"ruckig rejected the input: {str(error).strip()}") from error
    if result not in (ruckig.Result.Working, ruckig.Result.Finished):
        raise PlanningError(Code.PLANNING_FAILED, f"ruckig failed: {result.name}")
    duration = trajectory.duration
    if not math.isfinite(duration):
        raise PlanningError(Code.PLANNING_FAILED, "ruckig returned a non-finite duration")
    profiles = trajectory.profiles[0]
    splines = [JerkSpline.from_profile(profiles[k]) for k in range(dofs)]
    durations = list(trajectory.independent_min_durations) if independent else [duration] * dofs
    first_checked = 1 if velocity_control else 0
    for k, spline in enumerate(splines):
        # All DoFs end together (or, independent, at their own duration); a DoF whose pieces end
        # early holds its final state.
        end = spline.end_state()
        if spline.duration < durations[k]:
            tail = JerkSpline(np.zeros(1), np.array([end[0]]), np.array([end[1]]), np.array([end[2]]),
                              np.zeros(1), durations[k] - spline.duration)
            splines[k] = spline.then(tail)
            end = splines[k].end_state()
        goal = target[k]
        if any(abs(end[i] - goal[i]) > END_TOLERANCE * max(1.0, abs(goal[i])) * 10 for i in range(first_checked, 3)):
            raise PlanningError(Code.PLANNING_FAILED,
                                f"ruckig end state {list(end)} misses the target {goal} (DoF {k})")
    return splines


def _rows(values) -> list[list[float]]:
    """(n, 3) or (3,) array-like as n lists of 3 floats (np.atleast_2d, as lists)."""
    rows = np.asarray(values, dtype=float)
    if rows.ndim < 2:
        rows = rows.reshape(1, -1)
    return rows.tolist()


class _RuckigPool(threading.local):
    """One ruckig calculator, input and trajectory per DoF count and thread: building them costs more
    than a 1-DoF calculation, and calculate() depends on nothing but its input."""

    def __init__(self):
        self.by_dofs: dict[int, tuple] = {}


_pool = _RuckigPool()


def _ruckig_for(dofs: int) -> tuple:
    objects = _pool.by_dofs.get(dofs)
    if objects is None:
        objects = _pool.by_dofs[dofs] = (ruckig.Ruckig(dofs), ruckig.InputParameter(dofs), ruckig.Trajectory(dofs))
    return objects


# --------------------------------------------------------------------------------------------------
# Segments and trajectories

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
        h, v = np.array(h), np.array(v)
        for axis in range(3):  # per axis: cheaper than broadcasting into the strided (4, N, 3) view
            out[:, :, axis] = h * self.u_h[axis] + v * self.u_v[axis]
        out[0, :, :3] += self.origin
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


class CartesianTrajectory:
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
                    joint = spline.evaluate(np.concatenate([local[index] for index in indices]))
                    start = 0
                    for index in indices:
                        stop = start + len(local[index])
                        values[index][name] = tuple(column[start:stop] for column in joint)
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


# --------------------------------------------------------------------------------------------------
# Poses and inputs

def as_pose(pose, name: str = "pose") -> np.ndarray:
    """(x, y, z, phi) as a float array, refusing NaN, infinity and wrong lengths."""
    try:
        array = np.asarray(pose, dtype=float).reshape(-1)
    except (TypeError, ValueError) as error:
        raise PlanningError(Code.INVALID_INPUT, f"{name}: expected 4 numbers (x, y, z, phi)") from error
    if array.shape != (4,):
        raise PlanningError(Code.INVALID_INPUT, f"{name}: expected 4 numbers (x, y, z, phi), got {array.size}")
    if not np.isfinite(array).all():
        raise PlanningError(Code.INVALID_INPUT, f"{name}: contains NaN or infinity: {array.tolist()}")
    return array


def _finite(name: str, value: float, minimum: float | None = None, strictly: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating)) or not math.isfinite(value):
        raise PlanningError(Code.INVALID_INPUT, f"{name}: must be a finite number, got {value!r}")
    value = float(value)
    if minimum is not None and (value < minimum or (strictly and value == minimum)):
        relation = ">" if strictly else ">="
        raise PlanningError(Code.INVALID_INPUT, f"{name}: must be {relation} {minimum}, got {value}")
    return value


# --------------------------------------------------------------------------------------------------
# Arch (half Adept cycle) and point-to-point moves

@lru_cache(maxsize=4096)
def _reach_speed(distance: float, acceleration: float, jerk: float, final_acceleration: float = 0.0
                 ) -> tuple[float, float]:
    """Fastest crossing of a height `distance` above a rest point: full-throttle jerk-limited profile
    from rest that ends with acceleration final_acceleration (>= 0, lowered if it cannot be reached in
    time). Returns (speed, final acceleration)."""
    if distance <= 0:
        return 0.0, 0.0
    a, j = acceleration, jerk
    a_f = min(max(final_acceleration, 0.0), a)
    if a_f**3 / (6 * j * j) >= distance:  # not even the jerk ramp to a_f fits
        a_f = (6 * j * j * distance) ** (1.0 / 3.0)
        return a_f * a_f / (2 * j), a_f

    def profile(a_p: float, t2: float) -> tuple[float, float]:
        t1, t3 = a_p / j, (a_p - a_f) / j
        v1, d1 = j * t1**2 / 2, j * t1**3 / 6
        v2, d2 = v1 + a_p * t2, v1 * t2 + a_p * t2**2 / 2
        v3 = v2 + a_p * t3 - j * t3**2 / 2
        d3 = v2 * t3 + a_p * t3**2 / 2 - j * t3**3 / 6
        return v3, d1 + d2 + d3

    _, d_sat = profile(a, 0.0)
    if d_sat <= distance:
        # d(t2) = d_sat + c1 t2 + a t2^2 / 2 with c1 the speed gained during the ramps
        t3 = (a - a_f) / j
        c1 = a * a / (2 * j) + a * t3
        t2 = (-c1 + math.sqrt(c1 * c1 + 2 * a * (distance - d_sat))) / a
        return profile(a, t2)[0], a_f
    # The peak acceleration stays below a: d(a_p) is convex and increasing, so Newton from the right
    # (d(a) > distance) converges monotonically; d'(a_p) = a_p^2 / j^2 + 2 a_p t3 / j.
    a_p = a
    for _ in range(50):
        v_end, d_end = profile(a_p, 0.0)
        slope = a_p * a_p / (j * j) + 2 * a_p * (a_p - a_f) / (j * j)
        step = (d_end - distance) / slope
        a_p = max(a_f, a_p - step)
        if abs(step) <= 1e-13 * a:
            break
    return profile(a_p, 0.0)[0], a_f


class _ArchPhases:
    """The 1-DoF ruckig calculations of one arch search (duration-only queries, its inner loop).

    One input per kind of phase keeps the values that stay fixed during the search (the distances,
    the rest states, the tool's limits), so each query sets only what changes: building inputs costs
    more than a 1-DoF calculation, and calculate() depends on nothing but its input. Made per search,
    so it is never shared between threads. Every query answers None when ruckig finds no profile.
    """

    def __init__(self, rise: float, fall: float, top: float, distance: float, trans: tuple):
        self.otg, self.trajectory = ruckig.Ruckig(1), ruckig.Trajectory(1)

        def make(current, target, limits=None):
            inp = ruckig.InputParameter(1)
            inp.current_position, inp.current_velocity, inp.current_acceleration = ([x] for x in current)
            inp.target_position, inp.target_velocity, inp.target_acceleration = ([x] for x in target)
            if limits is not None:
                inp.max_velocity, inp.max_acceleration, inp.max_jerk = ([x] for x in limits)
            return inp

        self.horizontal = make((0.0, 0.0, 0.0), (distance, 0.0, 0.0))
        self.up_over = make((0.0, 0.0, 0.0), (top, 0.0, 0.0))          # from the upward crossing
        self.over_down = make((0.0, 0.0, 0.0), (-top, 0.0, 0.0))       # to the downward crossing
        self.rise = make((0.0, 0.0, 0.0), (rise, 0.0, 0.0), trans)     # start to the upward crossing
        self.fall = make((0.0, 0.0, 0.0), (-fall, 0.0, 0.0), trans)    # downward crossing to the end
        self.outer: dict = {}  # rise/fall durations: they repeat whenever the crossing state does

    def _calculate(self, inp):
        try:
            result = self.otg.calculate(inp, self.trajectory)
        except ruckig.RuckigError:
            return None
        if result is not ruckig.Result.Working and result is not ruckig.Result.Finished:
            return None
        return self.trajectory

    def horizontal_time(self, limits: tuple) -> float | None:
        inp = self.horizontal
        inp.max_velocity, inp.max_acceleration, inp.max_jerk = [limits[0]], [limits[1]], [limits[2]]
        trajectory = self._calculate(inp)
        return None if trajectory is None else trajectory.duration

    def over_the_top(self, upward: bool, speed: float, accel: float, limits: tuple):
        """(duration, highest position) from the upward crossing (speed, accel) to rest at the top, or
        from rest at the top to the downward crossing (-speed, accel); positions relative to the start."""
        if upward:
            inp = self.up_over
            inp.current_velocity, inp.current_acceleration = [speed], [accel]
        else:
            inp = self.over_down
            inp.target_velocity, inp.target_acceleration = [-speed], [accel]
        inp.max_velocity, inp.max_acceleration, inp.max_jerk = [limits[0]], [limits[1]], [limits[2]]
        trajectory = self._calculate(inp)
        if trajectory is None:
            return None
        return trajectory.duration, trajectory.position_extrema[0].max

    def outer_time(self, upward: bool, speed: float, accel: float) -> float | None:
        """Duration of the vertical phase at the tool's limits: start to the upward crossing (speed,
        accel), or the downward crossing (-speed, accel) to the end."""
        key = (upward, speed, accel)
        if key in self.outer:
            return self.outer[key]
        if upward:
            inp = self.rise
            inp.target_velocity, inp.target_acceleration = [speed], [accel]
        else:
            inp = self.fall
            inp.current_velocity, inp.current_acceleration = [-speed], [accel]
        trajectory = self._calculate(inp)
        duration = self.outer[key] = None if trajectory is None else trajectory.duration
        return duration


def _crossings(rise: float, fall: float, top: float, trans: tuple, z_limits: tuple, use_acceleration: bool,
               phases: _ArchPhases):
    """States of z at the two clearance crossings and the durations of the four z phases.

    Crossing upwards at (v_up, a_up) and downwards at (-v_down, a_down): as fast as the distance to the
    clearance allows, within the phase-2 vertical budget, optionally still accelerating (which saves
    the jerk ramp to zero). None if no such profile stays below the top of the arch.
    trans and z_limits are (v, a, j).
    """
    v, a, j = trans
    z_v, z_a, z_j = z_limits
    a_cross = z_a if use_acceleration else 0.0
    v_cap = min(z_v, v)
    states = []
    for distance in (rise, fall):
        if states and distance == rise:  # symmetric arch: the same crossing state
            states.append(states[0])
            continue
        speed, accel = _reach_speed(distance, a, j, a_cross)
        if speed >= v_cap:  # the speed limit binds: cross at it (or as fast as reachable), not accelerating
            speed, accel = min(v_cap, _reach_speed(distance, a, j)[0]), 0.0
        if not use_acceleration:
            # time-reversed throttle profile: from (speed, 0) the tool stops within `top` at z_limits
            speed = min(speed, _reach_speed(top, z_a, z_j)[0])
        speed *= 1 - 1e-9  # strictly inside the limits
        # a crossing that still accelerates must not carry the speed past the limit
        if speed + accel**2 / (2 * z_j) >= v_cap:
            return None
        states.append((speed, accel))
    (v_up, a_up), (v_down, a_down) = states
    # Over the top first: the arch must not rise above its lift height (ruckig's community edition
    # ignores position limits), and when it does, the two outer phases are not needed.
    over_up = phases.over_the_top(True, v_up, a_up, z_limits)
    if over_up is None or over_up[1] > top * (1 + 1e-9):
        return None
    over_down = phases.over_the_top(False, v_down, a_down, z_limits)
    if over_down is None or over_down[1] > 1e-9 * max(top, 1e-3):
        return None
    t1 = phases.outer_time(True, v_up, a_up)
    if t1 is None:
        return None
    t3 = phases.outer_time(False, v_down, a_down)
    if t3 is None:
        return None
    return (v_up, a_up, v_down, a_down), (t1, over_up[0], over_down[0], t3)


@dataclass(frozen=True)
class _ArchChoice:
    total: float
    vertical_share: float      # k_z of the phase-2 budget (1 for per-axis limits)
    use_acceleration: bool     # crossings still accelerating
    crossing: tuple            # v_up, a_up, v_down, a_down
    z_limits: tuple
    s_limits: tuple


def _arch_choice(rise: float, fall: float, top: float, distance: float, yaw_time: float,
                 trans: tuple, horizontal_scale: float, split: float | None,
                 phases: _ArchPhases) -> _ArchChoice | None:
    v, a, j = trans
    if split is None:
        z_limits, s_limits = (v, a, j), (v * horizontal_scale, a * horizontal_scale, j * horizontal_scale)
    else:
        # A constant split of the budget is safe by construction; _arch_relative then raises the
        # horizontal speed cap towards v where z, at rest at the top, leaves it room.
        share = math.sqrt(max(0.0, 1.0 - split * split))
        z_limits, s_limits = (v * split, a * split, j * split), (v * share, a * share, j * share)
    s_time = 0.0
    if distance > 0:
        s_time = phases.horizontal_time(s_limits)
        if s_time is None:
            return None
    # Crossing while still accelerating saves the jerk ramp to zero and was never slower in a sweep of
    # limits and clearances; the non-accelerating crossing is the fallback when it does not fit.
    for use_acceleration in (True, False):
        vertical = _crossings(rise, fall, top, trans, z_limits, use_acceleration, phases)
        if vertical is not None:
            crossing, (t1, t2a, t2b, t3) = vertical
            total = t1 + max(t2a + t2b, s_time, yaw_time) + t3
            return _ArchChoice(total, 1.0 if split is None else split, use_acceleration, crossing,
                               z_limits, s_limits)
    return None


@lru_cache(maxsize=256)
def _best_arch(rise: float, fall: float, top: float, distance: float, yaw_time: float,
               trans: tuple, horizontal_scale: float, per_axis: bool) -> _ArchChoice:
    trans = tuple(float(x) for x in trans)
    phases = _ArchPhases(rise, fall, top, distance, trans)
    if per_axis:
        best = _arch_choice(rise, fall, top, distance, yaw_time, trans, horizontal_scale, None, phases)
        if best is None:
            raise PlanningError(Code.PLANNING_FAILED, "no arch stays within the lift height at these limits")
        return best
    # Minimise the arch time over the vertical share k_z of the phase-2 budget: a coarse grid, then
    # golden-section refinement around the best grid point (the time is unimodal in k_z in practice).
    choices: dict[float, _ArchChoice | None] = {}

    def total(k: float) -> float:
        if k not in choices:
            choices[k] = _arch_choice(rise, fall, top, distance, yaw_time, trans, 1.0, k, phases)
        return math.inf if choices[k] is None else choices[k].total

    grid = np.linspace(0.05, 0.95, 8).tolist()
    k0 = float(min(grid, key=total))
    if math.isinf(total(k0)):
        raise PlanningError(Code.PLANNING_FAILED, "no arch stays within the lift height at these limits")
    lo, hi = max(0.01, k0 - 0.13), min(0.99, k0 + 0.13)
    ratio = (math.sqrt(5) - 1) / 2
    c, d = hi - ratio * (hi - lo), lo + ratio * (hi - lo)
    for _ in range(10):
        if total(c) < total(d):
            hi, d = d, c
            c = hi - ratio * (hi - lo)
        else:
            lo, c = c, d
            d = lo + ratio * (hi - lo)
    return min((choice for choice in choices.values() if choice is not None), key=lambda ch: ch.total)


def plan_arch(start, end, lift_height: float, clearance_height: float, limits: ToolLimits) -> Segment:
    """Pick/place move from start to end pose (x, y, z, phi), at rest at both ends.

    The arch top is lift_height above the higher end point and the corners are rounded above
    clearance_height over the higher end point (0 < clearance <= lift).
    """
    start, end = as_pose(start, "start"), as_pose(end, "end")
    lift = _finite("lift_height", lift_height, 0.0, strictly=True)
    clearance = _finite("clearance_height", clearance_height, 0.0, strictly=True)
    if clearance > lift:
        raise PlanningError(Code.INVALID_INPUT,
                            f"clearance_height ({clearance}) must not exceed lift_height ({lift})")
    limits.validate()
    z_high = max(start[2], end[2])
    z_clear, z_top = z_high + clearance, z_high + lift
    delta = end[:2] - start[:2]
    distance = float(np.hypot(*delta))
    u_h = np.zeros(3)
    if distance > TINY_MOVE:
        u_h[:2] = delta / distance
    else:
        distance = 0.0
    horizontal_scale = 1.0 / max(abs(u_h[0]), abs(u_h[1])) if (limits.per_axis and distance > 0) else 1.0
    yaw_change = float(end[3] - start[3])
    if abs(yaw_change) < TINY_MOVE:
        yaw_change = 0.0
    rise, fall, top = float(z_clear - start[2]), float(z_clear - end[2]), float(z_top - z_clear)
    s_rel, z_rel, phi_rel, info = _arch_relative(rise, fall, top, distance, yaw_change,
                                                 tuple(limits.translation()), tuple(limits.yaw()),
                                                 horizontal_scale, limits.per_axis)
    info = dict(info, z_clear=float(z_clear), z_top=float(z_top), start=start.copy(), end=end.copy(),
                limit_kind=limits.kind)
    return Segment("arch", start[:3].copy(), u_h, np.array([0.0, 0.0, 1.0]), s_rel, z_rel,
                   _offset(phi_rel, start[3]), info)


@lru_cache(maxsize=256)
def _arch_relative(rise: float, fall: float, top: float, distance: float, yaw_change: float,
                   trans: tuple, yaw: tuple, horizontal_scale: float, per_axis: bool):
    """The arch's splines relative to its start point: s (horizontal), z - z_start, phi - phi_start.

    Cached: a cell repeats the same moves, and the splines are immutable.
    """
    trans_a, yaw_a = np.array(trans), np.array(yaw)
    yaw_spline = None
    if yaw_change != 0:
        yaw_spline, = ruckig_profiles([[0.0, 0.0, 0.0]], [[yaw_change, 0.0, 0.0]], [yaw_a])
    yaw_time = yaw_spline.duration if yaw_spline else 0.0
    if per_axis:
        # Each axis within its own limits: z makes one time-optimal profile up to the top and one down,
        # and the horizontal move fills the time between the two clearance crossings.
        up, down = ruckig_profiles([[0, 0, 0], [rise + top, 0, 0]], [[rise + top, 0, 0], [rise - fall, 0, 0]],
                                   [trans_a, trans_a], independent=True)
        z1, z2a = up.split(up.first_time_at(rise))
        z2b, z3 = down.split(down.first_time_at(rise, descending=True))
        s_limits = trans_a * horizontal_scale
        share, accelerating = 1.0, True
    else:
        best = _best_arch(rise, fall, top, distance, yaw_time, trans, horizontal_scale, per_axis)
        v_up, a_up, v_down, a_down = best.crossing
        z_limits = np.array(best.z_limits)
        s_limits = np.array(best.s_limits)
        # The four z phases and the horizontal move in one ruckig call (each DoF on its own).
        current = [[0, 0, 0], [rise, v_up, a_up], [rise + top, 0, 0], [rise, -v_down, a_down]]
        target = [[rise, v_up, a_up], [rise + top, 0, 0], [rise, -v_down, a_down], [rise - fall, 0, 0]]
        limits = [trans_a, z_limits, z_limits, trans_a]
        if distance > 0:
            current, target, limits = current + [[0, 0, 0]], target + [[distance, 0, 0]], limits + [s_limits]
        z1, z2a, z2b, z3, *horizontal = ruckig_profiles(current, target, limits, independent=True)
        share, accelerating = best.vertical_share, best.use_acceleration
    window = max(z2a.duration + z2b.duration, yaw_time)
    s_spline = None
    if distance > 0:
        if per_axis:
            s_spline, = ruckig_profiles([[0, 0, 0]], [[distance, 0, 0]], [s_limits])
        else:
            s_spline, = horizontal
            s_limits, s_spline = _fit_horizontal_speed(float(trans_a[0]), distance, tuple(s_limits), z2a, z2b,
                                                       window, s_spline)
        window = max(window, s_spline.duration)
    t1, t2 = z1.duration, z1.duration + window
    # z rests at the top if the horizontal move takes longer than going over the top.
    z_rel = chain(z1, z2a, JerkSpline.hold(rise + top, window - z2a.duration - z2b.duration), z2b, z3)
    total = z_rel.duration
    if s_spline is not None:
        s_rel = chain(JerkSpline.hold(0.0, t1), _pad(s_spline, window), JerkSpline.hold(distance, total - t2))
    else:
        s_rel = JerkSpline.hold(0.0, total)
    if yaw_spline is not None:
        lead = (window - yaw_spline.duration) / 2  # centred in the horizontal window
        phi_rel = chain(JerkSpline.hold(0.0, t1 + lead), yaw_spline,
                        JerkSpline.hold(yaw_change, total - t1 - lead - yaw_spline.duration))
    else:
        phi_rel = JerkSpline.hold(0.0, total)
    _, v_up, a_up = z1.end_state()
    _, v_down, a_down = z2b.end_state()
    info = {"horizontal_start": float(t1), "horizontal_end": float(t2), "distance": distance,
            "vertical_share": float(share), "crossing_accelerates": bool(accelerating),
            "clearance_velocity_up": v_up, "clearance_acceleration_up": a_up,
            "clearance_velocity_down": v_down, "clearance_acceleration_down": a_down,
            "horizontal_limits": tuple(float(x) for x in s_limits)}
    for spline in (s_rel, z_rel, phi_rel):
        for array in (spline.starts, spline.p, spline.v, spline.a, spline.j):
            array.setflags(write=False)
    return s_rel, z_rel, phi_rel, info


def _fit_horizontal_speed(v_max: float, distance: float, s_limits: tuple, z_up: JerkSpline,
                          z_down: JerkSpline, min_window: float, s_spline: JerkSpline):
    """Raise the horizontal speed cap from the constant split's (safe by construction: z moves within
    k_z v_max) towards v_max, as far as the tool-point speed stays within v_max where z still moves
    (z_up at the start of the horizontal window, z_down at its end). Returns (s_limits, s_spline).

    The cruise is then at (nearly) the full speed, since z is at rest at the top by then. Regula falsi
    on the peak speed sampled every 0.1 ms, whose error between samples is below
    (|a|^2/|v| + |j|) dt^2 / 8 (~3e-5 m/s at 13 G); never slower than the constant split.
    """
    target = v_max * (1.0 - 2e-5)  # below the limit by more than the sampling error of the peak
    safe_cap, a_s, j_s = s_limits
    if safe_cap >= v_max * (1.0 - 1e-9):
        return s_limits, s_spline
    tau_up = np.linspace(0.0, z_up.duration, max(2, int(z_up.duration / 1e-4) + 1))
    tau_down = np.linspace(0.0, z_down.duration, max(2, int(z_down.duration / 1e-4) + 1))
    vz_squared = np.concatenate([z_up.evaluate(tau_up)[1], z_down.evaluate(tau_down)[1]]) ** 2

    def excess(spline: JerkSpline) -> float:
        """Peak speed over the target; the horizontal move starts the window and ends within it."""
        window = max(min_window, spline.duration)
        vs = spline.evaluate(np.concatenate([tau_up, window - z_down.duration + tau_down]))[1]
        return float(np.sqrt(vz_squared + vs * vs).max()) - target

    def build(cap: float):
        spline, = ruckig_profiles([[0, 0, 0]], [[distance, 0, 0]], [[cap, a_s, j_s]])
        return spline, excess(spline), cap

    # Secant iteration from v_max, first with slope 1 (the peak is reached cruising at the cap while z
    # still moves, so it drops one for one with the cap): two or three ruckig calls, not a bisection.
    best = (s_spline, -1.0, safe_cap)
    previous = None
    cap = v_max
    for _ in range(6):
        trial = build(cap)
        if trial[1] <= 0:
            best = max(best, trial, key=lambda candidate: candidate[2])
            if trial[1] > -1e-4 * v_max:  # within 0.01 % of the speed: microseconds per arch
                break
        slope = 1.0
        if previous is not None and previous[2] != cap:
            slope = (trial[1] - previous[1]) / (cap - previous[2])
            slope = slope if slope > 0.1 else 1.0  # the excess grows with the cap; else fall back
        previous = trial
        cap = cap - (trial[1] + 0.5e-4 * v_max) / slope  # aim halfway into the accepted band
        if not safe_cap < cap < v_max:
            break
    spline, _, cap = best
    return (cap, a_s, j_s), spline


def _offset(spline: JerkSpline, delta: float) -> JerkSpline:
    return replace(spline, p=spline.p + delta)


def _pad(spline: JerkSpline, duration: float) -> JerkSpline:
    """Extend a spline that ends at rest by holding its end position."""
    if duration <= spline.duration + 1e-15:
        return spline
    p, _, _ = spline.end_state()
    return spline.then(JerkSpline.hold(p, duration - spline.duration))


def plan_line(start, end, limits: ToolLimits) -> Segment:
    """Straight-line point-to-point move, rest to rest, translation and yaw synchronised.

    The tool point runs along the line, so ruckig's path limits are exactly the tool-point magnitudes
    (per_axis: the path limit is raised until the largest of |x|, |y|, |z| meets the axis limit).
    """
    start, end = as_pose(start, "start"), as_pose(end, "end")
    limits.validate()
    delta = end[:3] - start[:3]
    distance = float(np.linalg.norm(delta))
    if distance <= TINY_MOVE:
        distance = 0.0
    u = delta / distance if distance > 0 else np.zeros(3)
    scale = 1.0 / float(np.max(np.abs(u))) if (limits.per_axis and distance > 0) else 1.0
    yaw_change = float(end[3] - start[3])
    if abs(yaw_change) < TINY_MOVE:
        yaw_change = 0.0
    if distance == 0 and yaw_change == 0:
        return Segment("hold", start[:3].copy(), np.zeros(3), np.zeros(3), JerkSpline.hold(0.0, 0.0),
                       JerkSpline.hold(0.0, 0.0), JerkSpline.hold(start[3], 0.0),
                       {"start": start.copy(), "end": end.copy()})
    s, phi = ruckig_profiles([[0, 0, 0], [start[3], 0, 0]], [[distance, 0, 0], [end[3], 0, 0]],
                             [limits.translation() * scale, limits.yaw()])
    return Segment("line", start[:3].copy(), u, np.zeros(3), s, JerkSpline.hold(0.0, s.duration), phi,
                   {"distance": distance, "start": start.copy(), "end": end.copy()})


def hold(pose, duration: float) -> Segment:
    pose = as_pose(pose)
    duration = _finite("dwell_time", duration, 0.0)
    return Segment("hold", pose[:3].copy(), np.zeros(3), np.zeros(3), JerkSpline.hold(0.0, duration),
                   JerkSpline.hold(0.0, duration), JerkSpline.hold(pose[3], duration),
                   {"start": pose.copy(), "end": pose.copy()})


# --------------------------------------------------------------------------------------------------
# Cycles

@dataclass(frozen=True)
class CycleGeometry:
    """A round trip between a pick and a place pose, with the arch and dwell settings."""

    pick: np.ndarray
    place: np.ndarray
    lift_height: float = 0.025
    clearance_height: float = 0.010
    dwell_time: float = 0.0

    @classmethod
    def adept(cls, center=(0.0, 0.0, -0.875), length: float = 0.305, direction: float = 0.0,
              lift_height: float = 0.025, clearance_height: float = 0.010, rotation: float = 0.0,
              dwell_time: float = 0.0, yaw: float = 0.0) -> "CycleGeometry":
        """The Adept cycle: end points length apart through center; yaw goes from -rotation/2 to +rotation/2
        about `yaw` (symmetric, so the plate angle stays as central as possible)."""
        center = np.asarray(center, dtype=float).reshape(-1)
        if center.shape != (3,) or not np.all(np.isfinite(center)):
            raise PlanningError(Code.INVALID_INPUT, f"cycle center: expected 3 finite numbers, got {center.tolist()}")
        length = _finite("length", length, 0.0)
        direction = _finite("direction", direction)
        rotation = _finite("rotation", rotation)
        yaw = _finite("yaw", yaw)
        half = 0.5 * length * np.array([math.cos(direction), math.sin(direction), 0.0])
        pick = np.append(center - half, yaw - rotation / 2)
        place = np.append(center + half, yaw + rotation / 2)
        return cls(pick, place, lift_height, clearance_height, dwell_time)


def plan_cycle(geometry: CycleGeometry, limits: ToolLimits) -> CartesianTrajectory:
    """One round trip: pick -> place (arch), dwell, place -> pick (arch), dwell."""
    limits.validate()
    pick, place = as_pose(geometry.pick, "pick"), as_pose(geometry.place, "place")
    dwell = _finite("dwell_time", geometry.dwell_time, 0.0)
    out = plan_arch(pick, place, geometry.lift_height, geometry.clearance_height, limits)
    back = plan_arch(place, pick, geometry.lift_height, geometry.clearance_height, limits)
    segments = [out, hold(place, dwell), back, hold(pick, dwell)]
    return CartesianTrajectory(segments, limits, info={"pick": pick, "place": place, "dwell_time": dwell,
                                                       "kind": "cycle"})


def plan_move(start, target, limits: ToolLimits, vertical_approach: bool = False,
              lift_height: float = 0.025, clearance_height: float | None = None) -> CartesianTrajectory:
    """Point-to-point move for other software: a straight line, or a pick/place arch."""
    if vertical_approach:
        clearance = lift_height if clearance_height is None else clearance_height
        segment = plan_arch(start, target, lift_height, clearance, limits)
    else:
        segment = plan_line(start, target, limits)
    return CartesianTrajectory([segment], limits, info={"kind": "move"})


# --------------------------------------------------------------------------------------------------
# Stops

class StoppedTrajectory:
    """A trajectory slowed to rest along its own path from time t0: X(tau(t)), tau from ruckig.

    Staying on the planned path keeps every geometric guarantee of the plan (clearance, vertical
    approach, no overshoot of the end points); the path speed tau' drops from 1 to 0 jerk-limited.
    """

    def __init__(self, base: CartesianTrajectory, t0: float, tau: JerkSpline):
        self.base, self.t0, self.tau = base, float(t0), tau
        self.duration = tau.duration
        self.limits = base.limits
        self.time_scaling = base.time_scaling
        self.info = {"kind": "stop", "t0": self.t0}

    def evaluate(self, t: np.ndarray) -> np.ndarray:
        tau, tau_d, tau_dd, tau_ddd = self.tau.evaluate(t)
        tau = np.minimum(tau, self.base.duration)
        x = self.base.evaluate(tau)
        td, tdd, tddd = tau_d[:, None], tau_dd[:, None], tau_ddd[:, None]
        out = np.empty_like(x)
        out[0] = x[0]
        out[1] = x[1] * td
        out[2] = x[2] * td**2 + x[1] * tdd
        out[3] = x[3] * td**3 + 3 * x[2] * td * tdd + x[1] * tddd
        return out

    def sample(self, period: float) -> Samples:
        return self.sample_at(sample_times(self.duration, period))

    def sample_at(self, t: np.ndarray) -> Samples:
        out = self.evaluate(np.asarray(t, dtype=float))
        return Samples(np.asarray(t, dtype=float), out[0], out[1], out[2], out[3])

    @property
    def end(self) -> np.ndarray:
        return self.evaluate(np.array([self.duration]))[0, 0]


def plan_stop(base: CartesianTrajectory, t0: float, gentleness: float = 1.0) -> StoppedTrajectory | None:
    """Jerk-limited stop along the path of `base` starting at its time t0, or None when the plan itself
    reaches rest sooner (then playing it to its end is the gentler stop).

    The path-time deceleration is sized so that the tool's tangential deceleration stays within the
    plan's acceleration limit at the fastest point ahead (gentleness > 1 stops more softly).
    """
    t0 = float(np.clip(t0, 0.0, base.duration))
    ahead = base.sample_at(np.linspace(t0, base.duration, 64))
    speed = max(float(np.max(np.linalg.norm(ahead.Xd[:, :3], axis=1))), 1e-6)
    yaw_rate = max(float(np.max(np.abs(ahead.Xd[:, 3]))), 1e-6)
    lim = base.limits
    tau_acc = min(lim.max_acceleration / speed, lim.max_yaw_acceleration / yaw_rate) / gentleness
    tau_jerk = min(lim.max_jerk / speed, lim.max_yaw_jerk / yaw_rate) / gentleness**1.5
    tau, = ruckig_profiles([[t0, 1.0, 0.0]], [[0.0, 0.0, 0.0]], [[1.0, tau_acc, tau_jerk]],
                           velocity_control=True)
    if tau.end_state()[0] >= base.duration:
        return None
    return StoppedTrajectory(base, t0, tau)
