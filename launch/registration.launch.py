"""ros2 launch hregnet_ros registration.launch.py [points:=/velodyne_points] [rviz:=true] ...

Starts registration_node with config/registration_node.yaml (or params_file:=...). The frame,
TF and lifecycle arguments (use_sim_time, odom_frame, base_frame, publish_tf, invert_tf,
autostart) are empty unless given: one given on the command line overrides the file, one left
out leaves the file's value. launch_ros applies every entry of ``parameters`` after the file,
so an OpaqueFunction reads the arguments once the command line is known and passes only the
ones given. rviz:=true also opens config/hregnet.rviz (on /clock too with use_sim_time:=true).
autostart:=false leaves the node unconfigured for a lifecycle manager (nav2's
lifecycle_manager, given the node's name) to configure and activate.
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

BOOL_PARAMETERS = ("use_sim_time", "publish_tf", "invert_tf", "autostart")
STRING_PARAMETERS = ("odom_frame", "base_frame")
TRUE, FALSE = ("true", "1"), ("false", "0")  # as launch's IfCondition reads a boolean
FROM_FILE = " (left out: the parameter file's value)"


def launch_arguments(share: str):
    """(name, default, description) of every argument; the last six are node parameters."""
    return [
        ("namespace", "", "Namespace of the node and its topics (e.g. a robot's name)"),
        ("points", "points", "The sensor_msgs/PointCloud2 topic to register"),
        ("params_file", os.path.join(share, "config", "registration_node.yaml"),
         "Parameter file of registration_node"),
        ("rviz", "false", "Also start RViz with config/hregnet.rviz"),
        ("use_sim_time", "", "Use /clock (bag playback with --clock)" + FROM_FILE),
        ("odom_frame", "", "Frame of the published poses" + FROM_FILE),
        ("base_frame", "", "Frame whose pose is published" + FROM_FILE),
        ("publish_tf", "", "Broadcast odom_frame -> base_frame on /tf (false when an EKF owns "
                           "that transform)" + FROM_FILE),
        ("invert_tf", "", "Broadcast base_frame -> odom_frame instead" + FROM_FILE),
        ("autostart", "", "Configure and activate at start-up (false: wait for a lifecycle "
                          "manager)" + FROM_FILE),
    ]


def node_overrides(given: dict) -> dict:
    """The node parameters among the launch arguments ``given`` (name -> text) that are not
    empty, typed as the node declares them."""
    overrides = {}
    for name in BOOL_PARAMETERS + STRING_PARAMETERS:
        value = given.get(name, "")
        if value and name in BOOL_PARAMETERS:
            if value.lower() not in TRUE + FALSE:
                raise ValueError(f"{name}:={value} is neither true nor false")
            overrides[name] = value.lower() in TRUE
        elif value:
            overrides[name] = value
    return overrides


def nodes(context):
    """registration_node and RViz, given only the overrides on the command line."""
    share = get_package_share_directory("hregnet_ros")
    overrides = node_overrides(context.launch_configurations)
    sim_time = {name: value for name, value in overrides.items() if name == "use_sim_time"}
    return [
        Node(
            package="hregnet_ros",
            executable="registration_node",
            name="registration_node",
            namespace=LaunchConfiguration("namespace"),
            output="screen",
            parameters=[LaunchConfiguration("params_file")] + ([overrides] if overrides else []),
            remappings=[("points", LaunchConfiguration("points"))],
        ),
        Node(
            package="rviz2",
            executable="rviz2",
            name="rviz2",
            arguments=["-d", os.path.join(share, "config", "hregnet.rviz")],
            parameters=[sim_time] if sim_time else [],
            condition=IfCondition(LaunchConfiguration("rviz")),
        ),
    ]


def generate_launch_description():
    share = get_package_share_directory("hregnet_ros")
    arguments = [DeclareLaunchArgument(name, default_value=default, description=description)
                 for name, default, description in launch_arguments(share)]
    return LaunchDescription([*arguments, OpaqueFunction(function=nodes)])
