"""registration_node and TF over DDS: the odometry on /tf (and its inverse with invert_tf), and
the LiDAR mount read from /tf_static, overridden by base_to_lidar (test_node_mount: the mount
from any two frames, late, on /tf, after a reset)."""
from __future__ import annotations

import time

import numpy as np
import pytest
from conftest import require_modules, require_part

from hregnet_ros.node.config import pose_matrix

require_modules("ros", "rclpy")
from test_node import (  # noqa: E402
    TruthRegistrar,
    _counts_after,
    in_process_node,
    publish_static_mount,
    rclpy_context,
    reset,
    true_pose,
    truth_cloud,
)

from hregnet_ros.bags.messages import odometry_pose  # noqa: E402  (needs rclpy)
from hregnet_ros.harness.client import stamp_s  # noqa: E402  (needs rclpy)
from hregnet_ros.node.messages import transform_matrix, transform_message  # noqa: E402

__all__ = ["publish_static_mount", "rclpy_context"]  # a helper and a fixture of these tests

# an offset LiDAR turned by 90 degrees and tilted: a wrong mount moves every pose
MOUNT = [1.2, -0.3, 1.7, 0.02, -0.1, np.pi / 2]


@pytest.fixture(scope="module")
def tf2_msgs():
    """tf2_msgs: `make` builds it into .venv from the rosidl wheels; apt ROS 2 ships it."""
    try:
        import tf2_msgs.msg
    except ImportError:
        require_part("tf2_msgs", False, "tf2_msgs (built by `make` into .venv)")
    return tf2_msgs.msg


def mounted_registrar(mount) -> TruthRegistrar:
    """Registers with the true motion of a LiDAR at ``mount`` on the base."""
    return TruthRegistrar([true_pose(k) @ pose_matrix(mount) for k in range(100)])


class Recorder:
    """The messages of one topic, subscribed on the client's node."""

    def __init__(self, client, msg_type, topic: str, qos=100):
        self.messages = []
        self.subscription = client.node.create_subscription(msg_type, topic,
                                                            self.messages.append, qos)


def test_tf_carries_the_odometry_pose_and_invert_tf_its_inverse(rclpy_context, tf2_msgs):
    from rclpy.parameter import Parameter

    with in_process_node("tf", mounted_registrar(MOUNT), base_to_lidar=MOUNT,
                         odom_frame="odom_tf", base_frame="base_tf") as (node, client):
        tf = Recorder(client, tf2_msgs.TFMessage, "/tf")
        client.wait(lambda: node.tf_pub.get_subscription_count() > 0, 10.0, "/tf to match")
        for k in range(3):
            client.publish(truth_cloud(k))
        assert node.set_parameters([Parameter("invert_tf", value=True)])[0].successful
        for k in range(3, 6):
            client.publish(truth_cloud(k))
        client.wait(lambda: len(tf.messages) >= 6, 10.0, "a transform per scan on /tf")
        by_stamp = {stamp_s(m.transforms[0]): m.transforms[0] for m in tf.messages}
        for k, odom in enumerate(client.odom[-6:]):
            t = by_stamp[stamp_s(odom)]
            np.testing.assert_allclose(odometry_pose(odom), true_pose(k), atol=1e-6)
            if k < 3:
                assert (t.header.frame_id, t.child_frame_id) == ("odom_tf", "base_tf")
                np.testing.assert_allclose(transform_matrix(t.transform), odometry_pose(odom),
                                           atol=1e-9)
            else:  # base_frame -> odom_frame: the inverse
                assert (t.header.frame_id, t.child_frame_id) == ("base_tf", "odom_tf")
                np.testing.assert_allclose(transform_matrix(t.transform),
                                           np.linalg.inv(odometry_pose(odom)), atol=1e-9)


def test_the_lidar_mount_is_read_from_tf_static(rclpy_context, tf2_msgs):
    with in_process_node("mount", mounted_registrar(MOUNT)) as (node, client):
        latch = publish_static_mount(client, tf2_msgs, "base_link", "velodyne", MOUNT)
        client.wait(lambda: node.transforms.lookup("base_link", "velodyne") is not None, 10.0,
                    "the node to receive /tf_static")
        for k in range(4):
            client.publish(truth_cloud(k))
        assert node.mount_source == "tf"
        for k, odom in enumerate(client.odom[-4:]):  # poses of the base frame, not the LiDAR's
            np.testing.assert_allclose(odometry_pose(odom), true_pose(k), atol=1e-6)
        client.node.destroy_publisher(latch)


class Message:
    """A tf2_msgs/TFMessage stand-in: its transforms."""

    def __init__(self, *transforms):
        self.transforms = transforms


def test_a_chain_of_static_transforms_gives_the_mount():
    from hregnet_ros.node.static_tf import TransformTree

    to_bracket, to_lidar = pose_matrix([0.5, 0.0, 1.0, 0.0, 0.0, 0.3]), pose_matrix(MOUNT)
    transforms = TransformTree()
    transforms.add(Message(transform_message(to_bracket, None, "base_link", "bracket")))
    assert transforms.lookup("base_link", "velodyne") is None
    transforms.add(Message(transform_message(to_lidar, None, "bracket", "velodyne")))
    np.testing.assert_allclose(transforms.lookup("base_link", "velodyne"),
                               to_bracket @ to_lidar, atol=1e-12)
    assert transforms.lookup("odom", "velodyne") is None  # not in the tree


