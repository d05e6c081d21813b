"""ROS 2 launch file for ivm: runs ``ivm up`` beside the robot's nodes (UNTESTED here: no ROS on this machine).

    ros2 launch deploy/ros2/ivm.launch.py config:=/etc/ivm/robot.yaml

ivm is not a ROS package: it needs no colcon build, only the ``ivm`` command on PATH (pip install)
and a running rmw_zenohd (``ros2 run rmw_zenoh_cpp rmw_zenohd``; with ``RMW_IMPLEMENTATION=rmw_zenoh_cpp``
the robot's nodes use it).  ivm's services attach to it as Zenoh clients (deploy/ros2/robot.yaml).
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, ExecuteProcess
from launch.substitutions import LaunchConfiguration


def generate_launch_description() -> LaunchDescription:
    config = LaunchConfiguration("config")
    return LaunchDescription([
        DeclareLaunchArgument("config", default_value="/etc/ivm/robot.yaml",
                              description="ivm deploy file (see deploy/ros2/robot.yaml)"),
        DeclareLaunchArgument("ivm", default_value="ivm", description="the ivm command"),
        ExecuteProcess(cmd=[LaunchConfiguration("ivm"), "up", "-c", config], output="screen",
                       sigterm_timeout="30", name="ivm"),
    ])
