"""robot_visualizer in-process through real rclpy: the latched robot_description, robot_joint_states for
robot_state_publisher, the marker topics, bad input and parameters; its --urdf-out executable."""
import itertools
import math
import subprocess
import time
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from par4_ros.markers import JOINTS_ID

_COUNTER = itertools.count()


def _until(predicate, timeout=10.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return bool(predicate())


@pytest.fixture
def setup(executor):
    from rclpy.node import Node

    from par4_ros.nodes.direct_loop import DirectLoop
    from par4_ros.nodes.robot_visualizer_node import RobotVisualizer

    namespace = f"/viz_test_{next(_COUNTER)}"
    node = RobotVisualizer(namespace=namespace)
    loop = DirectLoop(node).start()  # as the executable serves it
    peer = Node("viz_peer", namespace=namespace)
    executor.add_node(peer)
    yield node, peer
    loop.stop()
    assert not loop.running() and loop.callback_errors == 0
    node.destroy_node()


def _collect(peer, msg_type, topic, qos):
    received = []
    peer.create_subscription(msg_type, topic, received.append, qos)
    return received


def _latched():
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)


def _joint_state(names, q, stamp_ns):
    from sensor_msgs.msg import JointState

    msg = JointState(name=list(names), position=[float(v) for v in q])
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(int(stamp_ns), 1_000_000_000)
    return msg


def test_late_transient_local_subscriber_gets_the_description(setup):
    from std_msgs.msg import String

    from par4_ros.description import Par4Description
    from par4_ros.model import Par4Model

    node, peer = setup
    time.sleep(0.5)  # the description was published long before this subscriber exists
    latched = _collect(peer, String, "robot_description", _latched())
    assert _until(lambda: latched), "no robot_description for a late transient-local subscriber"
    torque_limits = __import__("par4_ros.config", fromlist=["x"]).load_parameters()["dynamics"]["torque_limits"]
    assert latched[0].data == Par4Description(Par4Model.load(), torque_limits=torque_limits).urdf()
    ET.fromstring(latched[0].data)
    # A volatile subscriber (ros2 topic echo, a recorder subscribed before the node) gets it too.
    volatile = _collect(peer, String, "robot_description", 10)
    assert _until(lambda: volatile), "no robot_description for a volatile subscriber"
    info = peer.get_publishers_info_by_topic(node.resolve_topic_name("robot_description"))
    from rclpy.qos import DurabilityPolicy

    assert [p.qos_profile.durability for p in info] == [DurabilityPolicy.TRANSIENT_LOCAL]


def test_joint_states_are_completed_with_the_urdf_joints(setup):
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String
    from visualization_msgs.msg import Marker, MarkerArray

    from par4_ros.kinematics import Par4Kinematics
    from par4_ros.passive_joints import PassiveJoints

    node, peer = setup
    description = _collect(peer, String, "robot_description", _latched())
    completed = _collect(peer, JointState, "robot_joint_states", 10)
    markers = _collect(peer, MarkerArray, "robot_markers", 10)
    publisher = peer.create_publisher(JointState, "joint_states", 10)
    assert _until(lambda: description and node.count_publishers(node.resolve_topic_name("joint_states")) == 1
                  and peer.count_subscribers(publisher.topic_name) == 1)
    kin = Par4Kinematics()
    X = np.array([[0.05, -0.03, -0.9, 0.4], [0.1, 0.08, -0.85, -1.0], [-0.12, 0.0, -0.95, 2.0]])
    q = kin.inverse(X).q
    # Joint names in another order than the chains', as a JointState may have them.
    order = [2, 0, 3, 1]
    for k in range(len(q)):
        publisher.publish(_joint_state([kin.model.joint_names[i] for i in order], q[k][order], 1e9 + k * 0.1e9))
    assert _until(lambda: len(completed) == 3 and len(markers) == 3), (len(completed), len(markers))
    urdf_joints = [j.get("name") for j in ET.fromstring(description[0].data).iter("joint") if j.get("type") != "fixed"]
    expected = PassiveJoints(kin).state(q, kin.forward(q).X)
    for k, msg in enumerate(completed):
        assert sorted(msg.name) == sorted(urdf_joints) and len(msg.name) == len(urdf_joints)
        assert msg.header.stamp.sec == 1 and msg.header.stamp.nanosec == int(k * 0.1e9)
        assert np.allclose(msg.position, expected.positions[k], atol=1e-7)
    # The mechanism marker: in the base frame, the measurement's stamp, the TCP where the FK says.
    last = {(m.ns, m.id): m for m in markers[-1].markers}
    lines, balls = last[("mechanism", 0)], last[("mechanism", JOINTS_ID)]
    assert lines.type == Marker.LINE_LIST and lines.header.frame_id == "par4_base"
    assert lines.header.stamp.nanosec == int(2 * 0.1e9)
    assert balls.type == Marker.SPHERE_LIST
    assert sum(len(last[("mechanism", k)].points) for k in range(JOINTS_ID)) == 2 * len(node.geometry.segment_groups)
    tcp = balls.points[-1]
    assert [tcp.x, tcp.y, tcp.z] == pytest.approx(X[2, :3].tolist(), abs=1e-7)
    trail = last[("tool_trail", 0)]
    assert len(trail.points) == 3 and trail.points[0].x == pytest.approx(X[0, 0], abs=1e-7)


