"""registration_node over real DDS: the installed executable as a subprocess, plus the node's
pose arithmetic in-process with a registrar that knows the truth."""
from __future__ import annotations

import subprocess
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import require_modules

from hregnet_ros.node.config import pose_matrix

require_modules("ros", "rclpy")
from hregnet_ros.bags.messages import odometry_pose  # noqa: E402  (needs rclpy)
from hregnet_ros.harness.client import NodeClient, stamp_s, start_node, to_time  # noqa: E402  (needs rclpy)
from hregnet_ros.harness.process import find_node_executable  # noqa: E402
from hregnet_ros.node.pointcloud2 import xyz_to_cloud  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
YAML = REPO / "config" / "registration_node.yaml"
DT_S = 0.1
START_S = 1000  # stamps of the test drives start here

# what the shared node gets from its parameter file (non-defaults, checked in the output)
NODE_PARAMS = dict(frame_gap=3, num_points=1024, odom_frame="odom_test", base_frame="base_test",
                   initial_pose=[5.0, -2.0, 0.5, 0.0, 0.0, 0.3], position_covariance=0.04,
                   qos="reliable", use_sim_time=True, device="cpu", precision="float32",
                   voxel_size=0.25, min_range=0.5, max_range=90.0, max_speed=45.0,
                   max_yaw_rate=2.5, min_confidence=0.0001, loop_reset_s=5.0,
                   min_fitness=0.3, max_disagreement_m=0.4, max_disagreement_rad=0.03,
                   min_observability=0.0)  # the synthetic street is degenerate along x by design


# --- helpers ------------------------------------------------------------------------
def world_points(seed: int = 0) -> np.ndarray:
    """A street: ground, two building walls with windows, poles. [N, 3] in the odom frame."""
    rng = np.random.default_rng(seed)
    ground = np.c_[rng.uniform(-40, 90, (30000, 2)) * [1, 0.25], np.zeros(30000)]
    walls = []
    for y in (-9.0, 9.0):
        x, z = rng.uniform(-40, 90, 9000), rng.uniform(0, 6, 9000)
        keep = ~((np.sin(x) > 0.6) & (z > 2) & (z < 4))
        walls.append(np.c_[x[keep], np.full(keep.sum(), y), z[keep]])
    poles = [np.c_[px + rng.normal(0, .1, 300), np.full(300, py), rng.uniform(0, 5, 300)]
             for px, py in zip(rng.uniform(-40, 90, 30), rng.choice([-6.0, 6.0], 30))]
    return np.concatenate([ground, *walls, *poles]).astype(np.float32)


def true_pose(k: int) -> np.ndarray:
    """Base pose of scan k: 8 m/s, curving gently."""
    return pose_matrix([0.8 * k, 0.01 * k * k, 0.0, 0.0, 0.0, 0.02 * k])


def scan_points(world: np.ndarray, sensor_pose: np.ndarray) -> np.ndarray:
    """World points seen from ``sensor_pose`` [4, 4], within 60 m -> [N, 3] sensor frame."""
    local = (world - sensor_pose[:3, 3]) @ sensor_pose[:3, :3]
    return local[np.linalg.norm(local, axis=1) < 60.0]


@pytest.fixture(scope="module")
def rclpy_context():
    import rclpy

    rclpy.init()
    yield
    rclpy.try_shutdown()


def tf_message(client, tf2_msgs, edges):
    """A TFMessage of ``edges`` ((parent, child, x y z roll pitch yaw) each: the child's pose
    in the parent), stamped now."""
    from hregnet_ros.node.messages import transform_message

    stamp = client.node.get_clock().now().to_msg()
    return tf2_msgs.TFMessage(transforms=[
        transform_message(pose_matrix(mount), stamp, parent, child)
        for parent, child, mount in edges])


def publish_transforms(client, tf2_msgs, edges, topic: str = "/tf_static"):
    """Publish ``edges`` (see tf_message) on ``topic`` (/tf_static: latched, as a static
    broadcaster does; /tf: volatile, only to those already matched) -> the publisher (a
    latched message lives as long as it does)."""
    from hregnet_ros.node.static_tf import tf_qos, tf_static_qos

    qos = tf_static_qos() if topic == "/tf_static" else tf_qos()
    publisher = client.node.create_publisher(tf2_msgs.TFMessage, topic, qos)
    publisher.publish(tf_message(client, tf2_msgs, edges))
    return publisher


