"""The bridge answers a refused trajectory from its header alone (par4_ros.bag.fastcdr.joint_trajectory_header):
read from CDR as rclpy serialises it (an independent serialiser), without reading the points."""
import pytest
from builtin_interfaces.msg import Duration
from rclpy.serialization import serialize_message
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from par4_ros.bag.fastcdr import FastPathError, joint_trajectory_header


def trajectory(points, frame_id="par4_base", joints=("joint_0", "joint_1", "joint_2", "joint_3")):
    message = JointTrajectory(joint_names=list(joints))
    message.header.stamp.sec, message.header.stamp.nanosec = 1_766_000_123, 987_654_321
    message.header.frame_id = frame_id
    for k in range(points):
        message.points.append(JointTrajectoryPoint(positions=[0.1 * k] * len(joints),
                                                   time_from_start=Duration(sec=k, nanosec=0)))
    return message


@pytest.mark.parametrize("points, frame_id, joints", [(0, "", ()), (1, "par4_base", ("a",)),
                                                      (425, "odd_length_frame", ("joint_0", "j1", "joint_22"))])
def test_the_header_and_point_count_as_rclpy_serialises_them(points, frame_id, joints):
    raw = serialize_message(trajectory(points, frame_id, joints))
    assert joint_trajectory_header(raw) == (1_766_000_123, 987_654_321, frame_id, points)


def test_bytes_that_are_no_little_endian_trajectory_are_refused():
    raw = serialize_message(trajectory(3))
    with pytest.raises(FastPathError):
        joint_trajectory_header(raw[:12])  # cut inside the frame id
    with pytest.raises(FastPathError):
        joint_trajectory_header(b"\x00\x00" + raw[2:])  # big-endian encapsulation
    with pytest.raises(FastPathError):
        joint_trajectory_header(b"")
