"""The kinematics node in-process, through real rclpy service clients, publishers and subscribers."""
import array
import itertools
import math
import threading

import numpy as np
import pytest

from helpers import wait_for

_COUNTER = itertools.count()


@pytest.fixture
def setup(executor):
    from rclpy.node import Node

    from par4_ros.nodes.kinematics_node import KinematicsNode
    from par4_ros.nodes.direct_loop import DirectLoop

    namespace = f"/kin_test_{next(_COUNTER)}"
    node = KinematicsNode(namespace=namespace)
    client_node = Node("kin_client", namespace=namespace)
    loops = [DirectLoop(node.service_node).start(), DirectLoop(node).start()]  # as the executable serves them
    executor.add_node(client_node)
    yield node, client_node
    for loop in loops:
        loop.stop()
        assert not loop.running() and loop.callback_errors == 0
    node.destroy_node()


def call(client_node, srv_type, name, request, timeout=10.0):
    client = client_node.create_client(srv_type, name)
    assert client.wait_for_service(timeout_sec=5.0), f"service {name} not available"
    try:
        return wait_for(client.call_async(request), timeout)
    finally:
        client_node.destroy_client(client)


def pose(x, y, z, yaw=0.0, frame="par4_base", quaternion=None):
    from geometry_msgs.msg import PoseStamped

    msg = PoseStamped()
    msg.header.frame_id = frame
    msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = float(x), float(y), float(z)
    qx, qy, qz, qw = quaternion if quaternion is not None else (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))
    o = msg.pose.orientation
    o.x, o.y, o.z, o.w = float(qx), float(qy), float(qz), float(qw)
    return msg


def test_solve_ik_answers_every_pose_with_a_code(setup):
    from par4_msgs.msg import ErrorCode
    from par4_msgs.srv import SolveIK

    from par4_ros.kinematics import Par4Kinematics

    node, client = setup
    kin = Par4Kinematics()
    request = SolveIK.Request()
    request.poses = [
        pose(0.05, -0.02, -0.88, 0.7),
        pose(0.0, 0.0, -0.9, 0.0, frame=""),                                    # empty frame = base
        pose(0.0, 0.0, -0.9, 0.0, frame="world"),                               # unknown frame
        pose(0.0, 0.0, -0.9, quaternion=(0.0, 0.0, 0.0, 2.0)),                  # not unit
        pose(0.0, 0.0, -0.9, quaternion=(math.sin(0.1), 0.0, 0.0, math.cos(0.1))),  # tilted
        pose(math.nan, 0.0, -0.9),
        pose(0.0, 0.0, -3.0),                                                    # unreachable
        pose(0.0, 0.0, -1.18),                                                   # joint limits
    ]
    response = call(client, SolveIK, "solve_ik", request)
    codes = [c.val for c in response.codes]
    assert codes == [ErrorCode.SUCCESS, ErrorCode.SUCCESS, ErrorCode.FRAME, ErrorCode.INVALID_INPUT,
                     ErrorCode.TILTED_ORIENTATION, ErrorCode.INVALID_INPUT, ErrorCode.UNREACHABLE,
                     ErrorCode.JOINT_LIMITS]
    assert all(c.message for c in response.codes[2:])
    assert len(response.solutions) == len(request.poses)
    expected = kin.inverse([0.05, -0.02, -0.88, 0.7]).q
    np.testing.assert_allclose(response.solutions[0].position, expected, atol=1e-12)
    assert list(response.solutions[0].name) == ["joint_0", "joint_1", "joint_2", "joint_3"]
    assert all(len(s.position) == 0 for s in response.solutions[2:])


