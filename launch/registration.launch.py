"""ros2 launch hregnet_ros registration.launch.py [points:=/velodyne_points] [rviz:=true] ...

Starts registration_node with config/registration_node.yaml (or params_file:=...); the
frame and TF arguments override the file. rviz:=true also opens config/hregnet.rviz.
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue

BOOL_PARAMETERS = ("use_sim_time", "publish_tf", "invert_tf")
STRING_PARAMETERS = ("odom_frame", "base_frame")


def launch_arguments(share: str):
    """(name, default, description) of every argument; the last five are node parameters."""
    return [
        ("namespace", "", "Namespace of the node and its topics (e.g. a robot's name)"),
        ("points", "points", "The sensor_msgs/PointCloud2 topic to register"),
        ("params_file", os.path.join(share, "config", "registration_node.yaml"),
         "Parameter file of registration_node"),
        ("rviz", "false", "Also start RViz with config/hregnet.rviz"),
        ("use_sim_time", "false", "Use /clock (bag playback with --clock)"),
        ("odom_frame", "odom", "Frame of the published poses"),
        ("base_frame", "base_link", "Frame whose pose is published"),
        ("publish_tf", "true", "Broadcast odom_frame -> base_frame on /tf (false when an EKF "
                               "owns that transform)"),
        ("invert_tf", "false", "Broadcast base_frame -> odom_frame instead"),
    ]


def generate_launch_description():
    share = get_package_share_directory("hregnet_ros")
    arguments = [DeclareLaunchArgument(name, default_value=default, description=description)
                 for name, default, description in launch_arguments(share)]
    overrides = {name: ParameterValue(LaunchConfiguration(name), value_type=bool)
                 for name in BOOL_PARAMETERS}
    overrides.update({name: LaunchConfiguration(name) for name in STRING_PARAMETERS})
    return LaunchDescription([
        *arguments,
        Node(
            package="hregnet_ros",
            executable="registration_node",
            name="registration_node",
            namespace=LaunchConfiguration("namespace"),
            output="screen",
            parameters=[LaunchConfiguration("params_file"), overrides],
            remappings=[("points", LaunchConfiguration("points"))],
        ),
        Node(
            package="rviz2",
            executable="rviz2",
            name="rviz2",
            arguments=["-d", os.path.join(share, "config", "hregnet.rviz")],
            parameters=[{"use_sim_time": ParameterValue(LaunchConfiguration("use_sim_time"),
                                                        value_type=bool)}],
            condition=IfCondition(LaunchConfiguration("rviz")),
        ),
    ])
