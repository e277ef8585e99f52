"""The whole simulated Par4: kinematics, trajectory, can_bridge (simulated CiA 402 drives) and the recorder.

    ros2 launch par4_ros par4_sim.launch.py [namespace:=robot1] [record:=true]

DDS discovery stays on this host (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST) unless the environment
already says otherwise. Enable the drives with `ros2 service call /<ns>/enable std_srvs/srv/Trigger`.
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, SetEnvironmentVariable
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
        DeclareLaunchArgument("namespace", default_value="", description="namespace of this robot's stack"),
        DeclareLaunchArgument("record", default_value="true", description="start cycle_recorder"),
        SetEnvironmentVariable("ROS_AUTOMATIC_DISCOVERY_RANGE",
                               os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")),
        node("kinematics"),
        node("trajectory"),
        node("can_bridge", {"simulate": True, "realtime_priority": 80}),
        # Bags go to par4_cycles_<date-time> in the working directory, as `ros2 bag record` does.
        node("cycle_recorder", condition=IfCondition(LaunchConfiguration("record"))),
    ])
