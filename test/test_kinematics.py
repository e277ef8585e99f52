"""Core kinematics against the model's equations (par4-model.md, paper eqs. 1, 11-16), independent
computations (finite differences, brute-force root scans) and round trips."""
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from par4_ros.codes import Code
from par4_ros.config import ConfigError
from par4_ros.kinematics import Par4Kinematics, internal_singularity_margin
from par4_ros.model import Geometry, JointLimits, Par4Model


@pytest.fixture(scope="module")
def kin():
    return Par4Kinematics(Par4Model.load())


def workspace_grid(n_xy=11, n_z=7, n_phi=5):
    xy = np.linspace(-0.45, 0.45, n_xy)
    z = np.linspace(-1.1, -0.7, n_z)
    phi = np.linspace(-math.pi, math.pi, n_phi)
    return np.stack(np.meshgrid(xy, xy, z, phi, indexing="ij"), axis=-1).reshape(-1, 4)


def random_poses(n, seed=0):
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(-0.5, 0.5, (n, 2)), rng.uniform(-1.2, -0.6, n),
                            rng.uniform(-math.pi, math.pi, n)])


def closure_lengths(kin, X, q):
    """|B_i - A_i| from the model's definitions, written out independently of the kinematics module."""
    m = kin.model
    g = m.geometry
    X, q = np.atleast_2d(X), np.atleast_2d(q)
    theta = X[:, 3] / g.amplification
    D = X[:, :3] - np.asarray(g.tool_offset)
    C = D + g.plate_rod_length * np.column_stack([-np.sin(theta), np.cos(theta), np.zeros_like(theta)])
    out = np.empty(q.shape)
    for i in range(4):
        B = (C if i in (0, 1) else D) + m.attach[i]
        A = m.pivots[i] + g.arm_length * (np.cos(q[:, i])[:, None] * m.e[i]
                                          - np.sin(q[:, i])[:, None] * np.array([0, 0, 1.0]))
        out[:, i] = np.linalg.norm(B - A, axis=1)
    return out


# --------------------------------------------------------------------------------------------------
# Inverse kinematics
def test_nominal_pose_matches_model_document(kin):
    ik = kin.inverse([0.0, 0.0, -0.9, 0.0])
    assert int(ik.code) == Code.SUCCESS
    assert np.ptp(ik.q) < 1e-12  # symmetric plate below the centre: all four joints equal
    assert math.degrees(ik.q[0]) == pytest.approx(37.0, abs=0.5)


def test_ik_closes_every_chain_over_the_workspace(kin):
    X = workspace_grid()
    ik = kin.inverse(X)
    solved = np.isfinite(ik.q).all(axis=1)
    assert solved.sum() > 0.5 * len(X)
    lengths = closure_lengths(kin, X[solved], ik.q[solved])
    assert np.abs(lengths - kin.model.geometry.forearm_length).max() < 1e-12
    assert np.all(np.isin(ik.code[solved], [Code.SUCCESS, Code.JOINT_LIMITS, Code.SINGULAR]))
    assert np.all(ik.code[~solved] == Code.UNREACHABLE)


def test_ik_picks_the_elbows_out_root(kin):
    """Scan q over a full turn for the two roots of |A_i(q) - B_i| = l; IK must give the smaller one
    (beta - arccos), the mode whose elbow swings outward."""
    g = kin.model.geometry
    grid = np.linspace(-math.pi, math.pi, 20001)
    for X in random_poses(20, seed=3):
        ik = kin.inverse(X)
        if not np.isfinite(ik.q).all():
            continue
        B = kin.plate(X).B
        for i in range(4):
            A = kin.model.pivots[i] + g.arm_length * (np.cos(grid)[:, None] * kin.model.e[i]
                                                      - np.sin(grid)[:, None] * np.array([0, 0, 1.0]))
            f = np.linalg.norm(A - B[i], axis=1) - g.forearm_length
            roots = grid[:-1][np.sign(f[:-1]) != np.sign(f[1:])]
            assert len(roots) == 2
            # Both roots in the same unwrapped branch as ik.q: compare modulo 2 pi.
            nearest = roots[np.argmin(np.abs(np.angle(np.exp(1j * (roots - ik.q[i])))))]
            assert abs(np.angle(np.exp(1j * (nearest - ik.q[i])))) < 1e-3
            other = roots[roots != nearest][0]
            # The other root is the elbows-in one: its elbow is nearer the base axis.
            r_ours = np.hypot(*(kin.model.pivots[i, :2] + g.arm_length * math.cos(ik.q[i]) * kin.model.e[i, :2]))
            r_other = np.hypot(*(kin.model.pivots[i, :2] + g.arm_length * math.cos(other) * kin.model.e[i, :2]))
            assert r_ours > r_other


