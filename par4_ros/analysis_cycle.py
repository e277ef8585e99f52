"""One cycle measured (no ROS): the figures of one Adept cycle from the samples around it.

The streaming analysis (par4_ros.analysis_stream) cuts the bag into windows, each holding one
cycle's plan and measurements with a margin before and after it; `measure_cycle` turns a window into
a CycleReport. Everything here works on the window's arrays only, so a cycle costs the same whether
it is the first of a bag or the ten-thousandth.

Alignment. With playback_time or playback_delay in drive_states ("playback_delay" alignment) every
measured sample at wall time t is compared with the plan at p = t - d(t), d the delay in force then:
exactly per sample from playback_time where recorded; else piecewise constant, held from the
drive_states stream, each step placed at the stall, the largest gap of joint_states between the drive
states before and after it (a growth that no one gap can hold is an incident: unplaced_delay). The
first cycle mark of a run (the trajectory node's estimate of a wall time) goes to the plan's clock the
same way and snaps to the plan's own cycle boundaries (each trajectory's start plus whole planned
durations); each later one starts where its predecessor ended on the plan (plan_clock_mark).
Samples whose plan time was played again later are left out (without_replayed). Without it ("constant" alignment, bags of other software or older ones)
measured and planned are compared at the same instant.

Per cycle: cycle time (planned, and measured: commanded start to the measured tool point's return
within settle_tolerance of the end point), peak tool speed, acceleration (m/s^2 and G) and jerk of
the plan, tracking error max and RMS of the joints (commanded minus measured at the same instant)
and of the tool point (plan against FK of the measured joints), the tracking delay (the time shift
that best aligns measured with planned joints), the overshoot past the end points (along each axis's
direction of approach) and the peak torque per motor of the dynamic model along the plan against the
motor limits (plus the measured effort, if recorded).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from typing import Any, Sequence

import numpy as np

STANDARD_GRAVITY = 9.80665
ALIGN_PLAYBACK, ALIGN_CONSTANT = "playback_delay", "constant"
RESIDUAL_LEAD = 0.020  # s: how far ahead of the plan measured samples may seem once the delay is out
DELAY_PLACEMENT = 0.002  # s a growth of the delay may exceed the pause that places it (two SYNCs at 1 kHz)


class AnalysisError(ValueError):
    """The bag cannot be analysed: missing topics, inconsistent data. Says which."""


@dataclass(frozen=True)
class AnalysisSettings:
    settle_tolerance: float = 0.5e-3   # m: the measured tool point has arrived within this distance
    approach_distance: float = 0.030   # m: the last stretch before an end point checked for overshoot
    max_delay: float = 0.250           # s: tracking delays searched in [0, max_delay]
    max_gap_fraction: float = 0.25     # a cycle whose plan or measurements miss more of it in one gap
                                       # than this fraction of its planned time is cut off

    def __post_init__(self) -> None:
        for name in ("settle_tolerance", "approach_distance", "max_delay", "max_gap_fraction"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise AnalysisError(f"{name} must be a positive number, got {value!r}")


@dataclass
class CycleMark:
    index: int
    start: float                  # s
    end: float                    # s
    planned_duration: float       # s


@dataclass
class Window:
    """One cycle and the samples around it (all times in s; plan arrays on the plan's clock)."""
    run: int
    mark: CycleMark                  # the trajectory node's marks (wall-time estimates)
    horizon: float                   # wall time until which the arrival at the end point is searched
    plan_t: np.ndarray               # (N,)
    plan_q: np.ndarray               # (N, 4)
    plan_X: np.ndarray               # (N, 4)
    plan_Xd: np.ndarray
    plan_Xdd: np.ndarray
    plan_torques: np.ndarray         # (N, 4)
    pieces: list[tuple[float, float]]  # (start, end) of each trajectory message around the cycle
    meas_t: np.ndarray               # (M,) wall (the measurement's stamp)
    meas_q: np.ndarray               # (M, 4)
    meas_X: np.ndarray               # (M, 4) FK of meas_q
    meas_effort: np.ndarray | None   # (M, 4)
    playback: "DelaySteps | None" = None      # per sample, from playback_time
    drive_t: np.ndarray | None = None         # drive_states stamps
    drive_following: np.ndarray | None = None
    drive_delay: np.ndarray | None = None     # None: the bag's DriveState has no playback_delay
    reported: dict[str, float] = field(default_factory=dict)   # the trajectory node's cycle_metrics


@dataclass
class CycleReport:
    index: int
    start: float                    # s, since the first cycle's start (plan clock when aligned)
    planned_cycle_time: float       # s
    cycle_time: float               # s, measured on the plan's clock: what the robot did (NaN: never settled)
    wall_cycle_time: float          # s, the same on the wall clock, the bridge's pauses included
    playback_delay_added: float     # s, the bridge's pauses during the cycle (NaN: not recorded)
    peak_speed: float               # m/s of the tool point, plan
    peak_acceleration: float        # m/s^2, plan
    peak_acceleration_g: float      # in units of standard gravity
    peak_jerk: float                # m/s^3, plan
    peak_speed_measured: float      # m/s, from the measured joints (differentiated)
    max_joint_tracking_error: float  # rad, commanded minus measured, max over joints and samples
    rms_joint_tracking_error: float  # rad
    max_tool_tracking_error: float   # m, |plan - FK(measured)| of the tool point
    rms_tool_tracking_error: float   # m
    tracking_delay: float           # s, shift that best aligns measured with planned joints (after the
                                    # playback delay is taken out: the servos' own lag)
    overshoot: float                # m, largest excursion past an end point along its approach direction
    overshoot_axis: str             # x, y or z: the main axis of that approach ('' if none)
    max_following_error: float      # rad, max |following_error| of the drives (NaN: no drive_states)
    peak_torques: list[float]       # N m per motor, dynamic model along the plan
    torque_limits: list[float]      # N m per motor
    torque_ratio: float             # max over motors of peak / limit
    peak_measured_torques: list[float]  # N m per motor from joint_states effort (NaN if absent)
    reported_cycle_time: float      # s, the trajectory node's own figure (NaN if not recorded)
    run: int = 0                    # run of the bag (RUN_START events; 0 = the first one recorded)
    time: float = math.nan          # s, absolute start on the plan's clock (ROS time)
    alignment: str = ALIGN_CONSTANT

    def row(self) -> dict[str, Any]:
        """Flat mapping for CSV: the per-motor lists become columns _0.._3."""
        flat: dict[str, Any] = {"run": self.run}
        for key in _REPORT_FIELDS:
            if key == "run":
                continue
            value = getattr(self, key)
            if isinstance(value, list):
                for motor, item in enumerate(value):
                    flat[f"{key}_{motor}"] = item
            else:
                flat[key] = value
        return flat


_REPORT_FIELDS = tuple(f.name for f in fields(CycleReport))


# ---------------------------------------------------------------------------------------------
# Helpers
def _derivative(values: np.ndarray, t: np.ndarray) -> np.ndarray:
    """np.gradient(values, t, axis=0) (the same formulas, so the same numbers) without its overhead:
    second-order central differences inside, one-sided at both ends."""
    if t.size < 3:
        return np.zeros_like(values)
    f = values if values.ndim == 2 else values[:, None]
    dx = np.diff(t)
    out = np.empty_like(f, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        if (dx == dx[0]).all():
            step = dx[0]
            out[1:-1] = (f[2:] - f[:-2]) / (2.0 * step)
            out[0] = (f[1] - f[0]) / step
            out[-1] = (f[-1] - f[-2]) / step
        else:
            dx1, dx2 = dx[:-1, None], dx[1:, None]
            a = -dx2 / (dx1 * (dx1 + dx2))
            b = (dx2 - dx1) / (dx1 * dx2)
            c = dx1 / (dx2 * (dx1 + dx2))
            out[1:-1] = a * f[:-2] + b * f[1:-1] + c * f[2:]
            out[0] = (f[1] - f[0]) / dx[0]
            out[-1] = (f[-1] - f[-2]) / dx[-1]
    return out if values.ndim == 2 else out[:, 0]


def _norms(rows: np.ndarray) -> np.ndarray:
    """np.linalg.norm(rows, axis=1) of a real (n, k) array: numpy's own sum of squares, without the
    checks and dispatch that cost more than the arithmetic on one cycle's rows."""
    return np.sqrt(np.add.reduce(rows * rows, axis=1))


def _nanmax(values: np.ndarray, axis=None):
    """np.nanmax (numpy's own reduction for arrays: fmax ignores NaN) without its wrapper's cost;
    NaN where every value is NaN, as np.nanmax gives (without its warning)."""
    return np.fmax.reduce(values, axis=axis)


def _rms(values: np.ndarray) -> float:
    """sqrt(np.nanmean(values ** 2)): the same sum (numpy's, over the whole array) and count."""
    squared = values ** 2
    if np.isnan(squared).any():
        return float(np.sqrt(np.nanmean(squared)))
    return float(np.sqrt(np.add.reduce(squared, axis=None) / squared.size))


def _interp(t_new: np.ndarray, t: np.ndarray, values: np.ndarray) -> np.ndarray:
    """np.interp of each column of values (NaN outside t), columns last."""
    out = np.empty(np.shape(t_new) + (values.shape[1],))
    for k in range(values.shape[1]):
        out[..., k] = np.interp(t_new, t, values[:, k], left=np.nan, right=np.nan)
    return out


def _clip(values, low, high):
    """np.clip(values, low, high): numpy's own minimum(maximum(...)), without the cost of its checks."""
    return np.minimum(np.maximum(values, low), high)


def tracking_delay(t_meas, q_meas, t_plan, q_plan, max_delay, min_delay=0.0) -> float:
    """Shift tau in [min_delay, max_delay] minimising the mean square of q_meas(t) - q_plan(t - tau).

    A 4 ms grid over the whole range, a 0.5 ms grid around its best, a 0.05 ms grid around that
    (each grid in one vectorised interpolation), then a parabola through the three best points."""
    if t_meas.size < 3:
        return math.nan

    def costs(shifts):
        error = _interp(t_meas[None, :] - shifts[:, None], t_plan, q_plan) - q_meas[None, :, :]
        with np.errstate(invalid="ignore", over="ignore"):
            squared = error ** 2
            finite = np.isfinite(squared)
            if finite.all():   # the usual case (t_meas has samples): the same sums without the masking
                return squared.sum(axis=(1, 2)) / squared[0].size
            counts = finite.sum(axis=(1, 2))
            values = np.where(finite, squared, 0.0).sum(axis=(1, 2)) / np.maximum(counts, 1)
        return np.where(counts > 0, values, np.inf)

    coarse = np.arange(min_delay, max_delay + 2e-3, 4e-3)
    coarse_costs = costs(_clip(coarse, min_delay, max_delay))
    if not np.isfinite(coarse_costs).any():
        return math.nan
    centre = coarse[int(np.argmin(coarse_costs))]
    middle = _clip(np.arange(centre - 4e-3, centre + 4.25e-3, 0.5e-3), min_delay, max_delay)
    centre = middle[int(np.argmin(costs(middle)))]
    step = 0.05e-3
    fine = _clip(np.arange(centre - 0.5e-3, centre + 0.5e-3 + step / 2, step), min_delay, max_delay)
    fine_costs = costs(fine)
    best = int(np.argmin(fine_costs))
    if 0 < best < fine.size - 1 and fine[best - 1] < fine[best] < fine[best + 1]:
        c0, c1, c2 = fine_costs[best - 1:best + 2]
        curvature = c0 - 2 * c1 + c2
        if curvature > 0:
            return float(fine[best] + 0.5 * step * (c0 - c2) / curvature)
    return float(fine[best])


# ---------------------------------------------------------------------------------------------
# Playback delay: the plan's clock against the wall clock
@dataclass
class DelaySteps:
    """Piecewise constant playback delay: value[i] holds from time[i] (s, wall) to time[i + 1]."""
    time: np.ndarray
    value: np.ndarray

    def at(self, t) -> np.ndarray:
        index = np.searchsorted(self.time, np.asarray(t, dtype=float), side="right") - 1
        return self.value[_clip(index, 0, self.value.size - 1)]


def delay_steps(drive_t: np.ndarray, drive_delay: np.ndarray, joint_times: np.ndarray) -> DelaySteps:
    """The drive_states' playback_delay as steps, each placed where the pause happened.

    Drive states come less often than joint states, so a change is only known to lie between the
    last drive state with the old value and the first with the new one. The bridge's clock pauses
    while the process stalls, which leaves the largest gap in the joint_states stamps in that
    interval: the new value holds from the first sample after the gap."""
    t, d = drive_t, drive_delay
    change = np.flatnonzero(np.diff(d) != 0) + 1
    times, values = [t[0]], [d[0]]
    for index in change:
        before, after = t[index - 1], t[index]
        lo, hi = np.searchsorted(joint_times, [before, after], side="right")
        grid = np.concatenate(([before], joint_times[lo:hi], [after]))
        gaps = np.diff(grid)
        when = grid[int(np.argmax(gaps)) + 1] if gaps.size and gaps.max() > 0 else after
        if when <= times[-1]:
            values[-1] = d[index]   # two changes within one interval: keep the later value
            continue
        times.append(when)
        values.append(d[index])
    return DelaySteps(np.asarray(times, dtype=float), np.asarray(values, dtype=float))


def snap_to_plan(estimate: float, pieces: Sequence[tuple[float, float]], period: float) -> float:
    """The plan's own cycle boundary (a trajectory's start plus whole periods) nearest to a mark
    mapped onto the plan's clock, if one lies within a quarter period; else the estimate."""
    if not pieces or not (period > 0):
        return estimate
    best, distance = estimate, 0.25 * period
    for start, end in pieces:
        count = int(math.floor((end - start) / period + 1e-6))
        j = min(max(round((estimate - start) / period), 0), count)
        candidate = start + j * period
        if abs(candidate - estimate) <= distance:
            best, distance = candidate, abs(candidate - estimate)
    return best


def plan_clock_mark(mark: CycleMark, steps: DelaySteps | None, pieces,
                    follows: CycleMark | None = None) -> CycleMark:
    """The mark on the plan's clock (the delay in force taken out, snapped to the plan).

    follows: the previous cycle of the run on the plan's clock, if this one is its successor (the
    next index, starting at the instant it ended: the trajectory node stamps both events alike). A
    run's cycles follow each other without a pause on the plan, so this one starts where that one
    ended. That holds whatever the stamps: they are the node's estimates of the wall time (the plan
    time plus the delay it last heard of), seconds off while a starved bridge plays slower and slower
    and the node, starved too, hears of it late; the delay in force at such a stamp belongs to
    another part of the plan."""
    if steps is None:
        return mark
    period = mark.planned_duration
    if follows is not None:
        start = follows.end
    else:
        start = snap_to_plan(mark.start - float(steps.at(mark.start)), pieces, period)
    if follows is not None or abs((mark.end - mark.start) - period) <= 1e-6:
        end = snap_to_plan(start + period, pieces, period)   # no pause between the stamps: a whole period
    else:
        end = snap_to_plan(mark.end - float(steps.at(mark.end)), pieces, period)
    if end <= start:
        end = start + period
    return CycleMark(mark.index, start, end, period)


def _wall_time(plan_time: float, p_meas: np.ndarray, d_meas: np.ndarray) -> float:
    """Wall time at which plan_time was played: plan_time + the delay in force when it was."""
    later = int(np.searchsorted(p_meas, plan_time, side="left"))
    return plan_time + (float(d_meas[later]) if later < p_meas.size else float(d_meas[-1]))


def alignment_of(window: Window) -> tuple[str, DelaySteps | None]:
    """How the window's measured samples go onto the plan's clock."""
    t = window.meas_t
    steps = window.playback
    if steps is not None and steps.time.size >= 2 and steps.time[0] <= t[-1] and steps.time[-1] >= t[0]:
        return ALIGN_PLAYBACK, steps
    if window.drive_t is not None and window.drive_delay is not None and window.drive_t.size:
        return ALIGN_PLAYBACK, delay_steps(window.drive_t, window.drive_delay, t)
    return ALIGN_CONSTANT, None


def unplaced_delay(window: Window, steps: DelaySteps | None, mark: CycleMark, p: np.ndarray) -> str:
    """Why the drive_states' playback delay cannot be placed sample by sample in the cycle ('' if it can).

    Without playback_time the delay is known only at each drive state, and a growth between two of
    them is placed at the pause it caused (delay_steps): the longest gap of joint_states between
    them. A growth longer than that gap was not one pause (a playback running slow for a stretch, a
    late start while the bridge published on): where in between it happened is not recorded, and
    figures from a guess would be wrong by the speed times the error. p: the samples' plan times."""
    if steps is None or steps is window.playback or window.drive_t is None or window.drive_delay is None:
        return ""
    inside = window.meas_t[(p >= mark.start) & (p <= mark.end)]
    if inside.size < 2:
        return ""
    t, d = window.drive_t, window.drive_delay
    for i in (np.flatnonzero(np.diff(d) > 0) + 1).tolist():
        if t[i] < inside[0] or t[i - 1] > inside[-1]:
            continue
        grown, gap = float(d[i] - d[i - 1]), largest_gap(window.meas_t, t[i - 1], t[i])
        if grown > gap + DELAY_PLACEMENT:
            return (f"the playback delay grew by {grown * 1e3:.1f} ms between drive_states {t[i] - t[i - 1]:.3f} s "
                    f"apart, more than the longest pause of joint_states there ({gap * 1e3:.1f} ms), and no "
                    "playback_time was recorded: the samples cannot be put on the plan's clock")
    return ""


def without_replayed(window: Window, steps: DelaySteps | None) -> Window:
    """The window without the samples whose plan time the bridge played again later.

    A plan clock that goes back means the bridge re-timed the stream: a trajectory that reached it
    late is played from its start, the delay grown by the wait, while the samples published during
    the wait (the robot holding, the clock run on with the old delay) claimed those plan times. What
    the robot did along the plan is the later playback."""
    if steps is None or window.meas_t.size < 2:
        return window
    p = window.meas_t - steps.at(window.meas_t)
    later = np.append(np.minimum.accumulate(p[::-1])[::-1][1:], np.inf)
    keep = p < later
    if keep.all():
        return window
    effort = window.meas_effort[keep] if window.meas_effort is not None else None
    return replace(window, meas_t=window.meas_t[keep], meas_q=window.meas_q[keep], meas_X=window.meas_X[keep],
                   meas_effort=effort)


# ---------------------------------------------------------------------------------------------
# Arrival and overshoot at end points
def _approach(t_plan, X_plan, end_time, settings) -> tuple[np.ndarray, float, float, np.ndarray]:
    """End point, start of the approach stretch, time the plan leaves again, unit approach direction.

    The direction is that of the plan's motion on arrival: from its last point still a settle
    tolerance away to the end point (a straight final approach, even if the path curves before)."""
    end = np.array([np.interp(end_time, t_plan, X_plan[:, k]) for k in range(3)])
    distance = _norms(X_plan[:, :3] - end)
    until = t_plan <= end_time
    away = distance > settings.approach_distance
    before = np.flatnonzero(until & away)
    after = np.flatnonzero((t_plan > end_time) & away)
    begin = t_plan[before[-1]] if before.size else t_plan[0]
    leave = t_plan[after[0]] if after.size else t_plan[-1]
    near = np.flatnonzero(until & (t_plan >= begin) & (distance >= settings.settle_tolerance))
    if not near.size:
        return end, begin, leave, np.zeros(3)
    approach = end - X_plan[near[-1], :3]
    return end, begin, leave, approach / np.linalg.norm(approach)


def _overshoot(t_plan, X_plan, t_meas, X_meas, end_time, delay, settings) -> tuple[float, str]:
    """Largest excursion of the measured tool point past the plan's end point at end_time, along
    the direction the plan approached it (the distance beyond the plane through the end point
    normal to that direction), from the start of the approach until the plan has left again."""
    if not np.isfinite(delay):
        delay = 0.0
    end, begin, leave, direction = _approach(t_plan, X_plan, end_time, settings)
    window = (t_meas >= begin) & (t_meas <= leave + delay + 0.02)
    if not window.any() or not direction.any():
        return 0.0, ""
    past = (X_meas[window, :3] - end) @ direction
    past = past[np.isfinite(past)]
    value = float(past.max()) if past.size else 0.0
    return (value, "xyz"[int(np.argmax(np.abs(direction)))]) if value > 0 else (0.0, "")


def _far_end_time(t, X, speed) -> float:
    """Plan time of the cycle's far end point: where the plan comes to rest (its slowest instant)
    among the points at least half as far from the cycle's start as the farthest one. (The farthest
    point itself is not it: a path that rises, crosses and comes down is farthest from its start
    while still above the place point.)"""
    distance = _norms(X - X[0])
    far = np.flatnonzero(distance >= 0.5 * _nanmax(distance))
    slow = np.where(np.isfinite(speed[far]), speed[far], np.inf)
    return float(t[far[int(np.argmin(slow))]])


def _arrival(mark, plan_t, plan_X, p_meas, X_meas, far_time, horizon, residual_delay, settings) -> int | None:
    """Index of the measured sample at which the tool point arrived at the cycle's end point.

    Arrived = within settle_tolerance, for good: the start of the last stay inside the tolerance
    that begins before the measured departure (the plan leaving the tolerance again, plus the servo
    lag); an overshoot out of the tolerance and back counts from the re-entry. Searched after the
    plan's far end point, before the horizon (halfway through the next cycle)."""
    end_point = np.array([np.interp(mark.end, plan_t, plan_X[:, k]) for k in range(3)])
    search = np.flatnonzero((p_meas > far_time) & (p_meas <= horizon))
    if not search.size:
        return None
    inside = _norms(X_meas[search, :3] - end_point) <= settings.settle_tolerance
    entries = np.flatnonzero(inside & ~np.concatenate(([False], inside[:-1])))
    if not entries.size:
        return None
    plan_distance = _norms(plan_X[:, :3] - end_point)
    leaving = np.flatnonzero((plan_t > mark.end) & (plan_distance > settings.settle_tolerance))
    departure = plan_t[leaving[0]] + (residual_delay if np.isfinite(residual_delay) else 0.0) \
        if leaving.size else math.inf
    before = entries[p_meas[search[entries]] <= departure]
    return int(search[before[-1] if before.size else entries[0]])


def largest_gap(t: np.ndarray, start: float, end: float) -> float:
    """Longest stretch of [start, end] without a sample of t (sorted)."""
    lo, hi = np.searchsorted(t, [start, end], side="left")
    inside = t[lo:hi]
    grid = np.concatenate(([start], inside, [end]))
    return float(np.max(np.diff(grid))) if grid.size > 1 else end - start


# ---------------------------------------------------------------------------------------------
@dataclass
class MeasuredCycle:
    """A measured cycle: its report and what its plots need."""
    report: CycleReport
    window: Window
    mark: CycleMark                # on the plan's clock
    p_meas: np.ndarray             # plan time of each measured sample
    d_meas: np.ndarray             # playback delay of each measured sample
    jerk: np.ndarray               # (N,) |jerk| along the plan


def coverage_problem(window: Window, mark: CycleMark, p_meas: np.ndarray, settings: AnalysisSettings,
                     plan_gaps: bool = True):
    """(kind, reason) when the plan or the measurements miss the cycle, else None (plan_gaps: the
    mark is on the plan's clock, so a gap in the plan within it is one)."""
    limit = max(settings.max_gap_fraction * mark.planned_duration, 0.002)
    for what, t, kind_none in (("plan", window.plan_t, "no_plan"), ("joint_states", p_meas, "no_measurements")):
        if what == "plan" and not plan_gaps:
            inside = int(np.count_nonzero((t >= mark.start) & (t <= mark.end))) if t.size else 0
            if inside < 2:
                return kind_none, f"no {what} samples within the cycle"
            continue
        gap = largest_gap(t, mark.start, mark.end) if t.size else mark.end - mark.start
        inside = int(np.count_nonzero((t >= mark.start) & (t <= mark.end))) if t.size else 0
        if inside < 2:
            before = t[t < mark.start]
            if what == "joint_states" and before.size:
                # The bridge's plan clock stopped short of it, or jumped past it (a new stream)
                later = t[t > mark.end]
                went_on = f", then went on at {later.min() - mark.end:.3f} s after its end" if later.size else ""
                return kind_none, (f"never played: the bridge's plan clock got to {mark.start - before.max():.3f} s "
                                   f"before the cycle's start{went_on} (a stop replaced it?)")
            return kind_none, f"no {what} samples within the cycle"
        if gap > limit:
            return "cut_off", f"{what} missing for {gap:.3f} s of the {mark.planned_duration:.3f} s cycle"
    return None


def measure_cycle(window: Window, settings: AnalysisSettings, torque_limits: np.ndarray, kinematics,
                  t0: float, alignment: str, steps: DelaySteps | None, mark: CycleMark) -> MeasuredCycle:
    """The figures of the window's cycle (see the module docstring); the mark on the plan's clock."""
    plan_t, plan_q, plan_X = window.plan_t, window.plan_q, window.plan_X
    t_meas, q_meas, X_meas = window.meas_t, window.meas_q, window.meas_X
    d_meas = steps.at(t_meas) if steps is not None else np.zeros(t_meas.size)
    p_meas = t_meas - d_meas
    speed = _norms(window.plan_Xd[:, :3])
    acceleration = _norms(window.plan_Xdd[:, :3])
    jerk = _norms(_derivative(window.plan_Xdd, plan_t)[:, :3])
    speed_meas = _norms(_derivative(X_meas[:, :3], t_meas))

    in_plan = (plan_t >= mark.start) & (plan_t <= mark.end)
    in_meas = (p_meas >= mark.start) & (p_meas <= mark.end)
    q_plan_at = _interp(p_meas[in_meas], plan_t, plan_q)
    X_plan_at = _interp(p_meas[in_meas], plan_t, plan_X)
    joint_error = q_plan_at - q_meas[in_meas]
    tool_error = _norms(X_plan_at[:, :3] - X_meas[in_meas, :3])
    # After the playback delay is taken out what is left is the servos' lag, plus any error in
    # the published delay: searched both ways (a negative value: measured ahead of the plan).
    delay = tracking_delay(p_meas[in_meas], q_meas[in_meas], plan_t, plan_q, settings.max_delay,
                           -RESIDUAL_LEAD if alignment == ALIGN_PLAYBACK else 0.0)

    # Measured cycle time: from the commanded start to the measured arrival at the end point.
    far_time = _far_end_time(plan_t[in_plan], plan_X[in_plan, :3], speed[in_plan])
    # The search for the arrival goes as far past the end on the plan's clock as the marks give on theirs.
    horizon = mark.end + (window.horizon - window.mark.end) if steps is not None else window.horizon
    arrived = _arrival(mark, plan_t, plan_X, p_meas, X_meas, far_time, horizon, delay, settings)
    cycle_time = float(p_meas[arrived] - mark.start) if arrived is not None else math.nan
    wall_start = _wall_time(mark.start, p_meas, d_meas)
    wall_end = _wall_time(mark.end, p_meas, d_meas)
    wall_cycle_time = float(t_meas[arrived] - wall_start) if arrived is not None else math.nan
    delay_added = (wall_end - wall_start) - (mark.end - mark.start) if alignment == ALIGN_PLAYBACK else math.nan
    max_following = math.nan
    if window.drive_t is not None and window.drive_following is not None:
        in_drives = (window.drive_t >= wall_start) & (window.drive_t <= wall_end)
        errors = np.abs(window.drive_following[in_drives])
        if np.isfinite(errors).any():
            max_following = float(_nanmax(errors))

    overshoots = [_overshoot(plan_t, plan_X, p_meas, X_meas, when, delay, settings)
                  for when in (far_time, mark.end)]
    overshoot, axis = max(overshoots, key=lambda item: item[0])
    torques = window.plan_torques[in_plan]
    peak_torques = _nanmax(np.abs(torques), axis=0) if np.isfinite(torques).any() else np.full(4, np.nan)
    effort = window.meas_effort
    if effort is not None and np.isfinite(effort[in_meas]).any():
        peak_measured = _nanmax(np.abs(effort[in_meas]), axis=0)
    else:
        peak_measured = np.full(4, np.nan)
    peak_acc = float(_nanmax(acceleration[in_plan]))
    with np.errstate(invalid="ignore"):
        ratio = float(_nanmax(peak_torques / torque_limits)) if np.isfinite(peak_torques).any() else math.nan
    report = CycleReport(
        index=mark.index, start=mark.start - t0, planned_cycle_time=mark.planned_duration,
        cycle_time=cycle_time, wall_cycle_time=wall_cycle_time, playback_delay_added=float(delay_added),
        peak_speed=float(_nanmax(speed[in_plan])), peak_acceleration=peak_acc,
        peak_acceleration_g=peak_acc / STANDARD_GRAVITY, peak_jerk=float(_nanmax(jerk[in_plan])),
        peak_speed_measured=float(_nanmax(speed_meas[in_meas])),
        max_joint_tracking_error=float(_nanmax(np.abs(joint_error))),
        rms_joint_tracking_error=_rms(joint_error),
        max_tool_tracking_error=float(_nanmax(tool_error)),
        rms_tool_tracking_error=_rms(tool_error),
        tracking_delay=delay, overshoot=overshoot, overshoot_axis=axis, max_following_error=max_following,
        peak_torques=[float(v) for v in peak_torques], torque_limits=[float(v) for v in torque_limits],
        torque_ratio=ratio, peak_measured_torques=[float(v) for v in peak_measured],
        reported_cycle_time=float(window.reported.get("cycle_time", math.nan)),
        run=window.run, time=mark.start, alignment=alignment)
    return MeasuredCycle(report, window, mark, p_meas, d_meas, jerk)


__all__ = ["ALIGN_CONSTANT", "ALIGN_PLAYBACK", "AnalysisError", "AnalysisSettings", "CycleMark", "CycleReport",
           "DelaySteps", "MeasuredCycle", "STANDARD_GRAVITY", "Window", "alignment_of", "coverage_problem",
           "delay_steps", "largest_gap", "measure_cycle", "plan_clock_mark", "snap_to_plan", "tracking_delay",
           "unplaced_delay", "without_replayed"]
