"""Working-mode FK of the Par4 (par4_ros.kinematics): damped Newton on the four closure equations from
a fitted start, batched and for one joint set in plain floats, with the checks that the pose found
is the working mode's (its closed-form IK gives back q) and its status code.

Pure numpy, no ROS.
"""
from __future__ import annotations

import math
import operator

import numpy as np

from .dynamics import _cross
from .kinematics_geometry import BORDER_EPS, CHUNK, ON_HALF_2, as_batch, condition_numbers, condition_upper_bound
from .kinematics_inverse import ClosedFormInverse
from .kinematics_results import (INVALID_INPUT, JOINT_LIMITS, OUT_OF_ROTATION_RANGE, SINGULAR, SUCCESS,
                                 UNREACHABLE, FKResult)

# FK Newton steps are clipped (m, rad) so that a start far from the solution cannot jump to another
# assembly mode; the retry from the nominal pose takes smaller steps.
_STEPS_FIRST, _STEPS_RETRY = (0.2, 0.6), (0.1, 0.3)
_N_FEATURES = 15  # 1, q_i, q_i q_j (i <= j): the terms of the quadratic fit of the FK start


class WorkingModeForward(ClosedFormInverse):
    """The FK layer of Par4Kinematics: Newton on the closure equations, checked by the closed-form IK."""

    def forward(self, q, X_guess=None, max_iterations: int = 40, tolerance: float = 1e-10) -> FKResult:
        """Working-mode FK (IK(FK(q)) = q) by damped Newton on the four closure equations.

        The start is a quadratic fit of X over q (built once per model from closed-form IK samples);
        a solve that fails from there is retried from the nominal pose. X_guess (same shape as q)
        replaces the fitted start, e.g. the previous pose of a stream. Newton stops when a step is
        below `tolerance` (m, and 10 x tolerance rad): the error after it is far below that.
        """
        q, single = as_batch(q, "q")
        guess = None
        if X_guess is not None:
            guess, _ = as_batch(X_guess, "X_guess")
            if guess.shape != q.shape:
                raise ValueError("X_guess: must have the shape of q")
        if single:
            qs = q[0].tolist()
            result = self._forward_scalar(qs, None if guess is None else guess[0].tolist(),
                                          max_iterations, tolerance)
            if result[1] == UNREACHABLE:
                retry = self._forward_scalar(qs, self._nominal_guess(q[0]).tolist(), max_iterations, tolerance,
                                             _STEPS_RETRY)
                if retry[1] != UNREACHABLE:
                    result = retry
            return FKResult(*(np.asarray(v) for v in result))
        n = q.shape[0]
        if n == 0:
            empty = np.empty((0,))
            return FKResult(np.empty((0, 4)), np.empty((0,), dtype=np.int32), empty, empty, empty,
                            np.empty((0,), dtype=np.int32))
        columns = [np.empty((n, 4)), np.empty(n, dtype=np.int32), np.empty(n), np.empty(n), np.empty(n),
                   np.empty(n, dtype=np.int32)]
        with np.errstate(all="ignore"):
            for start in range(0, n, CHUNK):
                block = slice(start, min(start + CHUNK, n))
                qb = q[block]
                start_guess = self._fitted_guess(qb) if guess is None else guess[block]
                part = list(self._forward_block(qb, start_guess, max_iterations, tolerance))
                failed = np.flatnonzero(part[1] == UNREACHABLE)
                if failed.size:
                    retry = self._forward_block(qb[failed], self._nominal_guess(qb[failed]),
                                                max_iterations, tolerance, _STEPS_RETRY)
                    better = retry[1] != UNREACHABLE
                    for column, values in zip(part, retry):
                        column[failed[better]] = values[better]
                for column, values in zip(columns, part):
                    column[block] = values
        return FKResult(*columns)

    def _fit(self):
        """Least-squares quadratic X(q) over IK samples of a box around the workspace (cached)."""
        fit = getattr(self, "_fit_cache", None)
        if fit is None:
            reach = self.L + self.l
            xy = np.linspace(-0.9 * (self.R + self.L), 0.9 * (self.R + self.L), 13)
            zs = np.linspace(-0.98 * reach, -0.2 * reach, 13)
            phis = np.linspace(-self.max_yaw, self.max_yaw, 9)
            X = np.stack(np.meshgrid(xy, xy, zs, phis, indexing="ij"), axis=-1).reshape(-1, 4)
            ik = self.inverse(X)
            good = np.isfinite(ik.q).all(axis=1)
            fit = False
            if good.sum() >= 4 * _N_FEATURES:
                W, *_ = np.linalg.lstsq(_quadratic_features(ik.q[good]), X[good], rcond=None)
                fit = W
            self._fit_cache = fit
            self._fit_list = fit.T.tolist() if fit is not False else None
        return fit

    def _fitted_guess(self, q: np.ndarray) -> np.ndarray:
        W = self._fit()
        if W is False:
            return self._nominal_guess(q)
        return _quadratic_features(q) @ W

    def _fitted_guess_scalar(self, q: list) -> list:
        if self._fit() is False:
            return self._nominal_guess(np.asarray(q)).tolist()
        q0, q1, q2, q3 = q
        features = (1.0, q0, q1, q2, q3, q0 * q0, q0 * q1, q0 * q2, q0 * q3, q1 * q1, q1 * q2, q1 * q3,
                    q2 * q2, q2 * q3, q3 * q3)
        return [sum(map(operator.mul, row, features)) for row in self._fit_list]

    def _nominal_guess(self, q: np.ndarray) -> np.ndarray:
        """TCP below the base centre at the height the mean joint angle gives a square plate."""
        qm = np.mean(q, axis=-1)
        centre = np.array([0.0, self.h / 2, 0.0])  # plate centre relative to D at theta = 0
        rel = self.attach + ON_HALF_2[:, None] * np.array([0.0, self.h, 0.0]) - centre
        radial = rel[:, 0] * self._ex + rel[:, 1] * self._ey
        tangential2 = (rel[:, :2] ** 2).sum(axis=1) - radial ** 2
        gap = np.mean(radial) - self.R - self.L * np.cos(qm)
        depth2 = self.l ** 2 - np.mean(tangential2) - gap ** 2
        z = -self.L * np.sin(qm) - np.sqrt(np.maximum(depth2, 0.25 * self.l ** 2))
        guess = np.zeros(np.shape(qm) + (4,))
        guess[..., 0] = self.tool[0] - centre[0]
        guess[..., 1] = self.tool[1] - centre[1]
        guess[..., 2] = z + self.tool[2]
        return guess

    def _forward_block(self, q, guess, max_iterations, tolerance, steps=_STEPS_FIRST):
        max_step, max_yaw_step = steps
        n = q.shape[0]
        finite = np.isfinite(q).all(axis=1)
        q = np.where(finite[:, None], q, 0.0)
        X = np.where(np.isfinite(guess), guess, self._nominal_guess(q))
        sin_q, cos_q = np.sin(q), np.cos(q)
        # Elbows relative to the attachment offsets: closure is |D or C - (A_i - attach_i)| = l.
        Ax = self._px + self.L * cos_q * self._ex - self._ax
        Ay = self._py + self.L * cos_q * self._ey - self._ay
        Az = -self.L * sin_q - self._az
        iterations = np.zeros(n, dtype=np.int32)
        active = np.ones(n, dtype=bool)
        for _ in range(max_iterations):
            idx = np.flatnonzero(active)
            if idx.size == 0:
                break
            Xa = X[idx]
            lx, ly, lz, k, F, sin_t, cos_t = self._closure(Xa, Ax[idx], Ay[idx], Az[idx])
            step = self._solve_jx(lx, ly, lz, k[:, 0], k[:, 1], -F)
            # Limit the step so a poor start cannot jump to another assembly mode.
            scale = np.minimum(1.0, max_step / np.maximum(np.linalg.norm(step[:, :3], axis=1), 1e-300))
            scale = np.minimum(scale, max_yaw_step / np.maximum(np.abs(step[:, 3]), 1e-300))
            bad_step = ~np.isfinite(step).all(axis=1)
            step[bad_step] = 0.0
            step *= scale[:, None]
            X[idx] = Xa + step
            iterations[idx] += 1
            done = (np.abs(step[:, :3]).max(axis=1) < tolerance) & (np.abs(step[:, 3]) < tolerance * 10) \
                | bad_step
            active[idx[done]] = False
        return self._forward_finish(q, X, finite, iterations, Ax, Ay, Az)

    def _closure(self, X, Ax, Ay, Az):
        theta = X[:, 3:4] / self.rho
        sin_t, cos_t = np.sin(theta), np.cos(theta)
        dx = X[:, 0:1] - self.tool[0]
        dy = X[:, 1:2] - self.tool[1]
        dz = X[:, 2:3] - self.tool[2]
        lx = dx - self.h * sin_t * ON_HALF_2 - Ax
        ly = dy + self.h * cos_t * ON_HALF_2 - Ay
        lz = dz - Az
        F = 0.5 * (lx * lx + ly * ly + lz * lz - self.l ** 2)
        k = -self.h / self.rho * (lx[:, :2] * cos_t + ly[:, :2] * sin_t)
        return lx, ly, lz, k, F, sin_t[:, 0], cos_t[:, 0]

    @staticmethod
    def _solve_jx(lx, ly, lz, k0, k1, rhs):
        """Solve J_x dX = rhs using its structure (last column (k0, k1, 0, 0)), batched, (n, 4)."""
        # Eliminate dphi from rows 0 and 1; rows 2, 3 do not see it.
        # Cross products component-first ((3, n): np.cross on (n, 3) costs more than the arithmetic);
        # the dot products on contiguous (n, 3) rows, as einsum sums those (its order, its bits).
        m0 = np.stack([k1 * lx[:, 0] - k0 * lx[:, 1], k1 * ly[:, 0] - k0 * ly[:, 1],
                       k1 * lz[:, 0] - k0 * lz[:, 1]])
        m1 = np.stack([lx[:, 2], ly[:, 2], lz[:, 2]])
        m2 = np.stack([lx[:, 3], ly[:, 3], lz[:, 3]])
        r0 = k1 * rhs[:, 0] - k0 * rhs[:, 1]
        c12, c20, c01 = _cross(m1, m2), _cross(m2, m0), _cross(m0, m1)
        det = np.einsum("ij,ij->i", np.ascontiguousarray(m0.T), np.ascontiguousarray(c12.T))
        with np.errstate(divide="ignore", invalid="ignore"):
            dp = (r0 * c12 + rhs[:, 2] * c20 + rhs[:, 3] * c01) / det
            use0 = np.abs(k0) >= np.abs(k1)
            row = np.where(use0, 0, 1)
            pick = np.arange(lx.shape[0])
            l_row = np.stack([lx[pick, row], ly[pick, row], lz[pick, row]])
            k_row = np.where(use0, k0, k1)
            dphi = (rhs[pick, row] - np.einsum("ij,ij->i", np.ascontiguousarray(l_row.T),
                                               np.ascontiguousarray(dp.T))) / k_row
        return np.concatenate([dp.T, dphi[:, None]], axis=1)

    def _forward_finish(self, q, X, finite, iterations, Ax, Ay, Az):
        lx, ly, lz, k, F, sin_t, cos_t = self._closure(X, Ax, Ay, Az)
        residual = np.abs(np.sqrt(lx * lx + ly * ly + lz * lz) - self.l).max(axis=1)
        det = self._jx_det(lx.T, ly.T, lz.T, k[:, 0], k[:, 1])
        frob = np.sqrt((lx * lx + ly * ly + lz * lz).sum(axis=1) + (k * k).sum(axis=1))
        condition = condition_upper_bound(det, frob)
        suspect = ~(condition <= self.condition_max) & np.isfinite(X).all(axis=1)
        if suspect.any():
            rows = np.flatnonzero(suspect)
            jx = np.zeros((rows.size, 4, 4))
            jx[:, :, 0], jx[:, :, 1], jx[:, :, 2] = lx[rows], ly[rows], lz[rows]
            jx[:, :2, 3] = k[rows]
            condition[rows] = condition_numbers(jx)
        le = lx * self._ex + ly * self._ey
        margin = self._margin_from_le(le.T, lz.T)
        sin_q, cos_q = np.sin(q), np.cos(q)
        jq_norm = np.abs(sin_q * le + cos_q * lz).min(axis=1) / self.l
        converged = residual < 1e-9
        # The working mode: the closed-form IK of the found pose must give back q.
        ik = self.inverse(np.where(np.isfinite(X), X, 0.0)).q
        with np.errstate(invalid="ignore"):
            mode_ok = np.abs(_wrap(ik - q)).max(axis=1) < 1e-6  # IK answers in (-pi, pi]
        theta = X[:, 3] / self.rho
        code = np.full(q.shape[0], SUCCESS, dtype=np.int32)
        code[(margin < self.margin_threshold) | ~(condition <= self.condition_max)
             | (jq_norm * self.condition_max < 1.0)] = SINGULAR
        code[((q < self.q_min) | (q > self.q_max)).any(axis=1)] = JOINT_LIMITS
        code[np.abs(theta) > self.max_theta + BORDER_EPS] = OUT_OF_ROTATION_RANGE
        solved = converged & mode_ok & np.isfinite(X).all(axis=1)
        code[~solved] = UNREACHABLE
        # Newton stalled next to a solution where J_x is singular: that is over-mobility, not a miss.
        code[~solved & (residual < 1e-6) & ~(condition <= self.condition_max)] = SINGULAR
        code[~finite] = INVALID_INPUT
        X = np.where((solved & finite)[:, None], X, np.nan)
        return X, code, residual, condition, margin, iterations

    def _forward_scalar(self, q, guess, max_iterations, tolerance, steps=_STEPS_FIRST):
        """One joint set in plain floats (Newton with the structured 4x4 solve), then the checks."""
        if not all(math.isfinite(v) for v in q):
            return ([math.nan] * 4, INVALID_INPUT, math.nan, math.nan, math.nan, 0)
        if guess is None:
            guess = self._fitted_guess_scalar(q)
        if not all(math.isfinite(v) for v in guess):
            guess = self._nominal_guess(np.asarray(q)).tolist()
        L, h, rho, l2 = self.L, self.h, self.rho, self.l ** 2
        max_step, max_yaw_step = steps
        tx, ty, tz = self._tool_list
        elbows = []
        for (half2, ax, ay, az, px, py, ex, ey), qi in zip(self._chains, q):
            cq = math.cos(qi)
            elbows.append((half2, px + L * cq * ex - ax, py + L * cq * ey - ay, -L * math.sin(qi) - az))
        x, y, z, phi = guess
        iterations = 0
        for iterations in range(1, max_iterations + 1):
            theta = phi / rho
            sin_t, cos_t = math.sin(theta), math.cos(theta)
            dx, dy, dz = x - tx, y - ty, z - tz
            rows = []
            for half2, Ax, Ay, Az in elbows:
                if half2:
                    lx, ly = dx - h * sin_t - Ax, dy + h * cos_t - Ay
                else:
                    lx, ly = dx - Ax, dy - Ay
                lz = dz - Az
                k = -h / rho * (lx * cos_t + ly * sin_t) if half2 else 0.0
                rows.append((lx, ly, lz, k, -0.5 * (lx * lx + ly * ly + lz * lz - l2)))
            step = _solve4_structured(rows)
            if step is None:
                break
            sx, sy, sz, sp = step
            size = math.sqrt(sx * sx + sy * sy + sz * sz)
            scale = 1.0
            if size > max_step:
                scale = max_step / size
            if abs(sp) * scale > max_yaw_step:
                scale = max_yaw_step / abs(sp)
            x, y, z, phi = x + scale * sx, y + scale * sy, z + scale * sz, phi + scale * sp
            if max(abs(sx), abs(sy), abs(sz)) < tolerance and abs(sp) < 10 * tolerance:
                break
        # Closure residual at the final pose.
        theta = phi / rho
        sin_t, cos_t = math.sin(theta), math.cos(theta)
        dx, dy, dz = x - tx, y - ty, z - tz
        residual = 0.0
        for half2, Ax, Ay, Az in elbows:
            lx = (dx - h * sin_t if half2 else dx) - Ax
            ly = (dy + h * cos_t if half2 else dy) - Ay
            lz = dz - Az
            residual = max(residual, abs(math.sqrt(lx * lx + ly * ly + lz * lz) - self.l))
        X = [x, y, z, phi]
        finite = all(math.isfinite(v) for v in X)
        if finite and residual < 1e-9 and abs(theta) <= self.max_theta + BORDER_EPS:
            # The working mode and the pose's own status come from the closed-form IK of the result.
            q_ik, code, margin, condition = self._inverse_scalar(x, y, z, phi)
            if code != UNREACHABLE and max(abs(_wrap_scalar(a - b)) for a, b in zip(q_ik, q)) < 1e-6:
                return (np.array(X), code, residual, condition, margin, iterations)
            return ([math.nan] * 4, UNREACHABLE, residual, condition, margin, iterations)
        # Rare cases (rotation range, no convergence): the batch checks say which.
        qa = np.asarray(q, dtype=float)[None, :]
        Ax = np.array([[e[1] for e in elbows]])
        Ay = np.array([[e[2] for e in elbows]])
        Az = np.array([[e[3] for e in elbows]])
        with np.errstate(all="ignore"):
            Xb, code, residual_b, condition, margin, _ = self._forward_finish(
                qa, np.array([X]) if finite else np.full((1, 4), np.nan), np.ones(1, dtype=bool),
                np.array([iterations]), Ax, Ay, Az)
        return (Xb[0], int(code[0]), float(residual_b[0]), float(condition[0]), float(margin[0]), iterations)