def test_markers_follow_marker_rate_of_measured_time(setup):
    from sensor_msgs.msg import JointState
    from visualization_msgs.msg import MarkerArray

    from par4_ros.kinematics import Par4Kinematics

    from rclpy.parameter import Parameter

    node, peer = setup
    assert node.set_parameters([Parameter("marker_rate", value=50.0)])[0].successful
    completed = _collect(peer, JointState, "robot_joint_states", 100)
    markers = _collect(peer, MarkerArray, "robot_markers", 100)
    publisher = peer.create_publisher(JointState, "joint_states", 100)
    assert _until(lambda: peer.count_subscribers(publisher.topic_name) == 1)
    q = Par4Kinematics().inverse([0.0, 0.0, -0.9, 0.0]).q
    names = list(node.model.joint_names)
    for k in range(40):  # 200 Hz of measured time for 0.2 s: 10 marker periods at 50 Hz
        publisher.publish(_joint_state(names, q + 1e-3 * k, 5e9 + k * 5e6))
        time.sleep(0.002)
    assert _until(lambda: len(completed) == 40)
    # Wait for the tenth marker on the receive side (a loaded machine delivers late), then long enough
    # for an eleventh to show if the rate were wrong: the count is exact, its arrival time is not.
    assert _until(lambda: len(markers) >= 10, timeout=20.0), len(markers)
    time.sleep(0.3)
    assert len(markers) == 10


def test_bad_joint_states_are_skipped_and_the_node_goes_on(setup):
    from sensor_msgs.msg import JointState

    node, peer = setup
    completed = _collect(peer, JointState, "robot_joint_states", 10)
    publisher = peer.create_publisher(JointState, "joint_states", 10)
    assert _until(lambda: peer.count_subscribers(publisher.topic_name) == 1)
    names = list(node.model.joint_names)
    publisher.publish(_joint_state(names, [math.nan, 0.5, 0.5, 0.5], 1))
    publisher.publish(_joint_state(names[:3], [0.5, 0.5, 0.5], 2))
    publisher.publish(_joint_state(["a", "b", "c", "d"], [0.5] * 4, 3))
    publisher.publish(_joint_state(names, [1.5, -0.7, 1.5, -0.7], 4))   # joints the chains cannot close at
    publisher.publish(_joint_state(names, [0.6, 0.6, 0.6, 0.6], 5))
    assert _until(lambda: completed)
    time.sleep(0.2)
    assert len(completed) == 1 and completed[0].header.stamp.nanosec == 5
    assert node.skipped == 4 and node.received == 5


