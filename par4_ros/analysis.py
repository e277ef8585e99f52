"""Cycle analysis of a recorded run (no ROS): split a bag into cycles and measure each one.

Inputs, by topic (relative names, found under any one namespace of the bag):
- cycle_events (par4_msgs/CycleEvent): CYCLE_START / CYCLE_END marks on the trajectory's clock;
- joint_trajectory (trajectory_msgs/JointTrajectory): the plan, q, qd, qdd per point; a later
  trajectory replaces an earlier one from its start on (the bridge's semantics). reference_pose
  (PoseStamped) stands in for it when no trajectory was recorded;
- joint_states (sensor_msgs/JointState): the measured joints (effort = measured torque, if given);
- drive_states (par4_msgs/DriveState, optional): each drive's following_error and the bridge's
  playback_delay (its trajectory clock pauses when the SYNC loop misses periods, so plan time p plays
  at wall time p + playback_delay);
- playback_time (sensor_msgs/TimeReference, optional): for each joint_states stamp (header.stamp), the
  plan-clock time of that measurement (time_ref), published by the bridge with every joint_states.

Alignment. With playback_time or playback_delay in drive_states ("playback_delay" alignment) every
measured sample at wall time t is compared with the plan at p = t - d(t), d the delay in force then:
exactly per sample from playback_time where recorded; else piecewise constant, held from the
drive_states stream, each step placed at the stall, the largest gap of joint_states between the drive
states before and after it. The cycle marks (the trajectory node's estimates of
wall times) go to the plan's clock the same way and snap to the plan's own cycle boundaries (each
trajectory's start plus whole planned durations). Without it ("constant" alignment, bags of other
software or older ones) measured and planned are compared at the same instant, as before.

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
import pathlib
from dataclasses import asdict, dataclass, field
from typing import Any, Iterable, Sequence

import numpy as np

from .bag import BagError, BagReader
from .model import Par4Model

STANDARD_GRAVITY = 9.80665
CYCLE_START, CYCLE_END, RUN_END = 1, 2, 3
PLAN_TOPICS = ("joint_trajectory", "reference_pose")
REQUIRED = ("cycle_events", "joint_states")
TOPICS = ("cycle_events", "joint_states", "joint_trajectory", "reference_pose", "tcp_pose", "cycle_metrics",
          "drive_states", "playback_time")
ALIGN_PLAYBACK, ALIGN_CONSTANT = "playback_delay", "constant"
RESIDUAL_LEAD = 0.020  # s: how far ahead of the plan measured samples may seem once the delay is out


class AnalysisError(ValueError):
    """The bag cannot be analysed: missing topics, no cycles, inconsistent data. Says which."""


# ---------------------------------------------------------------------------------------------
# Data extracted from a bag
@dataclass
class Plan:
    t: np.ndarray                 # (N,) s, absolute (ROS time)
    q: np.ndarray | None          # (N, 4) rad, None if the plan came as poses only
    qd: np.ndarray | None
    qdd: np.ndarray | None
    X: np.ndarray | None = None   # (N, 4) tool pose, filled by the analysis (FK) or from poses
    source: str = "joint_trajectory"
    pieces: list[tuple[float, float]] = field(default_factory=list)  # (start, end) s of each trajectory


@dataclass
class Measured:
    t: np.ndarray                 # (M,) s
    q: np.ndarray                 # (M, 4) rad
    effort: np.ndarray | None     # (M, 4) N m, None if not recorded


@dataclass
class DriveStates:
    t: np.ndarray                 # (K,) s, sorted
    following_error: np.ndarray   # (K,) rad, of whichever drive published
    playback_delay: np.ndarray | None  # (K,) s, None if the bag's DriveState has no such field


@dataclass
class CycleMark:
    index: int
    start: float                  # s
    end: float                    # s
    planned_duration: float       # s


@dataclass
class RunData:
    plan: Plan
    measured: Measured
    cycles: list[CycleMark]
    namespace: str
    reported_metrics: dict[int, dict[str, float]] = field(default_factory=dict)
    drives: DriveStates | None = None
    playback: "DelaySteps | None" = None  # the delay of every measured SYNC, from playback_time


def _stamp(header, fallback_ns: int) -> float:
    sec, nanosec = int(header.stamp.sec), int(header.stamp.nanosec)
    if sec == 0 and nanosec == 0:
        return fallback_ns * 1e-9
    return sec + nanosec * 1e-9


def _duration(value) -> float:
    return int(value.sec) + int(value.nanosec) * 1e-9


def _choose_namespace(topic_names: Iterable[str], namespace: str | None) -> tuple[str, dict[str, str]]:
    """Map relative names (joint_states, ...) to the bag's full names within one namespace."""
    names = set(topic_names)
    if namespace is not None:
        prefix = "/" + namespace.strip("/")
        prefix = "" if prefix == "/" else prefix
        found = {rel: f"{prefix}/{rel}" for rel in TOPICS if f"{prefix}/{rel}" in names}
        return prefix or "/", found
    candidates: dict[str, dict[str, str]] = {}
    for name in names:
        prefix, _, rel = name.rpartition("/")
        if rel in TOPICS:
            candidates.setdefault(prefix, {})[rel] = name
    complete = {prefix: found for prefix, found in candidates.items()
                if all(rel in found for rel in REQUIRED) and any(rel in found for rel in PLAN_TOPICS)}
    if len(complete) > 1:
        listed = ", ".join(sorted(p or "/" for p in complete))
        raise AnalysisError(f"the bag holds several robots ({listed}); choose one with --namespace")
    if complete:
        prefix, found = next(iter(complete.items()))
        return prefix or "/", found
    if not candidates:
        return "/", {}
    prefix, found = max(candidates.items(), key=lambda item: len(item[1]))
    return prefix or "/", found