def test_ik_codes_for_bad_poses(kin):
    X = np.array([
        [0.0, 0.0, -0.9, 0.0],            # fine
        [np.nan, 0.0, -0.9, 0.0],         # non-finite
        [0.0, np.inf, -0.9, 0.0],
        [0.0, 0.0, -0.9, math.pi + 0.01],  # beyond rho * theta_max
        [0.0, 0.0, -3.0, 0.0],            # too far down
        [0.0, 0.0, 1.5, 0.0],             # above the base, beyond any reach
        [0.0, 0.0, -1.18, 0.0],           # reachable only with the arms lowered past the limit
        [1e300, 0.0, -0.9, 0.0],          # finite but overflowing
        [0.0, 0.0, -1e200, 1e-300],
    ])
    ik = kin.inverse(X)
    assert list(ik.code[:6]) == [Code.SUCCESS, Code.INVALID_INPUT, Code.INVALID_INPUT,
                                 Code.OUT_OF_ROTATION_RANGE, Code.UNREACHABLE, Code.UNREACHABLE]
    assert np.isnan(ik.q[1:6]).all() and np.isnan(ik.margin[1:6]).all()
    # Joint limits: q is still returned, and it really is out of range.
    assert ik.code[6] == Code.JOINT_LIMITS
    assert np.isfinite(ik.q[6]).all()
    assert (ik.q[6] < kin.q_min).any() or (ik.q[6] > kin.q_max).any()
    assert list(ik.code[7:]) == [Code.UNREACHABLE, Code.UNREACHABLE] and np.isnan(ik.q[7:]).all()
    # The same answers through the single-pose path.
    for row, code in zip(X, ik.code):
        assert int(kin.inverse(row).code) == code


def test_single_and_batch_paths_agree(kin):
    X = np.concatenate([workspace_grid(7, 5, 5), random_poses(200, seed=5)])
    batch = kin.inverse(X)
    for k, row in enumerate(X):
        one = kin.inverse(row)
        assert int(one.code) == batch.code[k]
        np.testing.assert_allclose(one.q, batch.q[k], atol=1e-12, equal_nan=True)
        np.testing.assert_allclose(one.margin, batch.margin[k], atol=1e-12, equal_nan=True)
    fk_batch = kin.forward(batch.q[np.isfinite(batch.q).all(axis=1)][:100])
    for k, q in enumerate(batch.q[np.isfinite(batch.q).all(axis=1)][:100]):
        one = kin.forward(q)
        assert int(one.code) == fk_batch.code[k]
        np.testing.assert_allclose(one.X, fk_batch.X[k], atol=1e-10)


def test_shapes_and_wrong_lengths(kin):
    assert kin.inverse(np.zeros((0, 4))).q.shape == (0, 4)
    assert kin.forward(np.zeros((0, 4))).X.shape == (0, 4)
    for bad in (np.zeros(3), np.zeros((2, 5)), np.zeros((2, 2, 4))):
        with pytest.raises(ValueError):
            kin.inverse(bad)
        with pytest.raises(ValueError):
            kin.forward(bad)


