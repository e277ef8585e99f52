"""CiA 402 state machine, units, EMCY decoding, trajectory interpolation, config validation (no bus)."""
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from par4_ros.codes import Code
from par4_ros.config import ConfigError
from par4_ros.drives import cia402, emcy
from par4_ros.drives.cia402 import State
from par4_ros.drives.master import BridgeConfig, load_can_parameters
from par4_ros.drives.playback import JointTrajectory, TrajectoryError, TrajectoryPlayer, check_samples
from par4_ros.drives.units import JointScaling

PARAMS = load_can_parameters()


# -- CiA 402 ------------------------------------------------------------------------------------
@pytest.mark.parametrize("state", [s for s in State if s != State.UNKNOWN])
def test_statusword_round_trip(state):
    for extra in (0, cia402.SW_TARGET_REACHED | cia402.SW_REMOTE, cia402.SW_FOLLOWING_ERROR | cia402.SW_WARNING):
        assert cia402.decode_statusword(cia402.encode_statusword(state, extra=extra)) == state


def test_statusword_table_values():
    # Values of the CiA 402 statusword table (bits 0-3, 5, 6), independent of our encoder.
    assert cia402.decode_statusword(0x0250) == State.SWITCH_ON_DISABLED
    assert cia402.decode_statusword(0x0231) == State.READY_TO_SWITCH_ON
    assert cia402.decode_statusword(0x0233) == State.SWITCHED_ON
    assert cia402.decode_statusword(0x1237) == State.OPERATION_ENABLED
    assert cia402.decode_statusword(0x0217) == State.QUICK_STOP_ACTIVE
    assert cia402.decode_statusword(0x021F) == State.FAULT_REACTION_ACTIVE
    assert cia402.decode_statusword(0x0218) == State.FAULT
    assert cia402.decode_statusword(0x0000) == State.NOT_READY_TO_SWITCH_ON


def test_enable_sequence_and_transitions():
    state = State.SWITCH_ON_DISABLED
    seen = [state]
    previous = 0
    for _ in range(5):  # master picks the controlword, slave applies it
        word = cia402.controlword_towards(state, True)
        state = cia402.next_state(state, word, previous)
        previous = word
        seen.append(state)
    assert seen[:4] == [State.SWITCH_ON_DISABLED, State.READY_TO_SWITCH_ON, State.SWITCHED_ON,
                        State.OPERATION_ENABLED]
    assert seen[-1] == State.OPERATION_ENABLED
    # Disable operation (5), shutdown (8), disable voltage (9), quick stop (11).
    assert cia402.next_state(State.OPERATION_ENABLED, cia402.CW_SWITCH_ON) == State.SWITCHED_ON
    assert cia402.next_state(State.OPERATION_ENABLED, cia402.CW_SHUTDOWN) == State.READY_TO_SWITCH_ON
    assert cia402.next_state(State.OPERATION_ENABLED, cia402.CW_DISABLE_VOLTAGE) == State.SWITCH_ON_DISABLED
    assert cia402.next_state(State.OPERATION_ENABLED, cia402.CW_QUICK_STOP) == State.QUICK_STOP_ACTIVE
    # Quick stop active stays until the stop completes or voltage is disabled (12).
    assert cia402.next_state(State.QUICK_STOP_ACTIVE, cia402.CW_ENABLE_OPERATION) == State.QUICK_STOP_ACTIVE
    assert cia402.next_state(State.QUICK_STOP_ACTIVE, cia402.CW_DISABLE_VOLTAGE) == State.SWITCH_ON_DISABLED
    # Enable operation is not reachable directly from SWITCH_ON_DISABLED.
    assert cia402.next_state(State.SWITCH_ON_DISABLED, cia402.CW_ENABLE_OPERATION) == State.SWITCH_ON_DISABLED


def test_fault_reset_needs_rising_edge():
    assert cia402.next_state(State.FAULT, cia402.CW_FAULT_RESET, 0) == State.SWITCH_ON_DISABLED
    assert cia402.next_state(State.FAULT, cia402.CW_FAULT_RESET, cia402.CW_FAULT_RESET) == State.FAULT
    assert cia402.next_state(State.FAULT, cia402.CW_ENABLE_OPERATION, 0) == State.FAULT
    # A fault never leads towards enabling from the master's side.
    assert cia402.controlword_towards(State.FAULT, True) == cia402.CW_DISABLE_VOLTAGE


