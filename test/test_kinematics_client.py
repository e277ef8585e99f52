"""KinematicsClient: blocking calls from user code to a real kinematics node (in-process, real rclpy)."""
import itertools
import math
import threading
import time

import numpy as np
import pytest

_COUNTER = itertools.count()


@pytest.fixture
def served(executor):
    from par4_ros.nodes.kinematics_client import KinematicsClient
    from par4_ros.nodes.kinematics_node import KinematicsNode
    from par4_ros.nodes.direct_loop import DirectLoop

    namespace = f"/kin_client_test_{next(_COUNTER)}"
    node = KinematicsNode(namespace=namespace)
    loops = [DirectLoop(node.service_node).start(), DirectLoop(node).start()]
    client = KinematicsClient(namespace=namespace, timeout=5.0)
    assert client.wait_for_services(timeout=10.0)
    yield node, client
    client.close()
    for loop in loops:
        loop.stop()
    node.destroy_node()


def test_single_poses_match_the_core_ik(served):
    from par4_ros.codes import Code

    node, client = served
    rng = np.random.default_rng(7)
    X = np.column_stack([rng.uniform(-0.25, 0.25, (20, 2)), rng.uniform(-0.95, -0.8, 20), rng.uniform(-1.0, 1.0, 20)])
    for x in X:
        q, code, message = client.solve_ik_one(*x)
        expected = node.kin.inverse(x)
        assert code == int(expected.code) == Code.SUCCESS and message == ""
        np.testing.assert_allclose(q, expected.q, atol=1e-12)


def test_an_unreachable_pose_comes_back_with_its_code_and_no_joints(served):
    from par4_ros.codes import Code

    _, client = served
    q, code, message = client.solve_ik_one(0.0, 0.0, -5.0, 0.0)
    assert code == Code.UNREACHABLE and message
    assert np.isnan(q).all()


def test_batches_round_trip_through_ik_and_fk(served):
    from par4_ros.codes import Code

    _, client = served
    rng = np.random.default_rng(8)
    X = np.column_stack([rng.uniform(-0.2, 0.2, (200, 2)), rng.uniform(-0.95, -0.8, 200), rng.uniform(-1.0, 1.0, 200)])
    X[3] = [0.0, 0.0, -5.0, 0.0]  # unreachable
    Q, codes = client.solve_ik_batch(X)
    assert codes[3] == Code.UNREACHABLE and np.isnan(Q[3]).all()
    ok = codes == Code.SUCCESS
    assert ok.sum() == 199
    X_back, fk_codes = client.solve_fk_batch(Q[ok])
    assert (fk_codes == Code.SUCCESS).all()
    np.testing.assert_allclose(X_back, X[ok], atol=1e-9)


def test_a_request_the_node_refuses_as_a_whole_raises_with_its_reason(served):
    from rclpy.parameter import Parameter

    node, client = served
    assert node.set_parameters([Parameter("max_batch_poses", value=10)])[0].successful
    with pytest.raises(ValueError, match="11 poses exceed max_batch_poses"):
        client.solve_ik_batch(np.tile([0.0, 0.0, -0.9, 0.0], (11, 1)))
    Q, codes = client.solve_ik_batch(np.tile([0.0, 0.0, -0.9, 0.0], (10, 1)))
    assert Q.shape == (10, 4) and (codes == 1).all()


def test_arrays_that_are_not_rows_of_four_are_refused_before_sending(served):
    _, client = served
    for bad in (np.zeros(5), np.zeros((4, 3)), np.zeros((2, 2, 4))):  # (4, 3) would pass as 3 poses
        with pytest.raises(ValueError, match=r"shape \(N, 4\)"):
            client.solve_ik_batch(bad)
        with pytest.raises(ValueError, match=r"shape \(N, 4\)"):
            client.solve_fk_batch(bad)