# --------------------------------------------------------------------------------------------------
# Forward kinematics
def test_fk_inverts_ik_over_grid_and_random_poses(kin):
    X = np.concatenate([workspace_grid(), random_poses(3000, seed=1)])
    ik = kin.inverse(X)
    have_q = np.isfinite(ik.q).all(axis=1)
    fk = kin.forward(ik.q[have_q])
    assert np.all(fk.code == ik.code[have_q])  # same status from both directions
    assert np.abs(fk.X - X[have_q]).max() < 1e-9
    assert fk.residual.max() < 1e-12
    lengths = closure_lengths(kin, fk.X, ik.q[have_q])
    assert np.abs(lengths - kin.model.geometry.forearm_length).max() < 1e-12


def test_ik_inverts_fk_for_random_joint_sets(kin):
    rng = np.random.default_rng(7)
    q = rng.uniform(0.0, 1.2, (3000, 4))
    fk = kin.forward(q)
    solved = np.isfinite(fk.X).all(axis=1)
    assert solved.mean() > 0.15
    ik = kin.inverse(fk.X[solved])
    assert np.abs(ik.q - q[solved]).max() < 1e-9
    # Where FK failed, it said so, with NaN.
    assert np.all(np.isin(fk.code[~solved], [Code.UNREACHABLE, Code.SINGULAR]))
    assert np.isnan(fk.X[~solved]).all()


def test_fk_near_the_workspace_border(kin):
    """Poses a hair inside the reach boundary (arm and forearm aligned, J_q nearly singular): FK
    still recovers them. The joint limits cut the workspace before this border, so the test takes
    every border pose with the arms between raised and folded under (-1.5 < q < 2.5 rad)."""
    rng = np.random.default_rng(11)
    directions = rng.normal(size=(200, 3))
    directions[:, 2] = -np.abs(directions[:, 2]) - 0.5  # downwards and sideways, where the joints stay in range
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    centre = np.array([0.0, 0.0, -0.9])
    phi = rng.uniform(-2.5, 2.5, 200)
    lo, hi = np.zeros(200), np.full(200, 2.0)
    for _ in range(60):  # bisection on reachability along each ray
        mid = 0.5 * (lo + hi)
        X = np.column_stack([centre + mid[:, None] * directions, phi])
        reachable = np.isfinite(kin.inverse(X).q).all(axis=1)
        lo, hi = np.where(reachable, mid, lo), np.where(reachable, hi, mid)
    X = np.column_stack([centre + (lo - 1e-7)[:, None] * directions, phi])
    ik = kin.inverse(X)
    assert np.isfinite(ik.q).all()
    in_range = ((ik.q > -1.5) & (ik.q < 2.5)).all(axis=1)
    assert in_range.sum() > 50
    X, ik_q = X[in_range], ik.q[in_range]
    _, jq = kin.jacobians(X, ik_q)
    assert (np.abs(jq).min(axis=1) < 1e-2 * kin.L * kin.l).all()  # really at the border
    fk = kin.forward(ik_q)
    assert np.isfinite(fk.X).all()
    assert np.abs(fk.X - X).max() < 1e-9


def test_fk_codes(kin):
    fk = kin.forward(np.array([[np.nan, 0.5, 0.5, 0.5], [0.5, 0.5, 0.5, np.inf],
                               [-0.6, 1.45, -0.6, 1.45], [0.5, 0.5, 0.5, 0.5]]))
    assert list(fk.code[:2]) == [Code.INVALID_INPUT, Code.INVALID_INPUT]
    assert fk.code[3] == Code.SUCCESS
    # Opposite arms far apart: if FK claims a pose, the closed-form IK must give the joints back.
    if np.isfinite(fk.X[2]).all():
        np.testing.assert_allclose(kin.inverse(fk.X[2]).q, [-0.6, 1.45, -0.6, 1.45], atol=1e-9)
    else:
        assert fk.code[2] == Code.UNREACHABLE
    # Joints beyond the limits still give a pose, flagged.
    X = kin.forward([1.55, 1.55, 1.55, 1.55])
    assert int(X.code) == Code.JOINT_LIMITS and np.isfinite(X.X).all()