def _joint_order(names: Sequence[str], joint_names: Sequence[str], topic: str) -> list[int]:
    names = list(names)
    if not names:
        return list(range(len(joint_names)))  # unnamed: take the configured order
    try:
        return [names.index(name) for name in joint_names]
    except ValueError as error:
        raise AnalysisError(f"{topic}: joint names {names} do not include all of {list(joint_names)}") from error


def load_run(path: str | pathlib.Path, namespace: str | None = None, model: Par4Model | None = None) -> RunData:
    """Read what the analysis needs from a bag (MCAP or sqlite3). Raises BagError or AnalysisError."""
    model = model or Par4Model.load()
    joint_names = list(model.joint_names)
    with BagReader(path) as bag:
        summaries = bag.topics()
        chosen_ns, topics = _choose_namespace([s.name for s in summaries], namespace)
        missing = [rel for rel in REQUIRED if rel not in topics]
        if not any(rel in topics for rel in PLAN_TOPICS):
            missing.append(" or ".join(PLAN_TOPICS))
        if missing:
            present = ", ".join(sorted(s.name for s in summaries)) or "none"
            raise AnalysisError(f"{bag.path}: missing topics {', '.join(missing)} under namespace "
                                f"{chosen_ns} (the bag has: {present})")
        data = bag.read(topics.values())

    events = data.get(topics["cycle_events"], [])
    marks = _cycle_marks(events)
    if not marks:
        ends = [e.message for e in events if int(e.message.event) == RUN_END]
        why = (f"; the run ended with code {int(ends[-1].code.val)}: {ends[-1].code.message}"
               if ends and int(ends[-1].code.val) != 1 else "")
        raise AnalysisError(f"{path}: {topics['cycle_events']} holds no complete cycle "
                            f"(no CYCLE_START followed by CYCLE_END){why}")
    measured = _measured(data.get(topics["joint_states"], []), joint_names, topics["joint_states"])
    plan = None
    if "joint_trajectory" in topics and data.get(topics["joint_trajectory"]):
        plan = _plan_from_trajectories(data[topics["joint_trajectory"]], joint_names, topics["joint_trajectory"])
    elif "reference_pose" in topics and data.get(topics["reference_pose"]):
        plan = _plan_from_poses(data[topics["reference_pose"]])
    if plan is None or plan.t.size < 2:
        raise AnalysisError(f"{path}: the plan topics ({', '.join(r for r in PLAN_TOPICS if r in topics)}) "
                            "hold no usable samples")
    reported = {}
    for item in data.get(topics.get("cycle_metrics", ""), []):
        msg = item.message
        reported[int(msg.cycle_index)] = {"cycle_time": float(msg.cycle_time),
                                          "planned_cycle_time": float(msg.planned_cycle_time)}
    drives = _drive_states(data.get(topics.get("drive_states", ""), []))
    playback = _playback_times(data.get(topics.get("playback_time", ""), []))
    return RunData(plan, measured, marks, chosen_ns, reported, drives, playback)


