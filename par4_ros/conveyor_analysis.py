"""Conveyor picking from a bag (`par4-conveyor-analyze BAG`): picks per minute, parts missed and why,
the tool's speed relative to the part during each grip dwell and its position error at the pick
(from joint_states through the forward kinematics, against the part's planned motion), the simulated
gripper's own view (gripper_state), and a plot of one pick. No ROS needed (par4_ros.bag)."""
from __future__ import annotations

import argparse
import json
import math
import pathlib
import sys
from dataclasses import dataclass, field

import numpy as np

from .bag import BagError, BagReader
from .kinematics import Par4Kinematics
from .model import Par4Model

PLACED, SKIPPED, PICKED, ABORTED = 0, 1, 2, 3
STATUS_NAMES = {PLACED: "placed", SKIPPED: "skipped", PICKED: "picked, not placed", ABORTED: "aborted"}


@dataclass
class PickFigures:
    part_id: str
    pick_time: float
    place_time: float
    pick_position: np.ndarray
    velocity: np.ndarray
    relative_speed: float = math.nan       # m/s, max during the dwell (measured, finite differences)
    position_error: float = math.nan       # m, max during the dwell (measured)
    samples: int = 0
    # m/s: the slope of tool minus part over the dwell (measured, 3 samples or more; Theil-Sen, the median
    # of the slopes between every two samples): the speed at the dwell's own time scale, which a stamp's
    # jitter (0.5 m/s x 40 us is 5 mm/s over one 4 ms difference) or one late stamp does not reach
    dwell_relative_speed: float = math.nan


@dataclass
class ConveyorReport:
    picks: list = field(default_factory=list)       # PickFigures of placed parts
    statuses: dict = field(default_factory=dict)    # status name -> count
    missed: dict = field(default_factory=dict)      # reason -> count (skipped parts)
    picks_per_minute: float = math.nan
    grips: int = 0
    grips_without_part: int = 0
    gripper_errors: list = field(default_factory=list)  # m, the simulated gripper's measurement
    detections: int = 0
    dwell: float = 0.035

    def lines(self) -> list[str]:
        out = [f"parts decided: {sum(self.statuses.values())} ("
               + ", ".join(f"{n} {name}" for name, n in self.statuses.items()) + f"); {self.detections} detections"]
        out.append(f"picks per minute: {self.picks_per_minute:.1f} (first pick to last release)")
        if self.missed:
            out.append("missed: " + "; ".join(f"{n} {reason}" for reason, n in sorted(self.missed.items())))
        else:
            out.append("missed: none")
        measured = [p for p in self.picks if p.samples >= 2]
        if measured:
            rel = np.array([p.relative_speed for p in measured])
            err = np.array([p.position_error for p in measured])
            out.append(f"relative speed in the grip dwell (joint_states, FK): max {rel.max() * 1e3:.2f} mm/s, "
                       f"mean {rel.mean() * 1e3:.2f} mm/s over {len(measured)} picks")
            slopes = np.array([p.dwell_relative_speed for p in measured if math.isfinite(p.dwell_relative_speed)])
            if slopes.size:
                out.append(f"relative speed over the grip dwell (Theil-Sen slope of tool minus part): max "
                           f"{slopes.max() * 1e3:.2f} mm/s")
            out.append(f"position error at pick (joint_states, FK, against the part as planned): max "
                       f"{err.max() * 1e3:.3f} mm, mean {err.mean() * 1e3:.3f} mm")
        if self.grips:
            errors = np.array(self.gripper_errors)
            out.append(f"gripper (simulated): {self.grips} grips, {self.grips_without_part} without a part under "
                       f"the tool" + (f"; tool to the part's true position at the grip: max {errors.max() * 1e3:.3f} mm"
                                      if errors.size else ""))
        return out


def _t(stamp) -> float:
    return stamp.sec + stamp.nanosec * 1e-9