def test_fk_warm_start(kin):
    X = random_poses(50, seed=4)
    ik = kin.inverse(X)
    ok = np.isfinite(ik.q).all(axis=1)
    fk = kin.forward(ik.q[ok], X_guess=X[ok] + 0.01)
    assert np.abs(fk.X - X[ok]).max() < 1e-9
    assert fk.iterations.max() <= 6


# --------------------------------------------------------------------------------------------------
# Jacobians and derivatives
def closure_function(kin, X, q):
    """F_i = |B_i - A_i|^2 / 2, whose derivatives define eq. (1): dF/dX = J_x, -dF/dq = J_q."""
    legs = kin.plate(X).B - kin.elbows(q)
    return 0.5 * np.sum(legs * legs, axis=-1)


def test_jacobians_against_central_differences(kin):
    X = random_poses(40, seed=9)
    ik = kin.inverse(X)
    ok = np.isfinite(ik.q).all(axis=1)
    X, q = X[ok], ik.q[ok]
    jx, jq = kin.jacobians(X, q)
    step = 1e-6
    for k in range(4):
        dX = np.zeros(4)
        dX[k] = step
        numeric = (closure_function(kin, X + dX, q) - closure_function(kin, X - dX, q)) / (2 * step)
        assert np.abs(numeric - jx[:, :, k]).max() <= 1e-6 * np.abs(jx).max()
        dq = np.zeros(4)
        dq[k] = step
        numeric_q = -(closure_function(kin, X, q + dq) - closure_function(kin, X, q - dq)) / (2 * step)
        assert np.abs(numeric_q[:, k] - jq[:, k]).max() <= 1e-6 * np.abs(jq).max()
        others = [i for i in range(4) if i != k]
        assert np.abs(numeric_q[:, others]).max() < 1e-9  # J_q is diagonal


def test_cartesian_jacobian_against_fk_differences(kin):
    X = random_poses(30, seed=12)
    ik = kin.inverse(X)
    ok = ik.code == Code.SUCCESS
    X, q = X[ok], ik.q[ok]
    J = kin.cartesian_jacobian(X, q)
    step = 1e-6
    for j in range(4):
        dq = np.zeros(4)
        dq[j] = step
        numeric = (kin.forward(q + dq).X - kin.forward(q - dq).X) / (2 * step)
        rel = np.abs(numeric - J[:, :, j]).max(axis=1) / np.abs(J[:, :, j]).max(axis=1)
        assert rel.max() < 1e-6


def smooth_path(t):
    """A 4-axis tool path with non-zero velocity and acceleration on every axis."""
    return np.column_stack([0.15 * np.sin(1.3 * t), 0.1 * np.cos(0.7 * t) - 0.05, -0.9 + 0.08 * np.sin(2.1 * t),
                            1.5 * np.sin(0.9 * t)])


def test_joint_velocities_and_accelerations_against_differences(kin):
    t = np.linspace(0.0, 5.0, 25)
    h = 1e-4
    X, Xp, Xm = smooth_path(t), smooth_path(t + h), smooth_path(t - h)
    Xd = (Xp - Xm) / (2 * h)
    Xdd = (Xp - 2 * X + Xm) / h ** 2
    # Analytic tool derivatives, so the finite differences test only the kinematics.
    Xd_exact = np.column_stack([0.15 * 1.3 * np.cos(1.3 * t), -0.1 * 0.7 * np.sin(0.7 * t),
                                0.08 * 2.1 * np.cos(2.1 * t), 1.5 * 0.9 * np.cos(0.9 * t)])
    Xdd_exact = np.column_stack([-0.15 * 1.69 * np.sin(1.3 * t), -0.1 * 0.49 * np.cos(0.7 * t),
                                 -0.08 * 4.41 * np.sin(2.1 * t), -1.5 * 0.81 * np.sin(0.9 * t)])
    assert np.abs(Xd - Xd_exact).max() < 1e-6 and np.abs(Xdd - Xdd_exact).max() < 1e-3
    q, qp, qm = kin.inverse(X).q, kin.inverse(Xp).q, kin.inverse(Xm).q
    assert np.isfinite(q).all()
    qd_num = (qp - qm) / (2 * h)
    qdd_num = (qp - 2 * q + qm) / h ** 2
    qd = kin.joint_velocities(X, q, Xd_exact)
    qdd = kin.joint_accelerations(X, q, Xd_exact, Xdd_exact)
    assert np.abs(qd - qd_num).max() <= 1e-6 * np.abs(qd).max()
    assert np.abs(qdd - qdd_num).max() <= 1e-4 * np.abs(qdd).max()  # second differences lose digits
    # And back: tool velocities/accelerations from the joints.
    np.testing.assert_allclose(kin.tool_velocities(q, X, qd), Xd_exact, atol=1e-12)
    np.testing.assert_allclose(kin.tool_accelerations(q, X, qd, qdd), Xdd_exact, atol=1e-9)


