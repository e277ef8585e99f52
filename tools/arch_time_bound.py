#!/usr/bin/env python3
"""Time-optimal lower bound for one Adept arch (half cycle) with jerk-limited tool-point limits.

The arch: from rest at the pick point, up, across `distance`, down, to rest at the place point, with
  |v| <= v, |a| <= a, |j| <= j for the tool point's (x, z) vector (Euclidean; --per-axis: each axis),
  x at rest until t1 and after t2, z >= clearance on [t1, t2], 0 <= z <= lift always,
  z at rest (zero speed and acceleration) at both ends.
The round trip (the Adept cycle figure) is two mirrored arches, so the cycle bound is 2 x the arch's.

For a duration T on a grid of N steps and crossing steps k1, k2 = N - k1, the largest horizontal
distance is a convex problem: linear dynamics and bounds, the Euclidean norms second-order cones. It is
solved with clarabel (an interior-point conic solver; pinned in tools/requirements-study.txt). A polygon
LP with scipy's HiGHS was tried first and abandoned: jerk increments per step (j dt^3 ~ 3e-7 m) sit
far below HiGHS' absolute tolerances next to the 0.3 m positions, and its statuses came back unreliable.
Two discretisations bracket the continuous optimum:
  restricted  piecewise-constant jerk on the grid (a real trajectory; velocity, acceleration and
              position checked at the grid points, which for a and j is exact and for v and z misses
              less than j dt^2 / 8 and a dt^2 / 8): the smallest N reaching `distance` gives a feasible
              arch time -> UPPER bound (up to those sub-step excesses, ~1e-5 relative);
  relaxed     each of the three jerk integrals over a step only bounded by its own disc, x merely at
              rest at grid points <= k1 and >= k2, z >= clearance only strictly inside: every continuous
              trajectory satisfies these, so if even this misses `distance`, T > N dt -> LOWER bound.
The crossing step k1 is searched (coarse scan + ternary search; the optimum is symmetric in time,
checked by a 2-D scan over (t1, T - t2) during the study). The extra distance per step is v dt at the
optimum (a cruise at full speed), which is used to estimate the continuous optimum between grid points.

Usage: tools/arch_time_bound.py v a j clearance [--lift 0.025] [--distance 0.305] [--dt 2.5e-4] [--per-axis]
Example: tools/arch_time_bound.py 3.8 130 20000 0.005   (about 10 s at dt = 0.25 ms; --dt 1e-4 about 2 min)
"""
from __future__ import annotations

import argparse
import math
import time

import clarabel
import numpy as np
import scipy.sparse as sp