def test_planned_path_and_scene_layers(setup):
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint
    from visualization_msgs.msg import Marker, MarkerArray

    from helpers import wait_for
    from par4_ros.kinematics import Par4Kinematics

    node, peer = setup
    scenes = _collect(peer, MarkerArray, "scene_markers", _latched())
    assert _until(lambda: scenes)
    first = {m.ns: m for m in scenes[-1].markers}
    assert first["planned_path"].action == Marker.DELETE and first["workspace"].action == Marker.DELETE
    clearance = first["clearance"]
    assert clearance.type == Marker.CUBE and clearance.pose.position.z == pytest.approx(-0.875 + 0.010)

    kin = Par4Kinematics()
    s = np.linspace(0, 1, 50)
    X = np.column_stack([-0.15 + 0.3 * s, 0.02 * s, -0.875 + 0.025 * np.sin(np.pi * s), 0.5 * s])
    q = kin.inverse(X).q
    trajectory = JointTrajectory(joint_names=list(node.model.joint_names))
    trajectory.points = [JointTrajectoryPoint(positions=row.tolist()) for row in q]
    publisher = peer.create_publisher(JointTrajectory, "joint_trajectory", 10)
    assert _until(lambda: peer.count_subscribers(publisher.topic_name) == 1)
    count = len(scenes)
    publisher.publish(trajectory)
    assert _until(lambda: len(scenes) > count)
    path = {m.ns: m for m in scenes[-1].markers}["planned_path"]
    assert path.type == Marker.LINE_STRIP and len(path.points) == 50
    assert np.allclose([[p.x, p.y, p.z] for p in path.points], X[:, :3], atol=1e-7)

    # The workspace layer on request (a parameter), as rclpy's parameter service sets it.
    client = peer.create_client(SetParameters, f"{node.get_fully_qualified_name()}/set_parameters")
    assert client.wait_for_service(timeout_sec=5.0)

    def set_parameters(*pairs):
        request = SetParameters.Request(parameters=[Parameter(name=name, value=value) for name, value in pairs])
        return wait_for(client.call_async(request), 30.0).results

    count = len(scenes)
    on = ParameterValue(type=ParameterType.PARAMETER_BOOL, bool_value=True)
    small = ParameterValue(type=ParameterType.PARAMETER_INTEGER, integer_value=7)
    assert all(r.successful for r in set_parameters(("workspace_resolution", small), ("workspace_layer", on)))
    # (a scene already on its way before the parameters took effect may come first: wait for one with the layer)
    assert _until(lambda: any(m.ns == "workspace" and m.type == Marker.CUBE_LIST
                              for m in scenes[-1].markers) if len(scenes) > count else False, timeout=20.0)
    layers = {m.ns: m for m in scenes[-1].markers}
    assert layers["workspace"].type == Marker.CUBE_LIST and len(layers["workspace"].points) > 10
    assert len(layers["planned_path"].points) == 50  # the other layers stay in the scene
    # The geometry belongs to the kinematics node: refused here, with the reason.
    longer = ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=0.4)
    result = set_parameters(("geometry.arm_length", longer))[0]
    assert not result.successful and "read-only" in result.reason
    bad = ParameterValue(type=ParameterType.PARAMETER_DOUBLE_ARRAY, double_array_value=[0.0, math.nan, -0.9])
    result = set_parameters(("cycle.center", bad))[0]
    assert not result.successful and "cycle.center" in result.reason


