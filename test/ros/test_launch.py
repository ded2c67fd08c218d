"""launch/registration.launch.py: its arguments, which node parameters a launch passes over the
parameter file, and the RViz and Foxglove views of the node's topics.

``launch`` and ``launch_ros`` are not installable from PyPI, so the launch file runs against a
stand-in of the names it imports: each action, condition and substitution only records its
arguments, and ``launch`` below does what ``ros2 launch`` does with them (argument defaults,
then the command line; the OpaqueFunction called with those). The node's parameters are then
handed to a real in-process RegistrationNode as launch_ros hands them over: ``--params-file``
per entry, in order, a dict written to a file of its own under ``/**``. So rcl itself decides
which value wins.
"""
from __future__ import annotations

import importlib.util
import json
import sys
import types
from pathlib import Path
from unittest import mock

import pytest
import yaml
from conftest import require_modules

require_modules("ros", "rclpy")
from test_node import in_process_node, rclpy_context, truth_registrar  # noqa: E402

__all__ = ["rclpy_context"]  # a fixture of these tests

REPO = Path(__file__).resolve().parents[2]
LAUNCH = REPO / "launch" / "registration.launch.py"
YAML = REPO / "config" / "registration_node.yaml"
SHARE = "/share"
VIEW_TOPICS = ("/registration_node/keypoints", "/registration_node/registered_scan", "/odom")
NODE_ARGUMENTS = ("use_sim_time", "odom_frame", "base_frame", "publish_tf", "invert_tf",
                  "autostart")
STAND_INS = {"launch": ["LaunchDescription"],
             "launch.actions": ["DeclareLaunchArgument", "OpaqueFunction"],
             "launch.conditions": ["IfCondition"],
             "launch.substitutions": ["LaunchConfiguration"],
             "launch_ros": [], "launch_ros.actions": ["Node"],
             "ament_index_python": [], "ament_index_python.packages": []}


class Recorded:
    """An action, condition or substitution of the stand-in: its arguments, kept."""

    def __init__(self, *args, **kwargs):
        self.args, self.kwargs = args, kwargs


def _stand_in_modules() -> dict[str, types.ModuleType]:
    modules = {}
    for name, classes in STAND_INS.items():
        modules[name] = types.ModuleType(name)
        for cls in classes:
            setattr(modules[name], cls, type(cls, (Recorded,), {}))
    modules["ament_index_python.packages"].get_package_share_directory = lambda package: SHARE
    return modules


def launch_file() -> types.ModuleType:
    """The launch file as a module, importing the stand-in."""
    with mock.patch.dict(sys.modules, _stand_in_modules()):
        spec = importlib.util.spec_from_file_location("registration_launch", LAUNCH)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    return module


def launch(**given: str) -> tuple[dict, dict[str, str]]:
    """``ros2 launch hregnet_ros registration.launch.py NAME:=VALUE ...`` with ``given``:
    -> (executable -> its Node's arguments, the launch configurations)."""
    entities = launch_file().generate_launch_description().args[0]
    declared = {e.args[0]: e.kwargs["default_value"] for e in entities
                if type(e).__name__ == "DeclareLaunchArgument"}
    assert set(given) <= set(declared), set(given) - set(declared)
    context = types.SimpleNamespace(launch_configurations={**declared, **given})
    (opaque,) = [e for e in entities if type(e).__name__ == "OpaqueFunction"]
    nodes = opaque.kwargs["function"](context)
    return ({n.kwargs["executable"]: n.kwargs for n in nodes}, context.launch_configurations)


def _resolved(value, configurations: dict[str, str]):
    return configurations[value.args[0]] if type(value).__name__ == "LaunchConfiguration" \
        else value


def params_file_arguments(node: dict, configurations: dict[str, str], folder: Path) -> list[str]:
    """``--params-file`` per entry of the Node's ``parameters``, as launch_ros passes them."""
    arguments = []
    for i, entry in enumerate(node["parameters"]):
        entry = _resolved(entry, configurations)
        if isinstance(entry, dict):
            path = folder / f"launch_params_{i}.yaml"
            path.write_text(yaml.safe_dump({"/**": {"ros__parameters": entry}}))
            entry = str(path)
        arguments += ["--params-file", entry]
    return arguments


