"""Inverse dynamics (par4_ros/dynamics.py) against independent computations of the lumped system.

The energies are rebuilt here from body positions only (plate halves D and C by the formulas of
par4-model.md, elbows A_i and arm centres of mass from q, q from the closed-form IK) and differentiated
numerically; nothing here uses the Jacobians that the torques are computed with.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from par4_ros.codes import Code
from par4_ros.config import ConfigError
from par4_ros.dynamics import CONTRIBUTIONS, DynamicParameters, Par4Dynamics
from par4_ros.kinematics import Par4Kinematics
from par4_ros.model import Par4Model

MODEL = Par4Model.load()
KIN = Par4Kinematics(MODEL)
E_Z = np.array([0.0, 0.0, 1.0])
ZERO = {name: 0.0 for name in ("arm_inertia", "motor_inertia", "arm_mass", "arm_com_distance",
                               "forearm_rod_mass", "half_1_mass", "half_2_mass", "plate_rod_mass",
                               "payload_mass", "tool_inertia")}
# Central first-derivative weights of 8th order for offsets 1..4 (f(x+kh) - f(x-kh)).
STENCIL = np.array([4 / 5, -1 / 5, 4 / 105, -1 / 280])


def params_with(**values) -> DynamicParameters:
    """Only the named bodies have mass: isolates one term of the model."""
    return DynamicParameters(**{**ZERO, **values})


def random_params(rng) -> DynamicParameters:
    m4, lg = rng.uniform(0.2, 1.0), rng.uniform(0.05, 0.3)
    return DynamicParameters(gravity=9.81, arm_inertia=m4 * lg ** 2 + rng.uniform(0.0, 0.03),
                             motor_inertia=rng.uniform(0.0, 0.03), arm_mass=m4, arm_com_distance=lg,
                             forearm_rod_mass=rng.uniform(0.02, 0.2), half_1_mass=rng.uniform(0.1, 0.5),
                             half_2_mass=rng.uniform(0.1, 0.5), plate_rod_mass=rng.uniform(0.0, 0.1),
                             payload_mass=rng.uniform(0.0, 1.0), tool_inertia=rng.uniform(1e-4, 2e-3))


# ---------------------------------------------------------------------------- independent energy
def bodies(X: np.ndarray, params: DynamicParameters):
    """Positions of every lumped body at poses X (M, 4): joint angles, D, C, TCP, elbows, arm CoMs."""
    g = MODEL.geometry
    ik = KIN.inverse(X)
    assert np.all(np.isfinite(ik.q)), "test poses must be reachable"
    q = ik.q
    theta = X[:, 3] / g.amplification
    D = X[:, :3] - np.asarray(g.tool_offset)
    C = D + g.plate_rod_length * np.stack([-np.sin(theta), np.cos(theta), np.zeros_like(theta)], axis=1)
    radial = np.cos(q)[..., None] * MODEL.e - np.sin(q)[..., None] * E_Z  # direction of each arm
    A = MODEL.pivots + g.arm_length * radial
    G = MODEL.pivots + params.arm_com_distance * radial
    return q, D, C, X[:, :3], A, G


def lumped_masses(params: DynamicParameters):
    """Half 1 at D: m1, both plate rods' ends (2 x m3/2) and chains 2, 3's forearm ends (2 x m5)."""
    m_D = params.half_1_mass + 2 * (params.plate_rod_mass / 2) + 2 * params.forearm_rod_mass
    m_C = params.half_2_mass + 2 * (params.plate_rod_mass / 2) + 2 * params.forearm_rod_mass
    return m_D, m_C


def potential(X: np.ndarray, params: DynamicParameters) -> np.ndarray:
    q, D, C, tcp, A, G = bodies(X, params)
    m_D, m_C = lumped_masses(params)
    heights = (m_D * D[:, 2] + m_C * C[:, 2] + params.payload_mass * tcp[:, 2]
               + params.forearm_rod_mass * A[..., 2].sum(axis=1) + params.arm_mass * G[..., 2].sum(axis=1))
    return params.gravity * heights


def time_derivative(values: np.ndarray, dt: float) -> np.ndarray:
    """8th-order central difference along axis 0; drops 4 samples at each end."""
    n = values.shape[0]
    out = np.zeros((n - 8,) + values.shape[1:])
    for k, weight in enumerate(STENCIL, start=1):
        out += weight * (values[4 + k:n - 4 + k] - values[4 - k:n - 4 - k])
    return out / dt


def smooth_trajectory(rng, duration=0.5, dt=1e-3):
    """X(t) = centre + sum of sines, with exact derivatives; stays well inside the workspace."""
    t = np.arange(-8, round(duration / dt) + 9) * dt  # 8 extra samples each side for the stencils
    centre = np.array([rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), rng.uniform(-0.92, -0.84),
                       rng.uniform(-1.0, 1.0)])
    amplitude = np.array([0.08, 0.08, 0.04, 1.5]) * rng.uniform(0.4, 1.0, 4)
    omega = 2 * np.pi * rng.uniform(1.0, 4.0, 4)
    phase = rng.uniform(0, 2 * np.pi, 4)
    arg = omega * t[:, None] + phase
    X = centre + amplitude * np.sin(arg)
    Xd = amplitude * omega * np.cos(arg)
    Xdd = -amplitude * omega ** 2 * np.sin(arg)
    return t, X, Xd, Xdd


def power_balance_error(params: DynamicParameters, seed: int):
    rng = np.random.default_rng(seed)
    t, X, Xd, Xdd = smooth_trajectory(rng)
    dt = t[1] - t[0]
    q, D, C, tcp, A, _ = bodies(X, params)
    # Velocities of every body by differentiating its positions in time (not through any Jacobian).
    qd, vD, vC, vT, vA = (time_derivative(v, dt) for v in (q, D, C, tcp, A))
    phid = time_derivative(X[:, 3], dt)
    m_D, m_C = lumped_masses(params)
    kinetic = 0.5 * ((params.arm_inertia + params.motor_inertia) * np.sum(qd ** 2, axis=1)
                     + params.forearm_rod_mass * np.sum(vA ** 2, axis=(1, 2))
                     + m_D * np.sum(vD ** 2, axis=1) + m_C * np.sum(vC ** 2, axis=1)
                     + params.payload_mass * np.sum(vT ** 2, axis=1) + params.tool_inertia * phid ** 2)
    energy = kinetic + potential(X[4:-4], params)
    energy_rate = time_derivative(energy, dt)

    inner = slice(8, -8)
    breakdown = Par4Dynamics(MODEL, params).torques(X[inner], Xd[inner], Xdd[inner])
    assert np.all(breakdown.valid), breakdown.code
    power = np.sum(breakdown.total * qd[4:-4], axis=1)
    # The module's own energy bookkeeping agrees with this one (up to V's constant).
    model_kinetic, model_potential = Par4Dynamics(MODEL, params).energy(X[4:-4], Xd[4:-4])
    np.testing.assert_allclose(model_kinetic, kinetic, rtol=1e-9, atol=1e-12)
    offset = model_potential - potential(X[4:-4], params)
    np.testing.assert_allclose(offset, offset[0], rtol=0, atol=1e-9 * (1 + np.max(np.abs(model_potential))))
    return np.max(np.abs(power - energy_rate)) / np.max(np.abs(power))


BODY_PARAMS = {
    "actuators": dict(arm_inertia=0.03, motor_inertia=0.02),
    "arm_weight": dict(arm_mass=0.6, arm_com_distance=0.15, arm_inertia=0.6 * 0.15 ** 2),
    "forearms": dict(forearm_rod_mass=0.1),
    "half_1": dict(half_1_mass=0.3),
    "half_2": dict(half_2_mass=0.3),
    "plate_rods": dict(plate_rod_mass=0.05),
    "payload": dict(payload_mass=0.5),
    "tool_inertia": dict(tool_inertia=1e-3),
}


@pytest.mark.parametrize("seed", range(4))
def test_power_balance_random_parameters(seed):
    """tau . qdot = d/dt (T + V) along random smooth trajectories, every body present."""
    params = random_params(np.random.default_rng(1000 + seed))
    assert power_balance_error(params, seed) < 1e-6


@pytest.mark.parametrize("body", sorted(BODY_PARAMS))
def test_power_balance_each_body(body):
    """The same balance with one body alone, so no small term can hide behind the big ones."""
    assert power_balance_error(params_with(gravity=9.81, **BODY_PARAMS[body]), seed=7) < 1e-6


def test_power_balance_default_parameters_without_gravity():
    params = DynamicParameters.from_parameters({"dynamics": {"gravity": 0.0}})
    assert power_balance_error(params, seed=11) < 1e-6


# ---------------------------------------------------------------------------- statics
def random_poses(rng, n):
    X = np.column_stack([rng.uniform(-0.12, 0.12, n), rng.uniform(-0.12, 0.12, n),
                         rng.uniform(-0.95, -0.8, n), rng.uniform(-2.5, 2.5, n)])
    ok = KIN.inverse(X).code == Code.SUCCESS
    assert ok.sum() >= n // 2
    return X[ok]


def test_statics_equal_gradient_of_potential_energy():
    """With Xd = Xdd = 0 the torques are dV/dq, V from the FK pose (4th-order central differences)."""
    rng = np.random.default_rng(3)
    params = random_params(rng)
    X = random_poses(rng, 12)
    dynamics = Par4Dynamics(MODEL, params)
    breakdown = dynamics.torques(X, np.zeros_like(X), np.zeros_like(X))
    q = breakdown.q
    step = 1e-4
    gradient = np.zeros_like(q)
    for j in range(4):
        for k, weight in ((1, 8 / 12), (2, -1 / 12)):
            plus, minus = q.copy(), q.copy()
            plus[:, j] += k * step
            minus[:, j] -= k * step
            fk_plus, fk_minus = KIN.forward(plus, X_guess=X), KIN.forward(minus, X_guess=X)
            assert np.all(np.isfinite(fk_plus.X)) and np.all(np.isfinite(fk_minus.X))
            gradient[:, j] += weight * (potential(fk_plus.X, params) - potential(fk_minus.X, params)) / step
    scale = np.max(np.abs(gradient))
    assert np.max(np.abs(breakdown.total - gradient)) < 1e-7 * scale
    # The static part the time scaling relies on is exactly this torque.
    np.testing.assert_allclose(breakdown.static, breakdown.total, rtol=0, atol=1e-12 * scale)


def test_static_part_is_what_stays_when_the_motion_slows_down():
    """Inertial and centripetal terms scale with 1/s^2 when the same path is played s times slower."""
    rng = np.random.default_rng(5)
    t, X, Xd, Xdd = smooth_trajectory(rng, duration=0.2)
    dynamics = Par4Dynamics.load()
    fast = dynamics.torques(X, Xd, Xdd)
    for s in (1.7, 4.0):
        slow = dynamics.torques(X, Xd / s, Xdd / s ** 2)
        np.testing.assert_allclose(slow.static, fast.static, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(slow.inertial, fast.inertial / s ** 2, rtol=1e-9, atol=1e-9)
    rest = dynamics.torques(X, np.zeros_like(X), np.zeros_like(X))
    np.testing.assert_allclose(fast.static, rest.total, rtol=1e-12, atol=1e-12)


# ---------------------------------------------------------------------------- Lagrangian check
def _jacobian(function, X, step):
    """d function / dX by 8th-order central differences: (M, k) -> (M, k, 4)."""
    columns = []
    for j in range(4):
        derivative = 0.0
        for k, weight in enumerate(STENCIL, start=1):
            offset = np.zeros(4)
            offset[j] = k * step
            derivative = derivative + weight * (function(X + offset) - function(X - offset))
        columns.append(derivative / step)
    return np.stack(columns, axis=-1)


def lagrangian_torques(X, Xd, Xdd, params, step=1e-3):
    """Generalised forces of each body from T = 1/2 Xd^T M(X) Xd and V(X) by Lagrange's equations in
    the coordinates X, mapped to joint torques with dq/dX (all derivatives numerical):
    Q = M Xdd + (dM/dt) Xd - 1/2 d(Xd^T M Xd)/dX + dV/dX, tau = (dq/dX)^-T Q."""
    m_D, m_C = lumped_masses(params)
    g = params.gravity

    def coordinate(index):
        # One body's coordinates, (M, k): q, D, C, TCP, elbows or arm centres of mass.
        return lambda Y: bodies(Y, params)[index].reshape(len(Y), -1)

    # (coordinates, mass or inertia, has kinetic energy, has potential energy)
    groups = {
        # The rotors and arms turn with q (i_a + i_m); the elbow masses are points at A_i.
        "actuator_inertia": [(coordinate(0), params.arm_inertia + params.motor_inertia, True, False),
                             (coordinate(4), params.forearm_rod_mass, True, False)],
        # Weights of the arms (at their centres of mass) and of the elbow masses.
        "gravity": [(coordinate(5), params.arm_mass, False, True),
                    (coordinate(4), params.forearm_rod_mass, False, True)],
        "half_1": [(coordinate(1), m_D, True, True)],
        "half_2": [(coordinate(2), m_C, True, True)],
        "payload": [(coordinate(3), params.payload_mass, True, True)],
        "tool_inertia": [(lambda Y: Y[:, 3:4], params.tool_inertia, True, False)],
    }

    def mass_matrix(Y, terms):
        total = np.zeros((len(Y), 4, 4))
        for function, weight, kinetic, _ in terms:
            if kinetic:
                G = _jacobian(function, Y, step)
                total += weight * np.einsum("mki,mkj->mij", G, G)
        return total

    def potential_gradient(Y, terms):
        total = np.zeros((len(Y), 4))
        for function, weight, _, has_potential in terms:
            if has_potential:
                G = _jacobian(function, Y, step).reshape(len(Y), -1, 3, 4)
                total += weight * g * G[:, :, 2, :].sum(axis=1)  # d(height)/dX
        return total

    dq_dX = _jacobian(lambda Y: KIN.inverse(Y).q, X, step)
    out = {}
    for name, terms in groups.items():
        M = mass_matrix(X, terms)
        Q = potential_gradient(X, terms)
        if any(kinetic for _, _, kinetic, _ in terms):
            dM = _jacobian(lambda Y: mass_matrix(Y, terms).reshape(len(Y), -1), X, step).reshape(len(X), 4, 4, 4)
            Q = (Q + np.einsum("mij,mj->mi", M, Xdd) + np.einsum("mijk,mk,mj->mi", dM, Xd, Xd)
                 - 0.5 * np.einsum("mijk,mi,mj->mk", dM, Xd, Xd))
        out[name] = np.linalg.solve(np.swapaxes(dq_dX, 1, 2), Q[..., None])[..., 0]
    return out


def test_lagrangian_equations_match_eq_35_term_by_term():
    rng = np.random.default_rng(21)
    params = random_params(rng)
    X = random_poses(rng, 10)[:6]
    n = len(X)
    Xd = np.column_stack([rng.uniform(-3, 3, (n, 3)), rng.uniform(-20, 20, n)])
    Xdd = np.column_stack([rng.uniform(-100, 100, (n, 3)), rng.uniform(-600, 600, n)])
    breakdown = Par4Dynamics(MODEL, params).torques(X, Xd, Xdd)
    expected = lagrangian_torques(X, Xd, Xdd, params)
    scale = np.max(np.abs(breakdown.total))
    for name in CONTRIBUTIONS:
        np.testing.assert_allclose(breakdown.contributions[name], expected[name], rtol=0, atol=1e-7 * scale,
                                   err_msg=name)
    np.testing.assert_allclose(breakdown.total, sum(expected.values()), rtol=0, atol=1e-7 * scale)


# ---------------------------------------------------------------------------- symmetry
@pytest.mark.parametrize("z", [-0.80, -0.875, -0.95])
def test_symmetric_pose_carries_equal_gravity_torques(z):
    dynamics = Par4Dynamics.load()
    X = np.array([[0.0, 0.0, z, 0.0]])
    breakdown = dynamics.torques(X, np.zeros((1, 4)), np.zeros((1, 4)))
    q, tau = breakdown.q[0], breakdown.total[0]
    np.testing.assert_allclose(q, q[0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(tau, tau[0], rtol=1e-10)
    for name in ("gravity", "half_1", "half_2", "payload"):
        values = breakdown.contributions[name][0]
        np.testing.assert_allclose(values, values[0], rtol=1e-10, atol=1e-12, err_msg=name)
    # Virtual work for a vertical move, which turns all four joints alike: 4 tau dq/dz = dV/dz.
    step = 1e-5
    dq_dz = (KIN.inverse(X + [0, 0, step, 0]).q[0, 0] - KIN.inverse(X - [0, 0, step, 0]).q[0, 0]) / (2 * step)
    dV_dz = (potential(X + [0, 0, step, 0], dynamics.params) - potential(X - [0, 0, step, 0], dynamics.params))[0] / (2 * step)
    assert 4 * tau[0] * dq_dz == pytest.approx(dV_dz, rel=1e-7)
    assert tau[0] < 0  # holding the robot up: the arms are pushed towards larger q (lower elbows)


# ---------------------------------------------------------------------------- time scaling
def test_time_scaling_makes_the_slowed_trajectory_just_fit():
    rng = np.random.default_rng(8)
    t, X, Xd, Xdd = smooth_trajectory(rng, duration=0.3)
    base = Par4Dynamics.load()
    peak = base.torques(X, Xd, Xdd).peak()
    static_peak = np.max(np.abs(base.torques(X, 0 * Xd, 0 * Xdd).total), axis=0)
    # Limits between the static and the dynamic peaks: the trajectory must be slowed down.
    limits = static_peak + 0.3 * (peak - static_peak)
    params = DynamicParameters.from_parameters({"dynamics": {"torque_limits": limits.tolist()}})
    dynamics = Par4Dynamics(MODEL, params)
    breakdown = dynamics.torques(X, Xd, Xdd)
    s = dynamics.time_scaling_for_limits(breakdown)
    assert s > 1
    check = dynamics.check_limits(breakdown)
    assert not check.within_limits and check.code == Code.TORQUE_LIMITS and check.time_scaling == s
    slowed = dynamics.torques(X, Xd / s, Xdd / s ** 2)
    utilisation = np.max(np.abs(slowed.total) / limits, axis=0)
    assert np.max(utilisation) == pytest.approx(1.0, abs=1e-9)  # one motor touches its limit
    assert dynamics.check_limits(dynamics.torques(X, Xd / (s * 1.0001), Xdd / (s * 1.0001) ** 2)).within_limits
    a_bit_faster = s * (1 - 1e-4)
    assert not dynamics.check_limits(dynamics.torques(X, Xd / a_bit_faster, Xdd / a_bit_faster ** 2)).within_limits


def test_time_scaling_is_one_when_within_limits_and_inf_when_gravity_alone_exceeds():
    rng = np.random.default_rng(9)
    t, X, Xd, Xdd = smooth_trajectory(rng, duration=0.3)
    slow = Par4Dynamics.load()
    breakdown = slow.torques(X, Xd / 20, Xdd / 400)
    assert slow.time_scaling_for_limits(breakdown) == 1.0
    assert slow.check_limits(breakdown).within_limits
    static = np.max(np.abs(breakdown.static))
    weak = Par4Dynamics(MODEL, DynamicParameters(torque_limits=(static / 2,) * 4))
    weak_breakdown = weak.torques(X, Xd, Xdd)
    assert weak.time_scaling_for_limits(weak_breakdown) == math.inf
    check = weak.check_limits(weak_breakdown)
    assert check.code == Code.TORQUE_LIMITS and "weights" in check.message


# ---------------------------------------------------------------------------- bad input
def test_bad_samples_get_codes_and_do_not_disturb_the_good_ones():
    dynamics = Par4Dynamics.load()
    good = np.array([0.05, -0.03, -0.88, 0.7])
    X = np.array([good, [np.nan, 0, -0.9, 0], [2.0, 0, -0.9, 0], good, [0, 0, -0.9, 4.0], good])
    Xd = np.tile([0.5, -1.0, 0.2, 3.0], (6, 1))
    Xdd = np.tile([20.0, 5.0, -30.0, 100.0], (6, 1))
    Xd[3, 1] = np.inf
    X = np.vstack([X, good]); Xd = np.vstack([Xd, [1e200, 0, 0, 0]]); Xdd = np.vstack([Xdd, Xdd[0]])  # overflows
    breakdown = dynamics.torques(X, Xd, Xdd)
    assert breakdown.code.tolist() == [Code.SUCCESS, Code.INVALID_INPUT, Code.UNREACHABLE, Code.INVALID_INPUT,
                                       Code.OUT_OF_ROTATION_RANGE, Code.SUCCESS, Code.INVALID_INPUT]
    assert breakdown.valid.tolist() == [True, False, False, False, False, True, False]
    assert np.all(np.isnan(breakdown.total[~breakdown.valid]))
    alone = dynamics.torques(good, Xd[0], Xdd[0])
    np.testing.assert_allclose(breakdown.total[[0, 5]], np.repeat(alone.total, 2, axis=0), rtol=1e-12)
    with pytest.raises(ValueError, match="no torques"):
        dynamics.time_scaling_for_limits(breakdown)
    check = dynamics.check_limits(breakdown)
    assert not check.within_limits and check.code == Code.INVALID_INPUT


def test_wrong_shapes_are_rejected():
    dynamics = Par4Dynamics.load()
    with pytest.raises(ValueError, match="Xd"):
        dynamics.torques(np.zeros((3, 4)), np.zeros((3, 3)), np.zeros((3, 4)))
    with pytest.raises(ValueError, match="same shape"):
        dynamics.torques(np.zeros((3, 4)), np.zeros((2, 4)), np.zeros((3, 4)))


@pytest.mark.parametrize("key, value, match", [
    ("half_1_mass", -0.1, "dynamics.half_1_mass: must not be negative"),
    ("payload_mass", float("nan"), "dynamics.payload_mass: must be a finite"),
    ("tool_inertia", float("inf"), "dynamics.tool_inertia: must be a finite"),
    ("gravity", "9.81", "dynamics.gravity: must be a finite number"),
    ("arm_mass", True, "dynamics.arm_mass"),
    ("torque_limits", [70.0, 70.0, 70.0], "dynamics.torque_limits: expected 4"),
    ("torque_limits", [70.0, 0.0, 70.0, 70.0], r"dynamics.torque_limits\[1\]"),
    ("torque_limits", [70.0, 70.0, float("nan"), 70.0], r"dynamics.torque_limits\[2\]"),
    ("arm_inertia", 0.001, "dynamics.arm_inertia: .* below arm_mass"),
    ("forearm_mass", 0.1, "dynamics.forearm_mass: unknown key"),
])
def test_bad_parameters_are_rejected_with_the_key_named(key, value, match):
    with pytest.raises(ConfigError, match=match):
        DynamicParameters.from_parameters({"dynamics": {key: value}})


def test_bad_parameters_in_a_config_file_are_rejected(tmp_path):
    import yaml

    from par4_ros.config import load_parameters

    params = load_parameters()
    params["dynamics"]["forearm_rod_mass"] = -1.0
    path = tmp_path / "par4.yaml"
    path.write_text(yaml.safe_dump({"/**": {"ros__parameters": params}}))
    with pytest.raises(ConfigError, match="dynamics.forearm_rod_mass"):
        Par4Dynamics.load(path)
    params["dynamics"]["forearm_rod_mass"] = 0.08
    params["dynamics"]["arm_com_distance"] = 0.5  # beyond the 0.375 m arm
    params["dynamics"]["arm_inertia"] = 1.0
    path.write_text(yaml.safe_dump({"/**": {"ros__parameters": params}}))
    with pytest.raises(ConfigError, match="dynamics.arm_com_distance"):
        Par4Dynamics.load(path)


def test_default_config_loads_and_is_plausible():
    dynamics = Par4Dynamics.load()
    p = dynamics.params
    assert p == DynamicParameters()  # the dataclass defaults mirror config/par4.yaml
    L = MODEL.geometry.arm_length
    np.testing.assert_allclose(dynamics.actuator_inertia, p.arm_inertia + p.motor_inertia + p.forearm_rod_mass * L ** 2)
    assert dynamics.torque_limits.shape == (4,) and np.all(dynamics.torque_limits > 0)
    # A uniform arm would have i_a = m4 L^2 / 3; a real one sits between m4 L_G^2 and that order.
    assert p.arm_mass * p.arm_com_distance ** 2 <= p.arm_inertia <= p.arm_mass * L ** 2
    # The motors hold the robot at rest with a wide margin (the limit is for accelerating it).
    rest = dynamics.torques([0, 0, -0.875, 0], np.zeros(4), np.zeros(4))
    assert np.all(np.abs(rest.total) < 0.2 * dynamics.torque_limits)


# ---------------------------------------------------------------------------- plot
def test_plot_writes_a_png(tmp_path):
    from par4_ros.dynamics_plot import plot_torque_contributions

    rng = np.random.default_rng(4)
    t, X, Xd, Xdd = smooth_trajectory(rng, duration=0.1, dt=2e-3)
    dynamics = Par4Dynamics.load()
    breakdown = dynamics.torques(X, Xd, Xdd)
    path = plot_torque_contributions(t, breakdown, tmp_path / "torques.png", torque_limits=dynamics.torque_limits)
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000
    with pytest.raises(ValueError, match="times"):
        plot_torque_contributions(t[:-1], breakdown, tmp_path / "bad.png")
    with pytest.raises(ValueError, match="torque_limits"):
        plot_torque_contributions(t, breakdown, tmp_path / "bad.png", torque_limits=[1.0, 2.0])


def test_parameter_declarations_cover_the_config_section():
    from par4_ros.config import flatten, load_parameters
    from par4_ros.dynamics import PARAMETER_DESCRIPTIONS, PARAMETER_RANGES

    section = flatten({"dynamics": load_parameters()["dynamics"]})
    assert set(section) == set(PARAMETER_DESCRIPTIONS)
    for name, (lo, hi) in PARAMETER_RANGES.items():
        assert lo <= section[name] <= hi, name


def test_flat_contributions_follow_the_analyze_pose_layout():
    dynamics = Par4Dynamics.load()
    breakdown = dynamics.torques([[0.0, 0.0, -0.9, 0.0], [0.05, 0.02, -0.88, 0.3]], np.ones((2, 4)),
                                 np.full((2, 4), 30.0))
    names, values = breakdown.flat_contributions(1)
    assert names == list(CONTRIBUTIONS) and len(values) == 4 * len(names)
    np.testing.assert_allclose(np.reshape(values, (-1, 4)).sum(axis=0), breakdown.total[1], rtol=1e-12)
    empty = dynamics.torques(np.zeros((0, 4)), np.zeros((0, 4)), np.zeros((0, 4)))
    assert empty.total.shape == (0, 4) and dynamics.time_scaling_for_limits(empty) == 1.0


def test_joint_limit_poses_keep_their_code_and_singular_jacobians_give_no_torques():
    beyond = np.array([-0.459, 0.2496, -0.5329, -1.1638])  # reachable, but an arm rises past q_min
    good = np.array([0.05, -0.03, -0.88, 0.7])
    assert KIN.inverse(beyond).code == Code.JOINT_LIMITS
    dynamics = Par4Dynamics.load()
    breakdown = dynamics.torques(np.array([good, beyond]), np.ones((2, 4)), np.ones((2, 4)))
    assert breakdown.code.tolist() == [Code.SUCCESS, Code.JOINT_LIMITS]
    assert breakdown.valid.all() and np.all(np.isfinite(breakdown.total))

    odd = good + [0.01, 0, 0, 0]

    class SingularAtOdd(Par4Kinematics):
        """The real kinematics, except that the pose `odd` is SINGULAR with a rank-deficient J_x."""

        def inverse(self, X):
            result = super().inverse(X)
            result.code[np.all(X == odd, axis=1)] = Code.SINGULAR
            return result

        def jacobians(self, X, q):
            Jx, Jq = super().jacobians(X, q)
            at_odd = np.all(X == odd, axis=1)
            Jx[at_odd, 3] = Jx[at_odd, 2]
            return Jx, Jq

    guarded = Par4Dynamics(MODEL, DynamicParameters(), kinematics=SingularAtOdd(MODEL))
    X = np.array([good, odd, good + [0, 0.01, 0, 0]])
    result = guarded.torques(X, np.ones((3, 4)), np.ones((3, 4)))
    assert result.code.tolist() == [Code.SUCCESS, Code.SINGULAR, Code.SUCCESS]
    assert result.valid.tolist() == [True, False, True] and np.all(np.isnan(result.total[1]))
    np.testing.assert_allclose(result.total[[0, 2]], dynamics.torques(X[[0, 2]], np.ones((2, 4)),
                                                                     np.ones((2, 4))).total, rtol=1e-12)


def test_one_pass_torques_match_the_public_kinematics_path():
    # Par4Dynamics builds J_x, J_q, qd, qdd and J_x^-T F from the IK's own intermediates in one pass;
    # a kinematics subclass takes the general path through inverse(), jacobians(), joint_accelerations()
    # and np.linalg.solve. Both must agree sample by sample, codes, NaN rows and margins included.
    class PublicOnly(Par4Kinematics):
        pass

    rng = np.random.default_rng(7)
    n = 4000
    X = np.column_stack([rng.uniform(-0.6, 0.6, n), rng.uniform(-0.6, 0.6, n), rng.uniform(-1.25, -0.5, n),
                         rng.uniform(-3.5, 3.5, n)])
    Xd, Xdd = rng.normal(0.0, 2.0, (n, 4)), rng.normal(0.0, 100.0, (n, 4))
    X[3, 2], Xd[5, 1], Xdd[8] = np.nan, np.inf, 1e300
    fused, general = Par4Dynamics.load(), Par4Dynamics(MODEL, Par4Dynamics.load().params, PublicOnly(MODEL))
    one, other = fused.torques(X, Xd, Xdd), general.torques(X, Xd, Xdd)
    assert one.code.tolist() == other.code.tolist() and one.valid.tolist() == other.valid.tolist()
    assert 500 < one.valid.sum() < n and set(one.code.tolist()) >= {Code.SUCCESS, Code.UNREACHABLE,
                                                                    Code.JOINT_LIMITS, Code.INVALID_INPUT}
    arrays = [("total", one.total, other.total), ("static", one.static, other.static), ("q", one.q, other.q),
              ("qd", one.qd, other.qd), ("qdd", one.qdd, other.qdd)]
    arrays += [(name, one.contributions[name], other.contributions[name]) for name in CONTRIBUTIONS]
    for name, a, b in arrays:
        assert np.array_equal(np.isnan(a), np.isnan(b)), name
        np.testing.assert_allclose(a[one.valid], b[one.valid], rtol=1e-11, atol=1e-11, err_msg=name)
    np.testing.assert_array_equal(one.margin, KIN.inverse(X).margin)
    # blocks: a long input is computed in pieces, with the same result as one call per sample range
    long = Par4Dynamics.load().torques(np.tile(X, (3, 1)), np.tile(Xd, (3, 1)), np.tile(Xdd, (3, 1)))
    np.testing.assert_array_equal(long.total[2 * n:], one.total)