def test_solve_ik_and_analyze_pose_read_every_quaternion_of_the_table(setup):
    """The one quaternion table (both signs, rounded, tilted, zero, NaN) through SolveIK, one request for
    all of it and one request per pose, and through AnalyzePose: the same code everywhere, and an accepted
    pose solved at the yaw of its rotation matrix."""
    from par4_msgs.msg import ErrorCode
    from par4_msgs.srv import AnalyzePose, SolveIK

    from par4_ros.kinematics import Par4Kinematics
    from quaternion_cases import QUATERNIONS, matrix_yaw

    node, client = setup
    kin = Par4Kinematics()
    position = (0.05, -0.03, -0.88)
    poses = [pose(*position, quaternion=q) for _, q, _ in QUATERNIONS]
    batch = call(client, SolveIK, "solve_ik", SolveIK.Request(poses=poses))
    for k, (label, quaternion, code) in enumerate(QUATERNIONS):
        single = call(client, SolveIK, "solve_ik", SolveIK.Request(poses=[poses[k]]))
        analyzed = call(client, AnalyzePose, "analyze_pose", AnalyzePose.Request(pose=poses[k]))
        expected = getattr(ErrorCode, code)
        for response_code in (batch.codes[k], single.codes[0], analyzed.code):
            assert response_code.val == expected, (label, response_code.message)
        if code == "SUCCESS":
            q = kin.inverse(np.array([*position, matrix_yaw(quaternion)])).q
            atol = 1e-3 if "tilt" in label else 1e-9
            np.testing.assert_allclose(batch.solutions[k].position, q, atol=atol, err_msg=label)
            np.testing.assert_allclose(single.solutions[0].position, q, atol=atol, err_msg=label)
            np.testing.assert_allclose(analyzed.joint_positions, q, atol=atol, err_msg=label)
        else:
            assert batch.codes[k].message and not batch.solutions[k].position


def test_solve_fk_matches_names_in_any_order(setup):
    from par4_msgs.msg import ErrorCode
    from par4_msgs.srv import SolveFK
    from sensor_msgs.msg import JointState

    from par4_ros.kinematics import Par4Kinematics

    node, client = setup
    kin = Par4Kinematics()
    X = np.array([0.1, 0.05, -0.9, -1.2])
    q = kin.inverse(X).q
    order = [2, 0, 3, 1]
    request = SolveFK.Request()
    request.joint_states = [
        JointState(name=[f"joint_{i}" for i in order], position=[float(q[i]) for i in order]),
        JointState(position=q.tolist()),                                # no names: chain order
        JointState(name=["joint_0", "joint_1", "joint_2", "elbow"], position=q.tolist()),  # unknown name
        JointState(position=q[:3].tolist()),                            # wrong length
        JointState(position=[math.nan, 0.5, 0.5, 0.5]),
        JointState(name=["joint_0", "joint_1"], position=q.tolist()),   # names and positions differ
    ]
    response = call(client, SolveFK, "solve_fk", request)
    assert [c.val for c in response.codes] == [ErrorCode.SUCCESS, ErrorCode.SUCCESS] + [ErrorCode.INVALID_INPUT] * 4
    for p in response.poses[:2]:
        assert p.header.frame_id == "par4_base"
        got = [p.pose.position.x, p.pose.position.y, p.pose.position.z,
               2 * math.atan2(p.pose.orientation.z, p.pose.orientation.w)]
        np.testing.assert_allclose(got, X, atol=1e-9)
    assert all(c.message for c in response.codes[2:])