def _playback_times(items) -> "DelaySteps | None":
    """The delay stamp - time_ref of each playback_time message, as steps from its stamp on."""
    rows = sorted((_stamp(item.message.header, item.log_time_ns), _stamp_of(item.message.time_ref))
                  for item in items)
    if len(rows) < 2:
        return None
    array = np.asarray(rows, dtype=float)
    delay = array[:, 0] - array[:, 1]
    if not np.all(np.isfinite(delay)):
        raise AnalysisError("playback_time: non-finite times")
    return DelaySteps(array[:, 0], delay)


def _stamp_of(time_msg) -> float:
    return int(time_msg.sec) + int(time_msg.nanosec) * 1e-9


def _drive_states(items) -> DriveStates | None:
    rows = []
    has_delay = bool(items) and all(hasattr(item.message, "playback_delay") for item in items)
    for order, item in enumerate(items):
        msg = item.message
        delay = float(msg.playback_delay) if has_delay else math.nan
        rows.append((_stamp(msg.header, item.log_time_ns), order, float(msg.following_error), delay))
    if not rows:
        return None
    rows.sort()  # by stamp, then receive order
    array = np.asarray(rows, dtype=float)
    delay = array[:, 3]
    if has_delay and not np.all(np.isfinite(delay)):
        raise AnalysisError("drive_states: playback_delay holds non-finite values")
    return DriveStates(array[:, 0], array[:, 2], delay if has_delay else None)


def _cycle_marks(events) -> list[CycleMark]:
    marks, open_start = [], None
    for item in sorted(events, key=lambda e: _stamp(e.message.header, e.log_time_ns)):
        msg = item.message
        t = _stamp(msg.header, item.log_time_ns)
        if int(msg.event) == CYCLE_START:
            open_start = (int(msg.cycle_index), t, float(msg.planned_duration))
        elif int(msg.event) == CYCLE_END and open_start is not None and int(msg.cycle_index) == open_start[0]:
            index, start, planned = open_start
            if t > start:
                marks.append(CycleMark(index, start, t, planned if planned > 0 else t - start))
            open_start = None
    return marks


def _measured(items, joint_names, topic) -> Measured:
    times, positions, efforts = [], [], []
    for item in items:
        msg = item.message
        order = _joint_order(msg.name, joint_names, topic)
        position = np.asarray(msg.position, dtype=float)
        if position.size <= max(order):
            continue  # a malformed sample: skip it rather than guess
        times.append(_stamp(msg.header, item.log_time_ns))
        positions.append(position[order])
        effort = np.asarray(msg.effort, dtype=float)
        efforts.append(effort[order] if effort.size > max(order) else np.full(len(order), np.nan))
    if len(times) < 2:
        raise AnalysisError(f"{topic}: fewer than 2 usable joint states")
    t = np.asarray(times)
    _, order = np.unique(t, return_index=True)   # sorted, one sample per instant
    effort = np.asarray(efforts)[order]
    return Measured(t[order], np.asarray(positions)[order], effort if np.isfinite(effort).any() else None)


def _plan_from_trajectories(items, joint_names, topic) -> Plan:
    pieces = []
    for item in items:
        msg = item.message
        if not msg.points:
            continue
        order = _joint_order(msg.joint_names, joint_names, topic)
        start = _stamp(msg.header, item.log_time_ns)
        t = np.array([start + _duration(p.time_from_start) for p in msg.points])

        def column(attribute):
            rows = [np.asarray(getattr(p, attribute), dtype=float) for p in msg.points]
            if not all(r.size > max(order) for r in rows):
                return None
            return np.array([r[order] for r in rows])

        q = column("positions")
        if q is None:
            raise AnalysisError(f"{topic}: a trajectory point lacks positions for {list(joint_names)}")
        pieces.append((start, t, q, column("velocities"), column("accelerations")))
    if not pieces:
        raise AnalysisError(f"{topic}: every trajectory is empty")
    pieces.sort(key=lambda piece: piece[0])
    ts, qs, qds, qdds = [], [], [], []
    have_qd = all(p[3] is not None for p in pieces)
    have_qdd = all(p[4] is not None for p in pieces)
    for index, (start, t, q, qd, qdd) in enumerate(pieces):
        # A later trajectory replaces this one from its own start on.
        until = pieces[index + 1][0] if index + 1 < len(pieces) else math.inf
        keep = t < until
        if ts:
            keep &= t > ts[-1][-1]
        ts.append(t[keep])
        qs.append(q[keep])
        if have_qd:
            qds.append(qd[keep])
        if have_qdd:
            qdds.append(qdd[keep])
    t = np.concatenate(ts)
    spans = [(start, float(t_piece[-1])) for start, t_piece, *_ in pieces]
    return Plan(t, np.concatenate(qs), np.concatenate(qds) if have_qd else None,
                np.concatenate(qdds) if have_qdd else None, pieces=spans)