@given(st.lists(st.integers(0, 0xFFFF), min_size=1, max_size=40))
def test_no_controlword_sequence_enables_a_drive_in_fault(words):
    state, previous = State.FAULT, 0
    for word in words:
        word &= ~cia402.CW_FAULT_RESET  # without a fault reset edge
        state = cia402.next_state(state, word, previous)
        previous = word
    assert state == State.FAULT


@given(st.lists(st.integers(0, 0xFFFF), min_size=1, max_size=40))
def test_operation_enabled_only_after_enable_command(words):
    state, previous = State.SWITCH_ON_DISABLED, 0
    for word in words:
        new = cia402.next_state(state, word, previous)
        if new == State.OPERATION_ENABLED and state != State.OPERATION_ENABLED:
            assert state == State.SWITCHED_ON and cia402.decode_command(word) == cia402.Command.ENABLE_OPERATION
        state, previous = new, word


# -- units --------------------------------------------------------------------------------------
def scaling(direction=(1, -1, 1, -1), offset=(0, 1000, -52345, 7)):
    return JointScaling.from_parameters(dict(PARAMS["drives"], direction=list(direction), zero_offset=list(offset)))


@given(st.lists(st.floats(-3.0, 3.0), min_size=4, max_size=4))
def test_position_round_trip_within_one_count(q):
    s = scaling()
    q = np.array(q)
    counts = s.position_to_counts(q)
    back = s.counts_to_position(counts)
    assert np.all(np.abs(back - q) <= 0.5 / s.counts_per_radian + 1e-12)
    assert np.array_equal(s.position_to_counts(back), counts)


def test_units_against_hand_computation():
    s = scaling()
    # Joint 1: direction -1, offset 1000; a quarter arm turn is gear * resolution / 4 motor counts.
    counts = s.position_to_counts([0, math.pi / 2, 0, 0])[1]
    assert counts == 1000 - 10 * 1048576 // 4
    assert s.velocity_to_counts([2 * math.pi, 0, 0, 0])[0] == 10 * 1048576  # one arm turn per second
    # Torque: 24 N.m at the arm = 2.4 N.m at a 10:1 motor = 1000 per mille of rated.
    assert s.torque_to_permille([24.0, 24.0, 0, 0]).tolist()[:2] == [1000, -1000]
    assert np.allclose(s.permille_to_torque([1000, -1000, 0, 0])[:2], [24.0, 24.0])
    assert s.torque_to_permille([1e9, 1e9, 0, 0]).tolist()[:2] == [32767, -32768]  # saturated, never wrapped


@pytest.mark.parametrize("key,value", [("direction", [1, 0, 1, 1]), ("gear_ratio", [10, -1, 10, 10]),
                                       ("encoder_resolution", [1048576, 1.5, 1, 1]), ("rated_torque", [1, 1, 1]),
                                       ("gear_ratio", [10, float("nan"), 10, 10]),
                                       ("encoder_resolution", [2 ** 30, 2 ** 30, 2 ** 30, 2 ** 30])])
def test_units_reject_bad_config(key, value):
    with pytest.raises(ConfigError, match=key):
        JointScaling.from_parameters(dict(PARAMS["drives"], **{key: value}))


# -- EMCY ---------------------------------------------------------------------------------------
def test_emcy_decoding():
    e = emcy.decode(3, emcy.encode(0x2310, 0x03, b"\x01\x02"))
    assert (e.node_id, e.code, e.register) == (3, 0x2310, 0x03)
    assert "over-current" in e.text and "current" in e.text.split("register")[1]
    assert "temperature" in emcy.describe_code(0x4299)       # class by the high byte
    assert "monitoring" in emcy.describe_code(0x8F00)        # class by the high nibble
    assert emcy.decode(1, bytes(8)).is_reset
    with pytest.raises(ValueError):
        emcy.decode(1, b"\x10\x23")


# -- playback -----------------------------------------------------------------------------------
def quintic_samples(duration=0.4, n=41, amplitude=0.3, q0=0.5):
    t = np.linspace(0, duration, n)
    s = t / duration
    p = q0 + amplitude * (10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5)
    v = amplitude * (30 * s ** 2 - 60 * s ** 3 + 30 * s ** 4) / duration
    a = amplitude * (60 * s - 180 * s ** 2 + 120 * s ** 3) / duration ** 2
    rep = lambda x: np.repeat(x[:, None], 4, axis=1)  # noqa: E731
    return t, rep(p), rep(v), rep(a), (q0, amplitude, duration)


