"""Inverse dynamic model of the Par4 (paper eqs. 17-35, conventions of shared/docs/par4-model.md).

Pure numpy, no ROS. The lumped-mass system:
- per chain, the motor, gearbox and arm turn with i_m + i_a about the pivot, the arm's mass m4 has its
  centre at L_G from the pivot, and each forearm pair (2 m5) is lumped as m5 at the elbow and m5 at
  the plate;
- half 1 (chains 2, 3; point D) carries m1 + m3 + 2 m5 and the payload at the TCP; half 2 (chains 0, 1;
  point C = D + h (-sin theta, cos theta, 0)) carries m2 + m3 + 2 m5; both halves only translate;
- the tool turns by phi = rho theta with inertia J_tool (rho^2 J_tool on theta).
The halves never rotate, so their own inertias (the paper's I_1, I_2) do no work and do not appear.

Every contribution is computed as tau_k = J^T F_k with J = J_x^-1 J_q (so J^T F = J_q J_x^-T F), F_k
the generalised force of body k on the operational coordinates X = (x, y, z, phi) of the TCP. The
kinematics core supplies q, qdot, qddot and the Jacobians.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Any, Mapping

import numpy as np

from .codes import Code
from .config import ConfigError, load_parameters
from .model import N_CHAINS, Par4Model

CONTRIBUTIONS = ("actuator_inertia", "half_1", "half_2", "gravity", "payload", "tool_inertia")

# For nodes that declare the `dynamics` section as ROS parameters (declare_config_parameters):
# generous physical ranges; DynamicParameters validates the rest (signs, i_a >= m4 L_G^2, L_G <= L).
PARAMETER_RANGES = {
    "dynamics.gravity": (0.0, 20.0),
    "dynamics.arm_inertia": (0.0, 10.0),
    "dynamics.motor_inertia": (0.0, 10.0),
    "dynamics.arm_mass": (0.0, 50.0),
    "dynamics.arm_com_distance": (0.0, 5.0),
    "dynamics.forearm_rod_mass": (0.0, 10.0),
    "dynamics.half_1_mass": (0.0, 50.0),
    "dynamics.half_2_mass": (0.0, 50.0),
    "dynamics.plate_rod_mass": (0.0, 10.0),
    "dynamics.payload_mass": (0.0, 50.0),
    "dynamics.tool_inertia": (0.0, 1.0),
}
PARAMETER_DESCRIPTIONS = {
    "dynamics.gravity": "m/s^2, along -z of par4_base",
    "dynamics.arm_inertia": "i_a, kg m^2: arm about its pivot (at least arm_mass * arm_com_distance^2)",
    "dynamics.motor_inertia": "i_m, kg m^2: rotor and gearbox reflected to the arm",
    "dynamics.arm_mass": "m4, kg: one arm",
    "dynamics.arm_com_distance": "L_G, m: pivot to the arm's centre of mass (at most the arm length)",
    "dynamics.forearm_rod_mass": "m5, kg: one forearm rod, lumped half at the elbow, half at the plate",
    "dynamics.half_1_mass": "m1, kg: half plate B2B3 (point D, carries the tool)",
    "dynamics.half_2_mass": "m2, kg: half plate B0B1 (point C)",
    "dynamics.plate_rod_mass": "m3, kg: one plate rod, lumped half on each half plate",
    "dynamics.payload_mass": "kg at the TCP, on half 1",
    "dynamics.tool_inertia": "J_tool, kg m^2 about the tool axis (rho^2 J_tool on theta)",
    "dynamics.torque_limits": "N m: peak |torque| of each motor at the arm, 4 values",
}

# Above this 2-norm condition number J_x cannot be inverted meaningfully for the force mapping.
_SINGULAR_CONDITION = 1e12


@dataclass(frozen=True)
class DynamicParameters:
    """The `dynamics` section of config/par4.yaml (SI units; paper symbols in the comments)."""

    gravity: float = 9.80665          # g, along -z of par4_base
    arm_inertia: float = 0.022        # i_a, arm about its pivot
    motor_inertia: float = 0.017      # i_m, rotor and gearbox reflected to the arm
    arm_mass: float = 0.55            # m4
    arm_com_distance: float = 0.16    # L_G, pivot to the arm's centre of mass
    forearm_rod_mass: float = 0.08    # m5, one forearm rod
    half_1_mass: float = 0.25         # m1, half plate B2B3 (point D)
    half_2_mass: float = 0.20         # m2, half plate B0B1 (point C)
    plate_rod_mass: float = 0.03      # m3, one plate rod
    payload_mass: float = 0.1         # at the TCP, on half 1
    tool_inertia: float = 0.0002      # J_tool about the tool axis
    torque_limits: tuple[float, float, float, float] = (70.0, 70.0, 70.0, 70.0)  # |tau| per motor

    def __post_init__(self) -> None:
        for item in fields(self):
            if item.name == "torque_limits":
                continue
            value = getattr(self, item.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ConfigError(f"dynamics.{item.name}: must be a finite number, got {value!r}")
            if value < 0:
                raise ConfigError(f"dynamics.{item.name}: must not be negative, got {value}")
            object.__setattr__(self, item.name, float(value))
        limits = self.torque_limits
        if not isinstance(limits, (tuple, list)) or len(limits) != N_CHAINS:
            raise ConfigError(f"dynamics.torque_limits: expected {N_CHAINS} numbers (N m), got {limits!r}")
        for index, value in enumerate(limits):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
                    or value <= 0:
                raise ConfigError(f"dynamics.torque_limits[{index}]: must be a positive finite number "
                                  f"(N m), got {value!r}")
        object.__setattr__(self, "torque_limits", tuple(float(v) for v in limits))
        # Parallel-axis theorem: the arm's inertia about the pivot includes m4 L_G^2.
        if self.arm_inertia < self.arm_mass * self.arm_com_distance ** 2 * (1 - 1e-9):
            raise ConfigError(
                f"dynamics.arm_inertia: {self.arm_inertia} kg m^2 is below arm_mass * arm_com_distance^2 "
                f"= {self.arm_mass * self.arm_com_distance ** 2:.6g}, impossible for a rigid arm")

    @classmethod
    def from_parameters(cls, params: Mapping[str, Any]) -> "DynamicParameters":
        """From the nested `ros__parameters` mapping of config/par4.yaml (its `dynamics` section)."""
        section = params.get("dynamics", {})
        if not isinstance(section, Mapping):
            raise ConfigError("dynamics: expected a mapping of dynamic parameters")
        known = {item.name for item in fields(cls)}
        values: dict[str, Any] = {}
        for key, value in section.items():
            if key not in known:
                raise ConfigError(f"dynamics.{key}: unknown key (known: {', '.join(sorted(known))})")
            if key == "torque_limits":
                if isinstance(value, (int, float)) and not isinstance(value, bool):
                    value = [value] * N_CHAINS  # one number: the same limit on every motor
                if not isinstance(value, (list, tuple)):
                    raise ConfigError(f"dynamics.torque_limits: expected {N_CHAINS} numbers (N m), got {value!r}")
                value = tuple(value)
            values[key] = value
        return cls(**values)

    @property
    def half_1_total_mass(self) -> float:
        """m1 + m3 + 2 m5 at D (the payload is kept apart)."""
        return self.half_1_mass + self.plate_rod_mass + 2 * self.forearm_rod_mass

    @property
    def half_2_total_mass(self) -> float:
        """m2 + m3 + 2 m5 at C."""
        return self.half_2_mass + self.plate_rod_mass + 2 * self.forearm_rod_mass


@dataclass(frozen=True)
class TorqueBreakdown:
    """Joint torques along N samples, N m. Rows whose code is not computable hold NaN.

    contributions[name] (N, 4) sum to total; `static` is the part that does not depend on velocity or
    acceleration (weights of arms, elbows, halves and payload), so total - static scales with 1/s^2
    when the trajectory is played s times slower.
    """

    total: np.ndarray
    contributions: dict[str, np.ndarray]
    static: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    code: np.ndarray  # (N,) int, Code values: the kinematics' code, INVALID_INPUT or SINGULAR
    valid: np.ndarray = field(repr=False)  # (N,) bool: torques computed
    # (N,) internal-singularity margin of the IK (NaN where no IK); None when not computed
    margin: np.ndarray | None = field(default=None, repr=False)

    @property
    def inertial(self) -> np.ndarray:
        return self.total - self.static

    def rows(self, index, contributions: bool = True) -> "TorqueBreakdown":
        """The breakdown of some of the samples (a slice or index array); contributions False leaves
        them out (empty), for callers that read only the totals and the joint states."""
        if isinstance(index, np.ndarray) and index.dtype.kind in "iu":  # take: the same rows, faster
            take = lambda value: None if value is None else value.take(index, axis=0)  # noqa: E731
        else:
            take = lambda value: None if value is None else value[index]  # noqa: E731
        return TorqueBreakdown(total=take(self.total),
                               contributions={name: take(value) for name, value in self.contributions.items()}
                               if contributions else {},
                               static=take(self.static), q=take(self.q), qd=take(self.qd), qdd=take(self.qdd),
                               code=take(self.code), valid=take(self.valid), margin=take(self.margin))

    def flat_contributions(self, index: int = 0) -> tuple[list[str], list[float]]:
        """Names and the 4 values per name (row-major) of one sample, as AnalyzePose carries them."""
        return list(CONTRIBUTIONS), [float(v) for name in CONTRIBUTIONS for v in self.contributions[name][index]]

    def peak(self) -> np.ndarray:
        """Peak |tau| per motor over the valid samples, (4,)."""
        if self.valid.all():
            return np.max(np.abs(self.total), axis=0)
        if not self.valid.any():
            return np.full(N_CHAINS, np.nan)
        return np.max(np.abs(self.total[self.valid]), axis=0)


@dataclass(frozen=True)
class TorqueCheck:
    """Feasibility of a trajectory against the motors' torque limits."""

    peak: np.ndarray          # (4,) N m, peak |tau| per motor
    limits: np.ndarray        # (4,) N m
    utilisation: np.ndarray   # (4,) peak / limit
    within_limits: bool
    time_scaling: float       # smallest uniform slow-down s >= 1 that fits (inf: gravity alone exceeds)
    code: Code                # SUCCESS, TORQUE_LIMITS, or the first invalid sample's code
    message: str


