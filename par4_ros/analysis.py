"""Cycle analysis of a recorded run (no ROS): split a bag into cycles and measure each one.

Inputs, by topic (relative names, found under any one namespace of the bag):
- cycle_events (par4_msgs/CycleEvent): CYCLE_START / CYCLE_END marks on the trajectory's clock;
- joint_trajectory (trajectory_msgs/JointTrajectory): the plan, q, qd, qdd per point; a later
  trajectory replaces an earlier one from its start on (the bridge's semantics). reference_pose
  (PoseStamped) stands in for it when no trajectory was recorded;
- joint_states (sensor_msgs/JointState): the measured joints (effort = measured torque, if given).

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
TOPICS = ("cycle_events", "joint_states", "joint_trajectory", "reference_pose", "tcp_pose", "cycle_metrics")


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


@dataclass
class Measured:
    t: np.ndarray                 # (M,) s
    q: np.ndarray                 # (M, 4) rad
    effort: np.ndarray | None     # (M, 4) N m, None if not recorded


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
    return RunData(plan, measured, marks, chosen_ns, reported)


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
    return Plan(t, np.concatenate(qs), np.concatenate(qds) if have_qd else None,
                np.concatenate(qdds) if have_qdd else None)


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
    start: float                    # s, since the first cycle's start
    planned_cycle_time: float       # s
    cycle_time: float               # s, measured (NaN: never settled within the tolerance)
    peak_speed: float               # m/s of the tool point, plan
    peak_acceleration: float        # m/s^2, plan
    peak_acceleration_g: float      # in units of standard gravity
    peak_jerk: float                # m/s^3, plan
    peak_speed_measured: float      # m/s, from the measured joints (differentiated)
    max_joint_tracking_error: float  # rad, commanded minus measured, max over joints and samples
    rms_joint_tracking_error: float  # rad
    max_tool_tracking_error: float   # m, |plan - FK(measured)| of the tool point
    rms_tool_tracking_error: float   # m
    tracking_delay: float           # s, shift that best aligns measured with planned joints
    overshoot: float                # m, largest excursion past an end point along its approach
    overshoot_axis: str             # x, y or z ('' if none)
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
    t0: float                       # s, start of the first cycle (plots use t - t0)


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


def _tracking_delay(t_meas, q_meas, t_plan, q_plan, max_delay) -> float:
    """Shift tau in [0, max_delay] minimising the mean square of q_meas(t) - q_plan(t - tau).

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

    coarse = np.arange(0.0, max_delay + 0.5e-3, 1e-3)
    coarse_costs = costs(coarse)
    if not np.isfinite(coarse_costs).any():
        return math.nan
    centre = coarse[int(np.argmin(coarse_costs))]
    step = 0.05e-3
    fine = np.clip(np.arange(centre - 1e-3, centre + 1e-3 + step / 2, step), 0.0, max_delay)
    fine_costs = costs(fine)
    best = int(np.argmin(fine_costs))
    if 0 < best < fine.size - 1 and fine[best - 1] < fine[best] < fine[best + 1]:
        c0, c1, c2 = fine_costs[best - 1:best + 2]
        curvature = c0 - 2 * c1 + c2
        if curvature > 0:
            return float(fine[best] + 0.5 * step * (c0 - c2) / curvature)
    return float(fine[best])