def test_joint_accelerations_match_second_differences_tightly(kin):
    """A polynomial path in time, with exact first and second derivatives, and Richardson-extrapolated
    joint differences: agreement to 1e-6 relative."""
    t0 = 0.3
    coeff = np.array([[0.05, 0.4, -0.3], [-0.02, -0.2, 0.5], [-0.88, 0.3, 0.2], [0.4, 2.0, -1.5]])

    def path(t):
        return coeff[:, 0] + coeff[:, 1] * t + coeff[:, 2] * t * t

    X = path(t0)
    Xd = coeff[:, 1] + 2 * coeff[:, 2] * t0
    Xdd = 2 * coeff[:, 2]
    q = kin.inverse(X).q

    def second_difference(h):
        return (kin.inverse(path(t0 + h)).q - 2 * q + kin.inverse(path(t0 - h)).q) / h ** 2

    richardson = (4 * second_difference(5e-4) - second_difference(1e-3)) / 3
    qdd = kin.joint_accelerations(X, q, Xd, Xdd)
    assert np.abs(qdd - richardson).max() <= 1e-6 * np.abs(qdd).max()


# --------------------------------------------------------------------------------------------------
# Singularities
def test_structured_margin_equals_general_eq16(kin):
    X = random_poses(500, seed=21)
    ik = kin.inverse(X)
    ok = np.isfinite(ik.q).all(axis=1)
    general = kin.internal_margin(X[ok], ik.q[ok])
    np.testing.assert_allclose(ik.margin[ok], general, atol=1e-12)


def test_margin_on_the_adept_cycle_matches_the_model_document(kin):
    """par4-model.md: the Adept cycle centred at (0, 0, -0.875) is reachable for every phi in
    [-pi, pi] with a normalised internal-singularity margin of about 0.77."""
    s = np.linspace(-0.1525, 0.1525, 31)
    up = np.linspace(0.0, 0.025, 6)
    phi = np.linspace(-math.pi, math.pi, 13)
    pts = [(x, 0.0, -0.875 + dz, p) for x in s for dz in up for p in phi]
    ik = kin.inverse(np.array(pts))
    assert np.all(ik.code == Code.SUCCESS)
    assert ik.margin.min() == pytest.approx(0.77, abs=0.01)


def test_margin_never_vanishes_over_the_workspace(kin):
    """The paper's claim for motors at 90 degrees: rank(J_int) = 3 everywhere in the workspace."""
    X = workspace_grid(15, 9, 9)
    ik = kin.inverse(X)
    usable = np.isin(ik.code, [Code.SUCCESS, Code.SINGULAR])
    assert usable.sum() > 1000
    assert ik.margin[usable].min() > 0.3


def test_h4_like_layout_with_parallel_actuator_axes_is_singular():
    """All f_i parallel (an H4-like actuator arrangement): every f_i x l_i is normal to f, the four
    vectors are coplanar and rank(J_int) < 3 for any legs."""
    rng = np.random.default_rng(2)
    f = np.broadcast_to([0.0, 0.11, 0.0], (50, 4, 3))
    legs = rng.normal(size=(50, 4, 3))
    assert internal_singularity_margin(f, legs).max() < 1e-12
    # The Par4 layout with the same legs is not.
    alpha = math.pi / 4 + np.arange(4) * math.pi / 2
    f_par4 = 0.11 * np.stack([-np.sin(alpha), np.cos(alpha), np.zeros(4)], axis=1)
    assert internal_singularity_margin(np.broadcast_to(f_par4, legs.shape), legs).min() > 1e-3


