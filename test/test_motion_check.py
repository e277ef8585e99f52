"""Joint-space image of a plan and the sample-by-sample checks (kinematics, rate limits, torques)."""
import math
from dataclasses import replace

import numpy as np
import pytest

from par4_ros.codes import Code
from par4_ros.dynamics import DynamicParameters, Par4Dynamics
from par4_ros.kinematics import Par4Kinematics
from par4_ros.model import Par4Model
from par4_ros.motion_check import MotionChecker
from par4_ros.trajectory import CartesianTrajectory, CycleGeometry, ToolLimits, plan_cycle, plan_line

FAST = ToolLimits(3.8, 130.0, 20000.0)
GEOMETRY = CycleGeometry.adept(clearance_height=0.008, rotation=math.pi / 2, dwell_time=0.01)


@pytest.fixture(scope="module")
def model():
    return Par4Model.load()


@pytest.fixture(scope="module")
def dynamics(model):
    return Par4Dynamics(model, DynamicParameters(), Par4Kinematics(model))


def cycle_planner(geometry=GEOMETRY):
    return lambda limits: plan_cycle(geometry, limits)


def test_joint_trajectory_is_the_ik_of_the_cartesian_one(dynamics):
    plan = MotionChecker(dynamics, 1e-3).plan(cycle_planner(), FAST)
    assert plan.feasible, plan.message
    kinematics = Par4Kinematics(dynamics.model)
    ik = kinematics.inverse(plan.samples.X)
    np.testing.assert_allclose(plan.q, ik.q, atol=1e-12)
    # velocities: eq. (1), J_x Xdot = J_q qdot, rebuilt from the Jacobians
    jx, jq = kinematics.jacobians(plan.samples.X, plan.q)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", jx, plan.samples.Xd), jq * plan.qd, atol=1e-9)
    # and independently by finite differences along time (exact Cartesian samples at t +- h)
    h = 1e-6
    t = plan.t[1:-1]
    q_plus = kinematics.inverse(plan.trajectory.sample_at(t + h).X).q
    q_minus = kinematics.inverse(plan.trajectory.sample_at(t - h).X).q
    qd_fd = (q_plus - q_minus) / (2 * h)
    qdd_fd = (q_plus - 2 * plan.q[1:-1] + q_minus) / h**2
    scale_v = np.abs(plan.qd).max()
    scale_a = np.abs(plan.qdd).max()
    np.testing.assert_allclose(plan.qd[1:-1], qd_fd, atol=1e-5 * scale_v)
    # second differences at h = 1e-6 lose digits; where jerk jumps, both sides differ: use the median
    assert np.median(np.abs(plan.qdd[1:-1] - qdd_fd)) < 1e-3 * scale_a
    # forward kinematics of the joint samples gives the Cartesian samples back
    fk = kinematics.forward(plan.q[::10])
    np.testing.assert_allclose(fk.X, plan.samples.X[::10], atol=1e-8)


def test_feasible_plan_is_within_every_limit(dynamics, model):
    plan = MotionChecker(dynamics, 1e-3).plan(cycle_planner(), FAST)
    assert plan.code == Code.SUCCESS and plan.time_scaling == 1.0
    assert np.all(plan.peak_joint_velocities <= model.limits.velocity_max)
    assert np.all(plan.peak_joint_accelerations <= model.limits.acceleration_max)
    assert np.all(plan.peak_torques <= dynamics.torque_limits)
    assert plan.min_margin > model.limits.internal_singularity_threshold
    assert np.all((plan.q >= model.limits.position_min) & (plan.q <= model.limits.position_max))