def test_batch_services_round_trip(setup):
    from par4_msgs.msg import ErrorCode
    from par4_msgs.srv import SolveFKBatch, SolveIKBatch

    node, client = setup
    rng = np.random.default_rng(0)
    X = np.column_stack([rng.uniform(-0.3, 0.3, (500, 2)), rng.uniform(-1.0, -0.75, 500),
                         rng.uniform(-3.0, 3.0, 500)])
    ik = call(client, SolveIKBatch, "solve_ik_batch", SolveIKBatch.Request(poses=X.ravel().tolist()))
    codes = np.asarray(ik.codes)
    assert codes.shape == (500,)
    q = np.asarray(ik.joint_positions).reshape(500, 4)
    ok = codes == ErrorCode.SUCCESS
    assert ok.sum() > 400
    assert np.isnan(q[~ok]).all() and np.isfinite(q[ok]).all()
    assert (ik.status.val == ErrorCode.SUCCESS) == ok.all()
    fk = call(client, SolveFKBatch, "solve_fk_batch", SolveFKBatch.Request(joint_positions=q[ok].ravel().tolist()))
    assert fk.status.val == ErrorCode.SUCCESS
    np.testing.assert_allclose(np.asarray(fk.poses).reshape(-1, 4), X[ok], atol=1e-9)
    # Lengths that are not 4 N.
    bad = call(client, SolveIKBatch, "solve_ik_batch", SolveIKBatch.Request(poses=[0.0] * 7))
    assert bad.status.val == ErrorCode.INVALID_INPUT and "7" in bad.status.message
    bad = call(client, SolveFKBatch, "solve_fk_batch", SolveFKBatch.Request(joint_positions=[0.5] * 5))
    assert bad.status.val == ErrorCode.INVALID_INPUT
    empty = call(client, SolveIKBatch, "solve_ik_batch", SolveIKBatch.Request(poses=[]))
    assert empty.status.val == ErrorCode.SUCCESS and len(empty.codes) == 0


def test_analyze_pose(setup):
    from par4_msgs.msg import ErrorCode
    from par4_msgs.srv import AnalyzePose

    from par4_ros.kinematics import Par4Kinematics

    node, client = setup
    kin = Par4Kinematics()
    request = AnalyzePose.Request()
    request.pose = pose(0.1, 0.0, -0.875, 0.5)
    request.tool_velocity.linear.x = 2.0
    request.tool_velocity.angular.z = 3.0
    request.tool_acceleration.linear.z = -50.0
    request.compute_dynamics = True
    response = call(client, AnalyzePose, "analyze_pose", request)
    assert response.code.val in (ErrorCode.SUCCESS, ErrorCode.TORQUE_LIMITS), response.code.message
    assert response.usable
    X = np.array([0.1, 0.0, -0.875, 0.5])
    q = kin.inverse(X).q
    np.testing.assert_allclose(response.joint_positions, q, atol=1e-12)
    jx = np.asarray(response.jacobian_x).reshape(4, 4)
    jq = np.asarray(response.jacobian_q)
    J = np.asarray(response.jacobian).reshape(4, 4)
    np.testing.assert_allclose(jx @ J, np.diag(jq), atol=1e-12)  # J = J_x^-1 J_q
    assert response.condition_jx == pytest.approx(np.linalg.cond(jx))
    Xd = np.array([2.0, 0.0, 0.0, 3.0])
    np.testing.assert_allclose(response.joint_velocities, np.linalg.solve(J, Xd), rtol=1e-9)
    assert 0 < response.internal_singularity_margin <= 1
    assert response.internal_singularity_threshold == pytest.approx(0.10)
    # Torques: the contributions add up to the total.
    names = list(response.contribution_names)
    assert "gravity" in names
    contributions = np.asarray(response.contributions).reshape(len(names), 4)
    np.testing.assert_allclose(contributions.sum(axis=0), response.joint_torques, atol=1e-9)
    # By joints: the same pose.
    by_joints = AnalyzePose.Request(joint_positions=q.tolist())
    response2 = call(client, AnalyzePose, "analyze_pose", by_joints)
    assert response2.code.val == ErrorCode.SUCCESS
    np.testing.assert_allclose([response2.pose.position.x, response2.pose.position.y, response2.pose.position.z],
                               X[:3], atol=1e-9)
    # Bad inputs.
    for bad in (AnalyzePose.Request(joint_positions=[0.1, 0.2]),
                AnalyzePose.Request(joint_positions=[math.inf, 0.2, 0.3, 0.4]),
                AnalyzePose.Request(pose=pose(0, 0, -0.9, frame="tool0"))):
        answer = call(client, AnalyzePose, "analyze_pose", bad)
        assert answer.code.val in (ErrorCode.INVALID_INPUT, ErrorCode.FRAME) and answer.code.message
    tilted_twist = AnalyzePose.Request(pose=pose(0, 0, -0.9))
    tilted_twist.tool_velocity.angular.x = 1.0
    assert call(client, AnalyzePose, "analyze_pose", tilted_twist).code.val == ErrorCode.TILTED_ORIENTATION


