"""The LiDAR's mount is always right, over DDS: scans wait (counted) until TF has it, it is
composed between any two frames of the tree, it may come on /tf, and it is read anew after
~/reset. Which TF reader the node uses: tf2_ros where it imports, else its own. (The
client's publishers go with its node: destroyed while it spins, one can break its wait.)"""
from __future__ import annotations

import sys
import time
import types

import numpy as np
from conftest import require_modules

from hregnet_ros.node.config import pose_matrix

require_modules("ros", "rclpy")
from test_node import (  # noqa: E402
    TruthRegistrar,
    _counts_after,
    in_process_node,
    publish_static_mount,
    publish_transforms,
    rclpy_context,
    reset,
    tf_message,
    true_pose,
    truth_cloud,
)
from test_node_tf import (  # noqa: E402
    MOUNT,
    _warnings_until_reset,
    mounted_registrar,
    rosout,
    tf2_msgs,
)

from hregnet_ros.bags.messages import odometry_pose  # noqa: E402  (needs rclpy)
from hregnet_ros.node.messages import transform_message  # noqa: E402
from hregnet_ros.node.static_tf import Tf2Lookup, TransformTree  # noqa: E402

__all__ = ["rclpy_context", "tf2_msgs"]  # fixtures of these tests

OTHER_MOUNT = [-0.4, 0.6, 1.1, -0.03, 0.08, -1.2]


def assert_base_poses(client, scans) -> None:
    """The last len(scans) poses are the base's true ones, from the first of ``scans`` on."""
    first = scans[0]
    for k, odom in zip(scans, client.odom[-len(scans):]):
        np.testing.assert_allclose(odometry_pose(odom), np.linalg.inv(true_pose(first))
                                   @ true_pose(k), atol=1e-6, err_msg=f"scan {k}")


def wait_for_mount(client, node, mount, base: str = "base_link") -> None:
    """Until the node's TF holds ``mount`` (x y z roll pitch yaw) of velodyne in ``base``."""
    def holds():
        found = node.transforms.lookup(base, "velodyne")
        return found is not None and np.allclose(found, mount, atol=1e-9)
    client.wait(holds, 10.0, f"the node's TF to hold {base} -> velodyne")


def test_scans_before_a_late_tf_static_are_skipped_and_counted_then_the_mount_is_right(
        rclpy_context, tf2_msgs):
    with in_process_node("late", mounted_registrar(MOUNT),
                         mount_timeout_s=0.0) as (node, client):  # 0: wait forever
        log = rosout(client, "late")
        for k in range(3):
            counted = _counts_after(node, client, truth_cloud(k), "waiting_for_mount")
            assert counted["processed"] == 0
        assert client.status_values()["mount"] == "waiting"
        publish_static_mount(client, tf2_msgs, "base_link", "velodyne", MOUNT)
        wait_for_mount(client, node, pose_matrix(MOUNT))
        for k in range(3, 7):
            client.publish(truth_cloud(k))
        assert_base_poses(client, range(3, 7))
        values = client.status_values()
        assert values["waiting_for_mount"] == "3" and values["mount"] == "tf"
        reset(client, "/late/registration_node/reset")
        assert _warnings_until_reset(client, log, 1, "waiting for the LiDAR mount base_link "
                                                     "-> velodyne") == 1  # throttled


def test_a_base_frame_beside_the_lidar_s_branch_gets_the_mount_composed_through_the_tree(
        rclpy_context, tf2_msgs):
    footprint, base = [0.0, 0.0, -0.35, 0.0, 0.0, 0.0], [0.2, 0.0, 0.5, 0.0, 0.03, 0.0]
    trees = {  # base_frame base_footprint; the sensor on base_link
        "siblings": [("chassis", "base_footprint", footprint), ("chassis", "base_link", base)],
        "ancestor": [("base_footprint", "base_link", base)],
    }
    for name, edges in trees.items():
        up = pose_matrix(footprint) if name == "siblings" else np.eye(4)
        mount = np.linalg.inv(up) @ pose_matrix(base) @ pose_matrix(MOUNT)
        registrar = TruthRegistrar([true_pose(k) @ mount for k in range(20)])
        with in_process_node(name, registrar, base_frame="base_footprint") as (node, client):
            publish_transforms(client, tf2_msgs, [*edges, ("base_link", "velodyne", MOUNT)])
            wait_for_mount(client, node, mount, base="base_footprint")
            for k in range(4):
                client.publish(truth_cloud(k))
            assert node.mount_source == "tf"
            assert_base_poses(client, range(4))
            assert {m.child_frame_id for m in client.odom} == {"base_footprint"}