def publish_static_mount(client, tf2_msgs, parent: str, child: str, mount):
    """Latch ``child``'s pose in ``parent`` on /tf_static -> the publisher."""
    return publish_transforms(client, tf2_msgs, [(parent, child, mount)])


def first_odometry(client, cloud_at, tries: int = 30) -> None:
    """Publish ``cloud_at(t_s)``, a second later each time, until one has its odometry: the
    node has its mount then (a cloud that came before the mount was skipped)."""
    for t_s in range(START_S - 900, START_S - 900 + tries):
        try:
            client.publish(cloud_at(float(t_s)), wait_for_odom_s=5.0)
            return
        except TimeoutError:
            continue
    raise TimeoutError(f"no odometry for any of {tries} clouds")


@pytest.fixture(scope="module")
def node(rclpy_context, fixture_checkpoint, tmp_path_factory):
    """One registration_node subprocess shared by the DDS tests, configured from YAML; its
    LiDAR (velodyne) sits at base_test's origin, as /tf_static says."""
    require_modules("tf2_msgs", "tf2_msgs")
    import tf2_msgs.msg

    config = yaml.safe_load(YAML.read_text())
    config["/**"]["ros__parameters"].update(NODE_PARAMS, weights=str(fixture_checkpoint))
    params_file = tmp_path_factory.mktemp("node") / "params.yaml"
    params_file.write_text(yaml.safe_dump(config))
    log = (params_file.parent / "node.log").open("w+")
    proc = start_node(["--params-file", str(params_file)], log)
    client = NodeClient()
    publish_static_mount(client, tf2_msgs.msg, NODE_PARAMS["base_frame"], "velodyne", [0.0] * 6)
    try:
        client.wait(lambda: "ready:" in Path(log.name).read_text(), 60.0, "the start-up line")
        client.wait_for_node()
        client.world = world_points()
        first_odometry(client, lambda t_s: drive_cloud(client, 0, t_s))
        client.log_path = Path(log.name)
        client.proc = proc
        yield client
    finally:
        client.close()  # and the latch with the client's node
        proc.terminate()
        proc.wait(timeout=20)
        log.close()


def drive_cloud(client, k: int, t_s: float | None = None, frame_id: str = "velodyne"):
    points = scan_points(client.world, true_pose(k))
    return xyz_to_cloud(points, frame_id=frame_id, stamp=to_time(START_S + k * DT_S
                                                                if t_s is None else t_s))


def reset(client, service_name: str = "/registration_node/reset"):
    from std_srvs.srv import Trigger

    return client.call(Trigger, service_name, Trigger.Request())


# --- the shared node ------------------------------------------------------------------
def test_node_publishes_odometry_and_transform_for_each_scan(node):
    assert reset(node).success
    first = len(node.odom)
    clouds = [drive_cloud(node, k) for k in range(5)]
    for cloud in clouds:
        node.publish(cloud)
    node.wait(lambda: len(node.transforms) >= len(node.odom), 5.0, "the transforms")
    odom = node.odom[first:]
    assert [stamp_s(m) for m in odom] == [stamp_s(c) for c in clouds]
    assert {(m.header.frame_id, m.child_frame_id) for m in odom} == {("odom_test", "base_test")}
    np.testing.assert_allclose(odometry_pose(odom[0]), pose_matrix(NODE_PARAMS["initial_pose"]),
                               atol=1e-6)
    by_stamp = {stamp_s(t): t for t in node.transforms}
    for m in odom:
        assert np.isfinite(odometry_pose(m)).all() and np.isfinite(m.twist.covariance).all()
        t = by_stamp[stamp_s(m)]
        assert (t.header.frame_id, t.child_frame_id) == ("odom_test", "base_test")
        assert (t.transform.translation.x, t.transform.translation.y) == (
            m.pose.pose.position.x, m.pose.pose.position.y)
        assert t.transform.rotation == m.pose.pose.orientation
        # from the YAML file (turned into the odom axes: equal up to rounding, or more)
        assert m.pose.covariance[0] >= NODE_PARAMS["position_covariance"] - 1e-12


