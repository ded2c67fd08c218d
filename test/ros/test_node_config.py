"""registration_node's parameters: one source of truth (NodeConfig and its YAML mirror),
ranges and read-only descriptors, a run-time change applied or refused with its reason."""
from __future__ import annotations

import math
from dataclasses import fields, replace
from pathlib import Path

import pytest
import yaml
from conftest import require_modules

from hregnet_core.odometry import PlausibilityLimits
from hregnet_ros.node.config import NodeConfig, registrar_config

REPO = Path(__file__).resolve().parents[2]
YAML = REPO / "config" / "registration_node.yaml"


def test_yaml_is_written_from_the_config_dataclass():
    from hregnet_ros.node.config import render_yaml

    assert YAML.read_text() == render_yaml(), (
        "config/registration_node.yaml is stale: python -c 'from hregnet_ros.node.config import "
        "render_yaml; print(render_yaml(), end=\"\")' > config/registration_node.yaml")


def test_registrar_parameters_are_the_core_s_own():
    from hregnet_core.config import RegistrarConfig
    from hregnet_ros.node.config import registrar_config

    assert registrar_config(NodeConfig()) == RegistrarConfig()  # the same defaults, once
    # REP 103: the node takes the retry's turns in radians, the core in degrees
    turns = registrar_config(NodeConfig(retry_turns=[math.pi / 2, -math.pi / 4])).retry_turns_deg
    assert turns == pytest.approx([90.0, -45.0])


def test_yaml_mirrors_the_config_dataclass():
    document = yaml.safe_load(YAML.read_text())
    assert list(document) == ["/**"]  # matches the node under any name and namespace
    params = document["/**"]["ros__parameters"]
    defaults = NodeConfig()
    assert list(params) == [f.name for f in fields(NodeConfig)]
    for name, value in params.items():
        default = getattr(defaults, name)
        assert value == default and type(value) is type(default), name
        if isinstance(default, list):
            assert all(type(v) is float for v in value), f"{name}: write floats (0.0, not 0)"
    comments = " ".join(line.strip().lstrip("# ") for line in YAML.read_text().splitlines())
    for f in fields(NodeConfig):
        assert " ".join(f.metadata["description"].split()) in comments, f.name


def test_plausibility_defaults_are_the_odometry_s_own():
    limits, config = PlausibilityLimits(), NodeConfig()
    assert (config.max_speed, config.max_yaw_rate, config.min_confidence,
            config.min_observability) == (limits.max_speed_mps, limits.max_yaw_rate_radps,
                                          limits.min_confidence, limits.min_observability)


def test_config_rejects_impossible_values_with_one_line():
    for bad in (dict(frame_gap=0), dict(device="tpu"), dict(base_to_lidar=[0.0] * 5),
                dict(min_range=10.0, max_range=5.0), dict(qos="fast"), dict(loop_reset_s=-1.0),
                dict(retry_turns=[math.inf]), dict(retry_along_m=[math.nan]),
                dict(retry_budget_ms=-5.0),
                dict(retry_budget_ms=math.nan)):
        with pytest.raises(ValueError) as exc:
            NodeConfig(**bad).validate()
        assert "\n" not in str(exc.value) and next(iter(bad)) in str(exc.value)


require_modules("ros", "rclpy")
from test_node import BASE_TO_LIDAR, in_process_node, rclpy_context, truth_cloud, truth_registrar  # noqa: E402  (needs rclpy)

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

    service = client.node.create_client(SetParameters,
                                        f"{node.get_fully_qualified_name()}/set_parameters")
    assert service.wait_for_service(timeout_sec=10.0)
    request = SetParameters.Request(parameters=[
        Parameter(name, value=value).to_parameter_msg() for name, value in values.items()])
    future = service.call_async(request)
    client.wait(future.done, 10.0, "the set_parameters response")
    client.node.destroy_client(service)
    return future.result().results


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
