"""The ROS 2 side of ``hregnet replay``: the node under test and the player that feeds it.

The node runs as a ``hregnet_ros.harness.process.NodeProcess``. :class:`Player` latches the
bag's ``/tf_static`` (so the node finds the LiDAR's mount before the first scan, as on the
robot), publishes ``/clock`` and serialized clouds straight from the bag and records the
node's odometry, keyed by stamp, with the wall time it arrived, and its keypoints.
"""
from __future__ import annotations

import os
import re
import sys
import threading
import time
from dataclasses import dataclass

import rclpy
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry
from rclpy.duration import Duration
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import PointCloud2

from hregnet_core.errors import HRegNetError
from hregnet_ros.bags import messages as msgs
from hregnet_ros.bags.topics import KEYPOINTS_TOPIC
from hregnet_ros.harness.process import DISCOVERY_RANGE, NodeProcess, ros_environment
from hregnet_ros.node.dds import use_large_cloud_transport
from hregnet_ros.node.status import COUNTERS, ONLINE_VALUES, STATUS_SUFFIX

PARAM_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_.]*$")
TF_STATIC_MATCH_S = 2.0  # a node without tf2_msgs never subscribes to /tf_static
TF_STATIC_ACK_S = 5.0


def node_arguments(cloud_topic: str, odom_topic: str, params: list[str]) -> list[str]:
    """``--ros-args`` for bag playback: sim time, reliable QoS, the user's ``NAME=VALUE``."""
    args = ["--ros-args", "-p", "use_sim_time:=true", "-p", "qos:=reliable"]
    for param in params:
        name, sep, value = param.partition("=")
        if not sep or not PARAM_NAME.match(name):
            raise HRegNetError(f"--param {param!r} is not NAME=VALUE with a ROS parameter name")
        args += ["-p", f"{name}:={value}"]
    return args + ["-r", f"points:={cloud_topic}", "-r", f"odom:={odom_topic}"]


@dataclass(frozen=True)
class Received:
    """One odometry message of the node: when it arrived and its serialized bytes."""

    wall_s: float
    raw: bytes