def test_joint_states_become_tcp_poses(setup):
    from geometry_msgs.msg import PoseStamped
    from par4_msgs.srv import SolveIK
    from sensor_msgs.msg import JointState

    from par4_ros.kinematics import Par4Kinematics

    node, client = setup
    kin = Par4Kinematics()
    received = []
    got = threading.Event()

    def on_pose(msg):
        received.append(msg)
        got.set()

    client.create_subscription(PoseStamped, "tcp_pose", on_pose, 10)
    pub = client.create_publisher(JointState, "joint_states", 10)
    X = np.array([-0.1, 0.12, -0.92, 2.0])
    q = kin.inverse(X).q
    order = [3, 1, 0, 2]
    deadline = 50
    msg = JointState(name=[f"joint_{i}" for i in order], position=[float(q[i]) for i in order])
    msg.header.stamp.sec, msg.header.stamp.nanosec = 1234, 5678
    bad = JointState(name=["joint_0"], position=[0.1])
    for _ in range(deadline):  # until discovery has matched the publisher and the subscription
        pub.publish(bad)
        pub.publish(msg)
        if got.wait(0.1):
            break
    assert received, "no tcp_pose received"
    p = received[-1]
    assert p.header.frame_id == "par4_base"
    assert (p.header.stamp.sec, p.header.stamp.nanosec) == (1234, 5678)
    got_X = [p.pose.position.x, p.pose.position.y, p.pose.position.z,
             2 * math.atan2(p.pose.orientation.z, p.pose.orientation.w)]
    np.testing.assert_allclose(got_X, X, atol=1e-9)
    # Bad messages were skipped (no pose for them) and the node still serves.
    assert all(abs(r.pose.position.z - X[2]) < 1e-9 for r in received)
    assert call(client, SolveIK, "solve_ik", SolveIK.Request(poses=[pose(0, 0, -0.9)])).codes[0].val == 1


def test_the_model_is_read_only_and_the_pose_rules_are_validated(setup):
    """The model cannot change on one node alone (the others would not see it): remote and local sets
    are refused, naming read-only, and the node keeps its model; the pose rules change, in range."""
    from par4_msgs.msg import ErrorCode
    from par4_msgs.srv import SolveIK
    from rcl_interfaces.msg import Parameter as ParameterMsg, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters
    from rclpy.parameter import Parameter

    node, client = setup

    def q_at_nominal():
        response = call(client, SolveIK, "solve_ik", SolveIK.Request(poses=[pose(0, 0, -0.9)]))
        return list(response.solutions[0].position)

    before = q_at_nominal()

    def remote_set(name, value):
        msg = ParameterMsg(name=name, value=ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=value))
        return call(client, SetParameters, f"{node.get_name()}/set_parameters",
                    SetParameters.Request(parameters=[msg])).results[0]

    for name, value in (("geometry.arm_length", 0.40), ("limits.joint_position_min", -0.5),
                        ("dynamics.payload_mass", 1.0)):
        result = remote_set(name, value)
        assert not result.successful and "read-only" in result.reason, (name, result.reason)
        assert "read-only" in node.describe_parameter(name).description
    results = node.set_parameters([Parameter("base_frame", value="world")])
    assert not results[0].successful
    assert q_at_nominal() == before
    assert node.get_parameter("geometry.arm_length").value == pytest.approx(0.375)
    # The pose rules: out of range refused by rclpy, in range taken at once.
    hand_typed = pose(0.0, 0.0, -0.9, quaternion=(0.0, 0.0, 0.1494, 0.9888))  # norm 1.0000229
    assert call(client, SolveIK, "solve_ik", SolveIK.Request(poses=[hand_typed])).codes[0].val == ErrorCode.SUCCESS
    assert not remote_set("pose_input.norm_tolerance", 0.5).successful
    assert remote_set("pose_input.norm_tolerance", 1e-6).successful
    code = call(client, SolveIK, "solve_ik", SolveIK.Request(poses=[hand_typed])).codes[0]
    assert code.val == ErrorCode.INVALID_INPUT and "norm 1.0000229" in code.message, code.message