def _malformed_clouds(client, k: int):
    """(name, cloud) of every kind of bad input, arriving after good scan ``k``."""
    from sensor_msgs.msg import PointField

    t_s = START_S + (k + 0.5) * DT_S
    no_x = drive_cloud(client, k, t_s)
    no_x.fields = [f for f in no_x.fields if f.name != "x"]
    empty = xyz_to_cloud(np.zeros((0, 3)), frame_id="velodyne", stamp=to_time(t_s))
    few = xyz_to_cloud(np.random.default_rng(1).uniform(-10, 10, (40, 3)), frame_id="velodyne",
                       stamp=to_time(t_s))
    short = drive_cloud(client, k, t_s)
    short.data = bytes(short.data)[: len(short.data) // 2]
    nan = xyz_to_cloud(np.full((5000, 3), np.nan), frame_id="velodyne", stamp=to_time(t_s))
    outside = drive_cloud(client, k, t_s)
    outside.fields = [PointField(name=f.name, offset=f.offset + 9, datatype=f.datatype, count=1)
                      for f in outside.fields]
    return [("no x field", no_x), ("empty", empty), ("too few points", few),
            ("short buffer", short), ("only NaN", nan), ("field outside point", outside),
            ("changed frame_id", drive_cloud(client, k, t_s, frame_id="another_lidar")),
            ("repeated stamp", drive_cloud(client, k))]


def test_node_survives_every_malformed_cloud_and_processes_the_next_good_one(node):
    assert reset(node).success
    node.publish(drive_cloud(node, 0))
    before = node.status_values()
    bad_clouds = _malformed_clouds(node, 0)
    for k, ((name, _), phrase) in enumerate(zip(bad_clouds, MALFORMED_LOG_PHRASES)):
        _, bad = _malformed_clouds(node, k)[k]
        node.publish(bad, wait_for_odom_s=None)
        # the worker has taken it once it says why it skipped it: a cloud still waiting
        # when the next arrives would be dropped instead
        node.wait(lambda phrase=phrase: phrase in node.log_path.read_text(), 30.0,
                  f"the {name} warning")
        node.publish(drive_cloud(node, k + 1))  # processed despite the bad cloud before it
        assert node.proc.poll() is None, f"node died after a cloud with {name}"
    after = node.status_values()
    assert int(after["bad_clouds"]) - int(before["bad_clouds"]) == len(bad_clouds) - 1
    assert int(after["duplicates"]) - int(before["duplicates"]) == 1
    assert int(after["resets"]) == int(before["resets"])  # none of these reset the state
    assert int(after["dropped"]) == int(before["dropped"])
    assert all(np.isfinite(odometry_pose(m)).all() for m in node.odom)


MALFORMED_LOG_PHRASES = ("no 'x' field", "is empty", "too few points", "fewer than row_step",
                         "no finite point", "outside point_step", "another_lidar",
                         "duplicate stamp")


def test_stamp_going_back_more_than_loop_reset_s_resets_the_state_as_when_a_bag_loops(node):
    node.publish(drive_cloud(node, 50))
    resets = int(node.status_values()["resets"])
    node.publish(drive_cloud(node, 3, t_s=START_S - 100.0))  # earlier stamp: processed anew
    np.testing.assert_allclose(odometry_pose(node.odom[-1]),
                               pose_matrix(NODE_PARAMS["initial_pose"]), atol=1e-6)
    assert node.odom[-1].twist.covariance[0] > 1e5  # no velocity known after a restart
    assert int(node.status_values()["resets"]) == resets + 1
    assert "as when a bag loops or a clock is set back: state reset" in node.log_path.read_text()


def test_reset_service_starts_again_at_the_initial_pose(node):
    for k in (60, 61):
        node.publish(drive_cloud(node, k))
    assert node.odom[-1].twist.covariance[0] < 1e5
    response = reset(node)
    assert response.success and response.message
    node.publish(drive_cloud(node, 62))
    np.testing.assert_allclose(odometry_pose(node.odom[-1]),
                               pose_matrix(NODE_PARAMS["initial_pose"]), atol=1e-6)
    assert node.odom[-1].twist.covariance[0] > 1e5


def test_diagnostics_report_device_weights_latency_and_counts(node):
    node.status_values()
    status = node.diagnostics[-1].status[0]
    values = {kv.key: kv.value for kv in status.values}
    assert status.name == "/registration_node: odometry"
    assert status.hardware_id == "velodyne"  # the LiDAR frame: no hardware_id parameter given
    assert values["device"] == "cpu"  # pinned by device:=cpu
    assert "parity_kitti_checkpoint.pth" in values["weights"]
    assert float(values["latency_ms_mean"]) > 0 and float(values["registration_ms_max"]) > 0
    assert int(values["processed"]) > 0 and int(values["errors"]) == 0


def test_parameters_reach_the_registrar_and_the_odometry(node):
    """Read back from what the Registrar and FrameGapOdometry report, not from the node."""
    values = node.status_values()
    p = NODE_PARAMS
    assert {name: values[name] for name in ("num_points", "frame_gap", "matcher_precision",
                                            "feature_precision")} == dict(
        num_points=str(p["num_points"]), frame_gap=str(p["frame_gap"]),
        matcher_precision=p["precision"], feature_precision=p["precision"])
    for reported, parameter in (("voxel_size", "voxel_size"), ("min_range", "min_range"),
                                ("max_range", "max_range"), ("max_speed_mps", "max_speed"),
                                ("max_yaw_rate_radps", "max_yaw_rate"),
                                ("min_confidence", "min_confidence"),
                                ("min_observability", "min_observability"),
                                ("min_fitness", "min_fitness"),
                                ("max_disagreement_m", "max_disagreement_m"),
                                ("max_disagreement_rad", "max_disagreement_rad")):
        assert float(values[reported]) == p[parameter], parameter
    assert values["refinement"] == "gicp"  # the default: refined, verified odometry


def test_use_sim_time_makes_the_node_follow_the_clock_topic(node):
    from rosgraph_msgs.msg import Clock

    clock_pub = node.node.create_publisher(Clock, "/clock", 10)
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline:
        clock_pub.publish(Clock(clock=to_time(123456.5)))
        if node.diagnostics and node.diagnostics[-1].header.stamp.sec == 123456:
            break
        time.sleep(0.1)
    node.node.destroy_publisher(clock_pub)
    assert node.diagnostics[-1].header.stamp.sec == 123456  # stamped in simulated time


# --- start-up failures: one clear line, non-zero exit -----------------------------------
def _run_node(args, env, timeout_s=60):
    return subprocess.run([find_node_executable(), "--ros-args", *args], env=env,
                          capture_output=True, text=True, timeout=timeout_s)


def _startup_error(**params) -> str:
    """The StartupError of a node constructed in this process with ``params``: what main()
    prints as its one line before it exits 2 (checked once, over a real process, below)."""
    from rclpy.parameter import Parameter

    from hregnet_ros.node.registration_node import RegistrationNode, StartupError

    with pytest.raises(StartupError) as caught:
        RegistrationNode(parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])
    message = str(caught.value)
    assert "\n" not in message and "Traceback" not in message
    return message


