"""The Par4 model's geometry as the kinematics evaluates it (par4_ros.kinematics): constants derived
from one Par4Model, the plate and elbow points and their derivatives, and the two measures of
singularity that IK and FK both apply, the internal-singularity margin of eqs. (15)-(16) and the
conditioning of J_x (eq. 1).

Pure numpy, no ROS. KinematicsGeometry is the base of Par4Kinematics (ClosedFormInverse and
WorkingModeForward add IK and FK to it); what it builds is read by them and by par4_ros.dynamics.
"""
from __future__ import annotations

import math
from typing import Optional

import numpy as np

from .kinematics_results import PlatePoints
from .model import N_CHAINS, Par4Model

# Chains 0 and 1 hang on half 2 (point C), chains 2 and 3 on half 1 (point D, which carries the TCP).
ON_HALF_2 = np.array([1.0, 1.0, 0.0, 0.0])
# The four triples (i, j, k) of eq. (15).
TRIPLES = ((0, 1, 2), (0, 1, 3), (0, 2, 3), (1, 2, 3))
# The triples as index arrays, for all of them in one pass.
_TRIPLE_I, _TRIPLE_J, _TRIPLE_K = (np.array(column) for column in zip(*TRIPLES))
# |cos| beyond 1 by less than this is rounding at the workspace border, not an unreachable pose.
BORDER_EPS = 1e-12
CHUNK = 8192  # poses per block in the batch paths: keeps the temporaries in cache


def internal_singularity_margin(f: np.ndarray, l: np.ndarray) -> np.ndarray:
    """max over the triples of eq. (15) of |D_ijk| (eq. 16) with f_i x l_i normalised: 0 singular .. 1.

    f, l: (..., 4, 3). General form, for any actuator layout (used to check other arrangements).
    """
    n = np.cross(np.asarray(f, dtype=float), np.asarray(l, dtype=float))
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        n = np.where(norm > 0, n / np.where(norm > 0, norm, 1.0), 0.0)
    dets = [np.abs(np.einsum("...k,...k->...", np.cross(n[..., i, :], n[..., j, :]), n[..., k, :]))
            for i, j, k in TRIPLES]
    return np.max(np.stack(dets, axis=-1), axis=-1)


