"""Conveyor benchmarks (issue 15): picks per minute from a moving belt, parts missed, relative speed
and position error during the grip dwell, and the planning time of one intercept arch.

The line (config/conveyor.yaml): parts on a 0.5 m/s belt at random spacing (exponential gaps above a
60 mm minimum: a Poisson stream of the mean rate), a camera reporting them 30 ms late with 0.2 mm
noise, a tray 305 mm across the belt, 35 ms grip and release dwells, and the fast limits 3.8 m/s,
130 m/s^2, 20000 m/s^3 (tool point), lift 25 mm, clearance 5 mm. Every arch is checked through the
kinematics and the dynamic model (MotionChecker) as on the robot; the planner runs `lookahead` ahead
of the motion and sees only what the camera has delivered by then. Plan-level figures: the motion
is not executed here (the simulated line of `par4_sim --job conveyor` measures it on drives).

What bounds the picked fraction (`conveyor_picked_fraction_bound`, conveyor/bound.py): a clairvoyant
queue on the bench's own parts, the best any schedule of these arches could do. Its service time is the
floor of a pick-place pair: two plan_arch arches at full limits over the shortest crossing (305 mm less
the parts' 30 mm lateral spread: 0.1335 s each) and the two 35 ms dwells, 0.337 s (178 pairs/min); its
patience is the whole reachable stretch of the belt line from the kinematics (travel 0.126 to 1.074 m:
1.9 s), not the configured 0.46 m window. Every real schedule is one of this relaxed problem, so the
count it serves (exact, by dynamic programming) bounds the real one from above. On seed 11 it serves
every part (1.0: the bound does not exclude the goal on the bench's own minute); over 8 minutes (seeds
11-18) 0.9942. With the configured window as patience the same queue serves 0.978 (8 minutes): inside
this window, 0.995 at 150 parts/min is out of reach of any schedule; a wider window could at best come
to about 0.994 (and needs the camera's lookahead upstream of 0.37 m). One 60 s run (~155 parts) reads
0.995 only with no part lost.
"""
from __future__ import annotations

import statistics
import time

import numpy as np

from . import Figure
from ..config import _SOURCE_CONFIG, config_path, load_parameters
from ..conveyor import ConveyorConfig, PickPlaceJob, plan_intercept
from ..conveyor.bound import line_bound
from ..conveyor.job import plan_ahead_run
from ..conveyor.line import LineSettings, SimulatedLine
from ..execution import Execution, RobotFeedback, Settings
from ..trajectory import ToolLimits

LIMITS = ToolLimits(3.8, 130.0, 20000.0)
SIMULATED_S = 60.0


def _config_params() -> dict:
    path = config_path("conveyor.yaml")
    return load_parameters(path if path.exists() else _SOURCE_CONFIG / "conveyor.yaml")


def _run_line(settings: Settings, rate: float, seconds: float, seed: int = 7):
    params = _config_params()
    config = ConveyorConfig.from_parameters(params)
    line_settings = LineSettings.from_parameters(params)
    line_settings.rate, line_settings.seed = rate, seed
    execution = Execution(settings, RobotFeedback(settings.model.joint_names, 0.0), outputs=None)
    job = PickPlaceJob(config, settings, LIMITS)
    belt = config.belts[config.pick_belt]
    line = SimulatedLine(belt, line_settings, start=-2.0)
    lo, hi = belt.window
    home = belt.origin + 0.5 * (lo + hi) * belt.unit
    plan_ahead_run(job, execution, line, np.append(home + [0, 0, config.lift_height], 0.0), 0.0, seconds)
    entered = [p for p in line.parts]  # noqa: C416 (parts still on the list)
    return job, line, entered


def fraction_bound(settings: Settings, rate: float, seconds: float, seed: int) -> dict:
    """The best picked fraction any schedule could reach on the parts of `_run_line(rate, seconds, seed)`
    (the same line, start and seed): conveyor.bound's clairvoyant queue at LIMITS."""
    params = _config_params()
    line_settings = LineSettings.from_parameters(params)
    line_settings.rate, line_settings.seed = rate, seed
    return line_bound(settings.kinematics, ConveyorConfig.from_parameters(params), line_settings, LIMITS, seconds)