def _wrap(angle):
    return (angle + np.pi) % (2 * np.pi) - np.pi


def _wrap_scalar(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


def _quadratic_features(q: np.ndarray) -> np.ndarray:
    """(n, 15): 1, q_i, q_i q_j (i <= j), in the order _fitted_guess_scalar spells out."""
    n = q.shape[0]
    out = np.empty((n, _N_FEATURES))
    out[:, 0] = 1.0
    out[:, 1:5] = q
    column = 5
    for i in range(4):
        for j in range(i, 4):
            out[:, column] = q[:, i] * q[:, j]
            column += 1
    return out


def _solve4_structured(rows):
    """Scalar J_x dX = r for rows (lx, ly, lz, k, r) with k = 0 on rows 2 and 3; None if singular."""
    (l0x, l0y, l0z, k0, r0), (l1x, l1y, l1z, k1, r1), (l2x, l2y, l2z, _, r2), (l3x, l3y, l3z, _, r3) = rows
    m0x, m0y, m0z = k1 * l0x - k0 * l1x, k1 * l0y - k0 * l1y, k1 * l0z - k0 * l1z
    rr = k1 * r0 - k0 * r1
    c12x, c12y, c12z = l2y * l3z - l2z * l3y, l2z * l3x - l2x * l3z, l2x * l3y - l2y * l3x
    det = m0x * c12x + m0y * c12y + m0z * c12z
    if det == 0.0 or not math.isfinite(det):
        return None
    c20x, c20y, c20z = l3y * m0z - l3z * m0y, l3z * m0x - l3x * m0z, l3x * m0y - l3y * m0x
    c01x, c01y, c01z = m0y * l2z - m0z * l2y, m0z * l2x - m0x * l2z, m0x * l2y - m0y * l2x
    dx = (rr * c12x + r2 * c20x + r3 * c01x) / det
    dy = (rr * c12y + r2 * c20y + r3 * c01y) / det
    dz = (rr * c12z + r2 * c20z + r3 * c01z) / det
    if abs(k0) >= abs(k1):
        dphi = (r0 - l0x * dx - l0y * dy - l0z * dz) / k0
    else:
        dphi = (r1 - l1x * dx - l1y * dy - l1z * dz) / k1
    return dx, dy, dz, dphi


__all__ = ["WorkingModeForward"]
