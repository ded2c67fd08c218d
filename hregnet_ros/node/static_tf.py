"""The LiDAR's mount from ``/tf_static``, without tf2_ros.

``StaticTransforms`` keeps the latest static transform of each child frame, as they arrive on
``/tf_static`` (transient-local: a late subscriber still gets every broadcaster's last
message), and chains them from a child frame up to one of its ancestors. A mount that moves
(on ``/tf``) is not followed: the mount is read once, before the first scan.
"""
from __future__ import annotations

import threading

import numpy as np

from hregnet_ros.node.messages import transform_matrix

# what the subscription must offer to receive every static broadcaster's latest message
TF_STATIC_DEPTH = 100


def tf_static_qos():
    """Reliable, transient-local QoS: that of tf2's static broadcasters and listeners."""
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(depth=TF_STATIC_DEPTH, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


class StaticTransforms:
    """Static transforms by child frame; ``add`` and ``lookup`` may run on different threads."""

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
        """Pose [4, 4] of ``child`` in ``parent``, an ancestor of it; None if not connected."""
        pose, frame, seen = np.eye(4), child, set()
        with self._lock:
            while frame != parent:
                if frame in seen or frame not in self._parent:
                    return None
                seen.add(frame)
                frame, up = self._parent[frame]
                pose = up @ pose
        return pose


def same_mount(a: np.ndarray, b: np.ndarray, tolerance_m: float = 1e-3,
               tolerance_rad: float = 1e-3) -> bool:
    """Whether two mounts [4, 4] agree within a millimetre and a milliradian (YAML rounding)."""
    delta = np.linalg.inv(a) @ b
    angle = np.arccos(np.clip((np.trace(delta[:3, :3]) - 1) / 2, -1.0, 1.0))
    return bool(np.linalg.norm(delta[:3, 3]) <= tolerance_m and angle <= tolerance_rad)