class ArchProgramme:
    """The max-distance SOCP for one arch, in units where a = j = 1 (keeps the solver well scaled)."""

    def __init__(self, v: float, a: float, j: float, clearance: float, lift: float, per_axis: bool):
        self.time_unit = a / j
        self.length_unit = a * self.time_unit ** 2
        self.v = v * self.time_unit / self.length_unit
        self.clearance = clearance / self.length_unit
        self.lift = lift / self.length_unit
        self.per_axis = per_axis

    def max_distance(self, duration: float, steps: int, k1: int, k2: int, relaxed: bool) -> float:
        """Largest x displacement in m, or -inf if z cannot keep the clearance on [k1, k2]."""
        n = steps
        dt = duration / self.time_unit / n
        inputs = 3 if relaxed else 1
        per_axis_vars = 3 * (n + 1) + inputs * n
        P, V, A, U = 0, n + 1, 2 * (n + 1), 3 * (n + 1)

        def col(axis, block, k, which=0):
            k = np.atleast_1d(np.asarray(k))
            return axis * per_axis_vars + block + (k * inputs + which if block == U else k)

        rows, cols, vals, rhs = [], [], [], []

        def add(terms, bound):
            """Rows sum(coefficient * variable) (+ slack) = bound, one per entry of the index arrays."""
            count = len(terms[0][0])
            first = sum(len(r) for r in rhs)
            for index, coefficient in terms:
                rows.append(first + np.arange(count)); cols.append(index)
                vals.append(np.broadcast_to(np.asarray(coefficient, float), (count,)))
            rhs.append(np.broadcast_to(np.asarray(bound, float), (count,)))

        # exact triple-integrator steps; relaxed: separate inputs for the p, v and a increments
        which_p, which_v, which_a = (0, 1, 2) if relaxed else (0, 0, 0)
        ks = np.arange(n)
        for axis in (0, 1):
            add([(col(axis, P, ks + 1), 1), (col(axis, P, ks), -1), (col(axis, V, ks), -dt),
                 (col(axis, A, ks), -dt * dt / 2), (col(axis, U, ks, which_p), -dt ** 3 / 6)], 0)
            add([(col(axis, V, ks + 1), 1), (col(axis, V, ks), -1), (col(axis, A, ks), -dt),
                 (col(axis, U, ks, which_v), -dt * dt / 2)], 0)
            add([(col(axis, A, ks + 1), 1), (col(axis, A, ks), -1), (col(axis, U, ks, which_a), -dt)], 0)
        fixed = [col(axis, block, 0) for axis in (0, 1) for block in (P, V, A)]
        fixed += [col(1, P, n), col(1, V, n), col(1, A, n), col(0, V, n), col(0, A, n)]
        still = np.r_[0:k1, k2:n]
        fixed += [col(0, U, still, which) for which in range(inputs)]
        if relaxed:  # the steps containing t1 and t2 are free, the grid points around them at rest
            fixed += [col(0, P, k1), col(0, V, k1), col(0, A, k1), col(0, V, k2), col(0, A, k2)]
        fixed = np.concatenate(fixed)
        add([(fixed, 1)], 0)
        equalities = sum(len(r) for r in rhs)
        z = col(1, P, np.arange(n + 1))
        add([(z, 1)], self.lift)
        add([(z, -1)], 0.0)
        above = np.arange(k1 + 1, k2) if relaxed else np.arange(k1, k2 + 1)
        add([(col(1, P, above), -1)], -self.clearance)
        groups = [(V, self.v, n + 1, 0), (A, 1.0, n + 1, 0)] + [(U, 1.0, n, m) for m in range(inputs)]
        if self.per_axis:
            for axis in (0, 1):
                for block, limit, count, which in groups:
                    index = col(axis, block, np.arange(count), which)
                    add([(index, 1)], limit)
                    add([(index, -1)], limit)
        inequalities = sum(len(r) for r in rhs) - equalities
        cones = [clarabel.ZeroConeT(equalities), clarabel.NonnegativeConeT(inequalities)]
        if not self.per_axis:
            # (limit, x, z) in the second-order cone, one cone of three rows per vector
            first = sum(len(r) for r in rhs)
            for block, limit, count, which in groups:
                base = first + 3 * np.arange(count)
                rows += [base + 1, base + 2]
                cols += [col(0, block, np.arange(count), which), col(1, block, np.arange(count), which)]
                vals += [np.full(count, -1.0), np.full(count, -1.0)]
                cone_rhs = np.zeros(3 * count); cone_rhs[0::3] = limit
                rhs.append(cone_rhs)
                first += 3 * count
                cones += [clarabel.SecondOrderConeT(3)] * count
        total_rows = sum(len(r) for r in rhs)
        matrix = sp.csc_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                               shape=(total_rows, 2 * per_axis_vars))
        cost = np.zeros(2 * per_axis_vars)
        cost[col(0, P, n)] = -1.0
        settings = clarabel.DefaultSettings()
        settings.verbose = False
        settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = 1e-9
        solution = clarabel.DefaultSolver(sp.csc_matrix((2 * per_axis_vars,) * 2), cost, matrix,
                                          np.concatenate(rhs), cones, settings).solve()
        status = str(solution.status)
        if "Infeasible" in status or "Solved" not in status:
            return -math.inf
        return float(np.asarray(solution.x)[col(0, P, n)][0]) * self.length_unit


def rise_time(height: float, a: float, j: float) -> float:
    """Shortest time for z to rise `height` from rest (full jerk, then full acceleration)."""
    ramp = a / j
    if j * ramp ** 3 / 6 >= height:
        return (6 * height / j) ** (1 / 3)
    z0, v0 = j * ramp ** 3 / 6, j * ramp ** 2 / 2
    return ramp + (-v0 + math.sqrt(v0 * v0 + 2 * a * (height - z0))) / a