def test_node_exits_at_start_up_naming_a_missing_weights_file(tmp_path, ros_env):
    weights = tmp_path / "weights.pth"
    result = _run_node(["-p", f"weights:={weights}"], ros_env)
    assert result.returncode == 2
    lines = [line for line in result.stderr.splitlines() if "error" in line]
    assert len(lines) == 1 and str(weights) in lines[0] and "Traceback" not in result.stderr


@pytest.mark.parametrize("content", [b"not a checkpoint", b"PK\x03\x04truncated"])
def test_node_refuses_a_bad_weights_file_naming_it(content, tmp_path, rclpy_context):
    weights = tmp_path / "weights.pth"
    weights.write_bytes(content)
    assert str(weights) in _startup_error(weights=str(weights))


def test_node_refuses_cuda_when_it_is_absent(fixture_checkpoint, rclpy_context):
    import torch

    if torch.cuda.is_available():
        pytest.skip("CUDA is available here")
    assert "CUDA is not available" in _startup_error(weights=str(fixture_checkpoint),
                                                     device="cuda")


@pytest.mark.parametrize("name, value", [("voxel_size", "fine"), ("precision", "half"),
                                         ("frame_gap", 0)])
def test_node_refuses_a_parameter_of_the_wrong_type_or_value(fixture_checkpoint, rclpy_context,
                                                             name, value):
    assert name in _startup_error(weights=str(fixture_checkpoint), **{name: value})


# --- the node's pose arithmetic, with a registrar that knows the truth -------------------
@dataclass
class _Result:
    transform: np.ndarray
    confidence: float


