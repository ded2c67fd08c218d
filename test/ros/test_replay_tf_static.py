"""``hregnet replay`` plays the bag's ``/tf_static``, latched, before the first cloud: a bag
recorded on a robot gives the node the LiDAR's mount, as the robot's own static broadcaster
would.

The bags here hold a non-identity mount (turned by 90 degrees and offset), so a node left
with the identity publishes other poses and says so in its log.
"""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
from conftest import require_modules

from hregnet_ros.bags import messages as msgs
from hregnet_ros.bags.topics import TF_STATIC_TOPIC, latched_qos, qos_profile
from hregnet_ros.node.config import pose_matrix

require_modules("ros", "rclpy")
from test_node import DT_S, START_S, in_process_node, rclpy_context, true_pose  # noqa: E402
from test_node_tf import MOUNT, mounted_registrar, tf2_msgs  # noqa: E402

__all__ = ["rclpy_context", "tf2_msgs"]  # fixtures of these tests

SCANS = 4


def write_bag(path: Path, topic: str, scans: list[np.ndarray], mount: list[float]) -> Path:
    """A bag of ``scans`` ([N, 4] each) in frame ``velodyne`` on ``topic``, 10 Hz, with
    ``/tf_static`` base_link -> velodyne at ``mount`` (x y z roll pitch yaw) before them."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    store = msgs.typestore()
    stamps = [int((START_S + k * DT_S) * 1e9) for k in range(len(scans))]
    with Writer(path, version=Writer.VERSION_LATEST, storage_plugin=StoragePlugin.MCAP) as bag:
        static = bag.add_connection(TF_STATIC_TOPIC, msgs.TF_TYPE, typestore=store,
                                    offered_qos_profiles=[latched_qos()])
        clouds = bag.add_connection(topic, msgs.CLOUD_TYPE, typestore=store,
                                    offered_qos_profiles=[qos_profile(depth=10, reliable=True)])
        tf = msgs.static_transform(pose_matrix(mount), stamps[0], "base_link", "velodyne")
        bag.write(static, stamps[0], store.serialize_cdr(tf, msgs.TF_TYPE))
        for stamp, points in zip(stamps, scans):
            cloud = msgs.point_cloud(points, stamp, "velodyne")
            bag.write(clouds, stamp, store.serialize_cdr(cloud, msgs.CLOUD_TYPE))
    return path


def test_replay_gives_the_node_the_bag_s_lidar_mount(rclpy_context, tf2_msgs, tmp_path):
    from hregnet_ros.bags.replay import replay

    # scan k for the TruthRegistrar (its id in every coordinate), seen from a LiDAR at MOUNT
    scans = [np.full((10, 4), float(k)) for k in range(SCANS)]
    bag = write_bag(tmp_path / "robot_bag", "/robot/points", scans, MOUNT)
    with in_process_node("robot", mounted_registrar(MOUNT), use_sim_time=True,
                         qos="reliable") as (node, _):
        summary = replay(bag, tmp_path / "replay", odom_topic="/robot/odom", attach=True,
                         timeout_s=30.0, progress=False)
        assert node.mount_source == "tf"
    assert summary["published"] == SCANS
    poses = np.loadtxt(tmp_path / "replay" / "trajectory.kitti.txt").reshape(-1, 3, 4)
    for k, pose in enumerate(poses):  # the base's poses: with the identity, the LiDAR's
        np.testing.assert_allclose(pose, true_pose(k)[:3], atol=1e-6)


def test_replay_latches_the_mount_for_a_node_that_starts_after_it(tmp_path, ros_env,
                                                                  fixture_checkpoint):
    from hregnet_core.kitti import KittiSequence
    from hregnet_core.simulator import ScannerConfig, simulate_drive

    simulate_drive(tmp_path / "kitti", "00", frames=3, seed=3, progress=False,
                   scanner=ScannerConfig(azimuth_steps=300))
    kitti = KittiSequence(tmp_path / "kitti", "00")
    bag = write_bag(tmp_path / "robot_bag", "/velodyne_points",
                    [kitti.scan(i) for i in range(3)], MOUNT)
    out = tmp_path / "replay"
    assert ros_env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    result = subprocess.run(
        [sys.executable, "-m", "hregnet_core.cli", "replay", str(bag), "--out", str(out),
         "--param", f"weights={fixture_checkpoint}", "--param", "num_points=1024",
         "--param", "device=cpu", "--param", "network_process=false", "--timeout", "60"],
        env=ros_env, capture_output=True, text=True, timeout=240)
    assert result.returncode == 0, result.stderr[-2000:]
    log = (out / "node.log").read_text()
    assert "LiDAR mount from TF: base_link -> velodyne" in log
    assert "base_to_lidar is not set" not in log


def test_the_report_scores_base_poses_with_the_bag_s_mount_unless_base_to_lidar_is_given():
    from hregnet_ros.bags.report import Replayed

    store = msgs.typestore()
    mount = msgs.static_transform(pose_matrix(MOUNT), 0, "base_link", "velodyne")
    played = Replayed("bag", "/points", None, [], {}, False, None, lidar_frame="velodyne",
                      static_transforms=[bytes(store.serialize_cdr(mount, msgs.TF_TYPE))])
    np.testing.assert_allclose(played.base_to_lidar, pose_matrix(MOUNT), atol=1e-9)
    given = [0.1, 0.0, 1.5, 0.0, 0.0, 0.2]
    played.params = [f"base_to_lidar={given}"]  # the node's override, and so the report's
    np.testing.assert_allclose(played.base_to_lidar, pose_matrix(given), atol=1e-9)
    played.params = ["base_frame=odom_base"]  # a frame the bag's tree does not hold
    np.testing.assert_allclose(played.base_to_lidar, np.eye(4))
