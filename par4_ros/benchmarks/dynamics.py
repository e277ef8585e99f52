"""Inverse dynamics benchmark: torques for an Adept cycle sampled at 1 kHz (goal: <= 2 ms per cycle)."""
from __future__ import annotations

import math
import statistics
import time

import numpy as np

from . import Figure

SPEED, ACCELERATION, ROTATION = 3.8, 130.0, math.pi / 2  # the paper's fast test, ABB-style 90 deg yaw


def _median_seconds(function, repeats: int) -> float:
    function()  # warm up caches and lazy imports
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def run() -> list[Figure]:
    from ..dynamics import Par4Dynamics
    from ..dynamics_plot import adept_cycle_samples

    dynamics = Par4Dynamics.load()
    t, X, Xd, Xdd, duration = adept_cycle_samples(1e-3, SPEED, ACCELERATION, rotation=ROTATION)
    n = len(t)
    cycle = (f"Adept cycle {duration:.3f} s planned by par4_ros.trajectory at |v| <= {SPEED} m/s, "
             f"|a| <= {ACCELERATION} m/s^2 (tool point), 90 deg yaw, {n} samples at 1 kHz")
    cycle_seconds = _median_seconds(lambda: dynamics.torques(X, Xd, Xdd), repeats=200)
    single = X[n // 3], Xd[n // 3], Xdd[n // 3]
    pose_seconds = _median_seconds(lambda: dynamics.torques(*single), repeats=500)
    breakdown = dynamics.torques(X, Xd, Xdd)
    check = dynamics.check_limits(breakdown)
    worst = int(np.argmax(check.utilisation))
    scaling_seconds = _median_seconds(lambda: dynamics.time_scaling_for_limits(breakdown), repeats=200)
    return [
        Figure("dyn_cycle_ms", cycle_seconds * 1e3, "ms",
               f"median of 200, all six contributions of eq. 35; {cycle}; goal <= 2 ms"),
        Figure("dyn_cycle_us_per_sample", cycle_seconds * 1e6 / n, "us", "dyn_cycle_ms / samples"),
        Figure("dyn_single_state_us", pose_seconds * 1e6, "us", "one (X, Xd, Xdd) state, as analyze_pose asks"),
        Figure("dyn_time_scaling_us", scaling_seconds * 1e6, "us", f"time_scaling_for_limits over {n} samples"),
        Figure("dyn_cycle_peak_torque", float(np.max(check.peak)), "N m",
               f"motor {worst}, default config/par4.yaml masses (illustrative); {cycle}"),
        Figure("dyn_cycle_torque_utilisation", float(check.utilisation[worst]), "",
               f"peak / limit ({check.limits[worst]:g} N m per motor, config/par4.yaml)"),
        Figure("dyn_cycle_time_scaling", check.time_scaling, "",
               "uniform slow-down needed to meet the torque limits (1 = feasible as planned)"),
    ]
