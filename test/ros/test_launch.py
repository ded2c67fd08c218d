"""launch/registration.launch.py, read without the launch package (not installable from PyPI):
its arguments, and that the node parameters among them keep NodeConfig's defaults; the RViz
and Foxglove views name the node's topics."""
from __future__ import annotations

import ast
import json
import os
from pathlib import Path

import yaml

from hregnet_ros.node.config import NodeConfig

REPO = Path(__file__).resolve().parents[2]
LAUNCH = REPO / "launch" / "registration.launch.py"
VIEW_TOPICS = ("/registration_node/keypoints", "/registration_node/registered_scan", "/odom")


def launch_arguments() -> dict[str, str]:
    """Name -> default of the launch file's arguments, by running its ``launch_arguments``
    alone (the rest needs the launch package)."""
    tree = ast.parse(LAUNCH.read_text())
    wanted = [node for node in tree.body
              if isinstance(node, ast.FunctionDef) and node.name == "launch_arguments"]
    namespace = {"os": os}
    exec(compile(ast.Module(body=wanted, type_ignores=[]), str(LAUNCH), "exec"), namespace)
    return {name: default for name, default, _ in namespace["launch_arguments"]("/share")}


def _module_constant(name: str):
    tree = ast.parse(LAUNCH.read_text())
    (value,) = [node.value for node in tree.body if isinstance(node, ast.Assign)
                and any(getattr(t, "id", None) == name for t in node.targets)]
    return ast.literal_eval(value)


def test_launch_file_declares_the_arguments_a_robot_needs():
    arguments = launch_arguments()
    assert set(arguments) == {"namespace", "points", "params_file", "odom_frame", "base_frame",
                              "publish_tf", "invert_tf", "use_sim_time", "rviz"}
    assert arguments["rviz"] == "false" and arguments["use_sim_time"] == "false"
    assert arguments["params_file"] == "/share/config/registration_node.yaml"


def test_launch_defaults_of_node_parameters_are_node_config_s():
    arguments, defaults = launch_arguments(), NodeConfig()
    passed = _module_constant("BOOL_PARAMETERS") + _module_constant("STRING_PARAMETERS")
    for name in passed:
        if name == "use_sim_time":  # rclpy's own parameter
            continue
        default = getattr(defaults, name)
        assert arguments[name] == (str(default).lower() if isinstance(default, bool)
                                   else default), name


def test_rviz_and_foxglove_views_show_the_node_s_topics():
    displays = yaml.safe_load((REPO / "config" / "hregnet.rviz").read_text())[
        "Visualization Manager"]["Displays"]
    rviz = {d["Topic"]["Value"]: d for d in displays if "Topic" in d}
    layout = json.loads((REPO / "config" / "foxglove_layout.json").read_text())
    shown = set(layout["configById"]["3D!hregnet"]["topics"])
    for topic in VIEW_TOPICS:
        assert topic in rviz and topic in shown, topic
    assert rviz[VIEW_TOPICS[0]]["Channel Name"] == "sigma"  # keypoints coloured by sigma
    assert layout["configById"]["3D!hregnet"]["topics"][VIEW_TOPICS[0]]["colorField"] == "sigma"
