"""Cycle analysis of a recorded run (no ROS): a bag read once, in time order, cycle by cycle.

`analyze_stream(bag)` reads the bag's messages in receive-time order, cuts them into runs and cycles
(par4_ros.analysis_stream), measures each cycle as soon as the stream has passed it
(par4_ros.analysis_cycle: cycle time, peak speed, acceleration and jerk, tracking error and delay,
overshoot, torques against the limits) and hands every CycleReport and Incident to callbacks as it is
found. Memory holds a few cycles' samples and running sums, not the recording; time is linear in its
length. `analyze_bag(bag)` does the same and keeps every report in the result.

Statistics (`summary`, and one per run in `runs`) cover the measured cycles only; cycles that a
halt, a fault or a cut interrupted, and the stops that ended failed runs, are Incidents.
"""
from __future__ import annotations

import heapq
import math
import pathlib
from array import array
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from .analysis_cycle import (ALIGN_CONSTANT, ALIGN_PLAYBACK, STANDARD_GRAVITY, AnalysisError, AnalysisSettings,
                             CycleMark, CycleReport, DelaySteps, MeasuredCycle, delay_steps)
from .analysis_stream import CycleStream, Incident, RunInfo
from .bag import BagError, BagReader
from .model import Par4Model

PLAN_TOPICS = ("joint_trajectory", "reference_pose")
REQUIRED = ("cycle_events", "joint_states")
TOPICS = ("cycle_events", "joint_states", "joint_trajectory", "reference_pose", "cycle_metrics",
          "drive_states", "playback_time")
SERIES = ("cycle_time", "planned_cycle_time", "wall_cycle_time", "playback_delay_added", "peak_acceleration",
          "max_joint_tracking_error", "max_tool_tracking_error", "rms_tool_tracking_error", "torque_ratio")


def choose_namespace(topic_names: Iterable[str], namespace: str | None) -> tuple[str, dict[str, str]]:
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


# ---------------------------------------------------------------------------------------------
# Statistics, kept as running sums
class _Stat:
    __slots__ = ("n", "total", "squares", "low", "high")

    def __init__(self) -> None:
        self.n, self.total, self.squares, self.low, self.high = 0, 0.0, 0.0, math.inf, -math.inf

    def add(self, value: float) -> None:
        if value is None or not math.isfinite(value):
            return
        self.n += 1
        self.total += value
        self.squares += value * value
        self.low = min(self.low, value)
        self.high = max(self.high, value)

    def mean(self) -> float:
        return self.total / self.n if self.n else math.nan

    def rms_of_rms(self) -> float:
        return math.sqrt(self.squares / self.n) if self.n else math.nan

    def min(self) -> float:
        return self.low if self.n else math.nan

    def max(self) -> float:
        return self.high if self.n else math.nan

    def sum(self) -> float:
        return self.total if self.n else math.nan


class Summary:
    """Running statistics over cycle reports: means of times, worst cases of the rest."""

    FIELDS = ("planned_cycle_time", "cycle_time", "wall_cycle_time", "playback_delay_added", "peak_speed",
              "peak_acceleration", "peak_acceleration_g", "peak_jerk", "max_joint_tracking_error",
              "rms_joint_tracking_error", "max_tool_tracking_error", "rms_tool_tracking_error", "tracking_delay",
              "overshoot", "max_following_error", "torque_ratio")

    def __init__(self) -> None:
        self.cycles = 0
        self.not_settled = 0
        self.over_limit = 0
        self.stats = {name: _Stat() for name in self.FIELDS}
        self.alignments: dict[str, int] = {}
        self.incidents: dict[str, int] = {}

    def add(self, report: CycleReport) -> None:
        self.cycles += 1
        for name, stat in self.stats.items():
            stat.add(getattr(report, name))
        if not math.isfinite(report.cycle_time):
            self.not_settled += 1
        if not report.torque_ratio <= 1.0:
            self.over_limit += 1
        self.alignments[report.alignment] = self.alignments.get(report.alignment, 0) + 1

    def add_incident(self, incident: Incident) -> None:
        self.incidents[incident.kind] = self.incidents.get(incident.kind, 0) + 1

    @property
    def alignment(self) -> str:
        return max(self.alignments.items(), key=lambda item: item[1])[0] if self.alignments else ALIGN_CONSTANT

    def as_dict(self) -> dict[str, Any]:
        s = self.stats
        left_out = sum(count for kind, count in self.incidents.items() if kind != "stop")
        return {
            "cycles": self.cycles,
            "planned_cycle_time_mean": s["planned_cycle_time"].mean(),
            "cycle_time_mean": s["cycle_time"].mean(),
            "cycle_time_min": s["cycle_time"].min(),
            "cycle_time_max": s["cycle_time"].max(),
            "cycles_not_settled": self.not_settled,
            "wall_cycle_time_mean": s["wall_cycle_time"].mean(),
            "wall_cycle_time_max": s["wall_cycle_time"].max(),
            "playback_delay_added_mean": s["playback_delay_added"].mean(),
            "playback_delay_added_total": s["playback_delay_added"].sum(),
            "peak_speed_max": s["peak_speed"].max(),
            "peak_acceleration_max": s["peak_acceleration"].max(),
            "peak_acceleration_g_max": s["peak_acceleration_g"].max(),
            "peak_jerk_max": s["peak_jerk"].max(),
            "max_joint_tracking_error": s["max_joint_tracking_error"].max(),
            "rms_joint_tracking_error": s["rms_joint_tracking_error"].rms_of_rms(),
            "max_tool_tracking_error": s["max_tool_tracking_error"].max(),
            "rms_tool_tracking_error": s["rms_tool_tracking_error"].rms_of_rms(),
            "tracking_delay_mean": s["tracking_delay"].mean(),
            "overshoot_max": s["overshoot"].max(),
            "max_following_error": s["max_following_error"].max(),
            "torque_ratio_max": s["torque_ratio"].max(),
            "torques_within_limits": self.over_limit == 0,
            "alignment": self.alignment,
            "cycles_left_out": left_out,
            "stops": self.incidents.get("stop", 0),
        }


