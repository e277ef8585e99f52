"""par4-analyze BAG: per-cycle report of a recorded run, as CSV or JSON, with PNG plots.

Exit codes: 0 analysed, 2 the bag cannot be analysed (missing, truncated, corrupt, missing topics,
no cycles) or bad arguments; the reason goes to stderr in one line, without a traceback.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import pathlib
import sys

from .analysis import AnalysisError, AnalysisSettings, analyze_bag
from .bag import BagError
from .config import ConfigError

COLUMNS = (("cycle", "index", "{:d}"), ("planned s", "planned_cycle_time", "{:.4f}"),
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


def _format(value, pattern: str) -> str:
    if isinstance(value, float) and not math.isfinite(value):
        return "n/a"
    return pattern.format(value)


def report_text(result) -> str:
    widths = [max(len(title), 8) for title, _, _ in COLUMNS]
    lines = [f"alignment: {result.alignment}: {ALIGNMENT_TEXT.get(result.alignment, '')}"]
    lines += ["  ".join(title.rjust(width) for (title, _, _), width in zip(COLUMNS, widths))]
    for cycle in result.cycles:
        cells = []
        for (title, key, pattern), width in zip(COLUMNS, widths):
            value = getattr(cycle, key)
            value = value * SCALE.get(key, 1) if isinstance(value, float) else value
            cells.append(_format(value, pattern).rjust(width))
        lines.append("  ".join(cells))
    s = result.summary
    lines.append(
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


def _json_safe(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_json_safe(v) for v in value]
    return value


def write_tables(result, out: pathlib.Path, fmt: str) -> pathlib.Path:
    out.mkdir(parents=True, exist_ok=True)
    if fmt == "json":
        path = out / "cycles.json"
        document = {"namespace": result.namespace, "alignment": result.alignment, "summary": result.summary,
                    "cycles": [cycle.row() for cycle in result.cycles]}
        path.write_text(json.dumps(_json_safe(document), indent=2) + "\n", encoding="utf-8")
        return path
    path = out / "cycles.csv"
    rows = [cycle.row() for cycle in result.cycles]
    with open(path, "w", newline="", encoding="utf-8") as stream:
        writer = csv.DictWriter(stream, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    summary_path = out / "summary.csv"
    with open(summary_path, "w", newline="", encoding="utf-8") as stream:
        writer = csv.DictWriter(stream, fieldnames=list(result.summary))
        writer.writeheader()
        writer.writerow(result.summary)
    return path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="par4-analyze", description="Cycle report of a recorded Par4 run.")
    parser.add_argument("bag", help="rosbag2 bag directory (MCAP or sqlite3 storage)")
    parser.add_argument("--out", help="directory for the table and the plots (default: <bag>_analysis)")
    parser.add_argument("--format", choices=("csv", "json"), default="csv", help="table format (default csv)")
    parser.add_argument("--namespace", help="robot namespace in the bag, when it holds several")
    parser.add_argument("--no-plots", action="store_true", help="write the table only")
    parser.add_argument("--settle-tolerance", type=float, default=AnalysisSettings.settle_tolerance,
                        help="m: the measured tool point has returned when this close to the end point")
    parser.add_argument("--approach-distance", type=float, default=AnalysisSettings.approach_distance,
                        help="m: stretch before each end point checked for overshoot")
    args = parser.parse_args(argv)
    bag = pathlib.Path(args.bag)
    out = pathlib.Path(args.out) if args.out else bag.with_name(bag.name.rstrip("/") + "_analysis")
    try:
        settings = AnalysisSettings(settle_tolerance=args.settle_tolerance,
                                    approach_distance=args.approach_distance)
        result = analyze_bag(bag, namespace=args.namespace, settings=settings)
        table = write_tables(result, out, args.format)
        plots = {} if args.no_plots else _plots(result, out)
    except (BagError, AnalysisError, ConfigError) as error:
        print(f"par4-analyze: {error}", file=sys.stderr)
        return 2
    except OSError as error:
        print(f"par4-analyze: cannot write results to {out}: {error.strerror or error}", file=sys.stderr)
        return 2
    print(report_text(result))
    print(f"table: {table}")
    for name, path in plots.items():
        print(f"plot {name}: {path}")
    return 0


def _plots(result, out):
    from .analysis_plots import write_plots

    return write_plots(result, out)


if __name__ == "__main__":
    sys.exit(main())