def test_low_torque_limits_slow_the_plan_by_the_reported_factor(model):
    base_dynamics = Par4Dynamics(model, DynamicParameters())
    base = MotionChecker(base_dynamics, 1e-3).plan(cycle_planner(), FAST)
    peak = float(base.peak_torques.max())
    limit = 0.5 * peak
    weak = Par4Dynamics(model, DynamicParameters(torque_limits=(limit,) * 4))
    checker = MotionChecker(weak, 1e-3)
    refused = checker.plan(cycle_planner(), FAST, allow_scaling=False)
    assert refused.code == Code.TORQUE_LIMITS and not refused.feasible
    assert "times slower would fit" in refused.message
    slowed = checker.plan(cycle_planner(), FAST)
    assert slowed.feasible, slowed.message
    factor = slowed.time_scaling
    assert factor > 1.0
    # the motion (not the dwell) takes exactly `factor` times as long ...
    dwell = 2 * GEOMETRY.dwell_time
    assert slowed.duration - dwell == pytest.approx(factor * (base.duration - dwell), rel=1e-6)
    # ... and then respects the limit at every sample, including an independent denser check
    assert np.all(np.abs(slowed.torques) <= limit)
    dense = slowed.trajectory.sample(2e-4)
    torques = weak.torques(dense.X, dense.Xd, dense.Xdd).total
    assert np.abs(torques).max() <= limit * 1.001
    # and the factor is close to the smallest that works: 3 % less slow-down violates the limit
    faster = plan_cycle(GEOMETRY, FAST.slowed(factor / 1.03)).sample(2e-4)
    assert np.abs(weak.torques(faster.X, faster.Xd, faster.Xdd).total).max() > limit


def test_torque_limit_below_the_weights_is_infeasible(model):
    weak = Par4Dynamics(model, DynamicParameters(torque_limits=(1.0,) * 4))
    plan = MotionChecker(weak, 1e-3).plan(cycle_planner(), FAST)
    assert plan.code == Code.TORQUE_LIMITS and not plan.feasible
    assert "weights alone" in plan.message


def test_joint_rate_limits_slow_the_plan(model):
    slow_joints = replace(model, limits=replace(model.limits, velocity_max=3.0))
    dynamics = Par4Dynamics(slow_joints, DynamicParameters())
    plan = MotionChecker(dynamics, 1e-3).plan(cycle_planner(), FAST)
    assert plan.feasible and plan.time_scaling > 1.0
    assert plan.peak_joint_velocities.max() <= 3.0
    refused = MotionChecker(dynamics, 1e-3).plan(cycle_planner(), FAST, allow_scaling=False)
    assert refused.code == Code.JOINT_LIMITS


def test_unreachable_and_singular_plans_carry_a_code_and_where(model, dynamics):
    checker = MotionChecker(dynamics, 1e-3)
    far = CycleGeometry.adept(center=(0.0, 0.0, -1.35))
    plan = checker.plan(cycle_planner(far), FAST)
    assert plan.code in (Code.UNREACHABLE, Code.JOINT_LIMITS) and not plan.feasible
    assert "t = " in plan.message
    # a yaw beyond the plate's range
    spin = CycleGeometry.adept(rotation=7.0)
    plan = checker.plan(cycle_planner(spin), FAST)
    assert plan.code == Code.OUT_OF_ROTATION_RANGE
    # an internal-singularity threshold above the cycle's margin (about 0.77 by par4-model.md)
    strict = replace(model, limits=replace(model.limits, internal_singularity_threshold=0.9))
    plan = MotionChecker(Par4Dynamics(strict, DynamicParameters()), 1e-3).plan(cycle_planner(), FAST)
    assert plan.code == Code.SINGULAR and "margin" in plan.message
    # time scaling cannot help any of these: the plan stays as planned
    assert plan.time_scaling == 1.0


def test_excessive_time_scaling_is_refused(model):
    weak = Par4Dynamics(model, DynamicParameters(torque_limits=(25.0,) * 4))
    needed = MotionChecker(weak, 1e-3).plan(cycle_planner(), FAST)
    assert needed.feasible and needed.time_scaling > 1.1
    checker = MotionChecker(weak, 1e-3, max_time_scaling=1.0 + 0.5 * (needed.time_scaling - 1.0))
    plan = checker.plan(cycle_planner(), FAST)
    assert not plan.feasible and plan.code == Code.TORQUE_LIMITS
    assert "allowed time scaling" in plan.message


def test_line_move_checked(dynamics):
    start, end = np.array([0.1, 0.1, -0.85, 0.0]), np.array([-0.1, -0.05, -0.95, 1.0])
    plan = MotionChecker(dynamics, 1e-3).plan(lambda lim: CartesianTrajectory([plan_line(start, end, lim)], lim),
                                              ToolLimits(1.0, 20.0, 1000.0))
    assert plan.feasible
    np.testing.assert_allclose(plan.samples.X[-1], end, atol=1e-9)