def _garbage(rng, n):
    """n values mixing plausible numbers, NaN, infinities, huge, tiny and negative zero."""
    pool = np.array([np.nan, np.inf, -np.inf, 1e300, -1e300, 1e-300, -0.0, 0.0, 4.0, -4.0])
    values = rng.normal(0.0, 0.6, n)
    pick = rng.random(n) < 0.15
    values[pick] = rng.choice(pool, pick.sum())
    return values


def test_fuzz_every_request_gets_a_code(setup):
    """More than 1e4 random and malformed requests, mostly in batches: each gets a valid code and the
    node keeps serving."""
    from par4_msgs.msg import ErrorCode
    from par4_msgs.srv import AnalyzePose, SolveFK, SolveFKBatch, SolveIK, SolveIKBatch
    from sensor_msgs.msg import JointState

    from par4_ros.codes import Code

    node, client = setup
    valid = {c.value for c in Code}
    rng = np.random.default_rng(1234)
    answered = 0
    clients = {name: client.create_client(kind, name) for name, kind in
               (("solve_ik_batch", SolveIKBatch), ("solve_fk_batch", SolveFKBatch), ("solve_ik", SolveIK),
                ("solve_fk", SolveFK), ("analyze_pose", AnalyzePose))}
    for c in clients.values():
        assert c.wait_for_service(timeout_sec=5.0)

    def ask(name, request):
        return wait_for(clients[name].call_async(request), 20.0)

    for _ in range(8):  # IK batches: workspace-like poses with garbage sprinkled in
        n = 1000
        X = np.column_stack([rng.uniform(-0.8, 0.8, (n, 2)), rng.uniform(-1.5, 0.2, n), rng.uniform(-4, 4, n)])
        mask = rng.random((n, 4)) < 0.05
        X[mask] = _garbage(rng, mask.sum())
        r = ask("solve_ik_batch", SolveIKBatch.Request(poses=X.ravel().tolist()))
        codes = np.asarray(r.codes)
        assert codes.shape == (n,) and set(codes.tolist()) <= valid
        assert r.status.val in valid
        q = np.asarray(r.joint_positions).reshape(n, 4)
        assert np.isfinite(q[codes == ErrorCode.SUCCESS]).all() and np.isnan(q[codes != ErrorCode.SUCCESS]).all()
        answered += n
    for _ in range(3):  # FK batches
        n = 1000
        q = rng.uniform(-1.0, 2.0, (n, 4))
        mask = rng.random((n, 4)) < 0.05
        q[mask] = _garbage(rng, mask.sum())
        r = ask("solve_fk_batch", SolveFKBatch.Request(joint_positions=q.ravel().tolist()))
        codes = np.asarray(r.codes)
        assert codes.shape == (n,) and set(codes.tolist()) <= valid
        answered += n
    for length in rng.integers(1, 40, 30):  # malformed flat lengths
        if length % 4 == 0:
            length += 1
        r = ask("solve_ik_batch", SolveIKBatch.Request(poses=_garbage(rng, int(length)).tolist()))
        assert r.status.val == ErrorCode.INVALID_INPUT
        r = ask("solve_fk_batch", SolveFKBatch.Request(joint_positions=_garbage(rng, int(length)).tolist()))
        assert r.status.val == ErrorCode.INVALID_INPUT
        answered += 2
    # SolveIK with malformed poses: frames, quaternions (non-unit, tilted, NaN), positions.
    frames = ["", "par4_base", "world", "par4_tcp", "PAR4_BASE", " "]
    poses = []
    for _ in range(1500):
        quaternion = rng.normal(size=4)
        kind = rng.integers(0, 4)
        if kind == 0:
            yaw = rng.uniform(-4, 4)
            quaternion = np.array([0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)])
        elif kind == 1:
            quaternion /= np.linalg.norm(quaternion)
        elif kind == 2:
            quaternion[rng.integers(0, 4)] = rng.choice([np.nan, np.inf])
        position = np.concatenate([rng.uniform(-0.6, 0.6, 2), rng.uniform(-1.4, -0.5, 1)])
        if rng.random() < 0.1:
            position[rng.integers(0, 3)] = rng.choice([np.nan, np.inf, 1e200])
        poses.append(pose(*position, frame=str(rng.choice(frames)), quaternion=quaternion))
    r = ask("solve_ik", SolveIK.Request(poses=poses))
    assert len(r.codes) == len(poses) == len(r.solutions)
    assert all(c.val in valid for c in r.codes)
    assert all(c.message for c in r.codes if c.val != ErrorCode.SUCCESS)
    answered += len(poses)
    # SolveFK with malformed joint states.
    names = ["joint_0", "joint_1", "joint_2", "joint_3", "joint_4", "", "joint_0"]
    states = []
    for _ in range(600):
        count = int(rng.integers(0, 7))
        state = JointState(position=_garbage(rng, int(rng.integers(0, 7))).tolist())
        if rng.random() < 0.7:
            state.name = [str(v) for v in rng.choice(names, count)]
        states.append(state)
    r = ask("solve_fk", SolveFK.Request(joint_states=states))
    assert len(r.codes) == len(states) == len(r.poses)
    assert all(c.val in valid for c in r.codes)
    answered += len(states)
    for _ in range(40):  # analyze_pose with garbage
        request = AnalyzePose.Request(pose=pose(*_garbage(rng, 3), quaternion=_garbage(rng, 4)),
                                      compute_dynamics=bool(rng.random() < 0.5))
        if rng.random() < 0.5:
            request.joint_positions = _garbage(rng, int(rng.integers(0, 6))).tolist()
        request.tool_velocity.linear.x = float(_garbage(rng, 1)[0])
        r = ask("analyze_pose", request)
        assert r.code.val in valid
        answered += 1
    assert answered >= 10_000
    good = ask("solve_ik", SolveIK.Request(poses=[pose(0, 0, -0.9)]))
    assert good.codes[0].val == ErrorCode.SUCCESS