def launched_node(namespace: str, params_file: Path, folder: Path, **given: str):
    """The registration_node that the launch with ``given`` starts, in this process."""
    nodes, configurations = launch(params_file=str(params_file), **given)
    arguments = params_file_arguments(nodes["registration_node"], configurations, folder)
    return in_process_node(namespace, truth_registrar(), cli_args=["--ros-args", *arguments])


def user_yaml(folder: Path, **values) -> Path:
    """The shipped parameter file with ``values`` changed, as a user keeps one."""
    document = yaml.safe_load(YAML.read_text())
    document["/**"]["ros__parameters"].update(values)
    path = folder / "robot.yaml"
    path.write_text(yaml.safe_dump(document))
    return path


def test_launch_file_declares_the_arguments_a_robot_needs():
    arguments = {name: default for name, default, _ in launch_file().launch_arguments(SHARE)}
    assert set(arguments) == {"namespace", "points", "params_file", "rviz", *NODE_ARGUMENTS}
    assert arguments["rviz"] == "false"
    assert arguments["params_file"] == "/share/config/registration_node.yaml"


def test_node_parameters_left_out_of_the_command_line_are_the_parameter_file_s():
    nodes, configurations = launch()
    assert all(configurations[name] == "" for name in NODE_ARGUMENTS)
    node = nodes["registration_node"]
    assert [_resolved(p, configurations) for p in node["parameters"]] == [
        "/share/config/registration_node.yaml"]  # nothing passed over the file
    assert nodes["rviz2"]["parameters"] == []


def test_node_parameters_given_on_the_command_line_are_passed_typed():
    nodes, _ = launch(publish_tf="false", invert_tf="True", use_sim_time="1",
                      base_frame="base_footprint")
    assert nodes["registration_node"]["parameters"][1] == {
        "publish_tf": False, "invert_tf": True, "use_sim_time": True,
        "base_frame": "base_footprint"}
    assert nodes["rviz2"]["parameters"] == [{"use_sim_time": True}]  # RViz on /clock as well


def test_autostart_false_given_on_the_command_line_leaves_the_node_to_a_lifecycle_manager(
        rclpy_context, tmp_path):
    from hregnet_ros.node.registration_node import RegistrationNode

    nodes, configurations = launch(params_file=str(YAML), autostart="false")
    assert nodes["registration_node"]["parameters"][1] == {"autostart": False}
    arguments = params_file_arguments(nodes["registration_node"], configurations, tmp_path)
    node = RegistrationNode(registrar=truth_registrar(), namespace="launch_managed",
                            cli_args=["--ros-args", *arguments])
    try:  # the file says true, the launch false: the node waits, not subscribed
        assert node.get_parameter("autostart").value is False and node.subscription is None
    finally:
        node.destroy_node()


def test_a_boolean_argument_that_is_not_true_or_false_is_refused_by_name():
    with pytest.raises(ValueError, match=r"publish_tf:=maybe is neither true nor false"):
        launch(publish_tf="maybe")


def test_publish_tf_false_in_the_parameter_file_holds_when_the_launch_leaves_it_out(
        rclpy_context, tmp_path):
    params_file = user_yaml(tmp_path, publish_tf=False, odom_frame="odom_robot")
    with launched_node("launch_file_value", params_file, tmp_path) as (node, _):
        assert node.get_parameter("publish_tf").value is False and node.tf_pub is None
        assert node.config.odom_frame == "odom_robot"


def test_publish_tf_given_on_the_command_line_overrides_the_parameter_file(rclpy_context,
                                                                           tmp_path):
    params_file = user_yaml(tmp_path, publish_tf=False, odom_frame="odom_robot")
    with launched_node("launch_override", params_file, tmp_path,
                       publish_tf="true") as (node, _):
        assert node.get_parameter("publish_tf").value is True and node.tf_pub is not None
        assert node.config.odom_frame == "odom_robot"  # what was not given stays the file's


def test_rviz_starts_only_with_rviz_true_and_opens_the_project_s_view():
    for given, starts in (({}, "false"), ({"rviz": "true"}, "true")):
        nodes, configurations = launch(**given)
        assert _resolved(nodes["rviz2"]["condition"].args[0], configurations) == starts
    assert nodes["rviz2"]["arguments"] == ["-d", "/share/config/hregnet.rviz"]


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
