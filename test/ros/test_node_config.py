"""registration_node's parameters: one source of truth (NodeConfig and its YAML mirror),
ranges and read-only descriptors, a run-time change applied or refused with its reason."""
from __future__ import annotations

import math
from dataclasses import fields, replace
from pathlib import Path

import pytest
import yaml
from conftest import require_modules

from hregnet_core.config import NetworkAlone
from hregnet_core.odometry import PlausibilityLimits
from hregnet_ros.node.config import (
    HUGE,
    REGISTRAR_PARAMETERS,
    NodeConfig,
    node_parameters,
    registrar_config,
    with_values,
)

REPO = Path(__file__).resolve().parents[2]
YAML = REPO / "config" / "registration_node.yaml"


def test_yaml_is_written_from_the_config_dataclass():
    from hregnet_ros.node.config import render_yaml

    assert YAML.read_text() == render_yaml(), (
        "config/registration_node.yaml is stale: python -c 'from hregnet_ros.node.config import "
        "render_yaml; print(render_yaml(), end=\"\")' > config/registration_node.yaml")


def test_registrar_parameters_are_the_core_s_own_fields():
    """Each registrar parameter is RegistrarConfig's field of the same name: its default,
    its help, its range; the registrar's config is built from them by name."""
    from hregnet_core.config import RegistrarConfig

    assert registrar_config(NodeConfig()) == RegistrarConfig()  # the same defaults, once
    core = {f.name: f for f in fields(RegistrarConfig)}
    mine = {f.name: f for f in fields(NodeConfig)}
    for name in REGISTRAR_PARAMETERS:
        assert mine[name].type == core[name].type, name
        assert mine[name].metadata["description"] == core[name].metadata["help"], name
        assert not mine[name].metadata["runtime"], name
    ranges = {p.name: p.range for p in node_parameters()}
    assert ranges["voxel_size"] == core["voxel_size"].metadata["range"]
    assert ranges["min_range"] == (0.0, HUGE)  # no upper bound in the core
    assert ranges["network_alone.layer1_keypoints"] == (1024, 1 << 20)
    # every value reaches the registrar's config under its own name
    changed = replace(NodeConfig(), voxel_size=0.5, precision="bfloat16_matchers",
                      retry_turns=[math.pi / 2], deskew_start=0.0,
                      network_alone=NetworkAlone(plane_m=0.0))
    core_config = registrar_config(changed)
    assert (core_config.voxel_size, core_config.precision) == (0.5, "bfloat16_matchers")
    assert (core_config.retry_turns, core_config.deskew_start) == ([math.pi / 2], 0.0)  # rad
    assert core_config.network_alone.plane_m == 0.0


def test_every_parameter_is_in_radians_metres_and_seconds():
    """REP 103: no parameter of the node, and no setting of the core, is in degrees."""
    from hregnet_core.config import RegistrarConfig

    assert not [p.name for p in node_parameters() if "deg" in p.name]
    assert not [f.name for f in fields(RegistrarConfig) if "deg" in f.name]
    assert NodeConfig().deskew_start == math.pi


def test_yaml_mirrors_the_config_dataclass():
    document = yaml.safe_load(YAML.read_text())
    assert list(document) == ["/**"]  # matches the node under any name and namespace
    params = document["/**"]["ros__parameters"]
    # a group of parameters is nested (ROS 2 reads it as group.member)
    flat = {f"{name}.{member}" if isinstance(value, dict) else name: inner
            for name, value in params.items()
            for member, inner in (value.items() if isinstance(value, dict) else [(None, value)])}
    parameters = node_parameters()
    assert list(flat) == [p.name for p in parameters]
    assert list(params["network_alone"]) == [f.name for f in fields(NetworkAlone)]
    for parameter in parameters:
        value, default = flat[parameter.name], parameter.default
        assert value == default and type(value) is type(default), parameter.name
        if isinstance(default, list):
            assert all(type(v) is float for v in value), f"{parameter.name}: write floats"
    comments = " ".join(line.strip().lstrip("# ") for line in YAML.read_text().splitlines())
    for parameter in parameters:
        assert " ".join(parameter.description.split()) in comments, parameter.name


def test_the_network_alone_group_says_it_is_used_only_with_refinement_none():
    text = YAML.read_text()
    group = text[text.index("network_alone:") - 200:text.index("network_alone:")]
    assert "used only with refinement none" in " ".join(
        line.strip().lstrip("# ") for line in group.splitlines())


def test_plausibility_defaults_are_the_odometry_s_own():
    limits, config = PlausibilityLimits(), NodeConfig()
    assert (config.max_speed, config.max_yaw_rate, config.min_confidence,
            config.min_observability) == (limits.max_speed_mps, limits.max_yaw_rate_radps,
                                          limits.min_confidence, limits.min_observability)


def test_config_rejects_impossible_values_with_one_line():
    """The node's own parameters by its checks, the registrar's by RegistrarConfig's: either
    way one line naming the parameter."""
    for bad in (dict(frame_gap=0), dict(device="tpu"), dict(base_to_lidar=[0.0] * 5),
                dict(min_range=10.0, max_range=5.0), dict(qos="fast"), dict(loop_reset_s=-1.0),
                dict(retry_turns=[math.inf]), dict(retry_along_m=[math.nan]),
                dict(retry_budget_ms=-5.0), dict(retry_budget_ms=math.nan),
                dict(precision="half"), dict(voxel_size=-0.1), dict(deskew_start=math.nan),
                dict(network_alone=NetworkAlone(plane_m=-1.0))):
        with pytest.raises(ValueError) as exc:
            NodeConfig(**bad).validate()
        assert "\n" not in str(exc.value) and next(iter(bad)) in str(exc.value)


