"""The overlap of a symmetric arch planned as one: the horizontal acceleration and z's stop over the
top share the tool-point budget along the way (a split that varies along the arch), instead of the
constant split of arch_search.py.

After the upward crossing (z at speed u, acceleration -b1) the tool point's acceleration (a_x, a_z)
moves along five straight pieces of constant jerk, while x accelerates from rest to its cruise:
  1  x ramps up at the full jerk j, z holds -b1             (a_x up to sqrt(a^2 - b1^2))
  2  (a_x, a_z) slides to (a_h, -k_z a) on the circle |a| = a, at |j| = j
  3  x holds a_h = sqrt(1 - k_z^2) a, z brakes at k_z a
  4  (a_x, a_z) slides to (a_2, -b3) on the circle, at |j| = j
  5  both accelerations fall to zero together, at |j| = j: x cruises, and z is at rest at its apex
Every piece is a straight segment in the (a_x, a_z) plane between points within the circle |a| <= a
(|a|^2 is a convex quadratic in t on it: its ends bound it), and its jerk vector has a constant
length <= j, so |a| and |j| hold exactly, by construction. z comes to rest (v = a = 0) at the end of
piece 5, at the height the pieces give (at most the top of the arch); the descent and x's deceleration
are the time reversal, so the arch must be symmetric (same rise and fall, same end accelerations).
The speed: x's speed grows and z's falls monotonically on each piece split where a_z changes sign, so
|v| is bounded by the piece ends (checked, never sampled).

This is the structure of the time-optimal arch (tools/arch_time_bound.py, solved and printed): z brakes
hard while x's acceleration ramps up, little while x accelerates, and hard again while x's acceleration
ramps down, reaching its apex just as x starts to cruise. The search: for the vertical share k_z
(golden section on 0.6-1.05 x the constant split's share), b1 balances the rise's crossing speed
against the stop's, and b3 is the end braking that brings z to rest exactly at the top (both secant
steps, warm-started from the neighbouring share); all closed forms (z's speed lost and rest height are
the integral and the first moment of its braking) but the rise time (ruckig, via _ArchPhases).
plan_arch takes it where it is faster than the constant split (the slow Adept cycle; not the fast one).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from .arch_search import _ArchPhases, _reach_speed, golden_section
from .splines import JerkSpline

_SHRINK = 1.0 - 1e-9  # strictly inside the limits (rounding of the closed forms)


@dataclass(frozen=True)
class Overlap:
    """One planned overlap: the pieces (duration, jerk) of x from rest and of z from the crossing."""
    total: float               # the arch's duration (s)
    vertical_share: float      # k_z
    speed: float               # u, z's speed at the crossings
    braking: float             # b1: z's acceleration at the upward crossing is -b1
    end_braking: float         # b3
    apex: float                # z's rest height above the clearance (<= top)
    cruise: float              # x's cruise speed
    hold: float                # x's acceleration on piece 3 (a_h)
    x_pieces: tuple
    z_pieces: tuple
    rise_time: float
    horizontal_time: float


def _integrate(pieces, p: float, v: float, a: float):
    for duration, jerk in pieces:
        p, v, a = (p + duration * (v + duration * (a / 2 + duration * jerk / 6)),
                   v + duration * (a + duration * jerk / 2), a + duration * jerk)
    return p, v, a


def _braking_moments(pieces) -> tuple[float, float, float]:
    """(duration, speed lost, first moment of the braking) of z's pieces ((duration, b_start, b_end),
    braking b = -a_z linear on each): from a crossing at speed u = the speed lost, z comes to rest at
    the height u T - the integral of the lost speed = the integral of t b(t) dt (by parts)."""
    elapsed = lost = moment = 0.0
    for duration, b_start, b_end in pieces:
        lost += (b_start + b_end) * duration / 2
        moment += b_start * (elapsed * duration + duration * duration / 2) \
            + (b_end - b_start) * (elapsed * duration / 2 + duration * duration / 3)
        elapsed += duration
    return elapsed, lost, moment


def _design(k_z: float, b1: float, b3: float, a: float, j: float, cruise: float):
    """The five pieces for one choice: (x pieces, z pieces as (duration, b_start, b_end), u, apex),
    or None when x would reach its cruise speed before piece 3 could start."""
    b2 = k_z * a
    a_h = math.sqrt(max(a * a - b2 * b2, 0.0))
    a1 = min(math.sqrt(max(a * a - b1 * b1, 0.0)), a_h)
    a2 = min(math.sqrt(max(a * a - b3 * b3, 0.0)), a_h)
    t1 = a1 / j
    t2 = math.hypot(a_h - a1, b1 - b2) / j
    t4 = math.hypot(a_h - a2, b3 - b2) / j
    t5 = math.hypot(a2, b3) / j
    gained = a1 * t1 / 2 + (a1 + a_h) * t2 / 2 + (a_h + a2) * t4 / 2 + a2 * t5 / 2
    t3 = (cruise - gained) / a_h if a_h > 0 else -1.0
    if t3 < 0:
        return None
    x_pieces = ((t1, 0.0, a1), (t2, a1, a_h), (t3, a_h, a_h), (t4, a_h, a2), (t5, a2, 0.0))
    z_pieces = ((t1, b1, b1), (t2, b1, b2), (t3, b2, b2), (t4, b2, b3), (t5, b3, 0.0))
    _, u, apex = _braking_moments(z_pieces)
    return x_pieces, z_pieces, u, apex


def _as_jerks(pieces, sign: float = 1.0):
    """(duration, jerk) of pieces given as (duration, value at start, value at end) of an acceleration
    (sign 1) or a braking (sign -1)."""
    return tuple((d, sign * (end - start) / d if d > 0 else 0.0) for d, start, end in pieces)


def _speed_bound(x_pieces, z_pieces, u: float, b1: float) -> float:
    """An upper bound on the tool point's speed while x accelerates: on each piece (split where a_z
    changes sign and in quarters) x's speed only grows (a_x >= 0) and z's is monotone, so |v|^2 <=
    v_x(end)^2 + max(v_z(start)^2, v_z(end)^2)."""
    x_state, z_state = (0.0, 0.0, 0.0), (0.0, u, -b1)
    peak = 0.0
    for (duration, x_jerk), (_, z_jerk) in zip(x_pieces, z_pieces):
        cuts = [0.0, duration]
        if z_jerk != 0.0:
            zero = -z_state[2] / z_jerk
            if 0.0 < zero < duration:
                cuts.append(zero)
        cuts += [duration * k / 4 for k in (1, 2, 3)]
        cuts.sort()
        for left, right in zip(cuts, cuts[1:]):
            _, vx, _ = _integrate(((right, x_jerk),), *x_state)
            _, vz_left, _ = _integrate(((left, z_jerk),), *z_state)
            _, vz_right, _ = _integrate(((right, z_jerk),), *z_state)
            peak = max(peak, vx * vx + max(vz_left * vz_left, vz_right * vz_right))
        x_state = _integrate(((duration, x_jerk),), *x_state)
        z_state = _integrate(((duration, z_jerk),), *z_state)
    return math.sqrt(peak)


def pieces_spline(pieces, p: float, v: float, a: float) -> JerkSpline:
    """A JerkSpline of constant-jerk pieces (duration, jerk) from the state (p, v, a)."""
    kept = [(duration, jerk) for duration, jerk in pieces if duration > 0]
    starts, ps, vs, accs, jerks, elapsed = [], [], [], [], [], 0.0
    for duration, jerk in kept:
        starts.append(elapsed)
        ps.append(p)
        vs.append(v)
        accs.append(a)
        jerks.append(jerk)
        p, v, a = _integrate(((duration, jerk),), p, v, a)
        elapsed += duration
    return JerkSpline(np.array(starts), np.array(ps), np.array(vs), np.array(accs), np.array(jerks), elapsed)


def _secant(f, memory: list, lo: float, hi: float, tolerance: float) -> float | None:
    """The largest x found in [lo, hi] with -tolerance < f(x) <= 0 (f increasing): secant steps from
    memory = [x, slope] of the neighbouring search's root (updated here), bisection of the bracket
    found so far where a step would leave it. None if no x with f(x) <= 0 turns up."""
    best = None
    xa = min(max(memory[0], lo), hi)
    fa = f(xa)
    step = 1e-2 * (hi - lo)  # no slope known yet: a small step towards the root
    if memory[1] is not None and math.isfinite(fa):
        step = min(abs(fa / memory[1]), 0.25 * (hi - lo))
    xb = xa - math.copysign(step, fa) if math.isfinite(fa) else 0.5 * (lo + xa)
    xb = min(max(xb, lo), hi)
    fb = f(xb)
    for _ in range(40):
        for x, fx in ((xa, fa), (xb, fb)):
            if fx <= 0:
                if x >= lo:
                    lo = x
                    best = x
                    if fx > -tolerance:
                        if math.isfinite(fa) and math.isfinite(fb) and xb != xa and fb != fa:
                            memory[1] = (fb - fa) / (xb - xa)
                        memory[0] = x
                        return x
            elif x < hi:
                hi = x
        if hi - lo < 1e-12 * (1.0 + abs(hi)):
            break
        finite = math.isfinite(fa) and math.isfinite(fb) and fb != fa
        x = xb - fb * (xb - xa) / (fb - fa) if finite else math.nan
        if not lo < x < hi:  # also NaN: no step from an infinite value
            x = 0.5 * (lo + hi)
        if x == xb:
            break
        xa, fa, xb, fb = xb, fb, x, f(x)
    return best


@lru_cache(maxsize=256)
def best_overlap(rise: float, top: float, distance: float, yaw_time: float, trans: tuple,
                 end_acceleration: float = 0.0, share_hint: float = 0.2,
                 to_beat: float = math.inf, braking_hint: float | None = None) -> Overlap | None:
    """The fastest symmetric arch of this construction near the constant split's share (share_hint),
    or None if none fits (then the constant split). to_beat: the constant split's time; the search
    stops after its first share when that is slower by more than 0.03 % (the refinement gains less
    than that near the best share, so the constant split would be taken anyway). braking_hint: where
    the search for b1 starts (the constant split's crossing braking: close to it)."""
    v, a_limit, j_limit = (float(x) for x in trans)
    if distance <= 0 or top <= 0:
        return None
    a, j = a_limit * _SHRINK, j_limit * _SHRINK
    a_squared = a * a
    cruise = v * (1.0 - 2e-5)
    phases = _ArchPhases(rise, rise, top, distance, trans, (end_acceleration, end_acceleration))
    b1_start = 0.4 * a if braking_hint is None else min(max(braking_hint, -0.5 * a), 0.95 * a)
    hints = {"b1": [b1_start, None], "b3": [0.65 * a, None]}  # [root, slope] of the last solve

    def solve(k_z: float):
        """(b1, b3, u) at this share: the crossing where the rise's speed meets the stop's (the stop
        side), and the end braking that brings z to rest exactly at the top; None if none."""
        b2 = k_z * a
        a_h = math.sqrt(a * a - b2 * b2)

        def stop_speed(b1: float) -> float:
            a1 = min(math.sqrt(max(a * a - b1 * b1, 0.0)), a_h)
            t1, t2 = a1 / j, math.hypot(a_h - a1, b1 - b2) / j
            head_time = t1 + t2
            head_lost = b1 * t1 + (b1 + b2) * t2 / 2
            head_moment = b1 * t1 * t1 / 2 + b1 * (t1 * t2 + t2 * t2 / 2) + (b2 - b1) * (t1 * t2 / 2 + t2 * t2 / 3)
            head_gained = a1 * t1 / 2 + (a1 + a_h) * t2 / 2
            left = cruise - head_gained  # t3's numerator starts with it (left to right: the same floats)

            def tail(b3: float) -> tuple[float, float, float]:
                """t3, t4, t5 of pieces 3-5 for the end braking b3 (max() and min() spelt out: the
                same values, NaN and the sign of a zero included, without the builtin calls)."""
                rest = a_squared - b3 * b3
                if rest < 0.0:
                    rest = 0.0
                a2 = math.sqrt(rest)
                if a_h < a2:
                    a2 = a_h
                t4, t5 = math.hypot(a_h - a2, b3 - b2) / j, math.hypot(a2, b3) / j
                return (left - (a_h + a2) * t4 / 2 - a2 * t5 / 2) / a_h, t4, t5

            def height(b3: float) -> float:  # pieces 3-5 added to the fixed head: the moments
                t3, t4, t5 = tail(b3)
                if t3 < 0:
                    return math.inf
                e3 = head_time + t3
                e4 = e3 + t4
                moment = (head_moment + b2 * (head_time * t3 + t3 * t3 / 2)
                          + b2 * (e3 * t4 + t4 * t4 / 2) + (b3 - b2) * (e3 * t4 / 2 + t4 * t4 / 3)
                          + b3 * (e4 * t5 / 2 + t5 * t5 / 6))
                return moment - top

            b3 = _secant(height, hints["b3"], 0.0, a, 2e-8 * top)
            if b3 is None:
                return None
            # the speed lost, for the root only (the same pieces as its height: a pure function)
            t3, t4, t5 = tail(b3)
            return b3, head_lost + b2 * t3 + (b2 + b3) * t4 / 2 + b3 * t5 / 2

        stops = {}

        def gap(b1: float) -> float:
            reach, accel = _reach_speed(rise, a_limit, j_limit, -b1, end_acceleration)
            if abs(accel + b1) > 1e-9 * a_limit:
                return math.inf
            found = stop_speed(b1)
            if found is None:
                return math.inf
            stops[b1] = found
            return found[1] - reach  # grows with b1: the stop allows more, the rise reaches less

        b1 = _secant(gap, hints["b1"], -0.5 * a, 0.95 * a, 1e-5 * v)
        if b1 is None or b1 not in stops:
            return None
        return b1, stops[b1][0], stops[b1][1]

    choices: dict[float, Overlap | None] = {}

    def total(k_z: float) -> float:
        if k_z not in choices:
            choices[k_z] = None
            found = solve(k_z)
            if found is not None:
                b1, b3, _ = found
                x_pieces, z_pieces, u, apex = _design(k_z, b1, b3, a, j, cruise)
                x_jerks, z_jerks = _as_jerks(x_pieces), _as_jerks(z_pieces, -1.0)
                x_distance, _, _ = _integrate(x_jerks, 0.0, 0.0, 0.0)
                accel_time = sum(duration for duration, _, _ in x_pieces)
                x_time = 2 * accel_time + (distance - 2 * x_distance) / cruise
                rise_time = phases.outer_time(True, u, -b1) if apex <= top * (1 + 1e-9) else None
                # the outer phases peak at u + b1^2 / (2 j) before braking into the crossing
                peak = u + max(b1, 0.0)**2 / (2 * j_limit)
                if rise_time is not None and distance >= 2 * x_distance and x_time >= yaw_time and peak < v:
                    choices[k_z] = Overlap(2 * rise_time + x_time, k_z, u, b1, b3, apex, cruise,
                                           x_pieces[2][1], x_jerks, z_jerks, rise_time, x_time)
        return math.inf if choices[k_z] is None else choices[k_z].total

    # The best share lies a little below the constant split's (z brakes harder at both ends of x's
    # acceleration here): a golden section on [0.6, 1.05] x the hint.
    lo, hi = 0.6 * share_hint, min(1.05 * share_hint, 0.9)
    ratio = (math.sqrt(5) - 1) / 2
    if total(lo + ratio * (hi - lo)) > to_beat * (1 + 3e-4):  # golden_section's first share
        return None
    golden_section(total, lo, hi, 3)
    found = [choice for choice in choices.values() if choice is not None]
    if not found:
        return None
    best = min(found, key=lambda ch: ch.total)
    if _speed_bound(best.x_pieces, best.z_pieces, best.speed, best.braking) > v * _SHRINK:
        return None  # z still too fast where x nears its cruise speed: the constant split's speed fit
    return best
