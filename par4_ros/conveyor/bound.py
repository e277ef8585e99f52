"""An upper bound on the picked fraction of a line: what no schedule, however clever, can beat. No ROS.

The relaxed problem: one robot; part i can be picked at any time in [e_i, e_i + W] (it enters the
belt's reachable stretch at e_i, W is the time it takes to cross the whole stretch); two picks are at
least S apart, S the floor of a pick-place pair (the grip dwell, the place arch, the release dwell and
the pick arch to the next part, each arch at the shortest crossing between the belt and the place
targets, at full limits, no drift and no checks). Every real schedule is a schedule of this problem
(it only adds constraints: the camera must have seen the part, the pick window is narrower than the
reach, arches are longer than the floor), so the most parts this problem can serve bounds every real
schedule from above.

With equal S and windows of equal length (the order of the e_i is the order of the deadlines), some
optimal schedule serves its parts in arrival order (two served out of order can swap their times:
both stay inside their windows). So the optimum is a subset served first-in first-out, each as early
as it can be; `max_served` finds the largest such subset exactly by dynamic programming over the parts
in arrival order, keeping for each count of served parts the earliest time the last pick can have
happened (an earlier last pick never hurts what follows).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..codes import Code
from ..trajectory import ToolLimits, plan_arch


ROUNDING = 1e-9  # s: a pick this much past its window still counts (sums of floats; the bound only grows)


def max_served(entries, patience: float, service: float, free_from: float = -math.inf) -> int:
    """The most parts one server can pick: part i at a time in [entries[i], entries[i] + patience],
    consecutive picks at least `service` apart, the first not before `free_from`."""
    e = np.sort(np.asarray(entries, dtype=float))
    if patience < 0 or service < 0:
        raise ValueError("patience and service must not be negative")
    # last[c]: the earliest time of the c-th pick over the parts seen so far (inf: c picks impossible)
    last = np.full(len(e) + 1, math.inf)
    last[0] = free_from - service  # the "0th pick": the server is free from free_from on
    served = 0
    for entry in e:
        # serve this part after the best schedule of each count c (from high c down: one part, one pick)
        for c in range(served, -1, -1):
            t = max(entry, last[c] + service)
            if t <= entry + patience + ROUNDING and t < last[c + 1]:
                last[c + 1] = t
                served = max(served, c + 1)
    return served


@dataclass(frozen=True)
class PairFloor:
    arch: float        # s: one arch over the shortest crossing at full limits (the planner's plan_arch)
    crossing: float    # m: that crossing
    dwells: float      # s: grip + release

    @property
    def pair(self) -> float:
        return 2.0 * self.arch + self.dwells


def _place_points(place) -> np.ndarray:
    """(n, 3) points the place targets lie at (a belt's: its centre line's origin)."""
    if place.kind == "belt":
        return np.atleast_2d(place.belt.origin)
    return np.atleast_2d(np.asarray(place.poses, dtype=float))[:, :3]


def pair_floor(config, limits: ToolLimits, spread: float = 0.0) -> PairFloor:
    """The shortest pick-place pair of a configured job: two arches (the planner's plan_arch at full
    limits) over the shortest distance across the pick belt between a part (`spread` m off the belt's
    centre line towards the targets at most) and the nearest place target, plus the two dwells."""
    belt = config.belts[config.pick_belt]
    normal = np.array([-belt.unit[1], belt.unit[0], 0.0])
    across = np.abs((_place_points(config.place) - belt.origin) @ normal) - float(spread)
    crossing = max(float(np.min(across)), 0.0)
    z = float(belt.origin[2] + config.part_height)
    arch = plan_arch(np.array([0.0, 0.0, z, 0.0]), np.array([0.0, crossing, z, 0.0]), config.lift_height,
                     config.clearance_height, limits).duration
    return PairFloor(float(arch), crossing, config.gripper.activation + config.gripper.release)


def reachable_stretch(kinematics, belt, lateral: float = 0.0, yaw: float = 0.0, step: float = 0.002,
                      reach: float = 1.5) -> tuple[float, float]:
    """(lo, hi) travel coordinates of the belt where the tool reaches the belt's line (at its origin
    height, `lateral` m off its centre line, tool yaw `yaw`) with the joints in range: the hull of every
    reachable point of a fine line, from the workspace itself (not the configured pick window)."""
    s = np.arange(-reach, reach + step / 2, step)
    normal = np.array([-belt.unit[1], belt.unit[0], 0.0])
    points = belt.origin[None, :] + s[:, None] * belt.unit[None, :] + lateral * normal[None, :]
    X = np.column_stack([points, np.full(len(s), yaw)])
    ok = np.asarray(kinematics.inverse(X).code) == Code.SUCCESS
    if not ok.any():
        return math.nan, math.nan
    inside = s[ok]
    # one more step either side: the boundary lies somewhere between a reachable and an unreachable point
    return float(inside.min() - step), float(inside.max() + step)


def line_bound(kinematics, config, line_settings, limits: ToolLimits, seconds: float, start: float = -2.0) -> dict:
    """The bound on a simulated line's parts (conveyor.line: the same settings, seed and start as the run
    it bounds) from time 0 to `seconds`, the robot free from 0: the parts still in reach at 0 and
    entering it by `seconds`. Returns served, parts, fraction, the floor, the stretch (the hull over the
    parts' lateral offsets and yaws), the patience, and window_fraction: the same queue with the
    configured pick window as patience (the best a schedule confined to that window could do)."""
    from dataclasses import replace

    from .line import SimulatedLine

    belt = config.belts[config.pick_belt]
    spread, yaws = line_settings.lateral_spread, line_settings.yaw_spread
    floor = pair_floor(config, limits, spread)
    stretches = [reachable_stretch(kinematics, belt, lateral, yaw)
                 for lateral in (-spread, 0.0, spread) for yaw in (-yaws, 0.0, yaws)]
    lo, hi = min(s[0] for s in stretches), max(s[1] for s in stretches)
    # the parts only: their stream does not depend on the camera's (conveyor.line), so no frames
    line = SimulatedLine(belt, replace(line_settings, camera_rate=1e-6), start=start)
    line.advance(seconds)
    entries = np.array([p.t0 + lo / belt.speed for p in line.parts])
    patience = (hi - lo) / belt.speed
    entries = entries[(entries + patience >= 0.0) & (entries <= seconds)]
    served = max_served(entries, patience, floor.pair, free_from=0.0)
    w_lo, w_hi = belt.window
    in_window = max_served(entries + (w_lo - lo) / belt.speed, (w_hi - w_lo) / belt.speed, floor.pair, free_from=0.0)
    parts = max(len(entries), 1)
    return {"served": served, "parts": len(entries), "fraction": served / parts, "floor": floor,
            "stretch": (lo, hi), "patience": patience, "window_served": in_window, "window_fraction": in_window / parts}
