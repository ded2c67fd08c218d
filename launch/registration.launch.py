"""ros2 launch hregnet_ros registration.launch.py [points:=/velodyne_points] [use_sim_time:=true]

Starts registration_node with config/registration_node.yaml (or params_file:=...).
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue


def generate_launch_description():
    default_params = os.path.join(get_package_share_directory("hregnet_ros"), "config",
                                  "registration_node.yaml")
    return LaunchDescription([
        DeclareLaunchArgument("params_file", default_value=default_params,
                              description="Parameter file of registration_node"),
        DeclareLaunchArgument("points", default_value="points",
                              description="The sensor_msgs/PointCloud2 topic to register"),
        DeclareLaunchArgument("use_sim_time", default_value="false",
                              description="Use /clock (bag playback with --clock)"),
        Node(
            package="hregnet_ros",
            executable="registration_node",
            name="registration_node",
            output="screen",
            parameters=[LaunchConfiguration("params_file"),
                        {"use_sim_time": ParameterValue(LaunchConfiguration("use_sim_time"),
                                                        value_type=bool)}],
            remappings=[("points", LaunchConfiguration("points"))],
        ),
    ])
