"""The main job measured: par4_sim runs 10 Adept cycles at the paper's fast limits; figures from its bag."""
import csv
import pathlib
import subprocess
import tempfile

from . import Figure
from ..processes import executable_path


def run() -> list[Figure]:
    with tempfile.TemporaryDirectory(prefix="par4_bench_demo_") as tmp:
        out = pathlib.Path(tmp) / "run"
        result = subprocess.run(executable_path("par4_sim") + ["--cycles", "10", "--out", str(out)],
                                capture_output=True, text=True, timeout=300)
        summary = out / "analysis" / "summary.csv"
        if result.returncode != 0 or not summary.exists():
            raise RuntimeError(f"par4_sim failed:\n{result.stdout[-2000:]}")
        row = next(csv.DictReader(summary.open()))
    note = "10 Adept cycles, 3.8 m/s, 130 m/s^2, jerk 20000 m/s^3, tool-point limits, clearance 5 mm"
    return [
        Figure("demo_cycle_time_s", float(row["cycle_time_mean"]), "s", note + "; measured in the bag, plan clock"),
        Figure("demo_planned_cycle_time_s", float(row["planned_cycle_time_mean"]), "s", note),
        Figure("demo_wall_cycle_time_s", float(row["wall_cycle_time_mean"]), "s",
               "same run on the wall clock, including the bridge's pauses for missed SYNC periods"),
        Figure("demo_max_following_error_mrad", 1e3 * float(row["max_following_error"]), "mrad", "drives' own"),
        Figure("demo_rms_tool_tracking_error_mm", 1e3 * float(row["rms_tool_tracking_error"]), "mm",
               "FK of measured joints against the plan"),
    ]