def test_urdf_out_writes_the_description_of_the_parameters_given(tmp_path):
    from par4_ros.processes import executable_path

    path = tmp_path / "par4.urdf"
    done = subprocess.run(executable_path("robot_visualizer") + ["--urdf-out", str(path), "--ros-args", "-p",
                                                                 "geometry.arm_length:=0.4"],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    joints = {j.get("name"): j for j in ET.fromstring(path.read_text()).iter("joint")}
    assert joints["chain_2_rod_b_elbow_bend"].find("origin").get("xyz").split()[0] == "0.4"
    missing = subprocess.run(executable_path("robot_visualizer") + ["--urdf-out"], capture_output=True, text=True,
                             timeout=60)
    assert missing.returncode == 2 and "--urdf-out needs a file name" in missing.stderr


def test_recorded_markers_decode_from_the_bag_alone(ros, executor, tmp_path):
    """The recorder's default topics (config/recorder.yaml) bring the URDF and both marker topics into the
    bag with their message definitions, so a reader that knows no ROS package (mcap_ros2, as Foxglove)
    decodes them. The recorder subscribes before the visualizer exists: the latched topics still arrive."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import JointState
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    from par4_ros.kinematics import Par4Kinematics
    from par4_ros.nodes.cycle_recorder_node import CycleRecorder
    from par4_ros.nodes.direct_loop import DirectLoop
    from par4_ros.nodes.robot_visualizer_node import RobotVisualizer

    namespace = f"/viz_bag_{next(_COUNTER)}"
    recorder = CycleRecorder(namespace=namespace, parameter_overrides=[Parameter("output", value=str(tmp_path / "bag"))])
    executor.add_node(recorder)
    wanted = {f"{namespace}/{name}" for name in ("robot_description", "robot_markers", "scene_markers")}
    assert _until(lambda: wanted <= set(recorder.subscribed_topics()))
    node = RobotVisualizer(namespace=namespace)
    loop = DirectLoop(node).start()
    try:
        peer = ros.create_node("viz_bag_peer", namespace=namespace)
        executor.add_node(peer)
        states = peer.create_publisher(JointState, "joint_states", 10)
        plans = peer.create_publisher(JointTrajectory, "joint_trajectory", 10)
        assert _until(lambda: states.get_subscription_count() >= 1 and plans.get_subscription_count() >= 1)
        assert _until(lambda: all(recorder._recordings[name].received for name in
                                  (f"{namespace}/robot_description", f"{namespace}/scene_markers")))
        kin = Par4Kinematics()
        q = kin.inverse([[0.0, 0.0, -0.9, 0.0], [0.1, 0.0, -0.88, 0.2], [0.2, 0.0, -0.9, 0.4]]).q
        plans.publish(JointTrajectory(joint_names=list(node.model.joint_names),
                                      points=[JointTrajectoryPoint(positions=row.tolist()) for row in q]))
        for k, row in enumerate(q):
            states.publish(_joint_state(node.model.joint_names, row, 1e9 + k * 0.1e9))
        assert _until(lambda: recorder._recordings[f"{namespace}/robot_markers"].received == 3)
        assert _until(lambda: recorder._recordings[f"{namespace}/scene_markers"].received >= 2)
    finally:
        loop.stop()
        node.destroy_node()
        recorder.close()
    decoded = {}
    with open(tmp_path / "bag" / "bag_0.mcap", "rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        schemas = {s.name: s.data.decode() for s in reader.get_summary().schemas.values()}
        for _, channel, _, message in reader.iter_decoded_messages():
            decoded.setdefault(channel.topic.rsplit("/", 1)[-1], []).append(message)
    assert "MSG: visualization_msgs/Marker" in schemas["visualization_msgs/msg/MarkerArray"]
    assert "MSG: geometry_msgs/Point" in schemas["visualization_msgs/msg/MarkerArray"]
    assert decoded["robot_description"][0].data == node.urdf
    last = {(m.ns, m.id): m for m in decoded["robot_markers"][-1].markers}
    tcp = last[("mechanism", JOINTS_ID)].points[-1]
    assert [tcp.x, tcp.y, tcp.z] == pytest.approx([0.2, 0.0, -0.9], abs=1e-7)
    assert last[("mechanism", 0)].header.frame_id == "par4_base"
    path = {m.ns: m for m in decoded["scene_markers"][-1].markers}["planned_path"]
    assert np.allclose([[p.x, p.y, p.z] for p in path.points], [[0, 0, -0.9], [0.1, 0, -0.88], [0.2, 0, -0.9]],
                       atol=1e-7)
