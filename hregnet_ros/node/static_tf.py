"""The LiDAR's mount from TF: the pose of one frame of the tree in any other.

``transform_lookup`` picks what the node looks it up in: tf2_ros's ``Buffer`` and
``TransformListener`` where tf2_ros imports (every ROS 2 install), else a ``TransformTree``
fed by ``/tf_static`` (transient-local: a late subscriber still gets every static
broadcaster's last message) and ``/tf`` (volatile: the latest transform of each edge), for
the install from PyPI, which has tf2_msgs but no tf2_ros. Either answers
``lookup(parent, child)``: the pose [4, 4] of ``child`` in ``parent``, composed through
their common ancestor, or None while the tree does not connect them.
"""
from __future__ import annotations

import threading

import numpy as np

from hregnet_ros.node.messages import transform_matrix

# what the subscriptions must offer to receive every broadcaster's latest message
TF_STATIC_DEPTH = 100
TF_DEPTH = 100  # tf2_ros's own listener's


def tf_static_qos():
    """Reliable, transient-local QoS: that of tf2's static broadcasters and listeners."""
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(depth=TF_STATIC_DEPTH, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


def tf_qos():
    """Reliable, volatile QoS: that of tf2's broadcasters and listeners on /tf."""
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(depth=TF_DEPTH, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


class TransformTree:
    """The latest transform of each child frame; ``add`` and ``lookup`` may run on different
    threads."""

    def __init__(self):
        self._parent: dict[str, tuple[str, np.ndarray]] = {}  # child -> (parent, [4, 4])
        self._lock = threading.Lock()

    def add(self, msg) -> None:
        """Take the transforms of a tf2_msgs/TFMessage (newer ones replace older ones)."""
        with self._lock:
            for t in msg.transforms:
                self._parent[t.child_frame_id] = (t.header.frame_id,
                                                  transform_matrix(t.transform))

    def lookup(self, parent: str, child: str) -> np.ndarray | None:
        """Pose [4, 4] of ``child`` in ``parent``; None if the tree does not connect them."""
        with self._lock:
            up_from_child, up_from_parent = self._ancestors(child), self._ancestors(parent)
        common = next((frame for frame in up_from_child if frame in up_from_parent), None)
        if common is None:
            return None
        return np.linalg.inv(up_from_parent[common]) @ up_from_child[common]

    def _ancestors(self, frame: str) -> dict[str, np.ndarray]:
        """``frame`` and each frame above it, nearest first -> its pose [4, 4] in each."""
        poses, pose = {frame: np.eye(4)}, np.eye(4)
        while frame in self._parent:
            frame, up = self._parent[frame]
            if frame in poses:  # a loop: not a tree above here
                break
            pose = up @ pose
            poses[frame] = pose
        return poses


class Tf2Lookup:
    """tf2_ros's Buffer, filled by a TransformListener on ``node`` (spun by its executor)."""

    def __init__(self, node, tf2_ros):
        self._error = tf2_ros.TransformException
        self.buffer = tf2_ros.Buffer()
        self.listener = tf2_ros.TransformListener(self.buffer, node)

    def lookup(self, parent: str, child: str) -> np.ndarray | None:
        """Pose [4, 4] of ``child`` in ``parent``, at the latest time TF has both; None
        while it cannot say."""
        from rclpy.time import Time

        try:
            transform = self.buffer.lookup_transform(parent, child, Time())
        except self._error:
            return None
        return transform_matrix(transform.transform)

    def close(self) -> None:
        """Stop listening (the listener's subscriptions go)."""
        self.listener.unregister()


class SubscribedTree(TransformTree):
    """A TransformTree fed by ``node``'s subscriptions to /tf_static and /tf (``tf_message``:
    tf2_msgs/TFMessage)."""

    def __init__(self, node, tf_message):
        super().__init__()
        self._node = node
        self._subscriptions = [
            node.create_subscription(tf_message, "/tf_static", self.add, tf_static_qos()),
            node.create_subscription(tf_message, "/tf", self.add, tf_qos())]

    def close(self) -> None:
        """Stop listening (the subscriptions go)."""
        for subscription in self._subscriptions:
            self._node.destroy_subscription(subscription)
        self._subscriptions.clear()


def transform_lookup(node, tf_message):
    """What ``node`` looks transforms up in: a Tf2Lookup where tf2_ros imports, else a
    SubscribedTree (``tf_message``: tf2_msgs/TFMessage), else None (neither is installed).
    Either's ``close`` ends its subscriptions."""
    try:
        import tf2_ros
    except ImportError:
        tf2_ros = None
    if tf2_ros is not None:
        return Tf2Lookup(node, tf2_ros)
    if tf_message is None:
        return None
    return SubscribedTree(node, tf_message)


def same_mount(a: np.ndarray, b: np.ndarray, tolerance_m: float = 1e-3,
               tolerance_rad: float = 1e-3) -> bool:
    """Whether two mounts [4, 4] agree within a millimetre and a milliradian (YAML rounding)."""
    delta = np.linalg.inv(a) @ b
    angle = np.arccos(np.clip((np.trace(delta[:3, :3]) - 1) / 2, -1.0, 1.0))
    return bool(np.linalg.norm(delta[:3, 3]) <= tolerance_m and angle <= tolerance_rad)