def test_quintic_interpolation_reproduces_a_quintic_exactly():
    t, p, v, a, (q0, amplitude, duration) = quintic_samples(n=5)  # only 5 points
    trajectory = JointTrajectory(t, p, v, a)
    query = np.linspace(0, duration, 997)
    s = query / duration
    pe, ve, ae = trajectory.evaluate(query)
    assert np.allclose(pe[:, 0], q0 + amplitude * (10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5), atol=1e-12)
    assert np.allclose(ve[:, 2], amplitude * (30 * s ** 2 - 60 * s ** 3 + 30 * s ** 4) / duration, atol=1e-9)
    assert np.allclose(ae[:, 3], amplitude * (60 * s - 180 * s ** 2 + 120 * s ** 3) / duration ** 2, atol=1e-6)


@given(st.lists(st.floats(-1, 1), min_size=3, max_size=8), st.lists(st.floats(-5, 5), min_size=8, max_size=8))
@settings(max_examples=50)
def test_interpolation_matches_points_and_derivatives(positions, velocities):
    n = len(positions)
    t = np.cumsum(np.full(n, 0.05)) - 0.05
    p = np.repeat(np.array(positions)[:, None], 4, axis=1)
    v = np.repeat(np.array(velocities[:n])[:, None], 4, axis=1)
    a = -p * 3.0
    trajectory = JointTrajectory(t, p, v, a)
    pe, ve, ae = trajectory.evaluate(t[:-1])
    assert np.allclose(pe, p[:-1], atol=1e-12) and np.allclose(ve, v[:-1], atol=1e-9)
    assert np.allclose(ae, a[:-1], atol=1e-6)
    # Derivatives are consistent with the positions (central finite differences inside a segment).
    h = 1e-6
    mid = t[:-1] + 0.021
    dp = (trajectory.evaluate(mid + h)[0] - trajectory.evaluate(mid - h)[0]) / (2 * h)
    assert np.allclose(dp, trajectory.evaluate(mid)[1], atol=1e-4)
    # Cubic and linear fallbacks still pass through the points.
    assert np.allclose(JointTrajectory(t, p, v).evaluate(t)[0], p)
    assert np.allclose(JointTrajectory(t, p).evaluate(t)[0], p)


def test_hold_before_and_after():
    t, p, v, a, _ = quintic_samples()
    trajectory = JointTrajectory(t + 0.1, p, v, a)
    before, vb, _ = trajectory.evaluate(0.05)
    after, va, _ = trajectory.evaluate(10.0)
    assert np.allclose(before, p[0]) and np.allclose(vb, 0)
    assert np.allclose(after, p[-1]) and np.allclose(va, 0)


@pytest.mark.parametrize("times,positions,code", [
    ([0, 0.1, 0.1], np.zeros((3, 4)), Code.INVALID_INPUT),
    ([0.1, 0.0], np.zeros((2, 4)), Code.INVALID_INPUT),
    ([-1.0, 0.0], np.zeros((2, 4)), Code.INVALID_INPUT),
    ([0, 0.1], [[0, 0, 0, math.nan], [0, 0, 0, 0]], Code.INVALID_INPUT),
    ([0, 0.1], [[0, 0, 0, math.inf], [0, 0, 0, 0]], Code.INVALID_INPUT),
    ([], np.zeros((0, 4)), Code.INVALID_INPUT),
    ([0, 0.1], np.zeros((3, 4)), Code.INVALID_INPUT),
])
def test_malformed_trajectories_rejected(times, positions, code):
    with pytest.raises(TrajectoryError) as info:
        JointTrajectory(times, positions)
    assert info.value.code == code


