"""par4-analyze BAG [BAG_B]: per-cycle report of a recorded run, as CSV or JSON, with PNG plots.

One bag: the bag is read once; every cycle's row goes to cycles.csv (or cycles.json) as soon as the
cycle is measured, incidents (interrupted, cut-off, ... cycles, stops) to incidents.csv, one line per
run to runs.csv and the totals to summary.csv; plots for a selection of cycles (first, last, the
worst by --worst-by, any --plot-cycle) and an overview of every cycle's figures. Two bags: each is
analysed into a directory of its own and their figures are put side by side (compare.csv/.json,
compare.png).

Exit codes: 0 analysed (at least one cycle measured), 1 the bag was read but holds no measurable
cycle (the incidents say why), 2 the bag cannot be analysed (missing, corrupt, missing topics) or
bad arguments; the reason goes to stderr in one line, without a traceback.
"""
from __future__ import annotations

import argparse
import collections
import csv
import json
import math
import pathlib
import sys

from .analysis import AnalysisError, AnalysisSettings, PlotSelection, analyze_stream
from .bag import BagError
from .config import ConfigError

COLUMNS = (("run", "run", "{:d}"), ("cycle", "index", "{:d}"), ("planned s", "planned_cycle_time", "{:.4f}"),
           ("measured s", "cycle_time", "{:.4f}"), ("wall s", "wall_cycle_time", "{:.4f}"),
           ("+delay ms", "playback_delay_added", "{:.1f}"), ("v m/s", "peak_speed", "{:.2f}"),
           ("a m/s2", "peak_acceleration", "{:.1f}"), ("a G", "peak_acceleration_g", "{:.2f}"),
           ("jerk m/s3", "peak_jerk", "{:.0f}"), ("err mrad", "max_joint_tracking_error", "{:.2f}"),
           ("tool mm", "max_tool_tracking_error", "{:.2f}"), ("delay ms", "tracking_delay", "{:.1f}"),
           ("oversh mm", "overshoot", "{:.2f}"), ("follow mrad", "max_following_error", "{:.2f}"),
           ("tau/limit", "torque_ratio", "{:.2f}"))
SCALE = {"max_joint_tracking_error": 1e3, "max_tool_tracking_error": 1e3, "tracking_delay": 1e3, "overshoot": 1e3,
         "playback_delay_added": 1e3, "max_following_error": 1e3}
ALIGNMENT_TEXT = {
    "playback_delay": "measured samples on the plan's clock with the bridge's playback delay (per sample from "
                      "playback_time, else from drive_states) (measured s: plan clock; wall s: with the bridge's pauses)",
    "constant": "measured and planned compared at the same instant (no playback_delay in the bag; "
                "wall s = measured s)",
}
# Figures compared side by side: (summary key, label, scale, unit)
COMPARED = (("cycles", "cycles measured", 1, "", "{:.0f}"), ("cycles_left_out", "cycles left out", 1, "", "{:.0f}"),
            ("stops", "stops", 1, "", "{:.0f}"),
            ("planned_cycle_time_mean", "planned cycle time", 1, "s", "{:.4f}"),
            ("cycle_time_mean", "cycle time mean", 1, "s", "{:.4f}"),
            ("cycle_time_min", "cycle time min", 1, "s", "{:.4f}"),
            ("cycle_time_max", "cycle time max", 1, "s", "{:.4f}"),
            ("wall_cycle_time_mean", "wall cycle time mean", 1, "s", "{:.4f}"),
            ("peak_acceleration_max", "peak acceleration", 1, "m/s^2", "{:.1f}"),
            ("max_joint_tracking_error", "joint tracking max", 1e3, "mrad", "{:.3f}"),
            ("rms_joint_tracking_error", "joint tracking rms", 1e3, "mrad", "{:.3f}"),
            ("max_tool_tracking_error", "tool tracking max", 1e3, "mm", "{:.3f}"),
            ("rms_tool_tracking_error", "tool tracking rms", 1e3, "mm", "{:.3f}"),
            ("overshoot_max", "overshoot max", 1e3, "mm", "{:.3f}"),
            ("torque_ratio_max", "torque / limit max", 1, "", "{:.3f}"))
