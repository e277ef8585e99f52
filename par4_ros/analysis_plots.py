"""PNG plots of an analysed run: x(t) and z(t) plan against measured (the paper's Figs. 8 and 9),
motor torques along the plan against the limits (Fig. 7), and the tool path in the x-z plane."""
from __future__ import annotations

import pathlib

import numpy as np

from .analysis import AnalysisResult


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")  # files only, never a window
    import matplotlib.pyplot as plt

    return plt


def _save(plt, figure, axis, path: pathlib.Path, legend: bool = True, **legend_options) -> pathlib.Path:
    """Every plot's ending: grid, legend (with legend_options), written as PNG, figure closed."""
    axis.grid(True, alpha=0.3)
    if legend:
        axis.legend(loc="best", **legend_options)
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)
    return path


def _cycle_marks(axis, result: AnalysisResult) -> None:
    for report in result.cycles:
        axis.axvline(report.start, color="0.85", linewidth=0.8, zorder=0)


def _measured_time(result: AnalysisResult) -> np.ndarray:
    """Measured samples on the plan's clock (the bridge's playback delay taken out), if known."""
    return result.measured_plan_t if result.measured_plan_t is not None else result.measured.t


def _time_label(result: AnalysisResult) -> str:
    if result.alignment == "playback_delay":
        return "plan time since the first cycle's start (s); measured: wall time - playback delay"
    return "time since the first cycle's start (s)"


def _delay_plot(result: AnalysisResult, path: pathlib.Path) -> pathlib.Path:
    plt = _pyplot()
    figure, axis = plt.subplots(figsize=(9, 4.5))
    wall0 = result.t0 + float(result.measured_delay[np.searchsorted(result.measured_plan_t, result.t0)
                                                    .clip(0, result.measured_delay.size - 1)])
    axis.step(result.measured.t - wall0, result.measured_delay * 1e3, where="post", label="playback delay")
    for report in result.cycles:
        axis.axvline(report.start + float(np.nansum([c.playback_delay_added for c in result.cycles
                                                      if c.index < report.index])),
                     color="0.85", linewidth=0.8, zorder=0)
    axis.set_xlabel("wall time since the first cycle's start (s)")
    axis.set_ylabel("playback delay of the CAN bridge (ms)")
    summary = result.summary
    axis.set_title(f"bridge pauses: {summary['playback_delay_added_mean'] * 1e3:.1f} ms added per cycle; "
                   f"wall {summary['wall_cycle_time_mean']:.3f} s vs plan clock {summary['cycle_time_mean']:.3f} s")
    return _save(plt, figure, axis, path, legend=False)


def _axis_plot(result: AnalysisResult, component: int, label: str, path: pathlib.Path) -> pathlib.Path:
    plt = _pyplot()
    figure, axis = plt.subplots(figsize=(9, 4.5))
    _cycle_marks(axis, result)
    axis.plot(result.plan.t - result.t0, result.plan.X[:, component] * 1e3, label="planned", linewidth=1.6)
    axis.plot(_measured_time(result) - result.t0, result.measured_X[:, component] * 1e3,
              label="measured (FK of joints)", linewidth=1.0, linestyle="--")
    axis.set_xlabel(_time_label(result))
    axis.set_ylabel(f"{label} of the tool point (mm)")
    summary = result.summary
    axis.set_title(f"{label}(t), {summary['cycles']} cycles: planned {summary['planned_cycle_time_mean']:.3f} s, "
                   f"measured {summary['cycle_time_mean']:.3f} s per cycle")
    return _save(plt, figure, axis, path)


def _torque_plot(result: AnalysisResult, path: pathlib.Path) -> pathlib.Path:
    plt = _pyplot()
    figure, axis = plt.subplots(figsize=(9, 4.5))
    _cycle_marks(axis, result)
    colours = ["C0", "C1", "C2", "C3"]
    for motor in range(result.plan_torques.shape[1]):
        axis.plot(result.plan.t - result.t0, result.plan_torques[:, motor], color=colours[motor],
                  label=f"motor {motor} (model, plan)", linewidth=1.3)
        if result.measured.effort is not None:
            axis.plot(_measured_time(result) - result.t0, result.measured.effort[:, motor], color=colours[motor],
                      linewidth=0.7, alpha=0.6, linestyle=":")
    for sign in (1, -1):
        for limit in np.unique(result.torque_limits):
            axis.axhline(sign * limit, color="k", linestyle="--", linewidth=0.9)
    axis.set_xlabel("time since the first cycle's start (s)")
    axis.set_ylabel("torque at the arm (N m)")
    title = "motor torques along the plan (dashed: limits"
    title += ", dotted: measured effort)" if result.measured.effort is not None else ")"
    axis.set_title(title)
    return _save(plt, figure, axis, path, fontsize="small")


def _path_plot(result: AnalysisResult, path: pathlib.Path) -> pathlib.Path:
    plt = _pyplot()
    figure, axis = plt.subplots(figsize=(9, 4.5))
    axis.plot(result.plan.X[:, 0] * 1e3, result.plan.X[:, 2] * 1e3, label="planned", linewidth=1.6)
    axis.plot(result.measured_X[:, 0] * 1e3, result.measured_X[:, 2] * 1e3, label="measured (FK of joints)",
              linewidth=0.9, linestyle="--")
    axis.set_xlabel("x (mm)")
    axis.set_ylabel("z (mm)")
    axis.set_aspect("equal", adjustable="datalim")
    axis.set_title(f"tool path in the x-z plane (overshoot max {result.summary['overshoot_max'] * 1e3:.2f} mm)")
    return _save(plt, figure, axis, path)


def write_plots(result: AnalysisResult, out_dir: str | pathlib.Path) -> dict[str, pathlib.Path]:
    """Write the four PNGs into out_dir; returns name -> path."""
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    plots = {
        "x_t": _axis_plot(result, 0, "x", out / "x_t.png"),
        "z_t": _axis_plot(result, 2, "z", out / "z_t.png"),
        "torques": _torque_plot(result, out / "torques.png"),
        "path_xz": _path_plot(result, out / "path_xz.png"),
    }
    if result.alignment == "playback_delay" and result.measured_delay is not None:
        plots["playback_delay"] = _delay_plot(result, out / "playback_delay.png")
    return plots
