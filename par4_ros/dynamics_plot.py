"""Torque contributions over a trajectory as a PNG, in the style of the paper's Fig. 7 (one panel per
motor). No ROS; matplotlib's object API with the Agg canvas, so it works headless and in threads."""
from __future__ import annotations

import math
import os
import pathlib

import numpy as np

from .dynamics import CONTRIBUTIONS, TorqueBreakdown

_STYLE = {  # contribution -> (colour, label)
    "actuator_inertia": ("tab:blue", "actuator inertia (eq. 17)"),
    "half_1": ("tab:orange", "half plate 1 (eq. 25)"),
    "half_2": ("tab:green", "half plate 2 (eq. 33)"),
    "gravity": ("tab:purple", "arms and elbows weight (eq. 34)"),
    "payload": ("tab:brown", "payload"),
    "tool_inertia": ("tab:cyan", "tool inertia"),
}


def plot_torque_contributions(times, breakdown: TorqueBreakdown, path: str | os.PathLike, *,
                              title: str | None = None, torque_limits=None, dpi: int = 120) -> pathlib.Path:
    """Write a 2 x 2 figure of the joint torques (total and each contribution of eq. 35) against time.

    times: (N,) s, one per sample of the breakdown; torque_limits: optional (4,) N m drawn as dashed
    lines. Samples without torques (NaN) leave gaps. Returns the path written.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    times = np.asarray(times, dtype=float)
    total = np.asarray(breakdown.total, dtype=float)
    if times.ndim != 1 or times.shape[0] != total.shape[0]:
        raise ValueError(f"times: expected shape ({total.shape[0]},) to match the breakdown, got {times.shape}")
    if times.size == 0:
        raise ValueError("times: nothing to plot (no samples)")
    if not np.all(np.isfinite(times)):
        raise ValueError("times: must be finite")
    limits = None
    if torque_limits is not None:
        limits = np.asarray(torque_limits, dtype=float).reshape(-1)
        if limits.shape != (total.shape[1],):
            raise ValueError(f"torque_limits: expected {total.shape[1]} values, got {limits.shape}")

    figure = Figure(figsize=(11, 7), layout="constrained")
    FigureCanvasAgg(figure)
    axes = figure.subplots(2, 2, sharex=True).reshape(-1)
    for motor, ax in enumerate(axes):
        for name in CONTRIBUTIONS:
            values = breakdown.contributions.get(name)
            if values is None:
                continue
            colour, label = _STYLE.get(name, (None, name))
            ax.plot(times, values[:, motor], color=colour, linewidth=1.0, label=label)
        ax.plot(times, total[:, motor], color="black", linewidth=2.0, label="total (eq. 35)")
        if limits is not None:
            for sign in (1, -1):
                ax.axhline(sign * limits[motor], color="red", linestyle="--", linewidth=1.0,
                           label="torque limit" if sign > 0 else None)
        ax.set_title(f"motor {motor}")
        ax.set_ylabel("torque (N m)")
        ax.grid(True, alpha=0.3)
    for ax in axes[2:]:
        ax.set_xlabel("time (s)")
    handles, labels = axes[0].get_legend_handles_labels()
    figure.legend(handles, labels, loc="outside lower center", ncol=4, fontsize="small")
    figure.suptitle(title or "Par4 joint torques by contribution")
    path = pathlib.Path(path)
    figure.savefig(path, dpi=dpi, format="png")
    return path


def adept_cycle_samples(period: float = 1e-3, max_speed: float = 3.8, max_acceleration: float = 130.0,
                        clearance_height: float = 0.010, rotation: float = math.pi / 2):
    """The Adept cycle (305 mm by 25 mm round trip at (0, 0, -0.875)) planned by par4_ros.trajectory with
    tool-point limits, sampled every `period` s: returns (t, X, Xd, Xdd) and the planner's duration."""
    from . import trajectory

    geometry = trajectory.CycleGeometry.adept(rotation=rotation, clearance_height=clearance_height)
    plan = trajectory.plan_cycle(geometry, trajectory.ToolLimits(max_speed=max_speed,
                                                                 max_acceleration=max_acceleration))
    samples = plan.sample(period)
    return samples.t, samples.X, samples.Xd, samples.Xdd, plan.duration


def main(argv=None) -> int:
    """python -m par4_ros.dynamics_plot [--output torques.png]: Fig. 7-style plot of an Adept cycle."""
    import argparse

    from .dynamics import Par4Dynamics

    parser = argparse.ArgumentParser(description="Plot the Par4 joint torques over an Adept cycle")
    parser.add_argument("--output", default="adept_torques.png", help="PNG file to write")
    parser.add_argument("--config", default=None, help="params file (default: config/par4.yaml)")
    parser.add_argument("--speed", type=float, default=3.8, help="tool-point speed limit, m/s")
    parser.add_argument("--acceleration", type=float, default=130.0, help="tool-point acceleration limit, m/s^2")
    parser.add_argument("--rotation", type=float, default=math.pi / 2, help="tool yaw change, rad")
    args = parser.parse_args(argv)
    dynamics = Par4Dynamics.load(args.config)
    t, X, Xd, Xdd, duration = adept_cycle_samples(max_speed=args.speed, max_acceleration=args.acceleration,
                                                  rotation=args.rotation)
    breakdown = dynamics.torques(X, Xd, Xdd)
    check = dynamics.check_limits(breakdown)
    title = (f"Adept cycle {duration:.3f} s at {args.speed:g} m/s, {args.acceleration:g} m/s^2, "
             f"{math.degrees(args.rotation):.0f} deg: peak {np.max(check.peak):.1f} N m")
    path = plot_torque_contributions(t, breakdown, args.output, title=title, torque_limits=dynamics.torque_limits)
    print(f"wrote {path}; peak torques {np.round(check.peak, 2).tolist()} N m, "
          f"limits {dynamics.torque_limits.tolist()} N m, time scaling {check.time_scaling:.4g}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