class Par4Dynamics:
    """Inverse dynamics of the lumped Par4: torques(X, Xd, Xdd) -> TorqueBreakdown."""

    def __init__(self, model: Par4Model, params: DynamicParameters | None = None, kinematics=None):
        self.model = model
        self.params = params if params is not None else DynamicParameters()
        geometry = model.geometry
        if self.params.arm_com_distance > geometry.arm_length:
            raise ConfigError(f"dynamics.arm_com_distance: {self.params.arm_com_distance} m lies beyond the "
                              f"arm (geometry.arm_length = {geometry.arm_length} m)")
        from .kinematics import Par4Kinematics  # the project's one kinematics

        if kinematics is None:
            kinematics = Par4Kinematics(model)
        self.kinematics = kinematics
        # The one-pass torques reuse the IK's intermediates; another kinematics (a subclass, a test
        # double, one of another model) goes through its public methods instead.
        self._fused = type(kinematics) is Par4Kinematics and (kinematics.model is model or kinematics.model == model)
        p = self.params
        self.actuator_inertia = np.full(N_CHAINS, p.arm_inertia + p.motor_inertia
                                        + p.forearm_rod_mass * geometry.arm_length ** 2)
        self.torque_limits = np.asarray(p.torque_limits, dtype=float)
        # tau_g,i = -gravity_moment g cos q_i (arm centre of mass and elbow mass, par4-model.md).
        self.gravity_moment = p.arm_mass * p.arm_com_distance + p.forearm_rod_mass * geometry.arm_length
        for array in (self.actuator_inertia, self.torque_limits):
            array.setflags(write=False)

    @classmethod
    def load(cls, path=None) -> "Par4Dynamics":
        """Model and dynamic parameters of config/par4.yaml (or of the file at path)."""
        params = load_parameters(path, "par4.yaml")
        return cls(Par4Model.from_parameters(params), DynamicParameters.from_parameters(params))

    @classmethod
    def from_parameters(cls, params: Mapping[str, Any]) -> "Par4Dynamics":
        return cls(Par4Model.from_parameters(params), DynamicParameters.from_parameters(params))

    # ------------------------------------------------------------------ torques
    def torques(self, X, Xd, Xdd) -> TorqueBreakdown:
        """Joint torques for N samples of the TCP state: X, Xd, Xdd each (N, 4) or (4,).

        Samples with non-finite input (INVALID_INPUT), no inverse kinematics (the kinematics' code)
        or a singular J_x / J_q (SINGULAR) get NaN torques; the others keep the kinematics' code (a
        sample beyond a joint limit still gets its torques, flagged JOINT_LIMITS).
        """
        X, Xd, Xdd = (_as_samples(name, value) for name, value in (("X", X), ("Xd", Xd), ("Xdd", Xdd)))
        if not X.shape == Xd.shape == Xdd.shape:
            raise ValueError(f"X, Xd, Xdd must have the same shape, got {X.shape}, {Xd.shape}, {Xdd.shape}")
        if not self._fused:
            return self._torques_general(X, Xd, Xdd)
        n = X.shape[0]
        if n <= _BLOCK:
            out = self._torque_block(X, Xd, Xdd)
        else:  # blocks keep the temporaries in cache; every sample is computed on its own
            blocks = [self._torque_block(X[k:k + _BLOCK], Xd[k:k + _BLOCK], Xdd[k:k + _BLOCK])
                      for k in range(0, n, _BLOCK)]
            out = {name: np.concatenate([block[name] for block in blocks]) for name in blocks[0]}
        return TorqueBreakdown(total=out["total"], contributions={name: out[name] for name in CONTRIBUTIONS},
                               static=out["static"], q=out["q"], qd=out["qd"], qdd=out["qdd"], code=out["code"],
                               valid=out["valid"], margin=out["margin"])

    def _torques_general(self, X, Xd, Xdd) -> TorqueBreakdown:
        """torques() through the kinematics' public interface (IK, jacobians, joint_accelerations), for a
        kinematics other than Par4Kinematics itself (a subclass may change any of them)."""
        n = X.shape[0]
        finite = np.all(np.isfinite(X) & np.isfinite(Xd) & np.isfinite(Xdd), axis=1)
        code = np.full(n, int(Code.INVALID_INPUT), dtype=np.int64)
        # The samples still being computed, and their data. A trajectory normally passes every stage
        # whole, so the arrays are only narrowed (copied) when a stage drops samples.
        rows = np.flatnonzero(finite)
        data = {"X": X, "Xd": Xd, "Xdd": Xdd}
        if rows.size < n:
            data = {key: value[rows] for key, value in data.items()}

        def narrow(keep, failure_code=None):
            nonlocal rows, data
            if failure_code is not None:
                code[rows[~keep]] = int(failure_code)
            if not keep.all():
                rows = rows[keep]
                data = {key: value[keep] for key, value in data.items()}

        if rows.size:
            ik = self.kinematics.inverse(data["X"])
            code[rows] = np.asarray(ik.code, dtype=np.int64)
            data["q"] = np.asarray(ik.q, dtype=float)
            narrow(np.all(np.isfinite(data["q"]), axis=1))
        if rows.size:
            Jx, Jq = self.kinematics.jacobians(data["X"], data["q"])
            data["Jx"], data["Jq"] = np.asarray(Jx, dtype=float), np.asarray(Jq, dtype=float)
            # The kinematics certifies J_x and J_q on SUCCESS rows; check the others (e.g. SINGULAR or
            # JOINT_LIMITS poses, which still have q) before inverting.
            unchecked = code[rows] != int(Code.SUCCESS)
            if unchecked.any():
                regular = np.ones(rows.size, dtype=bool)
                regular[unchecked] = _regular(data["Jx"][unchecked], data["Jq"][unchecked])
                narrow(regular, Code.SINGULAR)
        if rows.size:
            with np.errstate(over="ignore", invalid="ignore"):
                parts, data["static"], data["qd"], data["qdd"] = self._torques(
                    data["X"], data["Xd"], data["Xdd"], data["q"], data["Jx"], data["Jq"])
            data.update(parts)
            data["total"] = sum(parts.values())
            # Finite but absurd inputs (say 1e300 m/s^2) can overflow: no torques rather than inf.
            narrow(np.all(np.isfinite(data["static"]) & np.isfinite(data["total"]), axis=1), Code.INVALID_INPUT)

        valid = np.zeros(n, dtype=bool)
        valid[rows] = True
        names = ("total", "static", "q", "qd", "qdd") + CONTRIBUTIONS
        if rows.size == n and n:  # every sample computed: hand the arrays over as they are
            out = {name: data[name] for name in names}
        else:
            out = {name: np.full((n, N_CHAINS), np.nan) for name in names}
            if rows.size:
                for name in names:
                    out[name][rows] = data[name]
        return TorqueBreakdown(total=out["total"], contributions={name: out[name] for name in CONTRIBUTIONS},
                               static=out["static"], q=out["q"], qd=out["qd"], qdd=out["qdd"], code=code,
                               valid=valid)

    def _torques(self, X, Xd, Xdd, q, Jx, Jq):
        p, geometry = self.params, self.model.geometry
        rho, h = geometry.amplification, geometry.plate_rod_length
        n = X.shape[0]
        qd = np.einsum("nij,nj->ni", Jx, Xd) / Jq  # eq. (1) with the Jacobians already at hand
        qdd = np.asarray(self.kinematics.joint_accelerations(X, q, Xd, Xdd), dtype=float)

        theta, theta_d, theta_dd = X[:, 3] / rho, Xd[:, 3] / rho, Xdd[:, 3] / rho
        radial = np.stack([np.cos(theta), np.sin(theta), np.zeros(n)], axis=1)      # (cos, sin, 0)
        normal = np.stack([-np.sin(theta), np.cos(theta), np.zeros(n)], axis=1)     # C - D = h normal
        dC_dphi = -(h / rho) * radial
        # Half 2's true acceleration: D's plus the tangential and centripetal terms of theta (eq. 31).
        accel_D = Xdd[:, :3]
        accel_C = accel_D - h * theta_dd[:, None] * radial - h * (theta_d ** 2)[:, None] * normal
        minus_g = np.array([0.0, 0.0, p.gravity])  # -g_vec: a resting body needs +m g along z

        forces = np.zeros((n, N_CHAINS, 5))  # columns: half_1, half_2, payload, tool_inertia, static
        forces[:, :3, 0] = p.half_1_total_mass * (accel_D + minus_g)
        force_C = p.half_2_total_mass * (accel_C + minus_g)
        forces[:, :3, 1] = force_C
        forces[:, 3, 1] = np.einsum("nk,nk->n", dC_dphi, force_C)
        forces[:, :3, 2] = p.payload_mass * (accel_D + minus_g)
        forces[:, 3, 3] = p.tool_inertia * Xdd[:, 3]  # J_tool phi_dd = rho^2 J_tool theta_dd on theta
        # Weights alone (dC/dphi is horizontal, so half 2's weight has no phi component).
        forces[:, 2, 4] = (p.half_1_total_mass + p.half_2_total_mass + p.payload_mass) * p.gravity

        # tau = J^T F = J_q J_x^-T F for every column at once.
        mapped = Jq[:, :, None] * np.linalg.solve(np.swapaxes(Jx, 1, 2), forces)
        gravity = -self.gravity_moment * p.gravity * np.cos(q)
        parts = {
            "actuator_inertia": self.actuator_inertia * qdd,
            "half_1": mapped[:, :, 0],
            "half_2": mapped[:, :, 1],
            "gravity": gravity,
            "payload": mapped[:, :, 2],
            "tool_inertia": mapped[:, :, 3],
        }
        return parts, mapped[:, :, 4] + gravity, qd, qdd

    def _torque_block(self, X, Xd, Xdd) -> dict[str, np.ndarray]:
        """torques() for one block of samples. Every sample is computed in one vectorised pass from
        the IK's own intermediates, chain-first (4, n); the rows that fail a stage are set to NaN at
        the end (no row influences another, so computing them and discarding is the same as skipping)."""
        p, kin = self.params, self.kinematics
        n = X.shape[0]
        all_finite = bool(np.isfinite(X).all() and np.isfinite(Xd).all() and np.isfinite(Xdd).all())
        if all_finite:  # the usual case
            finite = np.ones(n, dtype=bool)
        else:
            finite = np.all(np.isfinite(X) & np.isfinite(Xd) & np.isfinite(Xdd), axis=1)
        with np.errstate(all="ignore"):
            ik = kin._inverse_parts(X, all_finite)
            code = ik.code.astype(np.int64) if all_finite else \
                np.where(finite, ik.code, int(Code.INVALID_INPUT)).astype(np.int64)
            valid = finite & np.all(np.isfinite(ik.q), axis=1)
            lx, ly, lz, le, sin_q, cos_q = ik.lx, ik.ly, ik.lz, ik.le, ik.sin_q, ik.cos_q
            sin_t, cos_t = ik.sin_t, ik.cos_t
            L, h, rho = kin.L, kin.h, kin.rho
            # J_x rows (l_i, k_i) with k_i = l_i . dB_i/dphi (zero on half 1, chains 2 and 3); J_q diagonal.
            k = ik.k
            jq = -L * (sin_q * le + cos_q * lz)
            # The kinematics certifies J_x and J_q on SUCCESS rows; check the others (e.g. SINGULAR or
            # JOINT_LIMITS poses, which still have q) before inverting.
            unchecked = valid & (code != int(Code.SUCCESS))
            if unchecked.any():
                rows = np.flatnonzero(unchecked)
                jx = np.zeros((rows.size, N_CHAINS, N_CHAINS))
                jx[:, :, 0], jx[:, :, 1], jx[:, :, 2] = lx[:, rows].T, ly[:, rows].T, lz[:, rows].T
                jx[:, :2, 3] = k[:, rows].T
                irregular = rows[~_regular(jx, jq[:, rows].T)]
                code[irregular] = int(Code.SINGULAR)
                valid[irregular] = False
            xd, yd, zd, phi_d = np.ascontiguousarray(Xd.T)  # contiguous rows: faster operations, the same values
            # eq. (1): J_x Xd = J_q qd, and its time derivative for qdd (the velocity terms are
            # |Bd - Ad|^2 + l . d2B/dphi2 phid^2 - l . d2A/dq2 qd^2 per chain).
            rate = lx * xd + ly * yd + lz * zd
            rate[:2] += k * phi_d
            qd = rate / jq
            arm_rate = L * sin_q * qd
            rel_x = xd + kin._ex_col * arm_rate
            rel_y = yd + kin._ey_col * arm_rate
            rel_z = zd + L * cos_q * qd
            turn = (-h / rho) * phi_d
            rel_x[:2] += turn * cos_t
            rel_y[:2] += turn * sin_t
            bias = rel_x * rel_x + rel_y * rel_y + rel_z * rel_z - L * (sin_q * lz - cos_q * le) * (qd * qd)
            bias[:2] += (h / rho ** 2) * (lx[:2] * sin_t - ly[:2] * cos_t) * (phi_d * phi_d)
            xdd, ydd, zdd, phi_dd = np.ascontiguousarray(Xdd.T)
            accel = lx * xdd + ly * ydd + lz * zdd
            accel[:2] += k * phi_dd
            qdd = (accel + bias) / jq

            # tau = J^T F = J_q J_x^-T F. J_x^T y = F is solved by its structure: with r the row of
            # k0, k1 of larger magnitude, y_j = (J_x^-1)_{xyz, j} . (F_xyz - l_r F_phi / k_r) + [j = r] F_phi / k_r,
            # and the xyz rows of J_x^-1 come from the 3x3 system (k1 l_0 - k0 l_1, l_2, l_3) (eliminating phi).
            use_0 = np.abs(k[0]) >= np.abs(k[1])
            k_r = np.where(use_0, k[0], k[1])
            # np.array rather than np.stack below: the same copies without np.stack's checks (~2 us each)
            legs = np.array([lx, ly, lz])  # (xyz, chain, n): l_i = legs[:, i]
            l_r = np.where(use_0, legs[:, 0], legs[:, 1])
            m = np.array([k[1] * lx[0] - k[0] * lx[1], k[1] * ly[0] - k[0] * ly[1], k[1] * lz[0] - k[0] * lz[1]])
            l2, l3 = legs[:, 2], legs[:, 3]
            c23 = np.array(ik.cross_23)  # l_2 x l_3 and det J_x = m . (l_2 x l_3), from the IK
            c3m, cm2 = _cross(l3, m), _cross(m, l2)
            inv_det = 1.0 / ik.det
            # Right-hand sides F = (F_xyz, F_phi), per unit mass or inertia: D's acceleration plus g
            # (half 1 and payload), C's (half 2, with its phi component dC/dphi . F_C) and phi's e_phi.
            # The weights' e_z comes last (its dot products are just the z components).
            g_z = p.gravity
            theta_d, theta_dd = phi_d / rho, phi_dd / rho
            centripetal = h * theta_d * theta_d
            acc_D = np.array([xdd, ydd, zdd + g_z])
            acc_C = np.array([xdd - h * theta_dd * cos_t + centripetal * sin_t,
                              ydd - h * theta_dd * sin_t - centripetal * cos_t, acc_D[2]])
            f_phi_C = (-h / rho) * (cos_t * acc_C[0] + sin_t * acc_C[1])
            forces = [(acc_D, None), (acc_C, f_phi_C), (None, 1.0)]
            inv_k = 1.0 / k_r
            rhs = np.empty((len(forces), 3, n))
            on_r = []  # F_phi / k_r, added on row r
            for index, (f_xyz, f_phi) in enumerate(forces):
                if f_phi is None:
                    rhs[index] = f_xyz
                    on_r.append(None)
                    continue
                scaled = f_phi * inv_k
                rhs[index] = -l_r * scaled if f_xyz is None else f_xyz - l_r * scaled
                on_r.append(scaled)
            y = np.empty((len(forces) + 1, N_CHAINS, n))  # right-hand side, chain, sample
            d23 = np.einsum("kn,rkn->rn", c23, rhs)
            y[:-1, 0] = k[1] * d23
            y[:-1, 1] = -k[0] * d23
            y[:-1, 2] = np.einsum("kn,rkn->rn", c3m, rhs)
            y[:-1, 3] = np.einsum("kn,rkn->rn", cm2, rhs)
            y[-1, 0], y[-1, 1], y[-1, 2], y[-1, 3] = k[1] * c23[2], -k[0] * c23[2], c3m[2], cm2[2]
            y *= inv_det
            for index, scaled in enumerate(on_r):
                if scaled is not None:
                    y[index, 0] += np.where(use_0, scaled, 0.0)
                    y[index, 1] += np.where(use_0, 0.0, scaled)
            y *= jq
            gravity = (-self.gravity_moment * p.gravity) * cos_q
            weights = (p.half_1_total_mass + p.half_2_total_mass + p.payload_mass) * p.gravity
            static = weights * y[-1] + gravity
            parts = {
                "actuator_inertia": self.actuator_inertia[:, None] * qdd,
                "half_1": p.half_1_total_mass * y[0],
                "half_2": p.half_2_total_mass * y[1],
                "gravity": gravity,
                "payload": p.payload_mass * y[0],
                "tool_inertia": (p.tool_inertia * phi_dd) * y[2],
            }
            total = sum(parts.values())
            # Finite but absurd inputs (say 1e300 m/s^2) can overflow: no torques rather than inf.
            overflow = valid & ~np.all(np.isfinite(static) & np.isfinite(total), axis=0)
            code[overflow] = int(Code.INVALID_INPUT)
            valid &= ~overflow
        out = {name: value.T for name, value in parts.items()}
        out.update(total=total.T, static=static.T, q=ik.q, qd=qd.T, qdd=qdd.T)
        if not valid.all():
            for name, value in out.items():
                value = value.copy() if name == "q" else value
                value[~valid] = np.nan
                out[name] = value
        out.update(code=code, valid=valid, margin=ik.margin)
        return out

    # ------------------------------------------------------------------ limits
    def time_scaling_for_limits(self, breakdown: TorqueBreakdown) -> float:
        """Smallest uniform time scaling s >= 1 such that the trajectory played s times slower needs
        no more than the torque limits at any sample; inf if the weights alone exceed a limit.

        Why exact: playing the same path s times slower keeps every position, divides velocities by s
        and accelerations by s^2, so every inertial and centripetal term (quadratic in the time
        derivatives) is multiplied by u = 1/s^2 while the weights stay. Each sample's torque is then
        affine in u, tau(u) = static + u inertial, and |tau(u)| <= limit is an interval of u that
        contains u = 0 whenever |static| <= limit; intersecting the intervals of every motor and sample
        gives the largest admissible u, hence the smallest s. It is exact at the given samples; the
        slowed trajectory's own samples fall elsewhere on the path, so sample densely (1 kHz) or keep
        a margin.
        """
        if not breakdown.valid.all():
            bad = int(np.flatnonzero(~breakdown.valid)[0])
            raise ValueError(f"sample {bad} has no torques (code {Code(int(breakdown.code[bad])).name}); "
                             "the time scaling needs a fully computable trajectory")
        static, inertial = breakdown.static, breakdown.inertial
        limits = self.torque_limits[None, :]
        if (np.abs(static) > limits).any():
            return math.inf
        # u * inertial <= limit - static when inertial > 0, >= -limit - static when inertial < 0; no
        # bound where the motion adds nothing (divided only where it does: no errstate needed).
        # (np.where of the limits, then one subtraction: the same differences as either side's own)
        room = np.where(inertial > 0, limits, -limits) - static
        bound = np.divide(room, inertial, out=np.full(inertial.shape, np.inf), where=inertial != 0)
        u = min(1.0, float(bound.min())) if bound.size else 1.0
        if u <= 0.0:
            return math.inf  # a static load sits exactly at the limit and the motion pushes beyond it
        return max(1.0, 1.0 / math.sqrt(u))

    def check_limits(self, breakdown: TorqueBreakdown) -> TorqueCheck:
        """Peak |tau| per motor against the limits, and the time scaling that would fit."""
        limits = np.array(self.torque_limits)
        if not breakdown.valid.all():
            bad = int(np.flatnonzero(~breakdown.valid)[0])
            code = Code(int(breakdown.code[bad]))
            return TorqueCheck(peak=breakdown.peak(), limits=limits, utilisation=breakdown.peak() / limits,
                               within_limits=False, time_scaling=math.nan, code=code,
                               message=f"sample {bad}: no torques ({code.name})")
        peak = breakdown.peak()
        utilisation = peak / limits
        scaling = self.time_scaling_for_limits(breakdown)
        within = bool(np.all(peak <= limits))
        if within:
            return TorqueCheck(peak, limits, utilisation, True, scaling, Code.SUCCESS, "")
        worst = int(np.argmax(utilisation))
        message = (f"motor {worst} needs {peak[worst]:.3g} N m, limit {limits[worst]:.3g} N m; "
                   + (f"playing {scaling:.4g} times slower fits" if math.isfinite(scaling)
                      else "the weights alone exceed the limit"))
        return TorqueCheck(peak, limits, utilisation, False, scaling, Code.TORQUE_LIMITS, message)

    # ------------------------------------------------------------------ energy
    def energy(self, X, Xd) -> tuple[np.ndarray, np.ndarray]:
        """Kinetic and potential energy (J) of the lumped system at N states, from the positions of
        the bodies (D, C, elbows, arm centres of mass) and their velocities through the kinematics.
        A convenience for callers (e.g. plots); the tests rebuild energy independently."""
        X, Xd = _as_samples("X", X), _as_samples("Xd", Xd)
        p, geometry = self.params, self.model.geometry
        ik = self.kinematics.inverse(X)
        q = np.asarray(ik.q, dtype=float)
        qd = np.asarray(self.kinematics.joint_velocities(X, q, Xd), dtype=float)
        rho, h = geometry.amplification, geometry.plate_rod_length
        theta, theta_d = X[:, 3] / rho, Xd[:, 3] / rho
        vel_D = Xd[:, :3]
        vel_C = vel_D - h * theta_d[:, None] * np.stack([np.cos(theta), np.sin(theta), np.zeros_like(theta)], 1)
        L = geometry.arm_length
        kinetic = (0.5 * (p.arm_inertia + p.motor_inertia + p.forearm_rod_mass * L ** 2) * np.sum(qd ** 2, 1)
                   + 0.5 * (p.half_1_total_mass + p.payload_mass) * np.sum(vel_D ** 2, 1)
                   + 0.5 * p.half_2_total_mass * np.sum(vel_C ** 2, 1)
                   + 0.5 * p.tool_inertia * Xd[:, 3] ** 2)
        z_D = X[:, 2] - self.model.tool_offset[2]  # half 1 translates: D = TCP - t
        potential = p.gravity * ((p.half_1_total_mass + p.half_2_total_mass) * z_D + p.payload_mass * X[:, 2]
                                 - self.gravity_moment * np.sum(np.sin(q), 1))
        return kinetic, potential


