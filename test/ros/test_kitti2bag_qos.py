"""The QoS a kitti2bag bag records: what `ros2 bag play` offers, and whether the node matches."""
from __future__ import annotations

from conftest import require_modules
from rosbags.interfaces import QosDurability, QosReliability
from rosbags.rosbag2 import Reader
from test_kitti2bag import kitti_root  # noqa: F401  (a fixture)

from hregnet_ros.bags.kitti2bag import convert
from hregnet_ros.bags.topics import CLOUD_TOPIC, GROUND_TRUTH_TOPIC, TF_STATIC_TOPIC


def _offered(bag) -> dict:
    with Reader(bag) as reader:
        return {c.topic: c.ext.offered_qos_profiles for c in reader.connections}


def test_kitti2bag_records_an_explicit_offered_qos_for_every_topic(
        kitti_root, tmp_path):  # noqa: F811
    offered = _offered(convert(kitti_root, "04", tmp_path / "bag", progress=False))
    (clouds,), (truth,), (tf_static,) = (offered[t] for t in (CLOUD_TOPIC, GROUND_TRUTH_TOPIC,
                                                              TF_STATIC_TOPIC))
    assert (clouds.reliability, clouds.durability, clouds.depth) == (
        QosReliability.BEST_EFFORT, QosDurability.VOLATILE, 5)
    assert truth.reliability == QosReliability.RELIABLE
    assert (tf_static.reliability, tf_static.durability) == (QosReliability.RELIABLE,
                                                             QosDurability.TRANSIENT_LOCAL)


def test_the_node_s_sensor_data_qos_matches_the_played_clouds_and_reliable_does_not(
        kitti_root, tmp_path):  # noqa: F811
    require_modules("ros", "rclpy")
    from rclpy import qos as rclpy_qos

    (clouds,) = _offered(convert(kitti_root, "04", tmp_path / "bag", progress=False))[CLOUD_TOPIC]
    offered = rclpy_qos.QoSProfile(
        depth=clouds.depth, reliability=rclpy_qos.ReliabilityPolicy.BEST_EFFORT,
        durability=rclpy_qos.DurabilityPolicy.VOLATILE)
    reliable = rclpy_qos.QoSProfile(depth=10, reliability=rclpy_qos.ReliabilityPolicy.RELIABLE)
    error = rclpy_qos.QoSCompatibility.ERROR  # (WARNING: a policy left at the system default)
    assert rclpy_qos.qos_check_compatible(offered, rclpy_qos.qos_profile_sensor_data)[0] != error
    assert rclpy_qos.qos_check_compatible(offered, reliable)[0] == error