class TruthRegistrar:
    """Scan id in the cloud's first x; registers with the true sensor motion. Like the real
    Registrar, its preprocessing rejects a scan of fewer than MIN_POINTS points."""

    device, weights_description = "cpu", "ground truth"
    MIN_POINTS = 5

    def __init__(self, sensor_poses, bad=()):
        self.sensor_poses, self.bad = sensor_poses, set(bad)

    def preprocess(self, points):
        if len(points) < self.MIN_POINTS:
            raise ValueError(f"too few points after preprocessing: {len(points)}")
        return points

    def extract(self, points, preprocess=True):
        if preprocess:
            points = self.preprocess(points)
        return int(round(points[0, 0]))

    def register(self, source, target):
        if source in self.bad:
            return _Result(np.full((4, 4), np.nan), 0.0)
        return _Result(np.linalg.inv(self.sensor_poses[target]) @ self.sensor_poses[source], 0.9)


BASE_TO_LIDAR = [1.0, 0.2, 1.8, 0.0, 0.05, 0.1]


@contextmanager
def in_process_node(namespace: str, registrar, cli_args=None, node_name="registration_node",
                    **parameters):
    """A RegistrationNode in this process with ``parameters`` (and ROS ``cli_args``), driven
    over DDS by a NodeClient in ``/namespace`` -> (node, client)."""
    from rclpy.parameter import Parameter

    from hregnet_ros.node.registration_node import RegistrationNode

    node = RegistrationNode(registrar=registrar, namespace=namespace, cli_args=cli_args,
                            parameter_overrides=[Parameter(name, value=value)
                                                 for name, value in parameters.items()])
    client = NodeClient(f"/{namespace}", node_name)
    client.executor.add_node(node)
    try:
        client.wait_for_node(10.0)
        yield node, client
    finally:
        client.close()
        node.stop()
        node.destroy_node()


def truth_registrar(bad=()) -> TruthRegistrar:
    return TruthRegistrar([true_pose(k) @ pose_matrix(BASE_TO_LIDAR) for k in range(1000)], bad)


@pytest.fixture(scope="module")
def truth_node(rclpy_context):
    """An in-process RegistrationNode (frame_gap 2) whose registrar returns the true motion
    (except for scan 5: NaN), driven over DDS by a NodeClient in /truth."""
    with in_process_node("truth", truth_registrar(bad={5}), base_to_lidar=BASE_TO_LIDAR,
                         frame_gap=2, fallback_covariance_scale=50.0) as node_and_client:
        yield node_and_client


def truth_cloud(k: int, t_s: float | None = None, frame_id: str = "velodyne"):
    """Scan k for the TruthRegistrar: its id in every coordinate."""
    return xyz_to_cloud(np.full((10, 3), float(k)), frame_id=frame_id,
                        stamp=to_time(START_S + k * DT_S if t_s is None else t_s))


def test_node_poses_are_of_the_base_frame_with_twist_and_inflated_fallback_covariance(
        truth_node):
    node, client = truth_node
    for k in range(8):
        client.publish(truth_cloud(k))
    odom = client.odom[-8:]
    for k, m in enumerate(odom):
        if k not in (5, 7):  # 5 was predicted; 7 was registered against it
            np.testing.assert_allclose(odometry_pose(m), true_pose(k), atol=1e-6)
    assert odom[5].pose.covariance[0] == pytest.approx(50 * odom[4].pose.covariance[0])
    assert node.status.counts["fallbacks"] == 1
    # twist: velocity between consecutive poses, in the later one's frame (REP 105)
    delta = np.linalg.inv(true_pose(2)) @ true_pose(3)
    np.testing.assert_allclose([odom[3].twist.twist.linear.x, odom[3].twist.twist.linear.y],
                               (delta[:3, :3].T @ delta[:3, 3])[:2] / DT_S, atol=1e-6)
    assert odom[3].twist.twist.angular.z == pytest.approx(0.02 / DT_S, abs=1e-6)


def _counts_after(node, client, cloud, counter: str) -> dict[str, int]:
    """Publish ``cloud`` and wait until the node has counted it under ``counter``."""
    before = dict(node.status.counts)
    client.publish(cloud, wait_for_odom_s=None)
    client.wait(lambda: node.status.counts[counter] > before[counter], 10.0,
                f"the node to count the cloud under {counter}")
    return {name: n - before[name] for name, n in node.status.counts.items()}


def _drive_from_reset(client, first: int, count: int) -> None:
    """Reset the truth node, then publish scans ``first .. first + count - 1``."""
    reset(client, "/truth/registration_node/reset")
    for k in range(first, first + count):
        client.publish(truth_cloud(k))