@pytest.mark.parametrize("signal_name", ["SIGINT", "SIGTERM"])
def test_node_process_exits_cleanly_on_signals(ros, signal_name, tmp_path):
    """`python -m par4_ros.nodes.kinematics_node` serves, then exits with code 0 on SIGINT and SIGTERM; a
    process-wide node rename gives the node and its services companion distinct names."""
    import os
    import pathlib
    import signal
    import sys

    from rclpy.executors import SingleThreadedExecutor

    from par4_msgs.srv import SolveIK

    from par4_ros.processes import ManagedProcess, ros_args

    namespace = f"/kin_proc_{os.getpid()}_{next(_COUNTER)}"
    process = ManagedProcess("kinematics", [sys.executable, "-m", "par4_ros.nodes.kinematics_node"]
                             + ros_args(namespace) + ["-r", "__node:=kin_left"],
                             log_path=pathlib.Path(tmp_path / "kinematics.log"))
    process.start(env=dict(os.environ))
    node = ros.create_node("kin_proc_client", namespace=namespace)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        client = node.create_client(SolveIK, "solve_ik")
        assert client.wait_for_service(timeout_sec=30.0), process.tail()
        future = client.call_async(SolveIK.Request(poses=[pose(0, 0, -0.9)]))
        executor.spin_until_future_complete(future, timeout_sec=10.0)
        assert future.result().codes[0].val == 1
        names = {(ns, name) for name, ns in node.get_node_names_and_namespaces()}
        assert {(namespace, "kin_left"), (namespace, "kin_left_services")} <= names, names
    finally:
        executor.remove_node(node)
        node.destroy_node()
        code = process.stop(getattr(signal, signal_name), timeout=5.0)
    assert code == 0, process.tail()