def test_the_tree_composes_any_two_frames_through_their_common_ancestor():
    from hregnet_ros.node.static_tf import TransformTree

    to_footprint = pose_matrix([0.0, 0.0, -0.3, 0.0, 0.0, 0.0])
    to_base = pose_matrix([0.1, 0.0, 0.4, 0.0, 0.02, 0.0])
    to_lidar = pose_matrix(MOUNT)
    tree = TransformTree()
    tree.add(Message(transform_message(to_footprint, None, "chassis", "base_footprint"),
                     transform_message(to_base, None, "chassis", "base_link"),
                     transform_message(to_lidar, None, "base_link", "velodyne")))
    expected = np.linalg.inv(to_footprint) @ to_base @ to_lidar  # a cousin: via chassis
    np.testing.assert_allclose(tree.lookup("base_footprint", "velodyne"), expected, atol=1e-12)
    np.testing.assert_allclose(tree.lookup("velodyne", "base_footprint"),
                               np.linalg.inv(expected), atol=1e-12)  # downwards too
    np.testing.assert_allclose(tree.lookup("base_link", "base_link"), np.eye(4))
    tree.add(Message(transform_message(to_base, None, "velodyne", "chassis")))  # a loop
    assert tree.lookup("base_footprint", "odom") is None  # ends, unconnected


def rosout(client, namespace: str) -> Recorder:
    """The log lines of ``/namespace/registration_node`` on /rosout, from its start on
    (/rosout keeps each node's recent lines for late subscribers)."""
    from rcl_interfaces.msg import Log
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    log = Recorder(client, Log, "/rosout", QoSProfile(
        depth=1000, reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL))
    log.name = f"{namespace}.registration_node"
    return log


def _warnings_until_reset(client, log, resets: int, phrase: str) -> int:
    """Wait for the node's ``resets``-th reset line on /rosout (each node's lines arrive in
    order); -> how many of its lines before it contained ``phrase``."""
    def lines():
        return [m.msg for m in log.messages if m.name == log.name]
    client.wait(lambda: sum("reset: state cleared" in line for line in lines()) >= resets,
                10.0, "the reset lines on /rosout")
    return sum(phrase in line for line in lines())


def test_base_to_lidar_overrides_tf_static_and_a_disagreement_warns_once(rclpy_context,
                                                                        tf2_msgs):
    wrong_in_tf = [0.0, 0.0, 1.7, 0.0, 0.0, 0.0]
    with in_process_node("override", mounted_registrar(MOUNT),
                         base_to_lidar=MOUNT) as (node, client):
        log = rosout(client, "override")
        latch = publish_static_mount(client, tf2_msgs, "base_link", "velodyne", wrong_in_tf)
        client.wait(lambda: node.transforms.lookup("base_link", "velodyne") is not None, 10.0,
                    "the node to receive /tf_static")
        for start in (0, 10):  # the mount is looked up again after a reset
            for k in range(start, start + 3):
                client.publish(truth_cloud(k))
            assert node.mount_source == "base_to_lidar"
            reset(client, "/override/registration_node/reset")
            for odom in client.odom[-3:]:
                k = round((stamp_s(odom) - stamp_s(truth_cloud(0))) / 0.1)
                relative = np.linalg.inv(true_pose(start)) @ true_pose(k)
                np.testing.assert_allclose(odometry_pose(odom), relative, atol=1e-6)
        assert _warnings_until_reset(client, log, 2, "disagrees with TF's") == 1
        client.node.destroy_publisher(latch)


def test_no_mount_anywhere_is_the_identity_after_mount_timeout_s_with_a_warning_each_time(
        rclpy_context):
    with in_process_node("unmounted", mounted_registrar(MOUNT),
                         mount_timeout_s=0.3) as (node, client):
        log = rosout(client, "unmounted")
        for start in (0, 10):  # after a reset: waited for, and warned about, again
            waiting = node.status.counts["waiting_for_mount"]
            _counts_after(node, client, truth_cloud(start), "waiting_for_mount")
            time.sleep(0.3)
            client.publish(truth_cloud(start + 1))
            assert node.mount_source == "none"
            assert node.status.counts["waiting_for_mount"] == waiting + 1
            reset(client, "/unmounted/registration_node/reset")
        assert _warnings_until_reset(client, log, 2, "base_to_lidar is not set") == 2


def test_no_mount_is_no_warning_for_clouds_in_the_base_frame(rclpy_context):
    with in_process_node("in_base", mounted_registrar(MOUNT)) as (node, client):
        log = rosout(client, "in_base")
        client.publish(truth_cloud(0, frame_id="base_link"))
        reset(client, "/in_base/registration_node/reset")
        assert _warnings_until_reset(client, log, 1, "base_to_lidar is not set") == 0