def test_pose_with_vertical_forearms_is_flagged_singular():
    """A plate wide enough that, in the elbows-out mode, every forearm can hang vertically below its
    elbow: all f_i x l_i are then horizontal (coplanar), the margin vanishes and IK flags SINGULAR."""
    geometry = Geometry(plate_half_width=0.3, plate_rod_length=0.6, tool_offset=(0.0, 0.3, 0.0))
    kin = Par4Kinematics(Par4Model(geometry=geometry))
    g = geometry
    r_plate = math.hypot(g.plate_half_width, g.plate_rod_length / 2)
    q_vertical = math.acos((r_plate - g.base_radius) / g.arm_length)
    z = -g.arm_length * math.sin(q_vertical) - g.forearm_length
    ik = kin.inverse([0.0, 0.0, z, 0.0])
    np.testing.assert_allclose(ik.q, q_vertical, atol=1e-6)
    assert float(ik.margin) < 1e-6
    assert int(ik.code) == Code.SINGULAR
    # A little higher the legs lean and the pose is usable again.
    assert int(kin.inverse([0.0, 0.0, z + 0.15, 0.0]).code) == Code.SUCCESS
    # FK says the same: singular at the pose (J_x loses rank too: l_i is normal to dB_i/dphi), still
    # solved but flagged next to it, and fine further away.
    # Exactly at it the Newton step is undefined: never SUCCESS (SINGULAR if it stalls close by).
    assert int(kin.forward(ik.q).code) in (Code.SINGULAR, Code.UNREACHABLE)
    near = kin.forward(kin.inverse([0.0, 0.0, z + 1e-3, 0.0]).q)
    assert int(near.code) == Code.SINGULAR and float(near.condition) > kin.condition_max
    np.testing.assert_allclose(near.X, [0.0, 0.0, z + 1e-3, 0.0], atol=1e-9)
    assert int(kin.forward(kin.inverse([0.0, 0.0, z + 0.15, 0.0]).q).code) == Code.SUCCESS


def test_workspace_border_is_flagged_under_mobility(kin):
    """Arm and forearm aligned at full reach: J_q loses rank, IK says SINGULAR or UNREACHABLE, never SUCCESS."""
    lo, hi = -0.9, -3.0
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        if np.isfinite(kin.inverse([0.0, 0.0, mid, 0.0]).q).all():
            lo = mid
        else:
            hi = mid
    ik = kin.inverse([0.0, 0.0, lo, 0.0])
    _, jq = kin.jacobians([0.0, 0.0, lo, 0.0], ik.q)
    assert np.abs(jq).max() < 1e-3 * kin.L * kin.l
    assert int(ik.code) in (Code.SINGULAR, Code.JOINT_LIMITS)


def test_condition_bound_is_an_upper_bound(kin):
    from par4_ros.kinematics import condition_upper_bound

    X = random_poses(300, seed=8)
    ik = kin.inverse(X)
    ok = np.isfinite(ik.q).all(axis=1)
    jx, _ = kin.jacobians(X[ok], ik.q[ok])
    exact = np.linalg.cond(jx)
    bound = condition_upper_bound(np.linalg.det(jx), np.linalg.norm(jx, axis=(1, 2)))
    assert np.all(bound >= exact * (1 - 1e-12))


def test_condition_limit_flags_singular():
    """A condition limit below the real conditioning flags every pose SINGULAR, with q still given."""
    kin = Par4Kinematics(Par4Model(limits=JointLimits(jacobian_condition_max=5.0)))
    ik = kin.inverse(random_poses(100, seed=2))
    have_q = np.isfinite(ik.q).all(axis=1)
    assert np.all(np.isin(ik.code[have_q], [Code.SINGULAR, Code.JOINT_LIMITS]))
    assert int(kin.inverse([0.0, 0.0, -0.9, 0.0]).code) == Code.SINGULAR