def test_check_samples_limits_and_steps():
    t, p, v, a, _ = quintic_samples(amplitude=0.3)
    trajectory = JointTrajectory(t, p, v, a)
    check_samples(trajectory, 0.002, -0.7, 1.5, 30.0, 0.07)
    with pytest.raises(TrajectoryError, match="outside") as info:
        check_samples(trajectory, 0.002, -0.7, 0.7, 30.0, 0.07)
    assert info.value.code == Code.JOINT_LIMITS
    with pytest.raises(TrajectoryError, match="step"):
        check_samples(trajectory, 0.002, -0.7, 1.5, 30.0, 0.001)
    with pytest.raises(TrajectoryError, match="speed"):
        check_samples(trajectory, 0.002, -0.7, 1.5, 0.5, 0.07)
    # A position jump between two points is seen between the samples even with linear interpolation.
    jump = JointTrajectory([0, 0.002], [[0.5] * 4, [0.9] * 4])
    with pytest.raises(TrajectoryError):
        check_samples(jump, 0.002, -0.7, 1.5, 1000.0, 0.07)


def test_player_replacement_from_start_time():
    player = TrajectoryPlayer()
    first = JointTrajectory([0, 1], np.zeros((2, 4)), start_time=10.0)
    second = JointTrajectory([0, 1], np.ones((2, 4)), start_time=10.5)
    third = JointTrajectory([0, 1], np.full((2, 4), 2.0), start_time=10.2)
    player.submit(first)
    player.submit(second)
    assert player.active_at(9.0) is None
    assert player.active_at(10.1) is first
    player.submit(third)  # starts before second: second is dropped
    assert player.active_at(10.3) is third
    assert player.active_at(11.0) is third
    assert player.expected_at(20.0) is third


def test_the_source_reported_is_the_one_whose_trajectory_plays_now():
    """A planner's trajectory accepted now but queued to start later plays only from its start: until
    then the drives still play the one before (its source), and after the last one ends they hold ('')."""
    player = TrajectoryPlayer()
    player.submit(JointTrajectory([0, 1], np.zeros((2, 4)), start_time=10.0, source="/ns/trajectory"))
    player.submit(JointTrajectory([0, 0.5], np.zeros((2, 4)), start_time=10.6, source="/ns/planner"))
    player.submit(JointTrajectory([0, 1], np.zeros((2, 4)), start_time=11.0, source="/ns/trajectory"))
    assert player.source_at(9.9) == ""
    assert player.source_at(10.5) == "/ns/trajectory"   # the planner's is accepted, not yet playing
    assert player.source_at(10.7) == "/ns/planner"
    assert player.source_at(11.2) == "/ns/trajectory"   # replaced from its own start on
    assert player.source_at(12.5) == ""                 # holding after the last one


@pytest.mark.parametrize("derivatives", ["pva", "pv", "p"])
def test_evaluate_at_one_time_matches_the_array_path_and_differentiates(derivatives):
    """The SYNC loop evaluates one time at a time (a float path); batches go through numpy: the two
    agree, and velocity and acceleration are the time derivatives of position (central differences),
    zero outside the trajectory where it holds."""
    t = np.linspace(0.0, 0.4, 41)
    rng = np.random.default_rng(3)
    p = np.cumsum(rng.normal(0, 0.01, (41, 4)), axis=0)
    v = np.gradient(p, t, axis=0) if "v" in derivatives else None
    a = np.gradient(v, t, axis=0) if "a" in derivatives else None
    trajectory = JointTrajectory(t, p, v, a)
    # inside each segment (the derivatives of a spline with fewer derivatives given jump at the knots)
    times = np.concatenate([[-0.1], (t[:-1, None] + np.array([0.0013, 0.0051, 0.0087])).ravel(), [0.5]])
    P, V, A = trajectory.evaluate(times)
    for k, x in enumerate(times):
        q, qd, qdd = trajectory.evaluate(float(x))
        assert np.allclose(q, P[k], atol=1e-15) and np.allclose(qd, V[k], atol=1e-12) and np.allclose(qdd, A[k], atol=1e-9)
    h = 1e-6
    inside = times[1:-1]
    fd_v = (trajectory.evaluate(inside + h)[0] - trajectory.evaluate(inside - h)[0]) / (2 * h)
    assert np.allclose(fd_v, V[1:-1], rtol=1e-5, atol=1e-5 * max(1.0, np.max(np.abs(V))))
    if derivatives != "p":
        fd_a = (trajectory.evaluate(inside + h)[1] - trajectory.evaluate(inside - h)[1]) / (2 * h)
        assert np.allclose(fd_a, A[1:-1], rtol=1e-4, atol=1e-5 * max(1.0, np.max(np.abs(A))))
    assert np.all(V[[0, -1]] == 0) and np.all(A[[0, -1]] == 0)
    assert np.allclose(P[0], p[0]) and np.allclose(P[-1], p[-1])