def _overshoot(t_plan, X_plan, t_meas, X_meas, end_time, delay, settings) -> tuple[float, str]:
    """Largest excursion of the measured tool point past the plan's point at end_time, per axis."""
    if not np.isfinite(delay):
        delay = 0.0
    end = np.array([np.interp(end_time, t_plan, X_plan[:, k]) for k in range(3)])
    distance = np.linalg.norm(X_plan[:, :3] - end, axis=1)
    before = np.flatnonzero((t_plan <= end_time) & (distance > settings.approach_distance))
    after = np.flatnonzero((t_plan > end_time) & (distance > settings.approach_distance))
    begin = t_plan[before[-1]] if before.size else t_plan[0]
    leave = t_plan[after[0]] if after.size else t_plan[-1]
    start_point = np.array([np.interp(begin, t_plan, X_plan[:, k]) for k in range(3)])
    approach = end - start_point
    sign = np.where(np.abs(approach) > 1e-5, np.sign(approach), 0.0)
    window = (t_meas >= begin) & (t_meas <= leave + delay + 0.02)
    if not window.any() or not sign.any():
        return 0.0, ""
    past = (X_meas[window, :3] - end) * sign      # > 0: beyond the end point on that axis
    past = np.where(np.isfinite(past), past, -np.inf)
    per_axis = np.max(past, axis=0)
    axis = int(np.argmax(per_axis))
    value = float(per_axis[axis])
    return (value, "xyz"[axis]) if value > 0 else (0.0, "")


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

    X_meas = _forward(kinematics, measured.q, "measured")
    speed_meas = np.linalg.norm(_derivative(X_meas[:, :3], measured.t), axis=1)
    q_plan_at_meas = _interp(measured.t, plan.t, plan.q)
    X_plan_at_meas = _interp(measured.t, plan.t, plan.X)

    t0 = run.cycles[0].start
    reports = []
    for index, mark in enumerate(run.cycles):
        in_plan = (plan.t >= mark.start) & (plan.t <= mark.end)
        in_meas = (measured.t >= mark.start) & (measured.t <= mark.end)
        if in_plan.sum() < 2 or in_meas.sum() < 2:
            raise AnalysisError(f"cycle {mark.index}: no plan or no measured joints between "
                                f"{mark.start - t0:.3f} s and {mark.end - t0:.3f} s")
        joint_error = q_plan_at_meas[in_meas] - measured.q[in_meas]
        tool_error = np.linalg.norm(X_plan_at_meas[in_meas, :3] - X_meas[in_meas, :3], axis=1)
        delay = _tracking_delay(measured.t[in_meas], measured.q[in_meas], plan.t, plan.q, settings.max_delay)

        # Measured cycle time: from the commanded start to the measured return to the end point,
        # searched after the plan's farthest point and before the next cycle's measured departure.
        cycle_plan_X = plan.X[in_plan, :3]
        start_point = cycle_plan_X[0]
        far_time = plan.t[in_plan][int(np.nanargmax(np.linalg.norm(cycle_plan_X - start_point, axis=1)))]
        end_point = np.array([np.interp(mark.end, plan.t, plan.X[:, k]) for k in range(3)])
        horizon = run.cycles[index + 1].end if index + 1 < len(run.cycles) else math.inf
        search = (measured.t > far_time) & (measured.t <= horizon)
        arrived = np.flatnonzero(search & (np.linalg.norm(X_meas[:, :3] - end_point, axis=1)
                                           <= settings.settle_tolerance))
        cycle_time = float(measured.t[arrived[0]] - mark.start) if arrived.size else math.nan

        overshoots = [_overshoot(plan.t, plan.X, measured.t, X_meas, when, delay, settings)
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
            cycle_time=cycle_time,
            peak_speed=float(np.nanmax(speed[in_plan])), peak_acceleration=peak_acc,
            peak_acceleration_g=peak_acc / STANDARD_GRAVITY, peak_jerk=float(np.nanmax(jerk_norm[in_plan])),
            peak_speed_measured=float(np.nanmax(speed_meas[in_meas])),
            max_joint_tracking_error=float(np.nanmax(np.abs(joint_error))),
            rms_joint_tracking_error=float(np.sqrt(np.nanmean(joint_error ** 2))),
            max_tool_tracking_error=float(np.nanmax(tool_error)),
            rms_tool_tracking_error=float(np.sqrt(np.nanmean(tool_error ** 2))),
            tracking_delay=delay, overshoot=overshoot, overshoot_axis=axis,
            peak_torques=[float(v) for v in peak_torques], torque_limits=[float(v) for v in limits],
            torque_ratio=float(np.nanmax(peak_torques / limits)) if np.isfinite(peak_torques).any() else math.nan,
            peak_measured_torques=[float(v) for v in peak_measured],
            reported_cycle_time=float(reported.get("cycle_time", math.nan))))
    return AnalysisResult(reports, summarize(reports), run.namespace, plan, measured, X_meas, torques, limits, t0)


def summarize(reports: Sequence[CycleReport]) -> dict[str, Any]:
    """One line over all cycles: means of times, worst cases of the rest."""
    def values(name):
        return np.array([getattr(r, name) for r in reports], dtype=float)

    def finite_or_nan(function, array):
        array = array[np.isfinite(array)]
        return float(function(array)) if array.size else math.nan

    cycle_times = values("cycle_time")
    return {
        "cycles": len(reports),
        "planned_cycle_time_mean": finite_or_nan(np.mean, values("planned_cycle_time")),
        "cycle_time_mean": finite_or_nan(np.mean, cycle_times),
        "cycle_time_min": finite_or_nan(np.min, cycle_times),
        "cycle_time_max": finite_or_nan(np.max, cycle_times),
        "cycles_not_settled": int(np.sum(~np.isfinite(cycle_times))),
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
        "torque_ratio_max": finite_or_nan(np.max, values("torque_ratio")),
        "torques_within_limits": bool(np.all(values("torque_ratio") <= 1.0)),
    }


def analyze_bag(path: str | pathlib.Path, namespace: str | None = None,
                settings: AnalysisSettings | None = None, model: Par4Model | None = None) -> AnalysisResult:
    """load_run + analyze. Raises BagError or AnalysisError with a message naming the problem."""
    model = model or Par4Model.load()
    return analyze(load_run(path, namespace, model), model=model, settings=settings)


__all__ = ["AnalysisError", "AnalysisResult", "AnalysisSettings", "BagError", "CycleReport", "RunData",
           "analyze", "analyze_bag", "load_run", "summarize"]