class Player:
    """An rclpy node publishing ``/clock`` and clouds, subscribed to the odometry topic.

    ``static_transforms`` (serialized tf2_msgs/TFMessage, the bag's ``/tf_static``) are
    published at once, reliable and transient local, all of them kept for late joiners.
    ``received`` maps stamp ns -> :class:`Received`; ``keypoints`` maps stamp ns -> the
    serialized keypoints cloud; ``node_counts`` holds the node's counters (see
    ``node_status.COUNTERS``) from its latest ``/diagnostics``.
    """

    def __init__(self, cloud_topic: str, odom_topic: str,
                 keypoints_topic: str = KEYPOINTS_TOPIC, static_transforms: list[bytes] = ()):
        os.environ.setdefault(DISCOVERY_RANGE, ros_environment()[DISCOVERY_RANGE])
        use_large_cloud_transport()
        self.received: dict[int, Received] = {}
        self.keypoints: dict[int, bytes] = {}
        self.node_counts: dict[str, int] = {}
        self._arrived = threading.Condition()
        self._context = rclpy.Context()
        rclpy.init(context=self._context)
        self.node = rclpy.create_node("hregnet_replay", context=self._context)
        reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self._tf_static = self._latch(list(static_transforms))
        self._clock = self.node.create_publisher(Clock, "/clock", reliable)
        self._clouds = self.node.create_publisher(PointCloud2, cloud_topic, reliable)
        self._odom = self.node.create_subscription(
            Odometry, odom_topic, self._on_odometry, QoSProfile(depth=1000), raw=True)
        self._keypoints = self.node.create_subscription(
            PointCloud2, keypoints_topic, self._on_keypoints, QoSProfile(depth=100), raw=True)
        self._diagnostics = self.node.create_subscription(
            DiagnosticArray, "/diagnostics", self._on_diagnostics, 10)
        self._executor = SingleThreadedExecutor(context=self._context)
        self._executor.add_node(self.node)
        self._spin = threading.Thread(target=self._executor.spin, daemon=True)
        self._spin.start()

    def _latch(self, static_transforms: list[bytes]):
        """Publish ``static_transforms`` on a latched ``/tf_static``; -> its publisher or None."""
        if not static_transforms:
            return None
        try:
            from tf2_msgs.msg import TFMessage
        except ImportError:
            print("hregnet replay: warning: tf2_msgs is not importable, so the bag's /tf_static "
                  "is not played: the node's LiDAR mount is base_to_lidar or the identity",
                  file=sys.stderr)
            return None
        latched = QoSProfile(depth=len(static_transforms),
                             reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        publisher = self.node.create_publisher(TFMessage, "/tf_static", latched)
        for raw in static_transforms:
            publisher.publish(raw)
        return publisher

    def _on_odometry(self, raw: bytes) -> None:
        odom = msgs.typestore().deserialize_cdr(raw, msgs.ODOMETRY_TYPE)
        with self._arrived:
            self.received[msgs.stamp_ns(odom.header)] = Received(time.monotonic(), bytes(raw))
            self._arrived.notify_all()

    def _on_keypoints(self, raw: bytes) -> None:
        cloud = msgs.typestore().deserialize_cdr(raw, msgs.CLOUD_TYPE)
        with self._arrived:
            self.keypoints[msgs.stamp_ns(cloud.header)] = bytes(raw)

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        for status in msg.status:
            if status.name.endswith(STATUS_SUFFIX):
                counts = {kv.key: int(kv.value) for kv in status.values if kv.key in COUNTERS}
                counts.update((kv.key, float(kv.value)) for kv in status.values
                              if kv.key in ONLINE_VALUES)
                with self._arrived:
                    self.node_counts = counts
                    self._arrived.notify_all()

    def wait_for_node_counts(self, processed: int, timeout_s: float) -> dict[str, int]:
        """The node's counters once its diagnostics cover ``processed`` scans (or at timeout)."""
        with self._arrived:
            self._arrived.wait_for(lambda: self.node_counts.get("processed", 0) >= processed,
                                   timeout_s)
            return dict(self.node_counts)

    def wait_for_node(self, timeout_s: float, node: NodeProcess | None) -> None:
        """Until the node subscribes to the clouds and publishes odometry, or raise; then
        until its ``/tf_static`` subscription has acknowledged the latched transforms."""
        deadline = time.monotonic() + timeout_s
        while (self._clouds.get_subscription_count() == 0
               or self._odom.get_publisher_count() == 0):
            if node is not None and not node.alive():
                raise HRegNetError(node.exit_message())
            if time.monotonic() > deadline:
                raise HRegNetError(f"no registration_node answered on {self._clouds.topic_name} "
                                   f"and {self._odom.topic_name} within {timeout_s:.0f} s")
            time.sleep(0.1)
        if self._tf_static is not None:
            matched = time.monotonic() + TF_STATIC_MATCH_S
            while self._tf_static.get_subscription_count() == 0 and time.monotonic() < matched:
                time.sleep(0.05)
            self._tf_static.wait_for_all_acked(Duration(seconds=TF_STATIC_ACK_S))

    def publish(self, stamp: int, raw_cloud: bytes) -> float:
        """Advance ``/clock`` to ``stamp`` (ns), publish the cloud; -> wall time (s) sent."""
        self._clock.publish(Clock(clock=Time(sec=stamp // 10**9, nanosec=stamp % 10**9)))
        self._clouds.publish(raw_cloud)
        return time.monotonic()

    def wait_for(self, stamp: int, timeout_s: float) -> Received | None:
        """The odometry stamped ``stamp``, waiting up to ``timeout_s``; None if it never came."""
        with self._arrived:
            self._arrived.wait_for(lambda: stamp in self.received, timeout_s)
            return self.received.get(stamp)

    def close(self) -> None:
        """Stop spinning, destroy the node and shut its ROS context down."""
        self._executor.shutdown()
        self.node.destroy_node()
        rclpy.shutdown(context=self._context)
        self._spin.join(timeout=5)