def summarize(reports: Sequence[CycleReport]) -> dict[str, Any]:
    """One line over the given cycles (the same figures as AnalysisResult.summary)."""
    summary = Summary()
    for report in reports:
        summary.add(report)
    return summary.as_dict()


# ---------------------------------------------------------------------------------------------
@dataclass
class PlotSelection:
    """Which cycles keep their samples for plots: the first, the last, the `worst` ones by
    `worst_by` (a CycleReport field; larger is worse) and the chosen (run, index) pairs."""
    worst: int = 2
    worst_by: str = "max_tool_tracking_error"
    cycles: tuple[tuple[int, int], ...] = ()

    def __post_init__(self) -> None:
        if self.worst_by not in CycleReport.__dataclass_fields__ or self.worst_by in ("overshoot_axis", "alignment"):
            raise AnalysisError(f"cannot rank cycles by {self.worst_by!r}: not a numeric cycle figure")
        if self.worst < 0:
            raise AnalysisError("the number of worst cycles to plot must be >= 0")


class _Selector:
    def __init__(self, selection: PlotSelection | None) -> None:
        self.selection = selection
        self.first: MeasuredCycle | None = None
        self.last: MeasuredCycle | None = None
        self.worst: list[tuple[float, int, MeasuredCycle]] = []
        self.chosen: dict[tuple[int, int], MeasuredCycle] = {}
        self.count = 0

    def offer(self, cycle: MeasuredCycle) -> None:
        selection = self.selection
        if selection is None:
            return
        self.count += 1
        if self.first is None:
            self.first = cycle
        self.last = cycle
        key = (cycle.report.run, cycle.report.index)
        if key in selection.cycles:
            self.chosen[key] = cycle
        value = getattr(cycle.report, selection.worst_by)
        if selection.worst and isinstance(value, (int, float)) and math.isfinite(value):
            entry = (float(value), self.count, cycle)
            if len(self.worst) < selection.worst:
                heapq.heappush(self.worst, entry)
            elif entry[0] > self.worst[0][0]:
                heapq.heapreplace(self.worst, entry)

    def traces(self) -> dict[str, MeasuredCycle]:
        out: dict[str, MeasuredCycle] = {}
        if self.first is not None:
            out["first"] = self.first
        if self.last is not None and self.last is not self.first:
            out["last"] = self.last
        for (run, index), cycle in sorted(self.chosen.items()):
            out[f"run{run}_cycle{index}"] = cycle
        for rank, (_, _, cycle) in enumerate(sorted(self.worst, key=lambda e: -e[0]), start=1):
            out[f"worst_{rank}"] = cycle
        unique: dict[str, MeasuredCycle] = {}
        for label, cycle in out.items():   # a cycle that is both first and worst is plotted once
            if all(cycle is not other for other in unique.values()):
                unique[label] = cycle
        return unique


@dataclass
class AnalysisResult:
    cycles: list[CycleReport]            # every measured cycle (empty when not kept)
    summary: dict[str, Any]
    namespace: str
    alignment: str = ALIGN_CONSTANT
    runs: list[dict[str, Any]] = field(default_factory=list)   # per run: its RunInfo and summary
    incidents: list[Incident] = field(default_factory=list)
    traces: dict[str, MeasuredCycle] = field(default_factory=dict)   # selected cycles' samples
    series: dict[str, np.ndarray] = field(default_factory=dict)      # per-cycle figures, in order
    truncated: str | None = None         # where an unfinished bag ended
    t0: float = math.nan                 # s, the bag's first cycle event (report times count from it)
    messages: int = 0                    # messages read
    plan_source: str = "joint_trajectory"  # or reference_pose, when no trajectory was recorded
    peak_buffered_samples: int = 0       # most samples the analysis held at once (bounded by a window)
    storage_files: int = 1               # files of the bag (a split bag: several, read as one recording)


