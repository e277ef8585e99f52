"""Intercept arches: from a tool state moving with one frame (at rest, or a belt) to a pose moving
with another, through the same rounded-corner arch as the Adept cycle. Pure numpy + ruckig, no ROS.

Galilean decomposition. The tool's path is the sum of
- an arch planned rest to rest by trajectory.plan_arch (vertical leave and arrival, corners rounded
  above the clearance height, yaw turned in the horizontal window), in a virtual frame, and
- a horizontal drift D(t) whose velocity is V_A (the start frame's) until the arch's horizontal
  window opens at t1, changes smoothly to V_B (the target's) inside the window [t1, t2], and stays
  V_B after it (through the dwell).
Below the clearance height the tool therefore moves exactly with the frame it leaves or meets: it
rises off and comes down onto a moving part vertically *relative to the part*, and the dwell is at
zero relative speed by construction. The velocity change uses the quintic smoothstep
sigma(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5 (sigma', sigma'' zero at both ends), so position, velocity
and acceleration stay continuous; its peaks are |dV| 1.875 / W (acceleration) and |dV| 5.774 / W^2
(jerk) for a window of W s.

Where the arch has to end follows in closed form: the tool must meet the part, P(t0 + T) = P0 +
V_B (t0 + T - t_P). With D(T) = V_A t1 + (V_A + V_B) W / 2 + V_B (T - t2), the arch's end point in
the virtual frame is B' = P(t0) + (V_B - V_A)(t1 + W / 2): only the rise time t1 and the window W
enter. They are known after the arch is planned, which needs B'; rather than iterate, the arch is
planned for a guess of B' and the small residual e (|dV| times the error of the guessed t1 + W / 2)
is added as one more smoothstep displacement inside the window, so the end is exact for any guess.

Tool-point limits: the arch is planned with limits reduced by what the drift and the correction may
use. The drift is horizontal and its acceleration and jerk lie along dV, so against the arch's
horizontal direction u only their component along u adds linearly, the rest as squares
(_directional_cap): r^2 + 2 r |x_drift . u| + |x_drift|^2 <= limit^2 bounds the sum (the triangle
inequality when the drift runs along the arch, Pythagoras when across it). The speed bound uses the
drift's velocity at whichever end (V_A or V_B) runs more along u; the acceleration and jerk the
drift's peaks for the last arch's window, checked again with this arch's own window (a window too
short for its reserve is planned again). Where the correction's share breaks the speed bound, the
summed speed is checked on samples and the arch planned again slower by the excess.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from ..codes import Code
from ..trajectory import PlanningError, SampledPath, Samples, ToolLimits, plan_arch, plan_stop
from .belts import MovingPose

SIGMA_ACCEL = 1.875            # max sigma' of the quintic smoothstep
SIGMA_JERK = 10.0 / math.sqrt(3.0)   # max |sigma''| (5.7735)
SMOOTH_THIRD = 60.0            # max |sigma'''|
SPEED_MARGIN = 2e-3             # of the speed limit, kept below it by the summed bound (sampling, rounding)
ACCEL_MARGIN = 2e-3             # of the acceleration and jerk limits, likewise
SPEED_CHECK_PERIOD = 5e-4       # s between the samples that check the summed speed


def _smoothstep(tau: np.ndarray) -> tuple[np.ndarray, ...]:
    """S, S', S'', S''' of the quintic smoothstep on [0, 1] (0 before, 1 after), and the integral of S
    from 0 to tau (for tau > 1: 0.5 + (tau - 1)).

    Every check evaluates the drift at 1 kHz: each term is computed once, clipping by maximum/minimum
    (np.clip costs more), and only S'' and S''' masked outside (S' is 0 at the clipped ends anyway)."""
    t = np.minimum(np.maximum(tau, 0.0), 1.0)
    t_squared, rest = t * t, 1 - t
    s = t**3 * (10 - 15 * t + 6 * t * t)
    d1 = 30 * t_squared * (rest * rest)
    inside = (tau > 0) & (tau < 1)
    d2 = np.where(inside, 60 * t * rest * (1 - 2 * t), 0.0)
    t_360 = 360 * t  # the same products as 60 - 360 t + 360 t t, each computed once
    d3 = np.where(inside, 60 - t_360 + t_360 * t, 0.0)
    integral = t**4 * (2.5 - 3 * t + t_squared) + np.maximum(tau - 1.0, 0.0)
    return s, d1, d2, d3, integral


class DriftedArch(SampledPath):
    """arch(t) + drift(t) (+ correction), then a dwell moving with the target; see the module doc.

    Offers what the execution needs of a trajectory (duration, evaluate, sample, sample_at, limits,
    time_scaling) and stop_from(): a stop along the path that continues with the target frame after
    the end, so a stop near the end (the tool still moving with a belt) still comes to rest.
    """

    def __init__(self, arch, start: np.ndarray, v_start: np.ndarray, v_end: np.ndarray, correction: np.ndarray,
                 dwell: float, limits: ToolLimits, info: dict):
        self.arch = arch
        self.start_pose = np.asarray(start, dtype=float)
        self.v_start, self.v_end = np.asarray(v_start, float)[:2], np.asarray(v_end, float)[:2]
        self.correction = np.asarray(correction, float)[:2]
        self.t1 = float(arch.info["horizontal_start"])
        self.window = float(arch.info["horizontal_end"]) - self.t1
        self.arrival = float(arch.duration)
        self.dwell = float(dwell)
        self.duration = self.arrival + self.dwell
        self.limits = limits
        self.time_scaling = 1.0
        self.info = dict(info, kind="intercept", arrival=self.arrival, dwell=self.dwell)
        self.segments = [arch]            # the arch's spline knots (MotionChecker checks torques there too)
        self.starts = np.zeros(1)

    def _drift_columns(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The horizontal drift's x and y columns, each (4, N): position, velocity, acceleration, jerk
        at t (unclamped). Per coordinate rather than (4, N, 2): numpy runs an inner loop of 2 elements on a last axis of 2,
        which cost more than every other step of the drift."""
        W, dv = self.window, self.v_end - self.v_start
        tau = (t - self.t1) / W
        s, d1, d2, d3, integral = _smoothstep(tau)
        d1, d2 = d1 / W, d2 / W**2
        # velocity V_A + dV S(tau); position its integral; the correction adds e S(tau). Per order k:
        # base_k + along_k dV + across_k e, summed in that order.
        along, across = np.array([W * integral, s, d1, d2]), np.array([s, d1, d2, d3 / W**3])
        columns = []
        for axis in range(2):
            column = along * dv[axis]
            column[0] += t * self.v_start[axis]
            column[1] += self.v_start[axis]
            column += across * self.correction[axis]
            columns.append(column)
        return columns[0], columns[1]

    def evaluate(self, t: np.ndarray, extend: bool = False) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        if not extend:
            t = np.minimum(np.maximum(t, 0.0), self.duration)
        out = self.arch.evaluate(np.minimum(t, self.arrival))
        after = t > self.arrival
        if after.any():  # the arch rests at its end: only the drift moves on
            out[1:, after, :] = 0.0
        x, y = self._drift_columns(t)
        out[:, :, 0] += x
        out[:, :, 1] += y
        return out

    def stop_from(self, t0: float, gentleness: float = 1.0):
        """Jerk-limited stop along the path from local time t0 (the path continues with the target's
        frame past the end, so the stop always reaches rest)."""
        return plan_stop(_Extended(self, 1.0), t0, gentleness)


class _Extended:
    """A DriftedArch whose path goes on with the target's frame for `extra` s after its end."""

    def __init__(self, base: DriftedArch, extra: float):
        self.base, self.duration = base, base.duration + extra
        self.limits, self.time_scaling = base.limits, base.time_scaling

    def evaluate(self, t):
        return self.base.evaluate(np.clip(np.asarray(t, dtype=float), 0.0, self.duration), extend=True)

    def sample_at(self, t):
        out = self.evaluate(t)
        return Samples(np.asarray(t, dtype=float), out[0], out[1], out[2], out[3])


@dataclass
class InterceptGuess:
    """t1 + W / 2 and W of the last arch: the guesses that make the correction and the reserve small."""

    lead: float = 0.075
    window: float = 0.12


def _directional_cap(limit: float, along: float, magnitude: float) -> float:
    """The largest bound r on an arch's |x| (speed, acceleration or jerk, tool point) such that
    |x_arch + x_drift| <= limit whenever the drift's term has this magnitude and a component `along`
    the arch's horizontal direction: the arch's horizontal part c u has |c| <= r and its vertical
    part is orthogonal to the (horizontal) drift, so |x|^2 <= r^2 + 2 r |along| + magnitude^2.
    along = magnitude is the triangle inequality; along = 0 (a drift across the arch) adds as squares."""
    along = abs(along)
    room = limit * limit - magnitude * magnitude
    if room <= 0:
        return 0.0
    return -along + math.sqrt(along * along + room)


def _drift_share_range(c: float) -> tuple[float, float]:
    """Least and greatest of lambda(tau) = S(tau) + c S'(tau) on [0, 1]: the drift's velocity is
    V_A + lambda dV (c = the lead's error over the window: the correction, along dV). lambda' =
    30 tau (1 - tau) (tau (1 - tau) + 2 c (1 - 2 tau)): besides the ends, its extremes are the roots
    of tau^2 + (4 c - 1) tau - 2 c (within the window)."""
    values = [0.0, 1.0]
    b = 1.0 - 4.0 * c
    root = math.sqrt(b * b + 8.0 * c)  # b^2 + 8 c = 1 + 16 c^2 > 0
    for tau in ((b - root) / 2.0, (b + root) / 2.0):
        if 0.0 < tau < 1.0:
            values.append(tau**3 * (10 - 15 * tau + 6 * tau * tau) + c * 30 * tau * tau * (1 - tau) ** 2)
    return min(values), max(values)


def plan_intercept(start: np.ndarray, v_start: np.ndarray, t0: float, target: MovingPose, dwell: float,
                   lift_height: float, clearance_height: float, limits: ToolLimits,
                   guess: InterceptGuess | None = None) -> DriftedArch:
    """The intercept arch that leaves `start` (moving at v_start, horizontal) at time t0 and meets
    `target` (moving), then dwells `dwell` s moving with it. PlanningError if no arch fits."""
    limits = limits.validate()
    guess = guess or InterceptGuess()
    start = np.asarray(start, dtype=float)
    v_start = np.append(np.asarray(v_start, dtype=float)[:2], 0.0)
    v_end = np.asarray(target.velocity, dtype=float)
    dv = (v_end - v_start)[:2]
    dv_norm = float(np.linalg.norm(dv))
    dv_unit = dv / dv_norm if dv_norm > 0 else np.zeros(2)
    carried = max(float(np.linalg.norm(v_start)), float(np.linalg.norm(v_end)))
    target_now = target.at(t0)
    v_max, a_max, j_max = limits.max_speed, limits.max_acceleration, limits.max_jerk
    lead_guess, window_guess = guess.lead, max(guess.window, 1e-3)
    extra_v = 0.0   # speed taken off after a sampled check found the sum too fast
    for _ in range(5):
        # the arch's end point in the virtual frame, for the guessed lead time
        end = target_now.copy()
        end[:2] += dv * lead_guess
        delta = end[:2] - start[:2]
        distance = float(np.hypot(*delta))
        u = delta / distance if distance > 1e-9 else np.zeros(2)
        cos_drift = float(abs(u @ dv_unit))   # the drift's acceleration and jerk lie along dV
        # The drift's velocity runs from V_A to V_B (the correction adds a little along dV): its
        # component along the arch is largest at one end. The drift's acceleration and jerk follow from
        # the guessed window (checked below with the real one, ~15 % kept for the correction).
        along_v = max(float(u @ v_start[:2]), float(u @ v_end[:2]), 0.0)
        drift_a = 1.15 * dv_norm * SIGMA_ACCEL / window_guess
        drift_j = 1.15 * dv_norm * SIGMA_JERK / window_guess**2
        cap_v = _directional_cap(v_max * (1 - SPEED_MARGIN), along_v, carried) - extra_v
        cap_a = _directional_cap(a_max * (1 - ACCEL_MARGIN), cos_drift * drift_a, drift_a)
        cap_j = _directional_cap(j_max * (1 - ACCEL_MARGIN), cos_drift * drift_j, drift_j)
        if cap_v <= 0.2 * v_max or cap_a <= 0.5 * a_max or cap_j <= 0.5 * j_max:
            raise PlanningError(Code.PLANNING_FAILED, f"belt speeds ({carried:.3g} m/s) leave too little of the "
                                f"tool's limits for an intercept arch")
        reduced = replace(limits, max_speed=cap_v, max_acceleration=cap_a, max_jerk=cap_j)
        arch = plan_arch(start, end, lift_height, clearance_height, reduced)
        t1 = float(arch.info["horizontal_start"])
        window = max(float(arch.info["horizontal_end"]) - t1, 1e-9)
        lead = t1 + window / 2
        correction = dv * (lead - lead_guess)
        # what the drift and the correction (along dV) use, with the real window
        e = float(np.linalg.norm(correction))
        need_a = dv_norm * SIGMA_ACCEL / window + e * SIGMA_JERK / window**2
        need_j = dv_norm * SIGMA_JERK / window**2 + e * SMOOTH_THIRD / window**3
        fits_a = cap_a <= _directional_cap(a_max, cos_drift * need_a, need_a)
        fits_j = cap_j <= _directional_cap(j_max, cos_drift * need_j, need_j)
        if fits_a and fits_j:
            if window <= 1e-9 and (dv_norm > 0 or e > 0):
                raise PlanningError(Code.PLANNING_FAILED, "intercept arch without a horizontal window")
            candidate = DriftedArch(arch, start, v_start, v_end, correction, dwell, limits,
                                    {"start_time": float(t0), "target": target, "lead": lead,
                                     "correction": e, "reserve": (cap_v, cap_a, cap_j)})
            # The speed bound with the correction: the drift's velocity is V_A + lambda dV with lambda =
            # S + c S' (c the lead's error over the window), whose range is barely wider than [0, 1];
            # within 0.1 % of the limit (the sampled check's threshold) it needs no samples. Else the
            # summed speed is checked on samples.
            low, high = _drift_share_range((lead - lead_guess) / window)
            ends = (v_start[:2] + low * dv, v_start[:2] + high * dv)
            along_c = max(float(u @ ends[0]), float(u @ ends[1]), 0.0)
            carried_c = max(float(np.hypot(*ends[0])), float(np.hypot(*ends[1])))
            if cap_v > _directional_cap(v_max * (1 - 1e-3), along_c, carried_c):
                t = np.arange(t1, t1 + window + SPEED_CHECK_PERIOD, SPEED_CHECK_PERIOD)
                speed = float(np.linalg.norm(candidate.evaluate(t)[1, :, :3], axis=1).max())
                if speed > v_max * (1 - 1e-3):  # a margin for the peak between samples
                    extra_v += speed - v_max * (1 - 2e-3)
                    lead_guess, window_guess = lead, window
                    continue
            guess.lead, guess.window = lead, window
            return candidate
        # again from this arch's lead and window (the next correction is small)
        lead_guess, window_guess = lead, window
    raise PlanningError(Code.PLANNING_FAILED, "no intercept arch fits the tool's limits (window too short)")