# --------------------------------------------------------------------------------------------------
# Plate and elbows
def test_plate_points_follow_the_model(kin):
    X = np.array([0.1, -0.05, -0.9, 2.0])
    plate = kin.plate(X)
    g = kin.model.geometry
    assert plate.theta == pytest.approx(2.0 / g.amplification)
    np.testing.assert_allclose(plate.D + np.asarray(g.tool_offset), X[:3])
    np.testing.assert_allclose(np.linalg.norm(plate.C - plate.D), g.plate_rod_length)
    assert plate.C[2] == plate.D[2]
    np.testing.assert_allclose(plate.B[0] - plate.B[1], [2 * g.plate_half_width, 0, 0])
    np.testing.assert_allclose(plate.B[3] - plate.B[2], [2 * g.plate_half_width, 0, 0])
    A = kin.elbows(kin.inverse(X).q)
    np.testing.assert_allclose(np.linalg.norm(A - kin.model.pivots, axis=1), g.arm_length)


# --------------------------------------------------------------------------------------------------
# Config validation
@pytest.mark.parametrize("key, value", [("arm_length", -0.1), ("forearm_length", 0.0),
                                        ("max_plate_angle", 2.0), ("amplification", float("nan"))])
def test_bad_geometry_names_the_key(key, value):
    params = {"geometry": {key: value}}
    with pytest.raises(ConfigError, match=f"geometry.{key}"):
        Par4Model.from_parameters(params)


def test_geometry_that_cannot_close_is_rejected():
    """A forearm too short to reach the plate from any arm angle within the limits."""
    with pytest.raises(ConfigError, match="geometry.forearm_length.*cannot close"):
        Par4Model.from_parameters({"geometry": {"forearm_length": 0.2}})
    # The same lengths with the arm allowed to hang lower close again: the check is about the limits too.
    Par4Model.from_parameters({"geometry": {"forearm_length": 0.2}, "limits": {"joint_position_max": 2.0}})


def test_unknown_geometry_key_is_rejected():
    with pytest.raises(ConfigError, match="geometry.arm_lenght"):
        Par4Model.from_parameters({"geometry": {"arm_lenght": 0.3}})


# --------------------------------------------------------------------------------------------------
# Property-based round trips
finite_pose = st.tuples(st.floats(-0.5, 0.5), st.floats(-0.5, 0.5), st.floats(-1.25, -0.55),
                        st.floats(-math.pi, math.pi))


@settings(max_examples=150, deadline=None)
@given(finite_pose)
def test_property_fk_of_ik_is_identity(pose):
    kin = _shared()
    ik = kin.inverse(np.array(pose))
    if not np.isfinite(ik.q).all():
        assert int(ik.code) in (Code.UNREACHABLE,)
        return
    fk = kin.forward(ik.q)
    assert int(fk.code) == int(ik.code)
    assert np.abs(fk.X - np.array(pose)).max() < 1e-9


@settings(max_examples=150, deadline=None)
@given(st.lists(st.floats(-0.7, 1.5), min_size=4, max_size=4))
def test_property_ik_of_fk_is_identity(q):
    kin = _shared()
    fk = kin.forward(np.array(q))
    if np.isfinite(fk.X).all():
        assert np.abs(kin.inverse(fk.X).q - np.array(q)).max() < 1e-9
    else:
        assert int(fk.code) in (Code.UNREACHABLE, Code.SINGULAR)


@settings(max_examples=100, deadline=None)
@given(st.lists(st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(-2, 2)),
                min_size=4, max_size=4))
def test_property_any_input_gets_a_code(values):
    kin = _shared()
    ik = kin.inverse(np.array(values))
    fk = kin.forward(np.array(values))
    assert int(ik.code) in {c.value for c in Code}
    assert int(fk.code) in {c.value for c in Code}
    if int(ik.code) == Code.SUCCESS:
        assert np.isfinite(ik.q).all()


_KIN = []


def _shared():
    if not _KIN:
        _KIN.append(Par4Kinematics(Par4Model.load()))
    return _KIN[0]
