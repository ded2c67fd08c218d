"""What registration_node shows in RViz and Foxglove, over DDS: ~/keypoints carries the
keypoints that the registration used, ~/registered_scan the registered scan in the odom frame,
and neither is built while nobody subscribes."""
from __future__ import annotations

import numpy as np
from conftest import require_modules

require_modules("ros", "rclpy")
from test_node import (  # noqa: E402
    TruthRegistrar,
    drive_cloud,
    in_process_node,
    rclpy_context,
    true_pose,
    truth_cloud,
    world_points,
)

from hregnet_ros.bags.messages import odometry_pose  # noqa: E402  (needs rclpy)
from hregnet_ros.harness.client import stamp_s  # noqa: E402  (needs rclpy)
from hregnet_ros.node.messages import KEYPOINT_FIELDS  # noqa: E402

__all__ = ["rclpy_context"]  # a fixture of these tests


def float_columns(cloud, names) -> np.ndarray:
    """A PointCloud2 of float32 fields ``names``, in that order, packed -> [N, len(names)]."""
    assert [f.name for f in cloud.fields] == list(names)
    assert cloud.point_step == 4 * len(names) and not cloud.is_bigendian
    return np.frombuffer(bytes(cloud.data), "<f4").reshape(-1, len(names))


class Views:
    """The node's ~/keypoints and ~/registered_scan as the client receives them."""

    def __init__(self, node, client):
        from sensor_msgs.msg import PointCloud2

        self.keypoints, self.scans = [], []
        prefix = node.get_fully_qualified_name()
        client.node.create_subscription(PointCloud2, f"{prefix}/keypoints",
                                        self.keypoints.append, 10)
        client.node.create_subscription(PointCloud2, f"{prefix}/registered_scan",
                                        self.scans.append, 10)
        client.wait(lambda: node.keypoints_pub.get_subscription_count() > 0
                    and node.registered_scan_pub.get_subscription_count() > 0, 10.0,
                    "the view topics to match")


class RecordingRegistrar:
    """A real Registrar that keeps every scan's features it extracts for the node."""

    def __init__(self, registrar):
        self._registrar, self.extracted = registrar, []

    def __getattr__(self, name):
        return getattr(self._registrar, name)

    def extract(self, points, preprocess=True, **options):
        features = self._registrar.extract(points, preprocess, **options)
        self.extracted.append(features)
        return features


def test_keypoints_are_those_the_registration_used_and_the_scan_is_moved_into_odom(
        rclpy_context, fixture_checkpoint):
    from hregnet_core.registrar import Registrar

    registrar = RecordingRegistrar(Registrar(weights=fixture_checkpoint, device="cpu",
                                             num_points=1024, precision="float32"))
    # lockstep: each scan's keypoints are its own extraction's (online, only the scans the
    # network reaches have keypoints: test_replay's rate replay checks that)
    with in_process_node("views", registrar, frame_gap=1, min_observability=0.0,
                         schedule="lockstep",
                         base_frame="velodyne",  # the drive's scans are seen from the base
                         initial_pose=[2.0, 1.0, 0.0, 0.0, 0.0, 0.4]) as (node, client):
        views = Views(node, client)
        client.world = world_points()
        clouds = [drive_cloud(client, k) for k in range(3)]
        for cloud in clouds:
            client.publish(cloud, wait_for_odom_s=120.0)
        client.wait(lambda: len(views.keypoints) == len(views.scans) == len(clouds), 10.0,
                    "the views of every scan")
    odometry = client.odom[-len(clouds):]
    for cloud, features, keypoints, scan, odom in zip(clouds, registrar.extracted[-3:],
                                                      views.keypoints, views.scans, odometry):
        assert keypoints.header == cloud.header  # the LiDAR frame and the scan's stamp
        expected = np.c_[features.pyramid["xyz_1"][0].numpy(),
                         features.pyramid["sigmas_1"][0].numpy()]
        np.testing.assert_array_equal(float_columns(keypoints, KEYPOINT_FIELDS),
                                      expected.astype(np.float32))
        assert (scan.header.frame_id, stamp_s(scan)) == ("odom", stamp_s(cloud))
        gicp_cloud = np.asarray(features.refine_input.cloud.points())[:, :3]
        sensor_pose = odometry_pose(odom) @ node.odometry.base_to_sensor
        np.testing.assert_allclose(float_columns(scan, "xyz"),
                                   gicp_cloud @ sensor_pose[:3, :3].T + sensor_pose[:3, 3],
                                   atol=1e-4)


class WatchedScan(int):
    """A TruthRegistrar scan id with a feature pyramid, counting every look at it."""

    looks = 0
    XYZ = np.arange(12, dtype=np.float32).reshape(1, 4, 3)
    SIGMAS = np.array([[0.5, 0.25, 2.0, 1.0]], dtype=np.float32)

    @property
    def pyramid(self):
        import torch

        WatchedScan.looks += 1
        return {"xyz_1": torch.from_numpy(self.XYZ), "sigmas_1": torch.from_numpy(self.SIGMAS)}

    @property
    def refine_input(self):
        WatchedScan.looks += 1
        return None


class WatchedRegistrar(TruthRegistrar):
    def extract(self, points, preprocess=True):
        return WatchedScan(super().extract(points, preprocess))


def test_views_are_built_only_while_someone_subscribes(rclpy_context):
    registrar, WatchedScan.looks = WatchedRegistrar([true_pose(k) for k in range(100)]), 0
    with in_process_node("watched", registrar, base_frame="velodyne") as (node, client):
        for k in range(3):
            client.publish(truth_cloud(k))
        assert WatchedScan.looks == 0 and node.status.counts["processed"] == 3
        views = Views(node, client)
        client.publish(truth_cloud(3))
        client.wait(lambda: views.keypoints and views.scans, 10.0, "the views of a scan")
    assert WatchedScan.looks > 0
    np.testing.assert_array_equal(float_columns(views.keypoints[0], KEYPOINT_FIELDS),
                                  np.c_[WatchedScan.XYZ[0], WatchedScan.SIGMAS[0]])
    # without a GICP cloud: the network input (here the 10 points of the scan), moved
    np.testing.assert_allclose(float_columns(views.scans[0], "xyz"),
                               np.full((10, 3), 3.0) @ true_pose(3)[:3, :3].T
                               + true_pose(3)[:3, 3], atol=1e-5)


def test_views_can_be_switched_off(rclpy_context):
    with in_process_node("no_views", TruthRegistrar([np.eye(4)]), publish_keypoints=False,
                         publish_registered_scan=False) as (node, client):
        assert node.keypoints_pub is None and node.registered_scan_pub is None
        names = {name for name, _ in client.node.get_topic_names_and_types()}
        assert not {"/no_views/registration_node/keypoints",
                    "/no_views/registration_node/registered_scan"} & names
