"""Par4 kinematics (shared/docs/par4-model.md): closed-form IK, working-mode FK, eq. (1) Jacobians,
joint <-> tool velocities and accelerations, and the internal-singularity margin of eqs. (11)-(16).

Pure numpy, no ROS. Everything is vectorised over N poses: X = (x, y, z, phi) of the TCP and
q = (q_0..q_3) as arrays shaped (N, 4); a single pose shaped (4,) is accepted too and answered in the
same shape (with a scalar fast path for IK and FK, which matter for single service calls).

Codes per pose are par4_ros.codes.Code values. Precedence, highest first:
IK: INVALID_INPUT, OUT_OF_ROTATION_RANGE, UNREACHABLE, JOINT_LIMITS, SINGULAR.
FK: INVALID_INPUT, UNREACHABLE, OUT_OF_ROTATION_RANGE, JOINT_LIMITS, SINGULAR.
q (IK) and X (FK) are returned where computable (JOINT_LIMITS, SINGULAR, and the FK rotation range),
NaN otherwise (also for an FK that stalls at a singular J_x, reported SINGULAR).

SINGULAR means any of: the normalised internal-singularity margin max |D_ijk| (eq. 16, f_i x l_i
normalised) below limits.internal_singularity_threshold (internal singularity); cond_2(J_x) above
limits.jacobian_condition_max (over-mobility); min |J_q,ii| / (L l) below 1 / jacobian_condition_max
(under-mobility: arm and forearm aligned; normalised so that all four chains at the border at once
count too, which the ratio max/min of the diagonal would miss). cond_2(J_x) is bounded cheaply
(Guggenheimer-Edelman-Johnson) and computed exactly by SVD only where the bound exceeds the limit.

The work is split by job: kinematics_results (codes, result types), kinematics_geometry (model
constants, plate and elbows, the singularity measures), kinematics_inverse (closed-form IK),
kinematics_forward (FK); Par4Kinematics adds the velocities, accelerations and Jacobians.
"""
from __future__ import annotations

import math

import numpy as np

from .kinematics_forward import WorkingModeForward
from .kinematics_geometry import (ON_HALF_2, TRIPLES, as_batch, condition_upper_bound,
                                  internal_singularity_margin)
from .kinematics_results import (INVALID_INPUT, JOINT_LIMITS, OUT_OF_ROTATION_RANGE, SINGULAR, SUCCESS,
                                 UNREACHABLE, FKResult, IKResult, PlatePoints, PoseAnalysis, describe)

# The name par4_ros.nodes.kinematics_client imports it by.
_as_batch = as_batch