def _plan_from_poses(items) -> Plan:
    rows = []
    for item in items:
        msg = item.message
        o = msg.pose.orientation
        yaw = math.atan2(2.0 * (o.w * o.z + o.x * o.y), 1.0 - 2.0 * (o.y * o.y + o.z * o.z))
        p = msg.pose.position
        rows.append((_stamp(msg.header, item.log_time_ns), p.x, p.y, p.z, yaw))
    rows.sort()
    array = np.asarray(rows, dtype=float)
    _, first = np.unique(array[:, 0], return_index=True)   # one pose per instant (cycles share ends)
    array = array[first]
    X = array[:, 1:].copy()
    X[:, 3] = np.unwrap(X[:, 3])
    return Plan(array[:, 0], None, None, None, X=X, source="reference_pose")


# ---------------------------------------------------------------------------------------------
# Results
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

    def row(self) -> dict[str, Any]:
        """Flat mapping for CSV: the per-motor lists become columns _0.._3."""
        flat: dict[str, Any] = {}
        for key, value in asdict(self).items():
            if isinstance(value, list):
                for motor, item in enumerate(value):
                    flat[f"{key}_{motor}"] = item
            else:
                flat[key] = value
        return flat


@dataclass
class AnalysisResult:
    cycles: list[CycleReport]
    summary: dict[str, Any]
    namespace: str
    plan: Plan
    measured: Measured
    measured_X: np.ndarray          # (M, 4) FK of the measured joints
    plan_torques: np.ndarray        # (N, 4) along the plan
    torque_limits: np.ndarray       # (4,)
    t0: float                       # s, start of the first cycle on the plan's clock (plots use t - t0)
    alignment: str = ALIGN_CONSTANT  # how measured samples were put on the plan's clock
    measured_plan_t: np.ndarray | None = None  # (M,) s, plan time of each measured sample
    measured_delay: np.ndarray | None = None   # (M,) s, playback delay in force at each measured sample


@dataclass(frozen=True)
class AnalysisSettings:
    settle_tolerance: float = 0.5e-3   # m: the measured tool point has arrived within this distance
    approach_distance: float = 0.030   # m: the last stretch before an end point checked for overshoot
    max_delay: float = 0.250           # s: tracking delays searched in [0, max_delay]

    def __post_init__(self) -> None:
        for name in ("settle_tolerance", "approach_distance", "max_delay"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise AnalysisError(f"{name} must be a positive number, got {value!r}")


def _forward(kinematics, q: np.ndarray, what: str) -> np.ndarray:
    result = kinematics.forward(q)
    X = np.array(result.X, dtype=float)
    if not np.isfinite(X).any():
        raise AnalysisError(f"forward kinematics failed for every {what} sample (joint names or "
                            "model mismatch?)")
    return X


def _derivative(values: np.ndarray, t: np.ndarray) -> np.ndarray:
    if t.size < 3:
        return np.zeros_like(values)
    return np.gradient(values, t, axis=0)


def _interp(t_new: np.ndarray, t: np.ndarray, values: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(t_new, t, values[:, k], left=np.nan, right=np.nan)
                     for k in range(values.shape[1])], axis=1)


