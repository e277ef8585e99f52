"""The shipped SROS2 policy (config/sros2/par4_policy.xml): valid against the SROS2 policy format,
and granting every topic, service and action the running nodes use (real rclpy graph)."""
import ast
import pathlib
import threading
import time

import pytest

etree = pytest.importorskip("lxml.etree")

from par4_ros.security import (ENCLAVES, OBSERVER_ENCLAVE, OPERATOR_ENCLAVE, expand, grants,  # noqa: E402
                               load_policy, policy_path)

TOP = pathlib.Path(__file__).resolve().parent.parent
SCHEMA = TOP / "config" / "sros2" / "policy.xsd"


def schema():
    return etree.XMLSchema(etree.parse(str(SCHEMA)))


def test_the_policy_is_valid_against_the_sros2_policy_schema():
    document = load_policy(policy_path())
    assert schema().validate(document), schema().error_log
    contexts = {c.get("path") for c in document.getroot().iter("context")}
    assert contexts == set(ENCLAVES.values()) | {OPERATOR_ENCLAVE, OBSERVER_ENCLAVE}


@pytest.mark.parametrize("broken", [
    '<policy version="0.2.0"><contexts/></policy>',                                   # no context
    '<policy><contexts><context path="/a"><profiles><profile ns="/" node="n"/></profiles></context>'
    '</contexts></policy>',                                                           # no version
    '<policy version="0.2.0"><contexts><context path="/a"><profiles><profile node="n"/></profiles>'
    '</context></contexts></policy>',                                                 # no ns
    '<policy version="0.2.0"><contexts><context path="/a"><profiles><profile ns="/" node="n">'
    '<topics publish="YES"><topic>t</topic></topics></profile></profiles></context></contexts></policy>',
    '<policy version="0.2.0"><contexts><context path="/a"><profiles><profile ns="/" node="n">'
    '<topics publish="ALLOW"/></profile></profiles></context></contexts></policy>',  # an empty list
    '<policy version="0.2.0"><contexts><context path="/a"><profiles><profile ns="/" node="n">'
    '<services call="ALLOW"><service>s</service></services></profile></profiles></context></contexts></policy>',
])
def test_the_schema_refuses_what_sros2_refuses(broken):
    assert not schema().validate(etree.fromstring(broken))


def test_names_expand_as_sros2_expands_them():
    assert expand("~get_parameters", "/", "trajectory") == "/trajectory/get_parameters"
    assert expand("~get_parameters", "/robot1", "trajectory") == "/robot1/trajectory/get_parameters"
    assert expand("joint_states", "/robot1", "trajectory") == "/robot1/joint_states"
    assert expand("/diagnostics", "/robot1", "trajectory") == "/diagnostics"


def test_only_the_trajectory_enclave_may_move_the_robot():
    granted = grants()
    movers = {enclave for enclave, grant in granted.items() if grant.permits("publish", "/joint_trajectory")}
    assert movers == {ENCLAVES["trajectory"]}
    operator, observer = granted[OPERATOR_ENCLAVE], granted[OBSERVER_ENCLAVE]
    for service in ("/enable", "/reset_fault", "/halt", "/disable", "/run_cycles/_action/send_goal",
                    "/move_to/_action/send_goal", "/run_cycles/_action/get_result"):
        assert operator.permits("request", service), service
    # The read-only client watches and stops, as anyone may, but neither powers nor moves the robot.
    for service in ("/halt", "/disable", "/run_cycles/_action/cancel_goal", "/move_to/_action/cancel_goal",
                    "/plan_cycle", "/solve_ik"):
        assert observer.permits("request", service), service
    for service in ("/enable", "/reset_fault", "/run_cycles/_action/send_goal", "/move_to/_action/send_goal",
                    "/trajectory/set_parameters"):
        assert not observer.permits("request", service), service
    assert observer.permits("subscribe", "/joint_states") and not observer.permits("publish", "/joint_states")


def test_the_launch_files_start_every_node_in_its_enclave():
    from par4_ros.security import enclave_arguments

    for executable in ("kinematics", "trajectory", "can_bridge", "cycle_recorder", "robot_visualizer"):
        assert enclave_arguments(executable) == ["--enclave", ENCLAVES[executable]]
    for path in sorted((TOP / "launch").glob("*.launch.py")):
        text = path.read_text()
        tree = ast.parse(text)
        declared = {call.args[0].value for call in ast.walk(tree) if isinstance(call, ast.Call)
                    and getattr(call.func, "id", "") == "DeclareLaunchArgument" and call.args
                    and isinstance(call.args[0], ast.Constant)}
        assert "enclaves" in declared, path.name
        assert "ros_arguments=enclave_arguments(executable) if secure" in text, path.name


