"""Closed-form IK of the Par4 in the elbows-out working mode (par4_ros.kinematics), batched and for
one pose in plain floats, with the status code and internal-singularity margin of each pose.

Pure numpy, no ROS.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .kinematics_geometry import BORDER_EPS, CHUNK, TRIPLES, KinematicsGeometry, as_batch, condition_numbers
from .kinematics_results import (INVALID_INPUT, JOINT_LIMITS, OUT_OF_ROTATION_RANGE, SINGULAR, SUCCESS,
                                 UNREACHABLE, IKResult)
from .model import N_CHAINS


@dataclass(frozen=True)
class InverseParts:
    """Block IK output plus its chain-first (4, n) intermediates: the legs l_i = B_i - A_i (lx, ly, lz),
    l_i . e_i (le), sin/cos q_i, and sin/cos of the plate angle theta (n,). Rows without a usable IK
    hold meaningless values there (q, margin are NaN)."""

    q: np.ndarray
    code: np.ndarray
    margin: np.ndarray
    lx: np.ndarray
    ly: np.ndarray
    lz: np.ndarray
    le: np.ndarray
    sin_q: np.ndarray
    cos_q: np.ndarray
    sin_t: np.ndarray
    cos_t: np.ndarray
    k: np.ndarray  # (2, n): J_x's last column on chains 0 and 1 (zero on 2 and 3)
    det: np.ndarray  # (n,) det J_x
    cross_23: tuple  # l_2 x l_3, three (n,) arrays


class ClosedFormInverse(KinematicsGeometry):
    """The IK layer of Par4Kinematics: the geometry's constants, and the closed-form IK on them."""

    def inverse(self, X) -> IKResult:
        """Closed-form IK in the elbows-out working mode, with a status code per pose."""
        X, single = as_batch(X, "X")
        if single:
            q, code, margin = self.inverse_one(*X[0].tolist())
            return IKResult(np.array(q), np.array(code), np.array(margin))
        n = X.shape[0]
        q = np.empty((n, N_CHAINS))
        code = np.empty(n, dtype=np.int32)
        margin = np.empty(n)
        with np.errstate(all="ignore"):  # non-finite rows are masked and reported by code
            for start in range(0, n, CHUNK):
                block = slice(start, min(start + CHUNK, n))
                q[block], code[block], margin[block] = self._inverse_block(X[block])
        return IKResult(q, code, margin)

    def inverse_one(self, x: float, y: float, z: float, phi: float) -> tuple[list[float], int, float]:
        """IK of one pose in plain floats: (q, code, margin), as inverse() gives for a (4,) pose, without
        its array wrapping (a service answering one pose spends its time here, not in numpy)."""
        q, code, margin, _ = self._inverse_scalar(float(x), float(y), float(z), float(phi))
        return q, code, margin

    def _inverse_block(self, X: np.ndarray):
        parts = self._inverse_parts(X)
        return parts.q, parts.code, parts.margin

    def _inverse_parts(self, X: np.ndarray, all_finite: bool = False) -> InverseParts:
        """The block IK and the intermediate chain-first quantities the Jacobians are made of (the
        dynamics reuses them instead of rebuilding the legs from q). Call under np.errstate(all=...).
        all_finite: the caller has checked that X is finite (the check is then skipped)."""
        # Chain-first layout: (4, n) arrays, so per-chain rows and reductions over chains are contiguous.
        if all_finite or np.isfinite(X).all():  # the usual case, without the per-row reduction
            finite = np.ones(X.shape[0], dtype=bool)
        else:
            finite = np.isfinite(X).all(axis=1)
            X = np.where(finite[:, None], X, 0.0)
        x, y, z, phi = np.ascontiguousarray(X.T)
        in_range = np.abs(phi) <= self.max_yaw + BORDER_EPS
        theta = phi * (1.0 / self.rho)
        sin_t, cos_t = np.sin(theta), np.cos(theta)
        half2 = self._half2_col
        bx = (x - self.tool[0]) + self._ax_col - (self.h * half2) * sin_t
        by = (y - self.tool[1]) + self._ay_col + (self.h * half2) * cos_t
        bz = (z - self.tool[2]) + self._az_col
        wx, wy = bx - self._px_col, by - self._py_col
        we = wx * self._ex_col + wy * self._ey_col
        # r cos(q - beta) = K solved without trigonometric calls on (4, n) arrays (they dominate the
        # cost): with r^2 = we^2 + bz^2 and s = sqrt(r^2 - K^2), the elbows-out root has
        # cos q = (we K - bz s) / r^2 and sin q = (-bz K - we s) / r^2.
        r2 = we * we + bz * bz
        K = (wx * wx + wy * wy + bz * bz + (self.L ** 2 - self.l ** 2)) * (0.5 / self.L)
        disc = r2 - K * K
        reach = ((disc >= -BORDER_EPS * r2) & (r2 > 0)).all(axis=0)
        s = np.sqrt(np.maximum(disc, 0.0))
        inv_r2 = 1.0 / r2
        cos_q = (we * K - bz * s) * inv_r2
        sin_q = (-bz * K - we * s) * inv_r2
        q = np.arctan2(sin_q, cos_q)
        reach &= np.isfinite(q).all(axis=0)  # overflow of huge finite inputs lands here as NaN
        L_cos = self.L * cos_q
        lx = wx - L_cos * self._ex_col
        ly = wy - L_cos * self._ey_col
        lz = bz + self.L * sin_q
        le = lx * self._ex_col + ly * self._ey_col
        # J_q = diag(l . dA/dq), normalised by its best value L l: 0 means under-mobility.
        jq_norm = np.abs(sin_q * le + cos_q * lz).min(axis=0) * (1.0 / self.l)
        margin = self._margin_from_le(le, lz)
        # J_x's last column: k_i = l_i . dB_i/dphi on half 2 (chains 0, 1), zero on half 1.
        k = (-self.h / self.rho) * (lx[:2] * cos_t + ly[:2] * sin_t)
        det, cross_23 = self._jx_det_parts(lx, ly, lz, k[0], k[1])
        cond_bad = self._jx_condition_exceeds(lx, ly, lz, k[0], k[1], det)
        limits = ((q < self.q_min) | (q > self.q_max)).any(axis=0)
        singular = (margin < self.margin_threshold) | (jq_norm * self.condition_max < 1.0) | cond_bad
        code = np.where(singular, SINGULAR, SUCCESS).astype(np.int32)
        code[limits] = JOINT_LIMITS
        code[~reach] = UNREACHABLE
        code[~in_range] = OUT_OF_ROTATION_RANGE
        code[~finite] = INVALID_INPUT
        q = q.T
        unusable = ~(reach & in_range & finite)
        if unusable.any():
            q = q.copy()
            q[unusable] = np.nan
            margin[unusable] = np.nan
        return InverseParts(q, code, margin, lx, ly, lz, le, sin_q, cos_q, sin_t, cos_t, k, det, cross_23)

    def _inverse_scalar(self, x: float, y: float, z: float, phi: float):
        """One pose in plain floats (numpy's per-call overhead would dominate a single IK).

        Returns q, code, margin and the condition number of J_x (an upper bound when below the limit)."""
        nan4 = [math.nan] * 4
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z) and math.isfinite(phi)):
            return nan4, INVALID_INPUT, math.nan, math.nan
        if abs(phi) > self.max_yaw + BORDER_EPS:
            return nan4, OUT_OF_ROTATION_RANGE, math.nan, math.nan
        L, l, h = self.L, self.l, self.h
        theta = phi / self.rho
        sin_t, cos_t = math.sin(theta), math.cos(theta)
        tx, ty, tz = self._tool_list
        dx, dy, dz = x - tx, y - ty, z - tz
        cx, cy = dx - h * sin_t, dy + h * cos_t
        c_const = L * L - l * l
        q, lxs, lys, lzs, a_n, b_n, ks = [], [], [], [], [], [], []
        jq_min = math.inf
        for half2, ax, ay, az, px, py, ex, ey in self._chains:
            bx, by = (cx + ax, cy + ay) if half2 else (dx + ax, dy + ay)
            bz = dz + az
            wx, wy = bx - px, by - py
            we = wx * ex + wy * ey
            r = math.sqrt(we * we + bz * bz)
            if r == 0.0:
                return nan4, UNREACHABLE, math.nan, math.nan
            ratio = (wx * wx + wy * wy + bz * bz + c_const) / (2.0 * L * r)
            if not -1.0 - BORDER_EPS <= ratio <= 1.0 + BORDER_EPS:  # also catches NaN from overflow
                return nan4, UNREACHABLE, math.nan, math.nan
            ratio = min(1.0, max(-1.0, ratio))
            qi = math.atan2(-bz, we) - math.acos(ratio)
            sin_q, cos_q = math.sin(qi), math.cos(qi)
            lx = wx - L * cos_q * ex
            ly = wy - L * cos_q * ey
            lz = bz + L * sin_q
            le = lx * ex + ly * ey
            jq = abs(sin_q * le + cos_q * lz) / l
            if jq < jq_min:
                jq_min = jq
            norm = math.sqrt(lz * lz + le * le)
            a_n.append(lz / norm)
            b_n.append(-le / norm)
            q.append(qi)
            lxs.append(lx)
            lys.append(ly)
            lzs.append(lz)
            if half2:
                ks.append(-h / self.rho * (lx * cos_t + ly * sin_t))
        s = self._sin_list
        margin = 0.0
        for i, j, k in TRIPLES:
            d = abs(b_n[i] * a_n[j] * a_n[k] * s[j][k] - b_n[j] * a_n[i] * a_n[k] * s[i][k]
                    + b_n[k] * a_n[i] * a_n[j] * s[i][j])
            if d > margin:
                margin = d
        def det3(a, b, c):
            return (lxs[a] * (lys[b] * lzs[c] - lzs[b] * lys[c])
                    - lys[a] * (lxs[b] * lzs[c] - lzs[b] * lxs[c])
                    + lzs[a] * (lxs[b] * lys[c] - lys[b] * lxs[c]))
        det = -ks[0] * det3(1, 2, 3) + ks[1] * det3(0, 2, 3)
        frob2 = 4.0 * l * l + ks[0] * ks[0] + ks[1] * ks[1]  # every row of J_x starts with l_i, |l_i| = l
        condition = 2.0 / abs(det) * (frob2 / 4.0) ** 2 if det != 0.0 else math.inf
        if not condition <= self.condition_max:  # the bound is not enough: the exact value decides
            jx = np.zeros((1, 4, 4))
            jx[0, :, 0], jx[0, :, 1], jx[0, :, 2] = lxs, lys, lzs
            jx[0, :2, 3] = ks
            condition = float(condition_numbers(jx)[0])
        code = SUCCESS
        if any(qi < self.q_min or qi > self.q_max for qi in q):
            code = JOINT_LIMITS
        elif margin < self.margin_threshold or jq_min * self.condition_max < 1.0 \
                or not condition <= self.condition_max:
            code = SINGULAR
        return q, code, margin, condition


__all__ = ["ClosedFormInverse", "InverseParts"]