def _tracking_delay(t_meas, q_meas, t_plan, q_plan, max_delay, min_delay=0.0) -> float:
    """Shift tau in [min_delay, max_delay] minimising the mean square of q_meas(t) - q_plan(t - tau).

    A 1 ms grid over the whole range, a 0.05 ms grid around its best, then a parabola through
    the three best points."""
    if t_meas.size < 3:
        return math.nan

    def costs(shifts):
        values = np.empty(shifts.size)
        for index, tau in enumerate(shifts):
            error = _interp(t_meas - tau, t_plan, q_plan) - q_meas
            values[index] = np.nanmean(error ** 2) if np.isfinite(error).any() else np.inf
        return values

    coarse = np.arange(min_delay, max_delay + 0.5e-3, 1e-3)
    coarse_costs = costs(coarse)
    if not np.isfinite(coarse_costs).any():
        return math.nan
    centre = coarse[int(np.argmin(coarse_costs))]
    step = 0.05e-3
    fine = np.clip(np.arange(centre - 1e-3, centre + 1e-3 + step / 2, step), min_delay, max_delay)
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
        return self.value[np.clip(index, 0, self.value.size - 1)]


def delay_steps(drives: DriveStates, joint_times: np.ndarray) -> DelaySteps:
    """The drive_states' playback_delay as steps, each placed where the pause happened.

    Drive states come less often than joint states, so a change is only known to lie between the
    last drive state with the old value and the first with the new one. The bridge's clock pauses
    while the process stalls, which leaves the largest gap in the joint_states stamps in that
    interval: the new value holds from the first sample after the gap."""
    t, d = drives.t, drives.playback_delay
    change = np.flatnonzero(np.diff(d) != 0) + 1
    times, values = [t[0]], [d[0]]
    for index in change:
        before, after = t[index - 1], t[index]
        inside = joint_times[(joint_times > before) & (joint_times <= after)]
        grid = np.concatenate(([before], inside, [after]))
        gaps = np.diff(grid)
        when = grid[int(np.argmax(gaps)) + 1] if gaps.size and gaps.max() > 0 else after
        if when <= times[-1]:
            values[-1] = d[index]   # two changes within one interval: keep the later value
            continue
        times.append(when)
        values.append(d[index])
    return DelaySteps(np.asarray(times, dtype=float), np.asarray(values, dtype=float))


def _snap_to_plan(estimate: float, plan: Plan, period: float) -> float:
    """The plan's own cycle boundary (a trajectory's start plus whole periods) nearest to a mark
    mapped onto the plan's clock, if one lies within a quarter period; else the estimate."""
    if not plan.pieces or not (period > 0):
        return estimate
    best, distance = estimate, 0.25 * period
    for start, end in plan.pieces:
        count = int(math.floor((end - start) / period + 1e-6))
        j = min(max(round((estimate - start) / period), 0), count)
        candidate = start + j * period
        if abs(candidate - estimate) <= distance:
            best, distance = candidate, abs(candidate - estimate)
    return best


def _plan_clock_marks(marks: Sequence[CycleMark], steps: DelaySteps, plan: Plan) -> list[CycleMark]:
    out = []
    for mark in marks:
        start = _snap_to_plan(mark.start - float(steps.at(mark.start)), plan, mark.planned_duration)
        end = _snap_to_plan(mark.end - float(steps.at(mark.end)), plan, mark.planned_duration)
        if end <= start:
            end = start + mark.planned_duration
        out.append(CycleMark(mark.index, start, end, mark.planned_duration))
    return out


def _wall_time(plan_time: float, p_meas: np.ndarray, d_meas: np.ndarray) -> float:
    """Wall time at which plan_time was played: plan_time + the delay in force when it was."""
    later = np.flatnonzero(p_meas >= plan_time)
    return plan_time + (float(d_meas[later[0]]) if later.size else float(d_meas[-1]))


# ---------------------------------------------------------------------------------------------
# Arrival and overshoot at end points
def _approach(t_plan, X_plan, end_time, settings) -> tuple[np.ndarray, float, float, np.ndarray]:
    """End point, start of the approach stretch, time the plan leaves again, unit approach direction.

    The direction is that of the plan's motion on arrival: from its last point still a settle
    tolerance away to the end point (a straight final approach, even if the path curves before)."""
    end = np.array([np.interp(end_time, t_plan, X_plan[:, k]) for k in range(3)])
    distance = np.linalg.norm(X_plan[:, :3] - end, axis=1)
    before = np.flatnonzero((t_plan <= end_time) & (distance > settings.approach_distance))
    after = np.flatnonzero((t_plan > end_time) & (distance > settings.approach_distance))
    begin = t_plan[before[-1]] if before.size else t_plan[0]
    leave = t_plan[after[0]] if after.size else t_plan[-1]
    near = np.flatnonzero((t_plan <= end_time) & (t_plan >= begin) & (distance >= settings.settle_tolerance))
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
    distance = np.linalg.norm(X - X[0], axis=1)
    far = np.flatnonzero(distance >= 0.5 * np.nanmax(distance))
    slow = np.where(np.isfinite(speed[far]), speed[far], np.inf)
    return float(t[far[int(np.argmin(slow))]])