def test_malformed_cloud_with_an_old_stamp_changes_nothing(truth_node):
    node, client = truth_node
    first = 20
    _drive_from_reset(client, first, 4)
    last_s = START_S + (first + 3) * DT_S
    few = xyz_to_cloud(np.full((TruthRegistrar.MIN_POINTS - 1, 3), 1.0), frame_id="velodyne",
                       stamp=to_time(last_s - 100.0))  # a bag-loop stamp, but no scan
    undecodable = truth_cloud(first, t_s=last_s - 100.0)
    undecodable.fields = [f for f in undecodable.fields if f.name != "x"]
    for bad in (few, undecodable):
        counted = _counts_after(node, client, bad, "bad_clouds")
        assert counted["resets"] == 0 and counted["processed"] == 0
    client.publish(truth_cloud(first + 4))
    relative = np.linalg.inv(true_pose(first)) @ true_pose(first + 4)
    np.testing.assert_allclose(odometry_pose(client.odom[-1]), relative, atol=1e-6)
    assert client.odom[-1].twist.covariance[0] < 1e5  # the velocity survived too


def test_out_of_order_and_duplicate_scans_are_dropped(truth_node):
    node, client = truth_node
    first = 30
    _drive_from_reset(client, first, 3)
    published = len(client.odom)
    late = truth_cloud(first + 5, t_s=START_S + (first + 1.5) * DT_S)  # between scans 1 and 2
    counted = _counts_after(node, client, late, "out_of_order")
    assert counted["out_of_order"] == 1 and counted["resets"] == 0
    counted = _counts_after(node, client, truth_cloud(first + 2), "duplicates")
    assert counted["duplicates"] == 1 and counted["processed"] == 0
    client.publish(truth_cloud(first + 3))
    assert len(client.odom) == published + 1  # nothing was published for the two dropped
    relative = np.linalg.inv(true_pose(first)) @ true_pose(first + 3)
    np.testing.assert_allclose(odometry_pose(client.odom[-1]), relative, atol=1e-6)


def test_a_step_back_of_more_than_loop_reset_s_restarts_at_the_initial_pose(truth_node):
    node, client = truth_node
    first = 40
    _drive_from_reset(client, first, 3)
    resets = node.status.counts["resets"]
    loop_s = START_S + (first + 2) * DT_S - node.config.loop_reset_s - 1.0
    client.publish(truth_cloud(first + 3, t_s=loop_s))
    np.testing.assert_allclose(odometry_pose(client.odom[-1]), np.eye(4), atol=1e-6)
    assert client.odom[-1].twist.covariance[0] > 1e5 and node.status.counts["resets"] == resets + 1


class SlowRegistrar(TruthRegistrar):
    """A TruthRegistrar whose feature extraction waits until ``gate`` is set: a node slower
    than any publisher, whatever the host."""

    def __init__(self, sensor_poses):
        super().__init__(sensor_poses)
        self.gate, self.entered = threading.Event(), threading.Event()

    def extract(self, points, preprocess=True):
        self.entered.set()
        self.gate.wait()
        return super().extract(points, preprocess)


def test_burst_faster_than_processing_drops_stale_clouds_and_processes_the_newest(
        rclpy_context):
    registrar = SlowRegistrar(truth_registrar().sensor_poses)
    with in_process_node("burst", registrar, base_to_lidar=BASE_TO_LIDAR,
                         qos="reliable") as (node, client):
        try:
            client.publish(truth_cloud(0), wait_for_odom_s=None)
            client.wait(registrar.entered.is_set, 10.0, "the worker to take the first cloud")
            burst = [truth_cloud(k) for k in range(1, 21)]
            for received, cloud in enumerate(burst, start=2):  # all while the worker is busy
                client.publish(cloud, wait_for_odom_s=None)
                client.wait(lambda received=received: node.status.counts["received"] == received,
                            10.0, "the node to receive the cloud")
        finally:
            registrar.gate.set()
        client.wait(lambda: client.odom and stamp_s(client.odom[-1]) == stamp_s(burst[-1]),
                    10.0, "odometry of the newest cloud of the burst")
        counts = node.status.counts
        # the one-cloud slot kept only the newest: every other cloud of the burst was dropped
        assert counts["dropped"] == len(burst) - 1 and counts["processed"] == 2
        assert [stamp_s(m) for m in client.odom] == [stamp_s(truth_cloud(0)), stamp_s(burst[-1])]


