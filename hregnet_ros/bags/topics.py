"""The topics, frames and offered QoS of the project's bags (kitti2bag writes them; the
replay, the bag source and the report read them)."""
from __future__ import annotations

CLOUD_TOPIC = "/kitti/velodyne_points"
GROUND_TRUTH_TOPIC = "/kitti/ground_truth"
TF_STATIC_TOPIC = "/tf_static"
LIDAR_FRAME = "velodyne"
BASE_FRAME = "base_link"
WORLD_FRAME = "world"
# 2011-09-30 00:00 UTC, when KITTI was recorded: a fixed epoch keeps bags reproducible.
START_EPOCH_NS = 1_317_340_800 * 10**9
KEYPOINTS_TOPIC = "/registration_node/keypoints"  # the node's ~/keypoints, under its name


def sensor_data_qos():
    """Best effort, volatile, keep-last-5: how LiDAR drivers offer their clouds (ROS 2's
    sensor data profile), so that ``ros2 bag play`` offers the bag's clouds the same way."""
    return qos_profile(depth=5, reliable=False)


def latched_qos():
    """Reliable, transient-local, keep-last-1: how ``/tf_static`` is offered in ROS 2."""
    return qos_profile(depth=1, reliable=True, transient_local=True)


def qos_profile(depth: int, reliable: bool, transient_local: bool = False):
    """A rosbag2 offered QoS profile (keep last ``depth``, default deadlines and liveliness)."""
    from rosbags.interfaces import (
        Qos,
        QosDurability,
        QosHistory,
        QosLiveliness,
        QosReliability,
        QosTime,
    )

    never = QosTime(sec=0, nsec=0)
    return Qos(history=QosHistory.KEEP_LAST, depth=depth,
               reliability=QosReliability.RELIABLE if reliable else QosReliability.BEST_EFFORT,
               durability=(QosDurability.TRANSIENT_LOCAL if transient_local
                           else QosDurability.VOLATILE),
               deadline=never, lifespan=never, liveliness=QosLiveliness.AUTOMATIC,
               liveliness_lease_duration=never, avoid_ros_namespace_conventions=False)