def _arrival(mark, plan, p_meas, X_meas, far_time, horizon, residual_delay, settings) -> int | None:
    """Index of the measured sample at which the tool point arrived at the cycle's end point.

    Arrived = within settle_tolerance, for good: the start of the last stay inside the tolerance
    that begins before the measured departure (the plan leaving the tolerance again, plus the servo
    lag); an overshoot out of the tolerance and back counts from the re-entry. Searched after the
    plan's farthest point, before the horizon (the next cycle's end)."""
    end_point = np.array([np.interp(mark.end, plan.t, plan.X[:, k]) for k in range(3)])
    search = np.flatnonzero((p_meas > far_time) & (p_meas <= horizon))
    if not search.size:
        return None
    inside = np.linalg.norm(X_meas[search, :3] - end_point, axis=1) <= settings.settle_tolerance
    entries = np.flatnonzero(inside & ~np.concatenate(([False], inside[:-1])))
    if not entries.size:
        return None
    plan_distance = np.linalg.norm(plan.X[:, :3] - end_point, axis=1)
    leaving = np.flatnonzero((plan.t > mark.end) & (plan_distance > settings.settle_tolerance))
    departure = plan.t[leaving[0]] + (residual_delay if np.isfinite(residual_delay) else 0.0) \
        if leaving.size else math.inf
    before = entries[p_meas[search[entries]] <= departure]
    return int(search[before[-1] if before.size else entries[0]])