def run() -> list[Figure]:
    settings = Settings.load()
    figures: list[Figure] = []
    conditions = ("0.5 m/s belt, Poisson arrivals above 60 mm spacing, tray 305 mm across, 35 ms grip/release, "
                  "v=3.8 m/s a=130 m/s^2 j=20000 m/s^3 tool point, lift 25 mm, clearance 5 mm")

    # capacity: more parts than the robot can take
    job, _, _ = _run_line(settings, 300.0, SIMULATED_S)
    placed = [o for o in job.outcomes if o.status == "placed"]
    span = placed[-1].place_time - placed[0].pick_time if len(placed) > 1 else float("nan")
    capacity = 60.0 * (len(placed) - 1) / span
    figures.append(Figure("conveyor_picks_per_min", capacity, "picks/min",
                          f"saturated belt (300 parts/min offered), {len(placed)} placed in {SIMULATED_S:g} s; "
                          f"{conditions}; goal >= 150"))

    # 150 parts per minute offered: how many are picked, and why the others are not
    job, line, _ = _run_line(settings, 150.0, SIMULATED_S, seed=11)
    decided = [o for o in job.outcomes if o.status in ("placed", "skipped")]
    placed = [o for o in decided if o.status == "placed"]
    skipped = [o for o in decided if o.status == "skipped"]
    fraction = len(placed) / max(len(decided), 1)
    reasons: dict[str, int] = {}
    for o in skipped:
        key = o.reason.split(" (")[0]
        reasons[key] = reasons.get(key, 0) + 1
    why = "; ".join(f"{n} {reason}" for reason, n in reasons.items()) or "none missed"
    figures.append(Figure("conveyor_picked_fraction", fraction, "",
                          f"150 parts/min offered, {len(placed)} of {len(decided)} decided parts placed ({why}); "
                          f"goal >= 0.995"))
    bound = fraction_bound(settings, 150.0, SIMULATED_S, seed=11)
    floor = bound["floor"]
    how = (f"a clairvoyant queue whose service time is the floor of a pick-place pair, {floor.pair:.4f} s (2 x "
           f"{floor.arch:.4f} s plan_arch over the shortest crossing {floor.crossing * 1e3:.0f} mm at full limits + "
           f"{floor.dwells:.3f} s dwells), and whose patience is the whole reachable stretch of the belt "
           f"({bound['stretch'][0]:.3f} to {bound['stretch'][1]:.3f} m of travel: {bound['patience']:.3f} s); an upper "
           f"bound by construction (conveyor/bound.py)")

    def verdict(value: float) -> str:
        return "the goal 0.995 is above it" if value < 0.995 else "it does not exclude the goal 0.995"

    figures.append(Figure(
        "conveyor_picked_fraction_bound", bound["fraction"], "",
        f"the best any schedule could reach on the same parts (150 parts/min, seed 11, {SIMULATED_S:g} s): "
        f"{bound['served']} of {bound['parts']} in {how}; {verdict(bound['fraction'])}; with the configured pick "
        f"window as patience instead: {bound['window_fraction']:.4f}"))
    pooled = [fraction_bound(settings, 150.0, SIMULATED_S, seed=seed) for seed in range(11, 19)]
    served, parts = sum(b["served"] for b in pooled), sum(b["parts"] for b in pooled)
    in_window = sum(b["window_served"] for b in pooled)
    figures.append(Figure(
        "conveyor_picked_fraction_bound_8min", served / parts, "",
        f"the same bound over 8 lines of {SIMULATED_S:g} s (seeds 11-18, 150 parts/min): {served} of {parts}; "
        f"{verdict(served / parts)}; with the configured window as patience: {in_window / parts:.4f}"))
    relative = max(o.plan_relative_speed for o in placed)
    error = max(o.plan_position_error for o in placed)
    figures.append(Figure("conveyor_pick_relative_speed_mm_s", relative * 1e3, "mm/s",
                          f"max over {len(placed)} picks of |v_tool - v_part| in the 35 ms grip dwell, on the plan "
                          f"(measured on simulated drives: par4_sim --job conveyor); goal <= 5"))
    figures.append(Figure("conveyor_pick_position_error_mm", error * 1e3, "mm",
                          f"max over {len(placed)} picks of |tool - part| in the grip dwell, on the plan (the part "
                          f"as detected; the camera's 0.2 mm noise comes on top on a real line); goal <= 0.5"))

    # one intercept arch, planned and checked (kinematics, joint limits, torques at 1 kHz)
    params = _config_params()
    config = ConveyorConfig.from_parameters(params)
    belt = config.belts[config.pick_belt]
    rng = np.random.default_rng(5)
    times = []
    for k in range(60):
        travel = rng.uniform(*belt.window)
        xy = belt.origin[:2] + travel * belt.unit[:2]
        target = belt.carry([xy[0], xy[1] + rng.uniform(-0.03, 0.03), belt.origin[2], rng.uniform(-0.5, 0.5)], 0.0)
        start = np.array([rng.uniform(-0.1, 0.1), 0.1525, -0.875, 0.0])
        started = time.perf_counter()
        arch = plan_intercept(start, np.zeros(3), 0.0, target, 0.035, config.lift_height, config.clearance_height,
                              LIMITS)
        plan = settings.checker.check(arch)
        elapsed = time.perf_counter() - started
        if k >= 10 and plan.feasible:  # the first ones warm up imports and ruckig
            times.append(elapsed * 1e3)
    times.sort()
    figures.append(Figure("conveyor_plan_ms", statistics.median(times), "ms",
                          f"median of {len(times)} intercept arches (tray -> belt, random part poses), ruckig arch "
                          f"+ drift + kinematics/torque check at 1 kHz; p90 {times[int(0.9 * len(times))]:.2f} ms; "
                          f"goal <= 2"))
    return figures