def _find(names, leaf: str) -> str | None:
    matches = sorted(n for n in names if n == f"/{leaf}" or n.endswith(f"/{leaf}"))
    return matches[0] if matches else None


def analyze(path, model: Par4Model | None = None) -> tuple[ConveyorReport, dict]:
    """The report, and the series a plot needs ({'t', 'X'} of the measured tool)."""
    model = model or Par4Model.load()
    kinematics = Par4Kinematics(model)
    with BagReader(path) as bag:
        names = [s.name for s in bag.topics()]
        wanted = {leaf: _find(names, leaf) for leaf in ("pick_events", "joint_states", "gripper_state",
                                                        "part_detections", "gripper_command")}
        if wanted["pick_events"] is None:
            raise BagError(f"{path}: no pick_events topic (was the pick_place job recorded? the bag has: "
                           f"{', '.join(sorted(names)) or 'none'})")
        data = bag.read([t for t in wanted.values() if t])
    report = ConveyorReport()
    events = [item.message for item in data.get(wanted["pick_events"], [])]
    report.detections = len(data.get(wanted["part_detections"] or "", []))
    commands = [item.message for item in data.get(wanted["gripper_command"] or "", [])]
    grips = [c for c in commands if c.grip]
    if grips:
        report.dwell = float(grips[0].delay)
    for event in events:
        name = STATUS_NAMES.get(int(event.status), str(event.status))
        report.statuses[name] = report.statuses.get(name, 0) + 1
        if int(event.status) == SKIPPED:
            reason = event.reason.split(" (")[0]
            report.missed[reason] = report.missed.get(reason, 0) + 1
        if int(event.status) == PLACED:
            p = event.pick_pose.position
            v = event.part_velocity
            report.picks.append(PickFigures(event.part_id, _t(event.pick_time), _t(event.place_time),
                                            np.array([p.x, p.y, p.z]), np.array([v.x, v.y, v.z])))
    if len(report.picks) > 1:
        span = report.picks[-1].place_time - report.picks[0].pick_time
        report.picks_per_minute = 60.0 * len(report.picks) / span if span > 0 else math.nan
    series = {"t": np.empty(0), "X": np.empty((0, 4))}
    states = data.get(wanted["joint_states"] or "", [])
    if states:
        t = np.array([_t(item.message.header.stamp) for item in states])
        q = []
        for item in states:
            msg = item.message
            index = {n: k for k, n in enumerate(msg.name)}
            q.append([msg.position[index[n]] if n in index else math.nan for n in model.joint_names]
                     if msg.name else list(msg.position[:4]))
        q = np.array(q, dtype=float)
        order = np.argsort(t)
        t, q = t[order], q[order]
        X = np.asarray(kinematics.forward(q).X)
        series = {"t": t, "X": X}
        for pick in report.picks:
            inside = (t >= pick.pick_time) & (t <= pick.pick_time + report.dwell)
            if inside.sum() < 2:
                continue
            tt, XX = t[inside], X[inside, :3]
            expected = pick.pick_position + (tt - pick.pick_time)[:, None] * pick.velocity
            pick.position_error = float(np.max(np.linalg.norm(XX - expected, axis=1)))
            if len(tt) >= 3:
                # Theil-Sen: per axis the median of the slopes between every two samples, so one sample
                # whose stamp is off (a SYNC 0.4 ms late: 0.2 mm at 0.5 m/s) does not move it
                i, j = np.triu_indices(len(tt), 1)
                rel = XX - expected
                slopes = (rel[j] - rel[i]) / (tt[j] - tt[i])[:, None]
                pick.dwell_relative_speed = float(np.linalg.norm(np.median(slopes, axis=0)))
            dt = np.diff(tt)
            ok = dt > 1e-4
            if ok.any():
                velocity = np.diff(XX, axis=0)[ok] / dt[ok, None]
                pick.relative_speed = float(np.max(np.linalg.norm(velocity - pick.velocity, axis=1)))
            pick.samples = int(inside.sum())
    for item in data.get(wanted["gripper_state"] or "", []):
        msg = item.message
        if msg.gripping:
            report.grips += 1
            if not msg.part_id:
                report.grips_without_part += 1
            elif math.isfinite(msg.position_error):
                report.gripper_errors.append(float(msg.position_error))
    return report, series