def test_a_mount_on_tf_is_used_and_after_reset_the_mount_is_read_anew(rclpy_context,
                                                                      tf2_msgs):
    registrar = mounted_registrar(MOUNT)
    with in_process_node("moving", registrar) as (node, client):
        tf = publish_transforms(client, tf2_msgs, [], "/tf")
        for first, mount in ((0, MOUNT), (10, OTHER_MOUNT)):  # a pan unit turned meanwhile
            def broadcast(mount=mount):  # /tf is volatile: a broadcaster repeats itself
                tf.publish(tf_message(client, tf2_msgs, [("base_link", "velodyne", mount)]))
                time.sleep(0.05)
                found = node.transforms.lookup("base_link", "velodyne")
                return found is not None and np.allclose(found, pose_matrix(mount), atol=1e-9)
            client.wait(broadcast, 10.0, "the node's TF to hold the mount from /tf")
            registrar.sensor_poses = [true_pose(k) @ pose_matrix(mount) for k in range(20)]
            reset(client, "/moving/registration_node/reset")
            for k in range(first, first + 4):
                client.publish(truth_cloud(k))
            assert node.mount_source == "tf"
            assert_base_poses(client, range(first, first + 4))


class FakeTf2:
    """A tf2_ros module that knows one transform, once ``known``; records its listener."""

    class TransformException(Exception):
        pass

    def __init__(self, mount):
        self.mount, self.known, self.asked, self.listener_node = mount, False, [], None
        fake = self

        class Buffer:
            def lookup_transform(self, target, source, time):
                fake.asked.append((target, source, time.nanoseconds))
                if not fake.known:
                    raise FakeTf2.TransformException(f"no {target} -> {source}")
                return transform_message(pose_matrix(fake.mount), None, target, source)

        class TransformListener:
            def __init__(self, buffer, node):
                fake.listener_node = node

        self.module = types.ModuleType("tf2_ros")
        self.module.Buffer, self.module.TransformListener = Buffer, TransformListener
        self.module.TransformException = FakeTf2.TransformException


def test_the_node_looks_the_mount_up_with_tf2_ros_where_it_imports(rclpy_context, monkeypatch):
    fake = FakeTf2(MOUNT)
    monkeypatch.setitem(sys.modules, "tf2_ros", fake.module)
    with in_process_node("tf2", mounted_registrar(MOUNT)) as (node, client):
        assert isinstance(node.transforms, Tf2Lookup) and fake.listener_node is node
        _counts_after(node, client, truth_cloud(0), "waiting_for_mount")
        fake.known = True
        for k in range(1, 4):
            client.publish(truth_cloud(k))
        assert node.mount_source == "tf"
        assert_base_poses(client, range(1, 4))
    assert set(fake.asked) == {("base_link", "velodyne", 0)}  # the latest transform


def test_without_tf2_ros_the_node_reads_tf_itself(rclpy_context, tf2_msgs, monkeypatch):
    monkeypatch.setitem(sys.modules, "tf2_ros", None)  # import fails, as on a PyPI install
    with in_process_node("own_tf", mounted_registrar(MOUNT)) as (node, _):
        assert isinstance(node.transforms, TransformTree)
        topics = {topic for topic, _ in node.get_subscriber_names_and_types_by_node(
            node.get_name(), node.get_namespace())}
        assert {"/tf", "/tf_static"} <= topics