def test_an_explicit_lidar_frame_skips_clouds_of_any_other_frame_even_after_reset(
        rclpy_context):
    with in_process_node("framed", truth_registrar(), base_to_lidar=BASE_TO_LIDAR,
                         lidar_frame="os_sensor") as (node, client):
        for k in (0, 2):
            counted = _counts_after(node, client, truth_cloud(k), "bad_clouds")  # velodyne
            assert counted["processed"] == 0
            client.publish(truth_cloud(k + 1, frame_id="os_sensor"))
            reset(client, "/framed/registration_node/reset")
        assert node.status.counts["processed"] == 2 and node.status.hardware_id == "os_sensor"


def test_a_new_lidar_frame_is_accepted_after_reset(truth_node):
    node, client = truth_node
    reset(client, "/truth/registration_node/reset")
    client.publish(truth_cloud(60))
    counted = _counts_after(node, client, truth_cloud(61, frame_id="lidar_b"), "bad_clouds")
    assert counted["processed"] == 0
    reset(client, "/truth/registration_node/reset")
    client.publish(truth_cloud(62, frame_id="lidar_b"))  # the first cloud sets the frame anew
    np.testing.assert_allclose(odometry_pose(client.odom[-1]), np.eye(4), atol=1e-6)
    counted = _counts_after(node, client, truth_cloud(63), "bad_clouds")  # velodyne, now
    assert counted["processed"] == 0 and node.status.hardware_id == "lidar_b"


def _next_report(client, predicate, what: str):
    """The first diagnostics status of the client's node from now on that meets ``predicate``."""
    seen = len(client.diagnostics)
    client.wait(lambda: any(predicate(d.status[0]) for d in client.diagnostics[seen:]), 30.0,
                what)
    return next(d.status[0] for d in client.diagnostics[seen:] if predicate(d.status[0]))


def test_diagnostics_warn_when_no_cloud_arrives_for_stale_input_s(rclpy_context):
    from diagnostic_msgs.msg import DiagnosticStatus

    with in_process_node("stale", truth_registrar(), base_to_lidar=BASE_TO_LIDAR,
                         stale_input_s=0.5, hardware_id="hdl64_front") as (node, client):
        stale = _next_report(client, lambda s: s.level == DiagnosticStatus.WARN,
                             "a WARN before any cloud")
        assert "no cloud received" in stale.message and stale.hardware_id == "hdl64_front"
        seen = len(client.diagnostics)
        for k in range(200):  # a steady stream, until a report covers it
            client.publish(truth_cloud(k))
            fresh = [d.status[0] for d in client.diagnostics[seen:]
                     if d.status[0].level == DiagnosticStatus.OK]
            if fresh:
                break
        assert fresh and fresh[0].name == "/stale/registration_node: odometry"
        stale = _next_report(client, lambda s: s.level == DiagnosticStatus.WARN,
                             "a WARN once the clouds stopped")
        assert "no cloud received" in stale.message


def test_diagnostics_report_error_after_error_after_failures_failures_in_a_row(rclpy_context):
    from diagnostic_msgs.msg import DiagnosticStatus

    with in_process_node("failing", truth_registrar(bad={2, 3, 4}), base_to_lidar=BASE_TO_LIDAR,
                         frame_gap=1, error_after_failures=3, stale_input_s=0.0) as (node, client):
        for k in range(4):  # scans 2 and 3 fall back: two in a row, not yet an error
            client.publish(truth_cloud(k))
        assert node.status.failures_in_a_row == 2
        warn = _next_report(client, lambda s: True, "a report after two fallbacks")
        assert warn.level == DiagnosticStatus.WARN
        client.publish(truth_cloud(4))
        error = _next_report(client, lambda s: s.level == DiagnosticStatus.ERROR, "an ERROR")
        assert "3 scans in a row failed" in error.message
        client.publish(truth_cloud(5))  # registered again
        ok = _next_report(client, lambda s: s.level != DiagnosticStatus.ERROR, "recovery")
        assert ok.level == DiagnosticStatus.OK and node.status.failures_in_a_row == 0


def test_a_scan_is_in_the_status_before_its_odometry_goes_out(rclpy_context):
    # whoever holds a scan's odometry finds that scan counted: at the moment each pose is
    # published the status already holds it, its fallbacks included
    with in_process_node("counted", truth_registrar(bad={2}), base_to_lidar=BASE_TO_LIDAR,
                         frame_gap=1, stale_input_s=0.0) as (node, client):
        seen = []
        publish = node.odom_pub.publish

        def recording(message):
            seen.append((node.status.counts["processed"], node.status.failures_in_a_row))
            publish(message)

        node.odom_pub.publish = recording
        for k in range(4):
            client.publish(truth_cloud(k))
        assert seen == [(1, 0), (2, 0), (3, 1), (4, 0)]