class Par4Kinematics(WorkingModeForward):
    """Kinematics of one Par4Model. Cheap to build; holds only constants derived from the model.

    The layers below it: KinematicsGeometry (constants, plate, elbows), ClosedFormInverse (IK),
    WorkingModeForward (FK); this class adds velocities, accelerations, Jacobians and analyze."""

    # ------------------------------------------------------------------------------------------
    # Velocities, accelerations, Jacobians
    def _legs(self, X: np.ndarray, q: np.ndarray):
        plate = self.plate(X)
        A = self.elbows(q)
        return plate, A, plate.B - A

    def jacobians(self, X, q):
        """J_x (N, 4, 4) and the diagonal of J_q (N, 4) of eq. (1): J_x Xdot = J_q qdot."""
        X, single = as_batch(X, "X")
        q, _ = as_batch(q, "q")
        plate, A, legs = self._legs(X, q)
        jx = np.concatenate([legs, np.einsum("nik,nik->ni", legs, self._dB_dphi(plate.theta))[..., None]],
                            axis=2)
        jq = np.einsum("nik,nik->ni", legs, self._dA_dq(q))
        return (jx[0], jq[0]) if single else (jx, jq)

    def cartesian_jacobian(self, X, q) -> np.ndarray:
        """J = J_x^-1 J_q, Xdot = J qdot (N, 4, 4)."""
        jx, jq = self.jacobians(X, q)
        return np.linalg.solve(jx, jq[..., None, :] * np.eye(4))

    def joint_velocities(self, X, q, Xd) -> np.ndarray:
        X, single = as_batch(X, "X")
        q, _ = as_batch(q, "q")
        Xd, _ = as_batch(Xd, "Xd")
        jx, jq = self.jacobians(X, q)
        qd = np.einsum("nij,nj->ni", jx, Xd) / jq
        return qd[0] if single else qd

    def tool_velocities(self, q, X, qd) -> np.ndarray:
        X, single = as_batch(X, "X")
        q, _ = as_batch(q, "q")
        qd, _ = as_batch(qd, "qd")
        jx, jq = self.jacobians(X, q)
        Xd = np.linalg.solve(jx, (jq * qd)[..., None])[..., 0]
        return Xd[0] if single else Xd

    def _velocity_terms(self, X, q, Xd, qd):
        """|Bdot - Adot|^2 + l.d2B/dphi2 phidot^2 - l.d2A/dq2 qdot^2 per chain: the acceleration bias."""
        plate, A, legs = self._legs(X, q)
        Bd = Xd[:, None, :3] + self._dB_dphi(plate.theta) * Xd[:, 3, None, None]
        Ad = self._dA_dq(q) * qd[..., None]
        rel = Bd - Ad
        return (np.einsum("nik,nik->ni", rel, rel)
                + np.einsum("nik,nik->ni", legs, self._d2B_dphi2(plate.theta)) * Xd[:, 3:4] ** 2
                - np.einsum("nik,nik->ni", legs, self._d2A_dq2(q)) * qd ** 2)

    def joint_accelerations(self, X, q, Xd, Xdd) -> np.ndarray:
        X, single = as_batch(X, "X")
        q, _ = as_batch(q, "q")
        Xd, _ = as_batch(Xd, "Xd")
        Xdd, _ = as_batch(Xdd, "Xdd")
        jx, jq = self.jacobians(X, q)
        qd = np.einsum("nij,nj->ni", jx, Xd) / jq
        qdd = (np.einsum("nij,nj->ni", jx, Xdd) + self._velocity_terms(X, q, Xd, qd)) / jq
        return qdd[0] if single else qdd

    def tool_accelerations(self, q, X, qd, qdd) -> np.ndarray:
        X, single = as_batch(X, "X")
        q, _ = as_batch(q, "q")
        qd, _ = as_batch(qd, "qd")
        qdd, _ = as_batch(qdd, "qdd")
        jx, jq = self.jacobians(X, q)
        Xd = np.linalg.solve(jx, (jq * qd)[..., None])[..., 0]
        Xdd = np.linalg.solve(jx, (jq * qdd - self._velocity_terms(X, q, Xd, qd))[..., None])[..., 0]
        return Xdd[0] if single else Xdd

    def internal_margin(self, X, q) -> np.ndarray:
        """Normalised internal-singularity margin max |D_ijk| (eqs. 15-16) at (X, q), (N,)."""
        X, single = as_batch(X, "X")
        q, _ = as_batch(q, "q")
        _, _, legs = self._legs(X, q)
        margin = internal_singularity_margin(self.f * np.broadcast_to(self.u, legs.shape), legs)
        return margin[0] if single else margin

    def closure_residual(self, X, q) -> np.ndarray:
        """max over chains of | |B_i - A_i| - l | (m), (N,)."""
        X, single = as_batch(X, "X")
        q, _ = as_batch(q, "q")
        _, _, legs = self._legs(X, q)
        res = np.abs(np.linalg.norm(legs, axis=2) - self.l).max(axis=1)
        return res[0] if single else res

    # ------------------------------------------------------------------------------------------
    def analyze(self, X=None, q=None) -> PoseAnalysis:
        """Jacobians, conditioning and margin at one pose, given X (IK) or q (FK)."""
        if q is not None:
            fk = self.forward(np.asarray(q, dtype=float).reshape(4))
            X, qv, code = fk.X, np.asarray(q, dtype=float).reshape(4), int(fk.code)
        else:
            ik = self.inverse(np.asarray(X, dtype=float).reshape(4))
            X, qv, code = np.asarray(X, dtype=float).reshape(4), ik.q, int(ik.code)
        nan44 = np.full((4, 4), np.nan)
        if not (np.isfinite(X).all() and np.isfinite(qv).all()):
            return PoseAnalysis(X, qv, code, describe(code), nan44, np.full(4, np.nan), nan44,
                                math.inf, math.inf, math.inf, math.nan, False)
        jx, jq = self.jacobians(X, qv)
        jac = np.linalg.solve(jx, np.diag(jq)) if np.linalg.cond(jx) < 1e15 else nan44
        cond_jx = float(np.linalg.cond(jx))
        cond_jq = float(np.max(np.abs(jq)) / np.min(np.abs(jq))) if np.min(np.abs(jq)) > 0 else math.inf
        cond_j = float(np.linalg.cond(jac)) if np.isfinite(jac).all() else math.inf
        margin = float(self.internal_margin(X, qv))
        usable = bool(margin >= self.margin_threshold and cond_jx <= self.condition_max
                      and np.min(np.abs(jq)) * self.condition_max >= self.L * self.l)
        return PoseAnalysis(X, qv, code, describe(code), jx, jq, jac, cond_jx, cond_jq, cond_j, margin, usable)


__all__ = ["FKResult", "IKResult", "INVALID_INPUT", "JOINT_LIMITS", "ON_HALF_2", "OUT_OF_ROTATION_RANGE",
           "Par4Kinematics", "PlatePoints", "PoseAnalysis", "SINGULAR", "SUCCESS", "TRIPLES", "UNREACHABLE",
           "condition_upper_bound", "describe", "internal_singularity_margin"]