NAMESPACE = "sros"


@pytest.fixture(scope="module")
def running_nodes(ros, tmp_path_factory):
    from rclpy.executors import MultiThreadedExecutor
    from rclpy.parameter import Parameter

    from par4_ros.nodes.can_bridge_node import CanBridgeNode
    from par4_ros.nodes.cycle_recorder_node import CycleRecorder
    from par4_ros.nodes.kinematics_node import KinematicsNode
    from par4_ros.nodes.robot_visualizer_node import RobotVisualizer
    from par4_ros.nodes.trajectory_node import TrajectoryNode

    kinematics = KinematicsNode(namespace=NAMESPACE)
    nodes = {
        "kinematics": [kinematics, kinematics.service_node],
        "trajectory": [TrajectoryNode(namespace=NAMESPACE)],
        "can_bridge": [CanBridgeNode(namespace=NAMESPACE, parameter_overrides=[
            Parameter("channel", value=f"sros_{time.monotonic_ns()}")])],
        "cycle_recorder": [CycleRecorder(namespace=NAMESPACE, parameter_overrides=[
            Parameter("output", value=str(tmp_path_factory.mktemp("bag") / "bag"))])],
        "robot_visualizer": [RobotVisualizer(namespace=NAMESPACE)],
    }
    executor = MultiThreadedExecutor(num_threads=4)
    for group in nodes.values():
        for node in group:
            executor.add_node(node)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    time.sleep(1.0)  # the recorder subscribes once it has looked at the graph
    try:
        yield nodes
    finally:
        executor.shutdown(timeout_sec=2.0)
        thread.join(timeout=5.0)  # the spin thread must be out of its wait set before any node goes
        for group in nodes.values():
            for node in group:
                executor.remove_node(node)
                close = getattr(node, "close", None)
                if callable(close):
                    close()
        for group in nodes.values():
            for node in reversed(group):
                if node is not kinematics.service_node:
                    node.destroy_node()


def used_by(node):
    """(permission, name) of everything `node` uses, from the graph: publishers, subscriptions,
    service servers and clients, hidden ones (actions, parameters) included."""
    name, namespace = node.get_name(), node.get_namespace()
    used = set()
    for permission, query in (("publish", node.get_publisher_names_and_types_by_node),
                              ("subscribe", node.get_subscriber_names_and_types_by_node),
                              ("reply", node.get_service_names_and_types_by_node),
                              ("request", node.get_client_names_and_types_by_node)):
        used |= {(permission, topic) for topic, _ in query(name, namespace)}
    return used


def test_every_interface_the_nodes_use_is_granted_to_their_enclave(running_nodes):
    granted = grants(namespace=f"/{NAMESPACE}")
    seen = set()
    for executable, group in running_nodes.items():
        grant = granted[ENCLAVES[executable]]
        for node in group:
            deadline = time.monotonic() + 5.0
            used = used_by(node)
            while not used and time.monotonic() < deadline:
                time.sleep(0.1)
                used = used_by(node)
            missing = sorted(item for item in used if not grant.permits(*item))
            assert not missing, f"{node.get_fully_qualified_name()} ({ENCLAVES[executable]}) lacks {missing}"
            seen |= used
    # The comparison saw the hidden parts too: action topics and services, parameter services.
    names = {name for _, name in seen}
    assert {f"/{NAMESPACE}/run_cycles/_action/send_goal", f"/{NAMESPACE}/run_cycles/_action/feedback",
            f"/{NAMESPACE}/trajectory/get_parameters", f"/{NAMESPACE}/enable", "/rosout"} <= names
    assert ("subscribe", f"/{NAMESPACE}/joint_trajectory") in seen and ("publish", "/diagnostics") in seen


def test_a_forgotten_permission_is_found(running_nodes):
    """The comparison fails where it should: a policy without the bridge's joint_trajectory
    subscription locks the bridge out of its command topic."""
    document = load_policy(policy_path())
    for context in document.getroot().iter("context"):
        if context.get("path") == ENCLAVES["can_bridge"]:
            for topics in context.iter("topics"):
                for topic in list(topics.iter("topic")):
                    if topic.text == "joint_trajectory" and topics.get("subscribe") == "ALLOW":
                        topics.remove(topic)
    broken = TOP / "build" / "sros2_broken_policy.xml"
    broken.parent.mkdir(exist_ok=True)
    broken.write_bytes(etree.tostring(document))
    grant = grants(broken, namespace=f"/{NAMESPACE}")[ENCLAVES["can_bridge"]]
    missing = [item for item in used_by(running_nodes["can_bridge"][0]) if not grant.permits(*item)]
    assert missing == [("subscribe", f"/{NAMESPACE}/joint_trajectory")]