def analyze(run: RunData, model: Par4Model | None = None, dynamics=None,
            settings: AnalysisSettings | None = None) -> AnalysisResult:
    """Per-cycle figures of a run (see the module docstring)."""
    from .dynamics import Par4Dynamics
    from .kinematics import Par4Kinematics

    settings = settings or AnalysisSettings()
    model = model or Par4Model.load()
    kinematics = Par4Kinematics(model)
    dynamics = dynamics or Par4Dynamics.load()
    plan, measured = run.plan, run.measured

    # The plan's tool state: exact from q, qd, qdd where the trajectory carries them.
    if plan.q is not None:
        plan.X = _forward(kinematics, plan.q, "planned")
        qd = plan.qd if plan.qd is not None else _derivative(plan.q, plan.t)
        qdd = plan.qdd if plan.qdd is not None else _derivative(qd, plan.t)
        with np.errstate(all="ignore"):
            Xd = kinematics.tool_velocities(plan.q, plan.X, qd)
            Xdd = kinematics.tool_accelerations(plan.q, plan.X, qd, qdd)
    else:
        Xd = _derivative(plan.X, plan.t)
        Xdd = _derivative(Xd, plan.t)
        inverse = kinematics.inverse(plan.X)
        plan.q = np.array(inverse.q, dtype=float)
    jerk = _derivative(Xdd, plan.t)
    speed = np.linalg.norm(Xd[:, :3], axis=1)
    acceleration = np.linalg.norm(Xdd[:, :3], axis=1)
    jerk_norm = np.linalg.norm(jerk[:, :3], axis=1)
    with np.errstate(all="ignore"):
        torques = np.array(dynamics.torques(plan.X, Xd, Xdd).total, dtype=float)
    limits = np.asarray(dynamics.torque_limits, dtype=float)

    # Measured samples on the plan's clock.
    drives = run.drives
    if run.playback is not None and run.playback.time[0] <= measured.t[-1] and run.playback.time[-1] >= measured.t[0]:
        alignment = ALIGN_PLAYBACK
        steps = run.playback
        d_meas = steps.at(measured.t)
        marks = _plan_clock_marks(run.cycles, steps, plan)
    elif drives is not None and drives.playback_delay is not None:
        alignment = ALIGN_PLAYBACK
        steps = delay_steps(drives, measured.t)
        d_meas = steps.at(measured.t)
        marks = _plan_clock_marks(run.cycles, steps, plan)
    else:
        alignment = ALIGN_CONSTANT
        d_meas = np.zeros(measured.t.size)
        marks = list(run.cycles)
    p_meas = measured.t - d_meas

    X_meas = _forward(kinematics, measured.q, "measured")
    speed_meas = np.linalg.norm(_derivative(X_meas[:, :3], measured.t), axis=1)
    q_plan_at_meas = _interp(p_meas, plan.t, plan.q)
    X_plan_at_meas = _interp(p_meas, plan.t, plan.X)

    t0 = marks[0].start
    reports = []
    for index, mark in enumerate(marks):
        in_plan = (plan.t >= mark.start) & (plan.t <= mark.end)
        in_meas = (p_meas >= mark.start) & (p_meas <= mark.end)
        if in_plan.sum() < 2 or in_meas.sum() < 2:
            raise AnalysisError(f"cycle {mark.index}: no plan or no measured joints between "
                                f"{mark.start - t0:.3f} s and {mark.end - t0:.3f} s ({alignment} alignment)")
        joint_error = q_plan_at_meas[in_meas] - measured.q[in_meas]
        tool_error = np.linalg.norm(X_plan_at_meas[in_meas, :3] - X_meas[in_meas, :3], axis=1)
        # After the playback delay is taken out what is left is the servos' lag, plus any error in
        # the published delay: searched both ways (a negative value: measured ahead of the plan).
        delay = _tracking_delay(p_meas[in_meas], measured.q[in_meas], plan.t, plan.q, settings.max_delay,
                                -RESIDUAL_LEAD if alignment == ALIGN_PLAYBACK else 0.0)

        # Measured cycle time: from the commanded start to the measured arrival at the end point.
        far_time = _far_end_time(plan.t[in_plan], plan.X[in_plan, :3], speed[in_plan])
        # Searched until halfway through the next cycle, where the tool point is on its way again.
        horizon = marks[index + 1].start + 0.5 * marks[index + 1].planned_duration \
            if index + 1 < len(marks) else math.inf
        arrived = _arrival(mark, plan, p_meas, X_meas, far_time, horizon, delay, settings)
        cycle_time = float(p_meas[arrived] - mark.start) if arrived is not None else math.nan
        wall_start = _wall_time(mark.start, p_meas, d_meas)
        wall_end = _wall_time(mark.end, p_meas, d_meas)
        wall_cycle_time = float(measured.t[arrived] - wall_start) if arrived is not None else math.nan
        delay_added = (wall_end - wall_start) - (mark.end - mark.start) if alignment == ALIGN_PLAYBACK else math.nan
        if drives is not None:
            in_drives = (drives.t >= wall_start) & (drives.t <= wall_end)
            errors = np.abs(drives.following_error[in_drives])
            max_following = float(np.nanmax(errors)) if np.isfinite(errors).any() else math.nan
        else:
            max_following = math.nan

        overshoots = [_overshoot(plan.t, plan.X, p_meas, X_meas, when, delay, settings)
                      for when in (far_time, mark.end)]
        overshoot, axis = max(overshoots, key=lambda item: item[0])
        peak_torques = np.nanmax(np.abs(torques[in_plan]), axis=0) if np.isfinite(torques[in_plan]).any() \
            else np.full(4, np.nan)
        if measured.effort is not None and np.isfinite(measured.effort[in_meas]).any():
            peak_measured = np.nanmax(np.abs(measured.effort[in_meas]), axis=0)
        else:
            peak_measured = np.full(4, np.nan)
        reported = run.reported_metrics.get(mark.index, {})
        peak_acc = float(np.nanmax(acceleration[in_plan]))
        reports.append(CycleReport(
            index=mark.index, start=mark.start - t0, planned_cycle_time=mark.planned_duration,
            cycle_time=cycle_time, wall_cycle_time=wall_cycle_time, playback_delay_added=float(delay_added),
            peak_speed=float(np.nanmax(speed[in_plan])), peak_acceleration=peak_acc,
            peak_acceleration_g=peak_acc / STANDARD_GRAVITY, peak_jerk=float(np.nanmax(jerk_norm[in_plan])),
            peak_speed_measured=float(np.nanmax(speed_meas[in_meas])),
            max_joint_tracking_error=float(np.nanmax(np.abs(joint_error))),
            rms_joint_tracking_error=float(np.sqrt(np.nanmean(joint_error ** 2))),
            max_tool_tracking_error=float(np.nanmax(tool_error)),
            rms_tool_tracking_error=float(np.sqrt(np.nanmean(tool_error ** 2))),
            tracking_delay=delay, overshoot=overshoot, overshoot_axis=axis, max_following_error=max_following,
            peak_torques=[float(v) for v in peak_torques], torque_limits=[float(v) for v in limits],
            torque_ratio=float(np.nanmax(peak_torques / limits)) if np.isfinite(peak_torques).any() else math.nan,
            peak_measured_torques=[float(v) for v in peak_measured],
            reported_cycle_time=float(reported.get("cycle_time", math.nan))))
    summary = summarize(reports)
    summary["alignment"] = alignment
    return AnalysisResult(reports, summary, run.namespace, plan, measured, X_meas, torques, limits, t0,
                          alignment, p_meas, d_meas)