def test_a_long_evaluation_goes_in_slices_with_the_same_values(monkeypatch):
    """A minute of samples is evaluated a slice at a time (EVALUATE_SLICE per numpy call, so the bus
    process's SYNC thread is never held for one long call): the same values as in one piece."""
    from par4_ros.drives import playback

    t = np.linspace(0.0, 6.0, 3001)
    rng = np.random.default_rng(4)
    p = np.cumsum(rng.normal(0, 0.001, (len(t), 4)), axis=0)
    v = np.gradient(p, t, axis=0)
    trajectory = JointTrajectory(t, p, v, np.gradient(v, t, axis=0))
    times = np.concatenate([[-0.5], np.arange(0.0, 6.0, 0.0007), [6.5]])  # 8573 samples: 9 slices
    sliced = trajectory.evaluate(times)
    monkeypatch.setattr(playback, "EVALUATE_SLICE", len(times))
    whole = trajectory.evaluate(times)
    for a, b in zip(sliced, whole):
        assert a.shape == b.shape == (len(times), 4) and np.array_equal(a, b)


# -- config -------------------------------------------------------------------------------------
def test_shipped_config_is_valid():
    config = BridgeConfig.from_parameters(PARAMS)
    assert config.node_ids == (1, 2, 3, 4) and config.sync_period == 0.002 and config.simulate


@pytest.mark.parametrize("key,value", [("sync_period", 0.0001), ("sync_period", 0.0012345), ("node_ids", [1, 2, 3]),
                                       ("node_ids", [1, 1, 2, 3]), ("node_ids", [1, 2, 3, 128]),
                                       ("interface", "no_such_interface"), ("feedforward", "magic"),
                                       ("heartbeat_timeout", 0.01), ("simulate", "yes"), ("bitrate", 1.5),
                                       ("following_error_limit", float("nan"))])
def test_bad_config_rejected(key, value):
    with pytest.raises(ConfigError, match=key):
        BridgeConfig.from_parameters(dict(PARAMS, **{key: value}))


# -- full feed-forward ----------------------------------------------------------------------------
def test_full_feedforward_matches_the_dynamics_core_along_a_tool_path():
    from par4_ros.drives.factory import DynamicsTorqueModel
    from par4_ros.drives.master import ActuatorTorqueModel
    from par4_ros.dynamics import Par4Dynamics
    from par4_ros.kinematics import Par4Kinematics
    from par4_ros.model import Par4Model

    model = Par4Model.load()
    kinematics, dynamics = Par4Kinematics(model), Par4Dynamics.load()
    # A tool path (independent of the model under test): a horizontal S-curve with yaw, at z = -0.875.
    t = np.linspace(0.0, 0.3, 151)
    s = t / 0.3
    shape = 10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5
    dshape = (30 * s ** 2 - 60 * s ** 3 + 30 * s ** 4) / 0.3
    ddshape = (60 * s - 180 * s ** 2 + 120 * s ** 3) / 0.09
    delta = np.array([0.15, -0.05, 0.02, 0.8])
    X = np.array([-0.075, 0.02, -0.875, -0.4]) + shape[:, None] * delta
    Xd, Xdd = dshape[:, None] * delta, ddshape[:, None] * delta
    ik = kinematics.inverse(X)
    assert np.all(ik.ok)
    q = ik.q
    qd = kinematics.joint_velocities(X, q, Xd)
    qdd = kinematics.joint_accelerations(X, q, Xd, Xdd)
    expected = dynamics.torques(X, Xd, Xdd).total
    fallback = ActuatorTorqueModel(np.full(4, 1e3))  # absurd on purpose: must not be used here
    got = DynamicsTorqueModel(model, None, fallback)(t, q, qd, qdd)
    assert np.allclose(got, expected, atol=1e-6 * np.max(np.abs(expected)) + 1e-9)
    # Its inertial part differs from the decoupled actuator model: the plate couples the chains.
    decoupled = ActuatorTorqueModel(dynamics.actuator_inertia, dynamics.gravity_moment * dynamics.params.gravity)(q, qd, qdd)
    assert np.max(np.abs(got - decoupled)) > 0.1 * np.max(np.abs(got))