def _as_message(layout: dict, t_s: float):
    from sensor_msgs.msg import PointCloud2, PointField

    msg = PointCloud2(height=layout["height"], width=layout["width"],
                      point_step=layout["point_step"], row_step=layout["row_step"],
                      is_bigendian=layout["is_bigendian"], data=layout["data"])
    msg.fields = [PointField(name=f.name, offset=f.offset, datatype=f.datatype, count=1)
                  for f in layout["fields"]]
    msg.header.stamp, msg.header.frame_id = to_time(t_s), "velodyne"
    return msg


def test_node_fed_fuzzed_malformed_clouds_keeps_its_state(truth_node):
    from hypothesis import HealthCheck, assume, given, settings
    from test_pointcloud2 import layouts

    from hregnet_ros.node.pointcloud2 import decode_xyz

    node, client = truth_node
    reset(client, "/truth/registration_node/reset")
    first = 100
    client.publish(truth_cloud(first))
    scans = [first]

    @settings(max_examples=40, deadline=None, suppress_health_check=list(HealthCheck))
    @given(layout=layouts())
    def feed(layout):
        assume(min(layout["point_step"], layout["row_step"]) >= 0)
        try:
            decode_xyz(**layout)
            assume(False)  # decodable: a scan, not a malformed cloud
        except ValueError:
            pass
        bad_before = node.status.counts["bad_clouds"]
        client.publish(_as_message(layout, START_S + (scans[-1] + 0.5) * DT_S), None)
        client.wait(lambda: node.status.counts["bad_clouds"] == bad_before + 1, 10.0,
                    "the node to count the malformed cloud")
        scans.append(scans[-1] + 1)
        client.publish(truth_cloud(scans[-1]))
        relative = np.linalg.inv(true_pose(first)) @ true_pose(scans[-1])
        np.testing.assert_allclose(odometry_pose(client.odom[-1]), relative, atol=1e-6)

    feed()
    assert len(scans) > 10 and node.status.counts["errors"] == 0


# --- accuracy against the ground truth, with the shipped weights --------------------------
SUCCESS_RTE_M, SUCCESS_RRE_DEG = 2.0, 5.0  # the paper's success criterion of a registration


def test_node_odometry_follows_the_ground_truth_of_a_simulated_drive(rclpy_context, tmp_path,
                                                                   simulator, shipped_weights):
    """Every published pose within the paper's 2 m / 5 deg of the true one (base_frame the
    LiDAR's own: the base pose is the LiDAR's). Doing nothing misses it: the drive goes
    farther."""
    from hregnet_core.metrics import rte_rre

    drive = simulator.Simulator(seed=7, frames=13)
    scans = [points for points, _ in drive.drive()]
    log = (tmp_path / "node.log").open("w")
    proc = start_node(["-p", "qos:=reliable", "-p", "num_points:=8192", "-p", "device:=cpu",
                       "-p", "precision:=float32", "-p", f"weights:={shipped_weights}",
                       "-p", "base_frame:=velodyne", "-p", "network_process:=false",
                       "-r", "__ns:=/accuracy"], log)  # (the network process: elsewhere)
    client = NodeClient("/accuracy")
    try:
        client.wait_for_node()
        for points, t in zip(scans, drive.times):
            client.publish(xyz_to_cloud(points, frame_id="velodyne", stamp=to_time(START_S + t)),
                           wait_for_odom_s=120.0)
    finally:
        client.close()
        proc.terminate()
        proc.wait(timeout=20)
        log.close()
    truth = np.linalg.inv(drive.poses_lidar[0]) @ drive.poses_lidar
    assert np.linalg.norm(truth[-1][:3, 3]) > 4 * SUCCESS_RTE_M  # the identity would fail
    assert len(client.odom) == len(scans)
    for k, m in enumerate(client.odom):
        rte_m, rre_deg = rte_rre(odometry_pose(m), truth[k])
        assert rte_m < SUCCESS_RTE_M and rre_deg < SUCCESS_RRE_DEG, (k, rte_m, rre_deg)