def summarize(reports: Sequence[CycleReport]) -> dict[str, Any]:
    """One line over all cycles: means of times, worst cases of the rest."""
    def values(name):
        return np.array([getattr(r, name) for r in reports], dtype=float)

    def finite_or_nan(function, array):
        array = array[np.isfinite(array)]
        return float(function(array)) if array.size else math.nan

    cycle_times = values("cycle_time")
    wall_times = values("wall_cycle_time")
    return {
        "cycles": len(reports),
        "planned_cycle_time_mean": finite_or_nan(np.mean, values("planned_cycle_time")),
        "cycle_time_mean": finite_or_nan(np.mean, cycle_times),
        "cycle_time_min": finite_or_nan(np.min, cycle_times),
        "cycle_time_max": finite_or_nan(np.max, cycle_times),
        "cycles_not_settled": int(np.sum(~np.isfinite(cycle_times))),
        "wall_cycle_time_mean": finite_or_nan(np.mean, wall_times),
        "wall_cycle_time_max": finite_or_nan(np.max, wall_times),
        "playback_delay_added_mean": finite_or_nan(np.mean, values("playback_delay_added")),
        "playback_delay_added_total": finite_or_nan(np.sum, values("playback_delay_added")),
        "peak_speed_max": finite_or_nan(np.max, values("peak_speed")),
        "peak_acceleration_max": finite_or_nan(np.max, values("peak_acceleration")),
        "peak_acceleration_g_max": finite_or_nan(np.max, values("peak_acceleration_g")),
        "peak_jerk_max": finite_or_nan(np.max, values("peak_jerk")),
        "max_joint_tracking_error": finite_or_nan(np.max, values("max_joint_tracking_error")),
        "rms_joint_tracking_error": finite_or_nan(lambda a: np.sqrt(np.mean(a ** 2)), values("rms_joint_tracking_error")),
        "max_tool_tracking_error": finite_or_nan(np.max, values("max_tool_tracking_error")),
        "rms_tool_tracking_error": finite_or_nan(lambda a: np.sqrt(np.mean(a ** 2)), values("rms_tool_tracking_error")),
        "tracking_delay_mean": finite_or_nan(np.mean, values("tracking_delay")),
        "overshoot_max": finite_or_nan(np.max, values("overshoot")),
        "max_following_error": finite_or_nan(np.max, values("max_following_error")),
        "torque_ratio_max": finite_or_nan(np.max, values("torque_ratio")),
        "torques_within_limits": bool(np.all(values("torque_ratio") <= 1.0)),
        "alignment": ALIGN_CONSTANT,
    }


def analyze_bag(path: str | pathlib.Path, namespace: str | None = None,
                settings: AnalysisSettings | None = None, model: Par4Model | None = None) -> AnalysisResult:
    """load_run + analyze. Raises BagError or AnalysisError with a message naming the problem."""
    model = model or Par4Model.load()
    return analyze(load_run(path, namespace, model), model=model, settings=settings)


__all__ = ["ALIGN_CONSTANT", "ALIGN_PLAYBACK", "AnalysisError", "AnalysisResult", "AnalysisSettings", "BagError",
           "CycleReport", "DelaySteps", "DriveStates", "RunData", "analyze", "analyze_bag", "delay_steps",
           "load_run", "summarize"]