def best_crossing(programme, steps, dt, relaxed, first, cache_log):
    """Largest distance over the symmetric crossing step k1 (scan, then ternary search)."""
    duration = steps * dt
    values = {}

    def value(k1):
        if k1 not in values:
            values[k1] = programme.max_distance(duration, steps, k1, steps - k1, relaxed)
            cache_log.append(k1)
        return values[k1]

    scan = np.unique(np.linspace(first, first + max(8, int(0.006 / dt)), 7).astype(int))
    best = int(max(scan, key=value))
    position = list(scan).index(best)
    lo, hi = scan[max(0, position - 1)], scan[min(len(scan) - 1, position + 1)]
    while hi - lo > 2:
        m1, m2 = lo + (hi - lo) // 3, hi - (hi - lo) // 3
        if value(m1) < value(m2):
            lo = m1
        else:
            hi = m2
    best = max(range(lo, hi + 1), key=value)
    return value(best), best


def bound(v, a, j, clearance, lift=0.025, distance=0.305, dt=2.5e-4, per_axis=False, verbose=True):
    programme = ArchProgramme(v, a, j, clearance, lift, per_axis)
    # z alone must reach the clearance before x may move; relaxed allows one step earlier
    first = max(1, int(math.floor(rise_time(clearance, a, j) / dt)) - 1)
    out = {}
    for relaxed in (False, True):
        found: dict[int, tuple[float, int]] = {}

        def reach(steps):
            if steps not in found:
                started, log = time.perf_counter(), []
                found[steps] = best_crossing(programme, steps, dt, relaxed, first, log)
                if verbose:
                    print(f"  {'relaxed' if relaxed else 'restricted'}: T = {steps * dt * 1e3:.3f} ms reaches "
                          f"{found[steps][0] * 1e3:.3f} mm (t1 = {found[steps][1] * dt * 1e3:.2f} ms, "
                          f"{len(log)} solves, {time.perf_counter() - started:.1f} s)", flush=True)
            return found[steps][0]

        # the rest-to-rest horizontal move alone at full limits plus the two rises is close to the answer
        steps = int(round((2 * rise_time(clearance, a, j) + distance / v + v / a + a / j) / dt))
        for _ in range(4):  # each extra step adds about v dt of cruise
            gap = distance - reach(steps)
            if not math.isfinite(gap):
                steps += int(0.005 / dt)
                continue
            move = int(math.ceil(gap / (v * dt))) if gap > 0 else int(math.floor(gap / (v * dt)))
            if move == 0:
                break
            steps += move
        while reach(steps) < distance:
            steps += 1
        while reach(steps - 1) >= distance:
            steps -= 1
        below, above = reach(steps - 1), reach(steps)
        estimate = (steps - 1 + (distance - below) / (above - below)) * dt
        if relaxed:
            out["lower"] = (steps - 1) * dt            # nothing reaches the distance within (steps - 1) dt
            out["relaxed_estimate"] = estimate
        else:
            out["upper"] = steps * dt
            out["estimate"] = estimate
            out["crossing"] = found[steps][1] * dt
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("v", type=float, help="speed limit, m/s")
    parser.add_argument("a", type=float, help="acceleration limit, m/s^2")
    parser.add_argument("j", type=float, help="jerk limit, m/s^3")
    parser.add_argument("clearance", type=float, help="clearance height above the end points, m")
    parser.add_argument("--lift", type=float, default=0.025, help="arch top above the end points, m")
    parser.add_argument("--distance", type=float, default=0.305, help="horizontal distance, m")
    parser.add_argument("--dt", type=float, default=2.5e-4, help="grid step, s (0.1 ms: a few minutes)")
    parser.add_argument("--per-axis", action="store_true", help="bound x and z separately")
    args = parser.parse_args()
    started = time.perf_counter()
    result = bound(args.v, args.a, args.j, args.clearance, args.lift, args.distance, args.dt, args.per_axis)
    kind = "per-axis" if args.per_axis else "tool-point"
    print(f"{kind} v={args.v:g} a={args.a:g} j={args.j:g} clearance={args.clearance * 1e3:g} mm "
          f"lift={args.lift * 1e3:g} mm distance={args.distance * 1e3:g} mm, grid {args.dt * 1e3:g} ms "
          f"({time.perf_counter() - started:.0f} s)")
    print(f"  arch: {result['lower'] * 1e3:.3f} ms < T* <= {result['upper'] * 1e3:.3f} ms, "
          f"estimate {result['estimate'] * 1e3:.3f} ms (relaxed grid estimate {result['relaxed_estimate'] * 1e3:.3f}); "
          f"x starts at {result['crossing'] * 1e3:.2f} ms")
    print(f"  cycle (2 arches): {2 * result['lower']:.4f} s < T* <= {2 * result['upper']:.4f} s, "
          f"estimate {2 * result['estimate']:.4f} s")


if __name__ == "__main__":
    main()