def plot_pick(report: ConveyorReport, series: dict, out: pathlib.Path) -> pathlib.Path | None:
    """The first measured pick: tool and part along the belt and in height, and their relative speed."""
    picks = [p for p in report.picks if p.samples >= 2]
    if not picks or not len(series["t"]):
        return None
    from .analysis_plots import _pyplot, _save

    plt = _pyplot()
    pick = picks[0]
    t, X = series["t"], series["X"]
    window = (t >= pick.pick_time - 0.15) & (t <= pick.pick_time + report.dwell + 0.15)
    tt, XX = t[window] - pick.pick_time, X[window]
    part = pick.pick_position + tt[:, None] * pick.velocity
    figure, axes = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    axes[0].plot(tt, XX[:, 0] * 1e3, label="tool x (measured)")
    axes[0].plot(tt, part[:, 0] * 1e3, "--", label="part x")
    axes[0].set_ylabel("x, mm")
    axes[1].plot(tt, XX[:, 2] * 1e3, label="tool z (measured)")
    axes[1].axhline(pick.pick_position[2] * 1e3, color="0.5", linestyle="--", label="part z")
    axes[1].set_ylabel("z, mm")
    velocity = np.gradient(XX[:, :3], tt, axis=0) if len(tt) > 2 else np.zeros((len(tt), 3))
    axes[2].plot(tt, np.linalg.norm(velocity - pick.velocity, axis=1) * 1e3, label="|v_tool - v_part|")
    axes[2].set_ylabel("relative speed, mm/s")
    axes[2].set_xlabel(f"s from the pick of {pick.part_id}")
    for axis in axes:
        axis.axvspan(0.0, report.dwell, color="0.9", zorder=0)
    for axis in axes[:2]:
        axis.grid(True, alpha=0.3)
        axis.legend(loc="best")
    out.mkdir(parents=True, exist_ok=True)
    return _save(plt, figure, out / "pick.png")


def conveyor_section(bag, out: pathlib.Path | None, plot: bool = True) -> list[str] | None:
    """par4-analyze's conveyor part: None if the bag holds no pick job (no pick_events), else the
    report's lines; with `out`, conveyor.json (the figures of every pick) and pick.png there."""
    try:
        report, series = analyze(bag)
    except BagError:
        return None
    lines = report.lines()
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        figures = {"statuses": report.statuses, "missed": report.missed, "picks_per_minute": report.picks_per_minute,
                   "grips": report.grips, "grips_without_part": report.grips_without_part,
                   "picks": [{"part_id": p.part_id, "pick_time": p.pick_time, "place_time": p.place_time,
                              "relative_speed": p.relative_speed, "position_error": p.position_error,
                              "dwell_relative_speed": p.dwell_relative_speed, "samples": p.samples}
                             for p in report.picks]}
        (out / "conveyor.json").write_text(json.dumps(figures, indent=2, default=lambda v: None) + "\n")
        if plot:
            path = plot_pick(report, series, out)
            if path is not None:
                lines.append(f"plot pick: {path}")
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="par4-conveyor-analyze", description=__doc__.splitlines()[0])
    parser.add_argument("bag", help="bag directory (cycle_recorder or ros2 bag record)")
    parser.add_argument("--out", default=None, help="directory for pick.png (default: no plot)")
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    try:
        report, series = analyze(args.bag)
    except BagError as error:
        print(f"par4-conveyor-analyze: {error}", file=sys.stderr)
        return 2
    for line in report.lines():
        print(line)
    if args.out:
        path = plot_pick(report, series, pathlib.Path(args.out))
        if path is not None:
            print(f"plot pick: {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
