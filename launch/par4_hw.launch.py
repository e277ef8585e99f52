"""The Par4 on real CANopen drives (SocketCAN): kinematics, trajectory, can_bridge and the recorder.

    ros2 launch par4_ros par4_hw.launch.py channel:=can0 [namespace:=robot1] [record:=false]

Discovery follows the environment (set ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET and ROS_STATIC_PEERS for
a multi-machine cell, see README). Drives stay disabled until `enable` is called.
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description():
    config = os.path.join(get_package_share_directory("par4_ros"), "config")
    params = [os.path.join(config, name) for name in ("par4.yaml", "trajectory.yaml", "can.yaml", "recorder.yaml")]
    namespace = LaunchConfiguration("namespace")

    def node(executable, extra=None, condition=None):
        return Node(package="par4_ros", executable=executable, namespace=namespace, output="screen",
                    parameters=params + ([extra] if extra else []), condition=condition)

    return LaunchDescription([
        DeclareLaunchArgument("namespace", default_value=""),
        DeclareLaunchArgument("channel", default_value="can0", description="SocketCAN interface"),
        DeclareLaunchArgument("record", default_value="false"),
        node("kinematics"),
        node("trajectory"),
        node("can_bridge", {"simulate": False, "interface": "socketcan",
                            "channel": LaunchConfiguration("channel")}),
        # Bags go to par4_cycles_<date-time> in the working directory, as `ros2 bag record` does.
        node("cycle_recorder", condition=IfCondition(LaunchConfiguration("record"))),
    ])