def test_no_server_times_out_in_about_the_timeout(ros):
    from par4_ros.nodes.kinematics_client import KinematicsClient, ServiceTimeout

    with KinematicsClient(namespace=f"/nobody_{next(_COUNTER)}", timeout=0.2) as client:
        start = time.monotonic()
        with pytest.raises(ServiceTimeout, match="solve_ik"):
            client.solve_ik_one(0.0, 0.0, -0.9, 0.0)
        assert 0.2 <= time.monotonic() - start < 1.0


def test_close_ends_a_call_that_is_waiting(ros):
    from par4_ros.nodes.kinematics_client import KinematicsClient

    client = KinematicsClient(namespace=f"/nobody_{next(_COUNTER)}", timeout=30.0)
    errors = []

    def waiting_call():
        try:
            client.solve_ik_one(0.0, 0.0, -0.9, 0.0)
        except RuntimeError as error:
            errors.append(error)

    thread = threading.Thread(target=waiting_call)
    thread.start()
    time.sleep(0.2)
    start = time.monotonic()
    client.close()
    thread.join(2.0)
    assert not thread.is_alive() and time.monotonic() - start < 1.0
    assert errors and "closed" in str(errors[0])


def test_bad_arguments_are_refused(ros):
    from par4_msgs.srv import PlanCycle

    from par4_ros.nodes.kinematics_client import KinematicsClient

    with pytest.raises(ValueError, match="timeout"):
        KinematicsClient(timeout=math.nan)
    with KinematicsClient(namespace=f"/nobody_{next(_COUNTER)}") as client:
        with pytest.raises(TypeError, match="PlanCycle"):
            client.call(PlanCycle.Request())


# ------------------------------------------------------------------------------ many clients at once
# A service's answers reach every client of that service (rmw_fastrtps and Cyclone DDS filter them in
# the client, ros2/rclcpp#2397), so each client's response history also holds the answers to the
# others. A client held up between sending and taking while more answers than its history depth go to
# others finds its own pushed out; before the fix that call was never answered
# (kinematics_8_clients_answered 0.70-1.0 in make bench).

class _HeldUpOnce:
    """A client's wait set whose first wait for an answer (a timeout above zero: after the request went
    out) first runs `meanwhile`: the client's thread held up after sending its request, before taking
    the answer, while other clients are answered (what the scheduler and the GIL do to a thread of a
    busy process, here made certain)."""

    def __init__(self, wait_set, meanwhile):
        self._wait_set, self._meanwhile = wait_set, meanwhile

    def wait(self, timeout_ns):
        meanwhile = self._meanwhile
        if meanwhile is not None and timeout_ns > 0:
            self._meanwhile = None
            meanwhile()
        return self._wait_set.wait(timeout_ns)

    def __getattr__(self, name):
        return getattr(self._wait_set, name)


def test_a_client_held_up_while_others_are_answered_still_gets_its_answer(served):
    from par4_ros.codes import Code
    from par4_ros.nodes.kinematics_client import KinematicsClient

    node, _ = served
    namespace = node.get_namespace()
    with KinematicsClient(namespace=namespace, timeout=5.0) as held_up, \
            KinematicsClient(namespace=namespace, timeout=5.0) as other:
        assert held_up.wait_for_services(timeout=10.0) and other.wait_for_services(timeout=10.0)
        depth = next(c for c in held_up.node.clients if c.srv_name.rsplit("/", 1)[-1] == "solve_ik").qos_profile.depth
        other_answers = []

        def others_answered():  # three history depths of answers to the other client
            for k in range(3 * depth):
                other_answers.append(other.solve_ik_one(0.001 * k, 0.0, -0.9, 0.0)[1])

        held_up._wait_set = _HeldUpOnce(held_up._wait_set, others_answered)
        q, code, _ = held_up.solve_ik_one(0.05, -0.02, -0.85, 0.1)
    assert other_answers == [Code.SUCCESS] * (3 * depth)  # the hold-up really happened, and was answered
    assert held_up.resends == 1  # its first answer was pushed out of the history; answered after the re-send
    expected = node.kin.inverse(np.array([0.05, -0.02, -0.85, 0.1]))
    assert code == Code.SUCCESS
    np.testing.assert_allclose(q, expected.q, atol=1e-12)  # its own answer, not another client's