SHOWN_ROWS = 10      # table rows printed at the start and at the end of a long run
SHOWN_INCIDENTS = 20


def _format(value, pattern: str) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "n/a"
    return pattern.format(value)


def _row_text(cycle, widths) -> str:
    cells = []
    for (_, key, pattern), width in zip(COLUMNS, widths):
        value = getattr(cycle, key)
        value = value * SCALE.get(key, 1) if isinstance(value, float) else value
        cells.append(_format(value, pattern).rjust(width))
    return "  ".join(cells)


def summary_text(s: dict) -> str:
    return (
        f"summary: {s['cycles']} cycles, planned {_format(s['planned_cycle_time_mean'], '{:.4f}')} s, "
        f"measured {_format(s['cycle_time_mean'], '{:.4f}')} s mean "
        f"({_format(s['cycle_time_min'], '{:.4f}')}..{_format(s['cycle_time_max'], '{:.4f}')}), "
        f"peak {_format(s['peak_speed_max'], '{:.2f}')} m/s, {_format(s['peak_acceleration_max'], '{:.1f}')} m/s^2 "
        f"({_format(s['peak_acceleration_g_max'], '{:.1f}')} G), tracking max "
        f"{_format(s['max_joint_tracking_error'] * 1e3, '{:.2f}')} mrad / "
        f"{_format(s['max_tool_tracking_error'] * 1e3, '{:.2f}')} mm (rms "
        f"{_format(s['rms_joint_tracking_error'] * 1e3, '{:.2f}')} mrad / "
        f"{_format(s['rms_tool_tracking_error'] * 1e3, '{:.2f}')} mm), delay "
        f"{_format(s['tracking_delay_mean'] * 1e3, '{:.1f}')} ms, overshoot max "
        f"{_format(s['overshoot_max'] * 1e3, '{:.2f}')} mm, torque/limit max "
        f"{_format(s['torque_ratio_max'], '{:.2f}')}")


def incident_text(incident) -> str:
    where = f"run {incident.run} cycle {incident.index}" if incident.index >= 0 else f"run {incident.run}"
    at = _format(incident.start, "{:.3f}")
    extra = f" for {incident.duration:.3f} s" if math.isfinite(incident.duration) else ""
    return f"  {where}: {incident.kind} at {at} s{extra}: {incident.reason}"


def report_text(result, head=(), tail=(), skipped: int = 0) -> str:
    """The printed report: the table (the first and last rows of a long run), incidents, runs, summary."""
    widths = [max(len(title), 8) for title, _, _ in COLUMNS]
    lines = [f"alignment: {result.alignment}: {ALIGNMENT_TEXT.get(result.alignment, '')}"]
    lines += ["  ".join(title.rjust(width) for (title, _, _), width in zip(COLUMNS, widths))]
    lines += [_row_text(cycle, widths) for cycle in head]
    if skipped:
        lines.append(f"  ... {skipped} more cycles (every one in the table file)")
    lines += [_row_text(cycle, widths) for cycle in tail]
    if result.storage_files > 1:
        lines.append(f"split bag: {result.storage_files} files, read as one recording")
    if result.truncated:
        lines.append(f"unfinished bag: {result.truncated}")
    if result.incidents:
        lines.append(f"left out of the statistics: {len(result.incidents)} incidents "
                     f"({', '.join(f'{k} {v}' for k, v in _kinds(result.incidents).items())})")
        lines += [incident_text(incident) for incident in result.incidents[:SHOWN_INCIDENTS]]
        if len(result.incidents) > SHOWN_INCIDENTS:
            lines.append(f"  ... {len(result.incidents) - SHOWN_INCIDENTS} more (incidents table)")
    if len(result.runs) > 1 or any(run["code"] not in ("", "SUCCESS") for run in result.runs):
        lines.append(f"runs: {len(result.runs)}")
        for run in result.runs:
            ended = run["code"] or "no RUN_END recorded"
            lines.append(f"  run {run['run']}: {run['cycles']} cycles measured, {run['cycles_left_out']} left out, "
                         f"cycle time {_format(run['cycle_time_mean'], '{:.4f}')} s mean, tool tracking max "
                         f"{_format(run['max_tool_tracking_error'] * 1e3, '{:.2f}')} mm, ended {ended}"
                         + (f": {run['message']}" if run["message"] else ""))
    s = result.summary
    lines.append(summary_text(s))
    if result.alignment == "playback_delay":
        lines.append(f"wall clock: {_format(s['wall_cycle_time_mean'], '{:.4f}')} s mean per cycle "
                     f"(max {_format(s['wall_cycle_time_max'], '{:.4f}')}), playback delay added "
                     f"{_format(s['playback_delay_added_mean'] * 1e3, '{:.1f}')} ms per cycle "
                     f"({_format(s['playback_delay_added_total'] * 1e3, '{:.1f}')} ms in all), drives' "
                     f"following error max {_format(s['max_following_error'] * 1e3, '{:.2f}')} mrad")
    elif math.isfinite(s["max_following_error"]):
        lines.append(f"drives' following error max {_format(s['max_following_error'] * 1e3, '{:.2f}')} mrad")
    if s["cycles_not_settled"]:
        lines.append(f"warning: {s['cycles_not_settled']} cycles never came within the settle tolerance "
                     "of their end point (measured cycle time n/a)")
    return "\n".join(lines)