def condition_upper_bound(det: np.ndarray, frobenius: np.ndarray, n: int = 4) -> np.ndarray:
    """Guggenheimer-Edelman-Johnson bound: cond_2(A) < 2/|det A| (||A||_F / sqrt n)^n. Cheap and safe."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return 2.0 / np.abs(det) * (frobenius / math.sqrt(n)) ** n


def as_batch(values, name: str) -> tuple[np.ndarray, bool]:
    """values as an (N, 4) float array, and whether one (4,) pose was given; ValueError otherwise."""
    array = np.asarray(values, dtype=float)
    single = array.ndim == 1
    if single:
        array = array[None, :]
    if array.ndim != 2 or array.shape[1] != N_CHAINS:
        raise ValueError(f"{name}: expected shape (N, 4) or (4,), got {np.shape(values)}")
    return array, single


class KinematicsGeometry:
    """The constants of one Par4Model that the kinematics evaluates, the plate and elbow points, and
    the singularity measures shared by IK and FK. Cheap to build; holds only constants derived from
    the model."""

    def __init__(self, model: Optional[Par4Model] = None):
        self.model = model if model is not None else Par4Model.load()
        g, lim = self.model.geometry, self.model.limits
        self.R, self.L, self.l = g.base_radius, g.arm_length, g.forearm_length
        self.f, self.h, self.rho = g.forearm_spacing, g.plate_rod_length, g.amplification
        self.max_theta = g.max_plate_angle
        self.max_yaw = g.amplification * g.max_plate_angle
        self.q_min, self.q_max = lim.position_min, lim.position_max
        self.margin_threshold = lim.internal_singularity_threshold
        self.condition_max = lim.jacobian_condition_max
        self.e = np.array(self.model.e)
        self.u = np.array(self.model.u)
        self.pivots = np.array(self.model.pivots)
        self.attach = np.array(self.model.attach)
        self.tool = np.array(self.model.tool_offset)
        # Row constants for broadcasting against (n, 4) arrays.
        self._ex, self._ey = self.e[:, 0], self.e[:, 1]
        self._px, self._py = self.pivots[:, 0], self.pivots[:, 1]
        self._ax, self._ay, self._az = self.attach[:, 0], self.attach[:, 1], self.attach[:, 2]
        for name in ("ex", "ey", "px", "py", "ax", "ay", "az"):
            setattr(self, f"_{name}_col", getattr(self, f"_{name}")[:, None].copy())
        self._half2_col = ON_HALF_2[:, None].copy()
        # sin(alpha_k - alpha_j) = (e_j x e_k).z, for the structured D_ijk of normalised f_i x l_i.
        self._sin = np.array([[self._ex[j] * self._ey[k] - self._ey[j] * self._ex[k] for k in range(4)]
                              for j in range(4)])
        # Plain-float copies for the scalar paths.
        self._chains = tuple(
            (bool(ON_HALF_2[i]), float(self._ax[i]), float(self._ay[i]), float(self._az[i]),
             float(self._px[i]), float(self._py[i]), float(self._ex[i]), float(self._ey[i]))
            for i in range(N_CHAINS))
        self._sin_list = self._sin.tolist()
        # sin(alpha_k - alpha_j) etc. per triple, as (4, 1) columns against (4 triples, n) arrays.
        self._sin_jk = self._sin[_TRIPLE_J, _TRIPLE_K][:, None].copy()
        self._sin_ik = self._sin[_TRIPLE_I, _TRIPLE_K][:, None].copy()
        self._sin_ij = self._sin[_TRIPLE_I, _TRIPLE_J][:, None].copy()
        self._tool_list = tuple(float(v) for v in self.tool)

    # ------------------------------------------------------------------------------------------
    # Plate and elbows
    def plate(self, X) -> PlatePoints:
        X, single = as_batch(X, "X")
        theta = X[:, 3] / self.rho
        D = X[:, :3] - self.tool
        C = D + self.h * np.stack([-np.sin(theta), np.cos(theta), np.zeros_like(theta)], axis=1)
        B = np.where(ON_HALF_2[None, :, None] > 0, C[:, None, :], D[:, None, :]) + self.attach
        if single:
            return PlatePoints(D[0], C[0], B[0], theta[0])
        return PlatePoints(D, C, B, theta)

    def elbows(self, q) -> np.ndarray:
        """A_i(q_i) = P_i + L (cos q_i e_i - sin q_i e_z), shape (N, 4, 3)."""
        q, single = as_batch(q, "q")
        A = self.pivots + self.L * (np.cos(q)[..., None] * self.e
                                   - np.sin(q)[..., None] * np.array([0.0, 0.0, 1.0]))
        return A[0] if single else A

    def _dB_dphi(self, theta: np.ndarray) -> np.ndarray:
        """(N, 4, 3): dB_i/dphi = dC/dtheta / rho on half 2, zero on half 1."""
        d = -self.h / self.rho * np.stack([np.cos(theta), np.sin(theta), np.zeros_like(theta)], axis=1)
        return ON_HALF_2[None, :, None] * d[:, None, :]

    def _d2B_dphi2(self, theta: np.ndarray) -> np.ndarray:
        d = self.h / self.rho ** 2 * np.stack([np.sin(theta), -np.cos(theta), np.zeros_like(theta)], axis=1)
        return ON_HALF_2[None, :, None] * d[:, None, :]

    def _dA_dq(self, q: np.ndarray) -> np.ndarray:
        return self.L * (-np.sin(q)[..., None] * self.e - np.cos(q)[..., None] * np.array([0.0, 0.0, 1.0]))

    def _d2A_dq2(self, q: np.ndarray) -> np.ndarray:
        return self.L * (-np.cos(q)[..., None] * self.e + np.sin(q)[..., None] * np.array([0.0, 0.0, 1.0]))

    # ------------------------------------------------------------------------------------------
    # Singularity measures, shared by IK and FK
    def _margin_from_le(self, le: np.ndarray, lz: np.ndarray) -> np.ndarray:
        """Structured eq. (16), chain-first (4, n): f_i x l_i is parallel to (lz e_i, -(l.e_i)), so the
        normalised n_i = (a_i e_i, b_i) and D_ijk reduces to sums of a a b times sin(alpha_k - alpha_j)."""
        inv = 1.0 / np.sqrt(lz * lz + le * le)
        a, b = lz * inv, -le * inv
        # All four triples at once, (4 triples, n): fewer and larger array operations.
        i, j, k = _TRIPLE_I, _TRIPLE_J, _TRIPLE_K
        # take(): the rows fancy indexing gives, a few times faster
        a_i, a_j, a_k = a.take(i, axis=0), a.take(j, axis=0), a.take(k, axis=0)
        d = np.abs(b.take(i, axis=0) * (a_j * a_k * self._sin_jk) - b.take(j, axis=0) * (a_i * a_k * self._sin_ik)
                   + b.take(k, axis=0) * (a_i * a_j * self._sin_ij))
        return d.max(axis=0)

    def _jx_condition_exceeds(self, lx, ly, lz, k0, k1, det) -> np.ndarray:
        """cond_2(J_x) > condition_max (chain-first inputs, k0, k1 J_x's last column, det its
        determinant), via a cheap upper bound and an SVD only where the bound is above the limit."""
        frobenius2 = (lx * lx + ly * ly + lz * lz).sum(axis=0) + k0 * k0 + k1 * k1
        # 2/|det| (||J||_F / 2)^4 <= cond_max, written without a division.
        suspect = ~(0.125 * frobenius2 * frobenius2 <= self.condition_max * np.abs(det))
        exceeds = np.zeros(lx.shape[1], dtype=bool)
        if suspect.any():
            rows = np.flatnonzero(suspect)
            jx = np.zeros((rows.size, 4, 4))
            jx[:, :, 0], jx[:, :, 1], jx[:, :, 2] = lx[:, rows].T, ly[:, rows].T, lz[:, rows].T
            jx[:, 0, 3], jx[:, 1, 3] = k0[rows], k1[rows]
            exceeds[rows] = ~(condition_numbers(jx) <= self.condition_max)
        return exceeds

    @staticmethod
    def _jx_det(lx, ly, lz, k0, k1):
        """det J_x (chain-first inputs) by its last column, which is (k0, k1, 0, 0)."""
        return KinematicsGeometry._jx_det_parts(lx, ly, lz, k0, k1)[0]

    @staticmethod
    def _jx_det_parts(lx, ly, lz, k0, k1):
        """det J_x and the components of l_2 x l_3 (chain-first inputs), which the dynamics reuses."""
        # The two 3x3 minors det(l_a, l_2, l_3), a = 0, 1, share the 2x2 minors of rows 2 and 3.
        yz = ly[2] * lz[3] - lz[2] * ly[3]
        xz = lx[2] * lz[3] - lz[2] * lx[3]
        xy = lx[2] * ly[3] - ly[2] * lx[3]
        det_a = lx[:2] * yz - ly[:2] * xz + lz[:2] * xy
        return -k0 * det_a[1] + k1 * det_a[0], (yz, -xz, xy)


def condition_numbers(matrices: np.ndarray) -> np.ndarray:
    """2-norm condition numbers of (n, 4, 4), inf where singular or not finite."""
    out = np.full(matrices.shape[0], np.inf)
    good = np.isfinite(matrices).all(axis=(1, 2))
    if good.any():
        s = np.linalg.svd(matrices[good], compute_uv=False)
        with np.errstate(divide="ignore"):
            out[good] = np.where(s[:, -1] > 0, s[:, 0] / np.where(s[:, -1] > 0, s[:, -1], 1.0), np.inf)
    return out


__all__ = ["BORDER_EPS", "CHUNK", "KinematicsGeometry", "ON_HALF_2", "TRIPLES", "as_batch", "condition_numbers",
           "condition_upper_bound", "internal_singularity_margin"]