# ------------------------------------------------------------------------------ issue 16: limits bite first
def test_an_oversized_request_is_refused_as_a_whole_before_any_work(setup):
    """Over max_message_poses / max_batch_poses: one INVALID_INPUT code, empty answers (the old answer
    to 1,000,001 poses was 1,000,001 codes and JointStates, built after converting every pose)."""
    from rclpy.parameter import Parameter

    from par4_msgs.msg import ErrorCode
    from par4_msgs.srv import AnalyzePose, SolveFK, SolveFKBatch, SolveIK, SolveIKBatch
    from sensor_msgs.msg import JointState

    node, client = setup
    assert node.set_parameters([Parameter("max_message_poses", value=5),
                                Parameter("max_batch_poses", value=5)])[0].successful
    r = call(client, SolveIK, "solve_ik", SolveIK.Request(poses=[pose(0, 0, -0.9)] * 6))
    assert [c.val for c in r.codes] == [ErrorCode.INVALID_INPUT] and not r.solutions
    assert "6 poses exceed max_message_poses (5)" in r.codes[0].message
    r = call(client, SolveFK, "solve_fk", SolveFK.Request(joint_states=[JointState(position=[0.6] * 4)] * 6))
    assert [c.val for c in r.codes] == [ErrorCode.INVALID_INPUT] and not r.poses
    r = call(client, SolveIKBatch, "solve_ik_batch", SolveIKBatch.Request(poses=[0.0, 0.0, -0.9, 0.0] * 6))
    assert r.status.val == ErrorCode.INVALID_INPUT and "max_batch_poses (5)" in r.status.message
    assert not len(r.joint_positions) and not len(r.codes)
    r = call(client, SolveFKBatch, "solve_fk_batch", SolveFKBatch.Request(joint_positions=[0.6] * 25))
    assert r.status.val == ErrorCode.INVALID_INPUT and "not a multiple of 4" in r.status.message
    # at the limit, served as usual
    r = call(client, SolveIK, "solve_ik", SolveIK.Request(poses=[pose(0, 0, -0.9)] * 5))
    assert [c.val for c in r.codes] == [ErrorCode.SUCCESS] * 5
    del AnalyzePose


def test_a_request_beyond_the_interfaces_bound_never_leaves_the_client(setup):
    """SolveIK/SolveFK bound their arrays (PoseStamped[<=10000]): a SolveIK of 1,000,001 PoseStamped held
    the node for minutes and a GB while rclpy turned it into Python objects, before any check of the
    node could run. Now the client's own serialisation refuses more than the bound (rclpy: RMWError;
    KinematicsClient: a ValueError naming it), nothing reaches the node, which answers the next call;
    the node's max_message_poses cannot exceed the bound; at the bound, served."""
    from rclpy.parameter import Parameter

    from par4_msgs.msg import ErrorCode
    from par4_msgs.srv import SolveFK, SolveIK
    from sensor_msgs.msg import JointState

    from par4_ros.nodes.kinematics_client import KinematicsClient
    from par4_ros.nodes.kinematics_node import MESSAGE_POSES_BOUND

    node, client_node = setup
    assert MESSAGE_POSES_BOUND == 10_000
    too_many = {SolveIK: SolveIK.Request(poses=[pose(0, 0, -0.9)] * (MESSAGE_POSES_BOUND + 1)),
                SolveFK: SolveFK.Request(joint_states=[JointState(position=[0.6] * 4)] * (MESSAGE_POSES_BOUND + 1))}
    for srv_type, request in too_many.items():
        client = client_node.create_client(srv_type, "solve_ik" if srv_type is SolveIK else "solve_fk")
        assert client.wait_for_service(timeout_sec=5.0)
        with pytest.raises(RuntimeError, match="failed to send request"):
            client.call_async(request)
        client_node.destroy_client(client)
    with KinematicsClient(namespace=client_node.get_namespace(), timeout=30.0) as kinematics:
        assert kinematics.wait_for_services()
        with pytest.raises(ValueError, match=r"poses: 10001 elements exceed the interface's bound of 10000"):
            kinematics.call(too_many[SolveIK])
        q, code, _ = kinematics.solve_ik_one(0.0, 0.0, -0.9, 0.0)
        assert code == ErrorCode.SUCCESS and np.all(np.isfinite(q))
        answer = kinematics.solve_ik([pose(0, 0, -0.9)] * MESSAGE_POSES_BOUND)
        assert [c.val for c in answer.codes] == [ErrorCode.SUCCESS] * MESSAGE_POSES_BOUND
    assert not node.set_parameters([Parameter("max_message_poses", value=MESSAGE_POSES_BOUND + 1)])[0].successful
    assert node.set_parameters([Parameter("max_message_poses", value=MESSAGE_POSES_BOUND)])[0].successful