def _kinds(incidents) -> dict[str, int]:
    counts: dict[str, int] = {}
    for incident in incidents:
        counts[incident.kind] = counts.get(incident.kind, 0) + 1
    return counts


def _json_safe(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    return value


class TableSink:
    """Writes each cycle's row as it is found (cycles.csv or cycles.json), the rest at the end.

    A row waits for the trajectory node's own cycle time (cycle_metrics, published at the end of each
    goal): until it is in, until a later run's cycle comes (its goal has ended, so its figures have too)
    or until HELD_ROWS rows wait (a goal of more cycles, or a bag without cycle_metrics: written with
    reported_cycle_time NaN, memory bounded)."""

    HELD_ROWS = 10_000

    def __init__(self, out: pathlib.Path, fmt: str) -> None:
        out.mkdir(parents=True, exist_ok=True)
        self.out, self.fmt = out, fmt
        self.path = out / ("cycles.json" if fmt == "json" else "cycles.csv")
        self._stream = open(self.path, "w", newline="", encoding="utf-8")
        self._csv = None
        self._count = 0
        self._held: collections.deque = collections.deque()
        self._incidents = None
        if fmt == "json":
            self._stream.write('{"cycles": [\n')
        else:
            self._incident_stream = open(out / "incidents.csv", "w", newline="", encoding="utf-8")
            self._incidents = csv.DictWriter(self._incident_stream, fieldnames=["run", "index", "kind", "start", "time",
                                                                                "duration", "reason"])
            self._incidents.writeheader()

    def cycle(self, report) -> None:
        held = self._held
        held.append(report)
        while held and (math.isfinite(held[0].reported_cycle_time) or held[0].run < report.run
                        or len(held) > self.HELD_ROWS):
            self._write(held.popleft())

    def _write(self, report) -> None:
        row = report.row()
        if self.fmt == "json":
            self._stream.write((",\n" if self._count else "") + json.dumps(_json_safe(row)))
        else:
            if self._csv is None:
                self._csv = csv.DictWriter(self._stream, fieldnames=list(row))
                self._csv.writeheader()
            self._csv.writerow(row)
        self._count += 1
        if self._count % 100 == 0:
            self._stream.flush()

    def incident(self, incident) -> None:
        if self._incidents is not None:
            self._incidents.writerow(incident.row())
            self._incident_stream.flush()

    def close(self, result) -> None:
        while self._held:
            self._write(self._held.popleft())
        if self.fmt == "json":
            document = {"namespace": result.namespace, "alignment": result.alignment, "truncated": result.truncated,
                        "incidents": [i.row() for i in result.incidents], "runs": result.runs,
                        "summary": result.summary}
            self._stream.write("\n],\n" + json.dumps(_json_safe(document), indent=2)[1:] + "\n")
            self._stream.close()
            return
        if self._csv is None:   # no cycle measured: the header alone
            self._stream.write("run,index\n")
        self._stream.close()
        self._incident_stream.close()
        _write_csv(self.out / "runs.csv", result.runs)
        _write_csv(self.out / "summary.csv", [result.summary])


def _write_csv(path: pathlib.Path, rows: list[dict]) -> None:
    with open(path, "w", newline="", encoding="utf-8") as stream:
        if not rows:
            return
        writer = csv.DictWriter(stream, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def _parse_cycle(text: str) -> tuple[int, int]:
    run, _, index = text.rpartition(":")
    try:
        return (int(run) if run else 0), int(index)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected [RUN:]INDEX, got {text!r}") from None


def analyse_one(bag: pathlib.Path, out: pathlib.Path, args) -> tuple[object, dict]:
    """Analyse one bag into out: tables as found, plots at the end; returns (result, plots)."""
    settings = AnalysisSettings(settle_tolerance=args.settle_tolerance, approach_distance=args.approach_distance)
    selection = None if args.no_plots else PlotSelection(args.plot_worst, args.worst_by, tuple(args.plot_cycle))
    sink = TableSink(out, args.format)
    head, tail = [], collections.deque(maxlen=args.rows)
    count = [0]

    def on_cycle(measured) -> None:
        sink.cycle(measured.report)
        count[0] += 1
        if len(head) < args.rows:
            head.append(measured.report)
        else:
            tail.append(measured.report)

    result = analyze_stream(bag, namespace=args.namespace, settings=settings, on_cycle=on_cycle,
                            on_incident=sink.incident, selection=selection)
    result.incidents.sort(key=lambda incident: incident.time)
    sink.close(result)
    plots = {} if args.no_plots else _plots(result, out)
    result.report_rows = (head, list(tail), count[0] - len(head) - len(tail))
    return result, plots


def compare_text(a, b, name_a: str, name_b: str) -> tuple[str, list[dict]]:
    rows, lines = [], []
    width = max(len(label) for _, label, _, _, _ in COMPARED) + 8
    lines.append(f"{'figure':<{width}}  {'A: ' + name_a:>22}  {'B: ' + name_b:>22}  {'B - A':>12}")
    for key, label, scale, unit, pattern in COMPARED:
        va, vb = a.summary.get(key, math.nan), b.summary.get(key, math.nan)
        va = float(va) * scale if va is not None else math.nan
        vb = float(vb) * scale if vb is not None else math.nan
        diff = vb - va
        relative = f" ({diff / va * 100:+.1f} %)" if math.isfinite(diff) and va != 0 and pattern != "{:.0f}" else ""
        title = f"{label} ({unit})" if unit else label
        lines.append(f"{title:<{width}}  {_format(va, pattern):>22}  {_format(vb, pattern):>22}  "
                     f"{_format(diff, pattern.replace('{:', '{:+')):>12}{relative}")
        rows.append({"figure": key, "unit": unit, "a": va, "b": vb, "b_minus_a": diff})
    return "\n".join(lines), rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="par4-analyze", description="Cycle report of a recorded Par4 run; "
                                     "with two bags, their figures side by side.")
    parser.add_argument("bags", nargs="+", metavar="BAG",
                        help="rosbag2 bag directory (MCAP or sqlite3), or an .mcap file; two to compare")
    parser.add_argument("--out", help="directory for the tables and plots (default: <bag>_analysis, "
                                      "or <A>_vs_<B> when comparing)")
    parser.add_argument("--format", choices=("csv", "json"), default="csv", help="table format (default csv)")
    parser.add_argument("--namespace", help="robot namespace in the bag, when it holds several")
    parser.add_argument("--no-plots", action="store_true", help="write the tables only")
    parser.add_argument("--plot-worst", type=int, default=2, metavar="N",
                        help="plot the N worst cycles (default 2), besides the first and the last")
    parser.add_argument("--worst-by", default="max_tool_tracking_error", metavar="FIGURE",
                        help="cycle figure that ranks the worst cycles (default max_tool_tracking_error)")
    parser.add_argument("--plot-cycle", type=_parse_cycle, action="append", default=[], metavar="[RUN:]INDEX",
                        help="also plot this cycle (repeatable)")
    parser.add_argument("--rows", type=int, default=SHOWN_ROWS, metavar="N",
                        help=f"table rows printed at the start and the end of a long run (default {SHOWN_ROWS})")
    parser.add_argument("--settle-tolerance", type=float, default=AnalysisSettings.settle_tolerance,
                        help="m: the measured tool point has returned when this close to the end point")
    parser.add_argument("--approach-distance", type=float, default=AnalysisSettings.approach_distance,
                        help="m: stretch before each end point checked for overshoot")
    args = parser.parse_args(argv)
    if len(args.bags) > 2:
        parser.error("give one bag, or two to compare")
    if args.rows < 1:
        parser.error("--rows must be at least 1")
    bags = [pathlib.Path(b) for b in args.bags]
    if args.out:
        out = pathlib.Path(args.out)
    elif len(bags) == 1:
        out = bags[0].with_name(bags[0].name.rstrip("/") + "_analysis")
    else:
        out = bags[0].with_name(f"{bags[0].name}_vs_{bags[1].name}")
    try:
        if len(bags) == 1:
            result, plots = analyse_one(bags[0], out, args)
            results = [result]
        else:
            names = _distinct_names(bags)
            results, plots = [], {}
            for bag, name in zip(bags, names):
                result, bag_plots = analyse_one(bag, out / name, args)
                results.append(result)
                plots.update({f"{name}/{key}": path for key, path in bag_plots.items()})
    except (BagError, AnalysisError, ConfigError) as error:
        from .conveyor_analysis import conveyor_section

        # a bag of the pick_place job alone (no cycle topics): its conveyor figures
        conveyor = conveyor_section(bags[0], out, plot=not args.no_plots) if len(bags) == 1 else None
        if conveyor is not None:
            print(f"no cycle analysis ({error})\nconveyor picking:\n  " + "\n  ".join(conveyor))
            return 0
        print(f"par4-analyze: {error}", file=sys.stderr)
        return 2
    except OSError as error:
        print(f"par4-analyze: cannot write results to {out}: {error.strerror or error}", file=sys.stderr)
        return 2
    conveyor = None
    if len(results) == 1:
        result = results[0]
        print(report_text(result, *result.report_rows))
        print(f"table: {out / ('cycles.json' if args.format == 'json' else 'cycles.csv')}")
        # a bag of the pick_place job: its figures too (par4_ros.conveyor_analysis)
        from .conveyor_analysis import conveyor_section

        conveyor = conveyor_section(bags[0], out, plot=not args.no_plots)
        if conveyor is not None:
            print("conveyor picking:\n  " + "\n  ".join(conveyor))
    else:
        for name, result in zip(names, results):
            print(f"=== {name}: {result.summary['cycles']} cycles, {len(result.incidents)} incidents")
            print(summary_text(result.summary))
        text, rows = compare_text(results[0], results[1], names[0], names[1])
        print(text)
        if args.format == "json":
            (out / "compare.json").write_text(json.dumps(_json_safe({"a": str(bags[0]), "b": str(bags[1]),
                                                                      "figures": rows}), indent=2) + "\n")
        else:
            _write_csv(out / "compare.csv", rows)
        if not args.no_plots:
            from .analysis_plots import compare_plot

            plots["compare"] = compare_plot(results[0], results[1], names, out / "compare.png")
        print(f"tables: {out}")
    for name, path in plots.items():
        print(f"plot {name}: {path}")
    return 0 if all(result.summary["cycles"] > 0 for result in results) or conveyor else 1


def _distinct_names(bags: list[pathlib.Path]) -> list[str]:
    names = [bag.name.rstrip("/") or "bag" for bag in bags]
    if names[0] == names[1]:
        names = [f"a_{names[0]}", f"b_{names[1]}"]
    return names


def _plots(result, out):
    from .analysis_plots import write_plots

    return write_plots(result, out)


if __name__ == "__main__":
    sys.exit(main())