def test_registrar_settings_are_checked_by_the_core_alone(monkeypatch):
    from hregnet_core.config import RegistrarConfig

    checked = []
    monkeypatch.setattr(RegistrarConfig, "validate", lambda config: checked.append(config))
    NodeConfig(voxel_size=-1.0).validate()  # the node has no check of its own for it
    assert checked == [registrar_config(NodeConfig(voxel_size=-1.0))]


def test_a_group_member_is_set_by_its_dotted_name():
    config = with_values(NodeConfig(), {"network_alone.plane_m": 0.0, "frame_gap": 3})
    assert config.network_alone == NetworkAlone(plane_m=0.0) and config.frame_gap == 3


require_modules("ros", "rclpy")
from test_node import (  # noqa: E402  (needs rclpy)
    BASE_TO_LIDAR,
    in_process_node,
    rclpy_context,
    truth_cloud,
    truth_registrar,
)

__all__ = ["rclpy_context"]  # a fixture of these tests


def test_a_renamed_node_in_a_namespace_gets_its_parameters_from_the_yaml(rclpy_context,
                                                                         tmp_path):
    document = yaml.safe_load(YAML.read_text())
    document["/**"]["ros__parameters"].update(frame_gap=4, max_speed=12.5, loop_reset_s=7.0,
                                              base_to_lidar=BASE_TO_LIDAR)
    params_file = tmp_path / "params.yaml"
    params_file.write_text(yaml.safe_dump(document))
    with in_process_node("robot1", truth_registrar(), cli_args=[
            "--ros-args", "-r", "__node:=lidar_odometry", "--params-file", str(params_file)],
            node_name="lidar_odometry") as (node, client):
        assert node.get_fully_qualified_name() == "/robot1/lidar_odometry"
        assert node.odometry.frame_gap == 4 and node.odometry.limits.max_speed_mps == 12.5
        assert node.config.loop_reset_s == 7.0
        client.publish(truth_cloud(0))  # and it runs under that name
        assert client.status_values()["frame_gap"] == "4"


def _set(node, client, **values):
    """Set parameters through the node's parameter service, as `ros2 param set` does."""
    from rcl_interfaces.srv import SetParameters
    from rclpy.parameter import Parameter

    request = SetParameters.Request(parameters=[
        Parameter(name, value=value).to_parameter_msg() for name, value in values.items()])
    return client.call(SetParameters, f"{node.get_fully_qualified_name()}/set_parameters",
                       request).results


def test_read_only_parameters_refuse_a_change_and_keep_their_value(rclpy_context):
    with in_process_node("read_only", truth_registrar(), frame_gap=2) as (node, client):
        for name, value in (("frame_gap", 5), ("voxel_size", 0.5), ("qos", "reliable"),
                            ("base_to_lidar", [1.0, 0.0, 0.0, 0.0, 0.0, 0.0])):
            (result,) = _set(node, client, **{name: value})
            assert not result.successful and "read-only" in result.reason, name
        assert node.get_parameter("frame_gap").value == 2 and node.odometry.frame_gap == 2
        assert node.describe_parameter("frame_gap").read_only


def test_run_time_parameters_are_applied_or_refused_with_the_reason(rclpy_context):
    with in_process_node("runtime", truth_registrar(),
                         base_to_lidar=BASE_TO_LIDAR) as (node, client):
        assert all(r.successful for r in _set(node, client, max_speed=20.0, stale_input_s=9.0))
        assert node.odometry.limits.max_speed_mps == 20.0 and node.status.stale_input_s == 9.0
        client.publish(truth_cloud(0))
        assert client.status_values()["max_speed_mps"] == "20.0"  # the odometry's own value
        (result,) = _set(node, client, max_speed=-1.0)  # outside the declared range
        assert not result.successful and node.odometry.limits.max_speed_mps == 20.0
        (result,) = _set(node, client, max_speed=0.0)  # in range, but impossible
        assert not result.successful and "max_speed" in result.reason
        assert node.describe_parameter("max_speed").floating_point_range[0].from_value == 0.0


def test_deskew_off_on_the_command_line_is_the_word_off_and_reaches_the_registrar(
        rclpy_context):
    """ROS reads ``-p deskew:=off`` (and an unquoted YAML ``off``) as false: it is ``off``,
    and the registrar deskews with it."""
    with in_process_node("deskew_off", truth_registrar(), cli_args=[
            "--ros-args", "-p", "deskew:=off"]) as (node, _):
        assert node.config.deskew == "off"
    assert registrar_config(replace(NodeConfig(), deskew="time")).deskew == "time"


def test_a_network_alone_parameter_is_declared_in_its_group_and_reaches_the_registrar(
        rclpy_context):
    with in_process_node("grouped", truth_registrar(), cli_args=[
            "--ros-args", "-p", "network_alone.plane_m:=0.0",
            "-p", "network_alone.layer1_keypoints:=1024"]) as (node, _):
        assert node.config.network_alone == NetworkAlone(plane_m=0.0, layer1_keypoints=1024)
        assert registrar_config(node.config).network_alone == node.config.network_alone
        descriptor = node.describe_parameter("network_alone.layer1_keypoints")
        assert descriptor.read_only and descriptor.integer_range[0].from_value == 1024