def _as_samples(name: str, value) -> np.ndarray:
    array = np.asarray(value, dtype=float)
    if array.ndim == 1:
        array = array[None, :]
    if array.ndim != 2 or array.shape[1] != N_CHAINS:
        raise ValueError(f"{name}: expected shape (N, 4) or (4,), got {np.shape(value)}")
    return array


_BLOCK = 8192  # samples per block in torques(), as the kinematics' batch paths


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product of component-first (3, n) arrays (np.cross on such small stacks costs more)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _regular(Jx: np.ndarray, Jq: np.ndarray) -> np.ndarray:
    """Rows where J_x can be inverted and J_q has no zero diagonal entry."""
    from .kinematics import condition_upper_bound

    finite = np.all(np.isfinite(Jx), axis=(1, 2)) & np.all(np.isfinite(Jq), axis=1)
    safe = np.where(finite[:, None, None], Jx, np.eye(N_CHAINS))
    # A cheap upper bound of cond_2(J_x) first; the SVD only where the bound is not conclusive.
    condition = condition_upper_bound(np.linalg.det(safe), np.sqrt(np.sum(safe ** 2, axis=(1, 2))))
    doubtful = finite & ~(condition < _SINGULAR_CONDITION)
    if doubtful.any():
        singular_values = np.linalg.svd(safe[doubtful], compute_uv=False)
        with np.errstate(divide="ignore"):
            condition[doubtful] = singular_values[:, 0] / singular_values[:, -1]
    scale = np.max(np.abs(np.where(finite[:, None], Jq, 1.0)), axis=1)
    jq_ok = np.min(np.abs(np.where(finite[:, None], Jq, 1.0)), axis=1) > 1e-12 * scale
    return finite & (condition < _SINGULAR_CONDITION) & jq_ok
