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
from functools import lru_cache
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
        for name in ("max_speed", "max_acceleration", "max_jerk", "max_yaw_rate",
                     "max_yaw_acceleration", "max_yaw_jerk"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise PlanningError(Code.INVALID_INPUT, f"limits.{name}: must be a finite number, got {value!r}")
            if value <= 0:
                raise PlanningError(Code.INVALID_INPUT, f"limits.{name}: must be positive, got {value}")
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
    """One scalar axis: pieces starting at `starts` with initial p, v, a and constant jerk j."""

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
        durations, p, v, a, j = [], [], [], [], []
        brake = profile.brake
        if brake.duration > 0:
            for k in range(len(brake.t)):
                if brake.t[k] > 0:
                    durations.append(brake.t[k]); p.append(brake.p[k]); v.append(brake.v[k])
                    a.append(brake.a[k]); j.append(brake.j[k])
        for k in range(7):
            if profile.t[k] > 0:
                durations.append(profile.t[k]); p.append(profile.p[k]); v.append(profile.v[k])
                a.append(profile.a[k]); j.append(profile.j[k])
        if not durations:  # already at the target: a zero-length hold
            return cls.hold(profile.pf, 0.0)
        durations = np.asarray(durations, dtype=float)
        starts = np.concatenate([[0.0], np.cumsum(durations)[:-1]])
        return cls(starts, np.asarray(p, float), np.asarray(v, float), np.asarray(a, float),
                   np.asarray(j, float), float(durations.sum()))

    def evaluate(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Position, velocity, acceleration, jerk at times t (clamped to [0, duration]; held after)."""
        t = np.clip(np.asarray(t, dtype=float), 0.0, self.duration)
        k = np.searchsorted(self.starts, t, side="right") - 1
        k = np.clip(k, 0, len(self.starts) - 1)
        tau = t - self.starts[k]
        p0, v0, a0, j = self.p[k], self.v[k], self.a[k], self.j[k]
        pos = p0 + tau * (v0 + tau * (a0 / 2 + tau * j / 6))
        vel = v0 + tau * (a0 + tau * j / 2)
        acc = a0 + tau * j
        return pos, vel, acc, j.copy()

    def end_state(self) -> tuple[float, float, float]:
        p, v, a, _ = self.evaluate(np.array([self.duration]))
        return float(p[0]), float(v[0]), float(a[0])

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
    out = splines[0]
    for spline in splines[1:]:
        out = out.then(spline)
    return out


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
                    synchronization=ruckig.Synchronization.Time) -> list[JerkSpline]:
    """State-to-state ruckig for n DoFs: current/target (n, 3) = p, v, a; limits (n, 3) = v, a, j.

    Returns one spline per DoF, all of the same duration. Errors become PlanningError with a code.
    """
    current = np.atleast_2d(np.asarray(current, dtype=float))
    target = np.atleast_2d(np.asarray(target, dtype=float))
    limits = np.atleast_2d(np.asarray(limits, dtype=float))
    dofs = current.shape[0]
    if not (np.all(np.isfinite(limits)) and np.all(limits > 0)):
        raise PlanningError(Code.INVALID_INPUT, f"limits must be positive and finite, got {limits.tolist()}")
    inp = ruckig.InputParameter(dofs)
    inp.current_position = _snap(current[:, 0])
    inp.current_velocity = _snap(current[:, 1], limits[:, 0])
    inp.current_acceleration = _snap(current[:, 2], limits[:, 1])
    inp.target_velocity = _snap(target[:, 1], limits[:, 0])
    inp.target_acceleration = _snap(target[:, 2], limits[:, 1])
    if velocity_control:
        inp.control_interface = ruckig.ControlInterface.Velocity
    else:
        inp.target_position = _snap(target[:, 0])
    inp.max_velocity = limits[:, 0].tolist()
    inp.max_acceleration = limits[:, 1].tolist()
    inp.max_jerk = limits[:, 2].tolist()
    inp.synchronization = synchronization
    if minimum_duration is not None and minimum_duration > 0:
        inp.minimum_duration = float(minimum_duration)
    trajectory = ruckig.Trajectory(dofs)
    try:
        result = ruckig.Ruckig(dofs).calculate(inp, trajectory)
    except ruckig.RuckigError as error:
        raise PlanningError(Code.PLANNING_FAILED, f"ruckig rejected the input: {str(error).strip()}") from error
    if result not in (ruckig.Result.Working, ruckig.Result.Finished):
        raise PlanningError(Code.PLANNING_FAILED, f"ruckig failed: {result.name}")
    if not math.isfinite(trajectory.duration):
        raise PlanningError(Code.PLANNING_FAILED, "ruckig returned a non-finite duration")
    splines = [JerkSpline.from_profile(trajectory.profiles[0][k]) for k in range(dofs)]
    for k, spline in enumerate(splines):
        # All DoFs end together; a DoF that finished early holds its final state.
        if spline.duration < trajectory.duration:
            p, v, a = spline.end_state()
            tail = JerkSpline(np.zeros(1), np.array([p]), np.array([v]), np.array([a]), np.zeros(1),
                              trajectory.duration - spline.duration)
            splines[k] = spline.then(tail)
        end = np.array(splines[k].end_state())
        goal = target[k].copy()
        check = slice(1, 3) if velocity_control else slice(0, 3)
        scale = np.maximum(1.0, np.abs(goal[check]))
        if np.any(np.abs(end[check] - goal[check]) > END_TOLERANCE * scale * 10):
            raise PlanningError(Code.PLANNING_FAILED,
                                f"ruckig end state {end.tolist()} misses the target {goal.tolist()} (DoF {k})")
    return splines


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

    def evaluate(self, t: np.ndarray) -> np.ndarray:
        """(4, N, 4): derivative order 0..3 by sample by (x, y, z, phi)."""
        h = self.s_h.evaluate(t)
        v = self.s_v.evaluate(t)
        f = self.phi.evaluate(t)
        out = np.empty((4, len(t), 4))
        for order in range(4):
            xyz = h[order][:, None] * self.u_h + v[order][:, None] * self.u_v
            if order == 0:
                xyz = xyz + self.origin
            out[order, :, :3] = xyz
            out[order, :, 3] = f[order]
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
        t = np.clip(np.asarray(t, dtype=float), 0.0, self.duration)
        k = np.clip(np.searchsorted(self.starts, t, side="right") - 1, 0, len(self.segments) - 1)
        out = np.empty((4, len(t), 4))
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
    if not np.all(np.isfinite(array)):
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


class _QuickRuckig(threading.local):
    """Reusable 1-DoF ruckig for duration-only queries, the inner loop of the arch search (per thread)."""

    def __init__(self):
        self.inp = ruckig.InputParameter(1)
        self.trajectory = ruckig.Trajectory(1)
        self.otg = ruckig.Ruckig(1)

    def solve(self, current, target, limits) -> tuple[float, float, float] | None:
        """(duration, min position, max position), or None if ruckig finds no profile."""
        inp = self.inp
        inp.current_position, inp.current_velocity, inp.current_acceleration = ([float(x)] for x in current)
        inp.target_position, inp.target_velocity, inp.target_acceleration = ([float(x)] for x in target)
        inp.max_velocity, inp.max_acceleration, inp.max_jerk = ([float(x)] for x in limits)
        try:
            result = self.otg.calculate(inp, self.trajectory)
        except ruckig.RuckigError:
            return None
        if result not in (ruckig.Result.Working, ruckig.Result.Finished):
            return None
        extrema = self.trajectory.position_extrema[0]
        return self.trajectory.duration, extrema.min, extrema.max


_quick = _QuickRuckig()


def _crossings(rise: float, fall: float, top: float, trans: np.ndarray, z_limits: np.ndarray,
               use_acceleration: bool):
    """States of z at the two clearance crossings and the durations of the four z phases.

    Crossing upwards at (v_up, a_up) and downwards at (-v_down, a_down): as fast as the distance to the
    clearance allows, within the phase-2 vertical budget, optionally still accelerating (which saves
    the jerk ramp to zero). None if no such profile stays below the top of the arch.
    """
    v, a, j = trans
    a_cross = z_limits[1] if use_acceleration else 0.0
    v_cap = min(z_limits[0], v)
    states = []
    for distance in (rise, fall):
        speed, accel = _reach_speed(distance, a, j, a_cross)
        if speed >= v_cap:  # the speed limit binds: cross at it (or as fast as reachable), not accelerating
            speed, accel = min(v_cap, _reach_speed(distance, a, j)[0]), 0.0
        if not use_acceleration:
            # time-reversed throttle profile: from (speed, 0) the tool stops within `top` at z_limits
            speed = min(speed, _reach_speed(top, z_limits[1], z_limits[2])[0])
        speed *= 1 - 1e-9  # strictly inside the limits
        # a crossing that still accelerates must not carry the speed past the limit
        if speed + accel**2 / (2 * z_limits[2]) >= v_cap:
            return None
        states.append((speed, accel))
    (v_up, a_up), (v_down, a_down) = states
    phases = [_quick.solve((0, 0, 0), (rise, v_up, a_up), trans),
              _quick.solve((0, v_up, a_up), (top, 0, 0), z_limits),
              _quick.solve((0, 0, 0), (-top, -v_down, a_down), z_limits),
              _quick.solve((0, -v_down, a_down), (-fall, 0, 0), trans)]
    if any(phase is None for phase in phases):
        return None
    # the arch must not rise above its lift height (ruckig's community edition ignores position limits)
    if phases[1][2] > top * (1 + 1e-9) or phases[2][2] > 1e-9 * max(top, 1e-3):
        return None
    return (v_up, a_up, v_down, a_down), tuple(phase[0] for phase in phases)


@dataclass(frozen=True)
class _ArchChoice:
    total: float
    vertical_share: float      # k_z of the phase-2 budget (1 for per-axis limits)
    use_acceleration: bool     # crossings still accelerating
    crossing: tuple            # v_up, a_up, v_down, a_down
    z_limits: tuple
    s_limits: tuple


def _arch_choice(rise: float, fall: float, top: float, distance: float, yaw_time: float,
                 trans: np.ndarray, horizontal_scale: float, split: float | None) -> _ArchChoice | None:
    if split is None:
        z_limits, s_limits = trans.copy(), trans * horizontal_scale
    else:
        z_limits, s_limits = trans * split, trans * math.sqrt(max(0.0, 1.0 - split * split))
    s_time = 0.0
    if distance > 0:
        found = _quick.solve((0, 0, 0), (distance, 0, 0), s_limits)
        if found is None:
            return None
        s_time = found[0]
    # Crossing while still accelerating saves the jerk ramp to zero and was never slower in a sweep of
    # limits and clearances; the non-accelerating crossing is the fallback when it does not fit.
    for use_acceleration in (True, False):
        vertical = _crossings(rise, fall, top, trans, z_limits, use_acceleration)
        if vertical is not None:
            crossing, (t1, t2a, t2b, t3) = vertical
            total = t1 + max(t2a + t2b, s_time, yaw_time) + t3
            return _ArchChoice(total, 1.0 if split is None else split, use_acceleration, crossing,
                               tuple(z_limits), tuple(s_limits))
    return None


@lru_cache(maxsize=256)
def _best_arch(rise: float, fall: float, top: float, distance: float, yaw_time: float,
               trans: tuple, horizontal_scale: float, per_axis: bool) -> _ArchChoice:
    trans_a = np.array(trans)
    if per_axis:
        best = _arch_choice(rise, fall, top, distance, yaw_time, trans_a, horizontal_scale, None)
        if best is None:
            raise PlanningError(Code.PLANNING_FAILED, "no arch stays within the lift height at these limits")
        return best
    # Minimise the arch time over the vertical share k_z of the phase-2 budget: a coarse grid, then
    # golden-section refinement around the best grid point (the time is unimodal in k_z in practice).
    choices: dict[float, _ArchChoice | None] = {}

    def total(k: float) -> float:
        if k not in choices:
            choices[k] = _arch_choice(rise, fall, top, distance, yaw_time, trans_a, 1.0, k)
        return math.inf if choices[k] is None else choices[k].total

    grid = np.linspace(0.05, 0.95, 8)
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
        up, = ruckig_profiles([[0, 0, 0]], [[rise + top, 0, 0]], [trans_a])
        down, = ruckig_profiles([[rise + top, 0, 0]], [[rise - fall, 0, 0]], [trans_a])
        z1, z2a = up.split(up.first_time_at(rise))
        z2b, z3 = down.split(down.first_time_at(rise, descending=True))
        s_limits = trans_a * horizontal_scale
        share, accelerating = 1.0, True
    else:
        best = _best_arch(rise, fall, top, distance, yaw_time, trans, horizontal_scale, per_axis)
        v_up, a_up, v_down, a_down = best.crossing
        z_limits = np.array(best.z_limits)
        z1, = ruckig_profiles([[0, 0, 0]], [[rise, v_up, a_up]], [trans_a])
        z2a, = ruckig_profiles([[rise, v_up, a_up]], [[rise + top, 0, 0]], [z_limits])
        z2b, = ruckig_profiles([[rise + top, 0, 0]], [[rise, -v_down, a_down]], [z_limits])
        z3, = ruckig_profiles([[rise, -v_down, a_down]], [[rise - fall, 0, 0]], [trans_a])
        s_limits = np.array(best.s_limits)
        share, accelerating = best.vertical_share, best.use_acceleration
    window = max(z2a.duration + z2b.duration, yaw_time)
    s_spline = None
    if distance > 0:
        s_spline, = ruckig_profiles([[0, 0, 0]], [[distance, 0, 0]], [s_limits])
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