def _topics(bag: BagReader, namespace: str | None) -> tuple[str, dict[str, str]]:
    summaries = bag.topics()
    chosen_ns, topics = choose_namespace([s.name for s in summaries], namespace)
    missing = [rel for rel in REQUIRED if rel not in topics]
    if not any(rel in topics for rel in PLAN_TOPICS):
        missing.append(" or ".join(PLAN_TOPICS))
    if missing:
        present = ", ".join(sorted(s.name for s in summaries)) or "none"
        raise AnalysisError(f"{bag.path}: missing topics {', '.join(missing)} under namespace "
                            f"{chosen_ns} (the bag has: {present})")
    if "joint_trajectory" in topics and "reference_pose" in topics:
        counts = {s.name: s.message_count for s in summaries}
        if counts.get(topics["joint_trajectory"], -1) != 0:
            del topics["reference_pose"]   # the exact plan is there: the poses are not needed
    return chosen_ns, topics


def analyze_stream(path: str | pathlib.Path, namespace: str | None = None, settings: AnalysisSettings | None = None,
                   model: Par4Model | None = None,
                   on_cycle: Callable[[MeasuredCycle], None] | None = None,
                   on_incident: Callable[[Incident], None] | None = None,
                   keep_cycles: bool = False, selection: PlotSelection | None = None) -> AnalysisResult:
    """Analyse a bag in one pass; on_cycle / on_incident see each result as it is found.

    Raises BagError (unreadable bag) or AnalysisError (missing topics, inconsistent data)."""
    from .dynamics import Par4Dynamics
    from .kinematics import Par4Kinematics

    settings = settings or AnalysisSettings()
    model = model or Par4Model.load()
    kinematics = Par4Kinematics(model)
    dynamics = Par4Dynamics.load()
    total = Summary()
    per_run: dict[int, Summary] = {}
    kept: list[CycleReport] = []
    incidents: list[Incident] = []
    selector = _Selector(selection)
    series = {name: array("d") for name in SERIES}
    series_run, series_index = array("l"), array("l")

    def handle(outcome) -> None:
        if isinstance(outcome, Incident):
            total.add_incident(outcome)
            per_run.setdefault(outcome.run, Summary()).add_incident(outcome)
            incidents.append(outcome)
            if on_incident is not None:
                on_incident(outcome)
            return
        report = outcome.report
        total.add(report)
        per_run.setdefault(report.run, Summary()).add(report)
        for name in SERIES:
            series[name].append(float(getattr(report, name)))
        series_run.append(report.run)
        series_index.append(report.index)
        if keep_cycles:
            kept.append(report)
        selector.offer(outcome)
        if on_cycle is not None:
            on_cycle(outcome)

    with BagReader(path) as bag:
        chosen_ns, topics = _topics(bag, namespace)
        stream = CycleStream(topics, model.joint_names, kinematics, dynamics, settings)
        for batch in bag.batches(topics.values()):
            for outcome in stream.feed(batch):
                handle(outcome)
        for outcome in stream.finish(bag.truncated):
            handle(outcome)
        truncated = bag.truncated
        storage_files = len(bag.storage_files)
    runs = []
    for info in stream.runs or [RunInfo(0)]:
        summary = per_run.get(info.index, Summary()).as_dict()
        runs.append({"run": info.index, "start": info.start, "end": info.end, "code": info.code,
                     "message": info.message, "planned_duration": info.planned_duration, **summary})
    summary = total.as_dict()
    summary["runs"] = len(runs)
    arrays = {name: np.frombuffer(values, dtype=float) if len(values) else np.zeros(0)
              for name, values in series.items()}
    arrays["run"] = np.asarray(series_run, dtype=int)
    arrays["index"] = np.asarray(series_index, dtype=int)
    return AnalysisResult(kept, summary, chosen_ns, total.alignment, runs, incidents, selector.traces(), arrays,
                          truncated, stream.t0 if stream.t0 is not None else math.nan, stream.messages,
                          "joint_trajectory" if "joint_trajectory" in topics else "reference_pose",
                          stream.peak_buffered, storage_files)


def analyze_bag(path: str | pathlib.Path, namespace: str | None = None, settings: AnalysisSettings | None = None,
                model: Par4Model | None = None, selection: PlotSelection | None = None) -> AnalysisResult:
    """analyze_stream keeping every cycle's report (result.cycles)."""
    return analyze_stream(path, namespace, settings, model, keep_cycles=True, selection=selection)


__all__ = ["ALIGN_CONSTANT", "ALIGN_PLAYBACK", "AnalysisError", "AnalysisResult", "AnalysisSettings", "BagError",
           "CycleMark", "CycleReport", "DelaySteps", "Incident", "MeasuredCycle", "PlotSelection", "RunInfo",
           "STANDARD_GRAVITY", "Summary", "analyze_bag", "analyze_stream", "choose_namespace", "delay_steps",
           "summarize"]
