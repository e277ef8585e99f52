"""ServiceLoop: services answered from a wait set of their own, with real rclpy clients in-process."""
import itertools
import threading
import time

import pytest

from helpers import wait_for

_COUNTER = itertools.count()


def _pose_request(z):
    from geometry_msgs.msg import PoseStamped
    from par4_msgs.srv import SolveIK

    pose = PoseStamped()
    pose.pose.position.z = float(z)
    return SolveIK.Request(poses=[pose])


def _serving_node(context=None, fail_on=None):
    """A node with two services: `echo_z` answers the request's z as the error-code value, `count`
    answers how many calls it has had. `fail_on`: a z that makes echo_z raise."""
    from par4_msgs.msg import ErrorCode
    from par4_msgs.srv import SolveIK
    from rclpy.node import Node

    node = Node(f"loop_test_{next(_COUNTER)}", context=context, start_parameter_services=False)
    calls = []

    def echo_z(request, response):
        z = request.poses[0].pose.position.z
        if fail_on is not None and z == fail_on:
            raise RuntimeError("deliberate failure")
        response.codes = [ErrorCode(val=int(z))]
        return response

    def count(request, response):
        calls.append(threading.get_ident())
        response.codes = [ErrorCode(val=len(calls))]
        return response

    node.create_service(SolveIK, "~/echo_z", echo_z)
    node.create_service(SolveIK, "~/count", count)
    return node, calls


@pytest.fixture(params=[True, False], ids=["direct", "executor-fallback"])
def served(request, executor):
    from par4_ros.nodes.service_loop import ServiceLoop

    node, calls = _serving_node(fail_on=13.0)
    loop = ServiceLoop(node, direct=request.param).start()
    yield node, loop, calls
    loop.stop()
    node.destroy_node()


def _call(executor, node, name, z, timeout=5.0):
    from rclpy.node import Node

    from par4_msgs.srv import SolveIK

    client_node = Node(f"c_{next(_COUNTER)}")
    executor.add_node(client_node)
    try:
        client = client_node.create_client(SolveIK, f"{node.get_fully_qualified_name()}/{name}")
        assert client.wait_for_service(timeout_sec=5.0)
        return wait_for(client.call_async(_pose_request(z)), timeout)
    finally:
        executor.remove_node(client_node)
        client_node.destroy_node()


def test_every_service_of_the_node_is_answered_by_the_loop_thread(served, executor):
    node, loop, calls = served
    assert [c.val for c in _call(executor, node, "echo_z", 7.0).codes] == [7]
    assert [c.val for c in _call(executor, node, "count", 0.0).codes] == [1]
    assert [c.val for c in _call(executor, node, "count", 0.0).codes] == [2]
    assert loop.running()
    if loop.direct:
        assert loop.requests_served == 3
        assert set(calls) == {loop._thread.ident}  # answered in the loop's own thread


def test_concurrent_clients_are_all_answered(served, executor):
    from rclpy.node import Node

    from par4_msgs.srv import SolveIK

    node, loop, _ = served
    client_node = Node(f"many_{next(_COUNTER)}")
    executor.add_node(client_node)
    clients = [client_node.create_client(SolveIK, f"{node.get_fully_qualified_name()}/echo_z") for _ in range(4)]
    assert all(c.wait_for_service(timeout_sec=5.0) for c in clients)
    for client in clients:  # one call each first: a response is only delivered once both sides matched
        wait_for(client.call_async(_pose_request(1.0)), 10.0)
    # 8 in flight: within the default service QoS depth of 10, beyond which DDS itself drops requests.
    futures = [(z, clients[z % 4].call_async(_pose_request(z))) for z in range(8)]
    assert [wait_for(f, 10.0).codes[0].val for _, f in futures] == [z for z, _ in futures]
    executor.remove_node(client_node)
    client_node.destroy_node()


def test_a_failing_callback_is_logged_answered_empty_and_the_loop_goes_on(executor):
    # (the executor fallback keeps rclpy's own behaviour for a raising callback)
    from par4_ros.nodes.service_loop import ServiceLoop

    node, _ = _serving_node(fail_on=13.0)
    loop = ServiceLoop(node).start()
    try:
        response = _call(executor, node, "echo_z", 13.0)
        assert list(response.codes) == []  # answered, so the client is not left waiting
        assert loop.callback_errors == 1
        assert [c.val for c in _call(executor, node, "echo_z", 5.0).codes] == [5]
        assert loop.running()
    finally:
        loop.stop()
        node.destroy_node()


def test_stop_ends_the_loop_promptly(executor):
    from par4_ros.nodes.service_loop import ServiceLoop

    node, _ = _serving_node()
    loop = ServiceLoop(node).start()
    assert [c.val for c in _call(executor, node, "echo_z", 3.0).codes] == [3]
    start = time.monotonic()
    loop.stop()
    assert not loop.running()
    assert time.monotonic() - start < 0.4  # woken by its guard condition, not by the 0.5 s re-check
    node.destroy_node()


def test_shutting_the_context_down_ends_the_loop():
    import rclpy

    from par4_ros.nodes.service_loop import ServiceLoop

    context = rclpy.Context()
    rclpy.init(context=context)
    node, _ = _serving_node(context=context)
    loop = ServiceLoop(node).start()
    assert loop.running()
    rclpy.shutdown(context=context)
    loop._thread.join(2.0)
    assert not loop.running()
    node.destroy_node()


def test_a_node_with_anything_but_services_is_refused(ros):
    from rclpy.node import Node
    from sensor_msgs.msg import JointState

    from par4_ros.nodes.service_loop import ServiceLoop

    node = Node(f"mixed_{next(_COUNTER)}")
    node.create_subscription(JointState, "joint_states", lambda msg: None, 10)
    with pytest.raises(ValueError, match="subscriptions"):
        ServiceLoop(node).start()
    node.destroy_node()