def test_analyze_pose_never_succeeds_with_non_finite_output(setup):
    """tool_velocity 1e300 answered SUCCESS with NaN accelerations: now refused with the field named;
    within the ranges, every number of a SUCCESS answer is finite."""
    from par4_msgs.msg import ErrorCode
    from par4_msgs.srv import AnalyzePose

    node, client = setup
    for field, axis, value in (("tool_velocity", "linear.x", 1e300), ("tool_velocity", "angular.z", 1e200),
                               ("tool_acceleration", "linear.z", 1e308), ("tool_velocity", "linear.y", 101.0)):
        request = AnalyzePose.Request(pose=pose(0.05, 0.0, -0.9), compute_dynamics=True)
        part, name = axis.split(".")
        setattr(getattr(getattr(request, field), part), name, value)
        r = call(client, AnalyzePose, "analyze_pose", request)
        assert r.code.val == ErrorCode.INVALID_INPUT and r.code.message.startswith(field), r.code.message
        assert "Error" not in r.code.message  # no raw exception text
    request = AnalyzePose.Request(pose=pose(0.05, 0.0, -0.9), compute_dynamics=True)
    request.tool_velocity.linear.x, request.tool_acceleration.linear.z = 100.0, 1e5  # the edges of the ranges
    r = call(client, AnalyzePose, "analyze_pose", request)
    assert r.code.val in (ErrorCode.SUCCESS, ErrorCode.TORQUE_LIMITS, ErrorCode.SINGULAR)
    numbers = [*r.joint_velocities, *r.joint_accelerations, *r.joint_torques, *r.contributions, *r.jacobian]
    assert r.code.val != ErrorCode.SUCCESS or all(math.isfinite(v) for v in numbers)
    assert all(math.isfinite(v) for v in [*r.joint_velocities, *r.joint_accelerations])


def test_eight_clients_at_once_are_all_answered(setup):
    """8 clients in threads of their own (KinematicsClient), single IK calls and 1000-pose batches
    interleaved, all at once: every call is answered within its timeout, and correctly (no client
    starved or given another's answer)."""
    from par4_ros.kinematics import Par4Kinematics
    from par4_ros.nodes.kinematics_client import KinematicsClient

    node, _ = setup
    kin = Par4Kinematics()
    failures, answered = [], []

    def client_run(k: int) -> None:
        rng = np.random.default_rng(k)
        try:
            with KinematicsClient(namespace=node.get_namespace(), timeout=10.0) as client:
                assert client.wait_for_services(timeout=10.0)
                for _ in range(10):
                    x = float(rng.uniform(-0.1, 0.1))
                    q, code, message = client.solve_ik_one(x, 0.0, -0.9, 0.0)
                    np.testing.assert_allclose(q, kin.inverse([x, 0.0, -0.9, 0.0]).q, atol=1e-9)
                    X = np.column_stack([rng.uniform(-0.1, 0.1, 1000), np.zeros(1000), np.full(1000, -0.9),
                                         np.zeros(1000)])
                    Q, codes = client.solve_ik_batch(X)
                    np.testing.assert_allclose(Q[::97], kin.inverse(X[::97]).q, atol=1e-9)
                    answered.append(2)
        except Exception as error:  # noqa: BLE001 - reported by the main thread
            failures.append(f"client {k}: {error!r}")

    threads = [threading.Thread(target=client_run, args=(k,)) for k in range(8)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=120.0)
    assert not failures, failures
    assert sum(answered) == 8 * 10 * 2
