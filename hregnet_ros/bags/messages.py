"""ROS 2 messages for bags, built and read with the rosbags type store (no ROS install needed).

Poses are 4x4 homogeneous matrices (float64); stamps are integer nanoseconds.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

CLOUD_TYPE = "sensor_msgs/msg/PointCloud2"
ODOMETRY_TYPE = "nav_msgs/msg/Odometry"
TF_TYPE = "tf2_msgs/msg/TFMessage"


@lru_cache(maxsize=1)
def typestore():
    """The ROS 2 Jazzy message definitions shipped with rosbags."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def header(stamp_ns: int, frame_id: str):
    """std_msgs/Header at ``stamp_ns``."""
    types = typestore().types
    stamp = types["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9)
    return types["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)


def stamp_ns(msg_header) -> int:
    """Integer nanoseconds of a Header's stamp."""
    return int(msg_header.stamp.sec) * 10**9 + int(msg_header.stamp.nanosec)


def point_cloud(points: np.ndarray, stamp: int, frame_id: str,
                times_s: np.ndarray | None = None):
    """sensor_msgs/PointCloud2 of KITTI points [N, 4] (x, y, z, intensity): float32, 16 bytes;
    with ``times_s [N]`` (each point's time from ``stamp``, s) a float32 ``time`` field too,
    20 bytes, as velodyne_pointcloud writes it.

    The rosbags twin of :func:`hregnet_ros.node.pointcloud2.xyz_to_cloud` (which builds the rclpy
    message), so bags can be written without a ROS install.
    """
    from hregnet_ros.node.pointcloud2 import FLOAT32

    types = typestore().types
    names = ["x", "y", "z", "intensity"]
    points = np.asarray(points, dtype="<f4")
    if times_s is not None:
        points = np.column_stack([points, np.asarray(times_s, dtype="<f4")])
        names.append("time")
    points = np.ascontiguousarray(points)
    fields = [types["sensor_msgs/msg/PointField"](name=name, offset=4 * i, datatype=FLOAT32,
                                                   count=1)
              for i, name in enumerate(names)]
    step = 4 * len(names)
    return types[CLOUD_TYPE](
        header=header(stamp, frame_id), height=1, width=len(points), fields=fields,
        is_bigendian=False, point_step=step, row_step=step * len(points),
        data=points.reshape(-1).view(np.uint8), is_dense=bool(np.isfinite(points).all()))


def _translation_rotation(pose: np.ndarray, point_type: str) -> tuple[object, object]:
    """Pose [4, 4] -> (``point_type`` message of its translation, geometry_msgs/Quaternion)."""
    from scipy.spatial.transform import Rotation

    types = typestore().types
    t, q = pose[:3, 3], Rotation.from_matrix(pose[:3, :3]).as_quat()  # x, y, z, w
    return (types[point_type](x=t[0], y=t[1], z=t[2]),
            types["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]))


def odometry(pose: np.ndarray, stamp: int, frame_id: str, child_frame_id: str):
    """nav_msgs/Odometry holding ``pose`` [4, 4] of ``child_frame_id`` in ``frame_id``."""
    types = typestore().types
    position, orientation = _translation_rotation(pose, "geometry_msgs/msg/Point")
    msg_pose = types["geometry_msgs/msg/Pose"](position=position, orientation=orientation)
    zero = types["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
    return types[ODOMETRY_TYPE](
        header=header(stamp, frame_id), child_frame_id=child_frame_id,
        pose=types["geometry_msgs/msg/PoseWithCovariance"](pose=msg_pose, covariance=np.zeros(36)),
        twist=types["geometry_msgs/msg/TwistWithCovariance"](
            twist=types["geometry_msgs/msg/Twist"](linear=zero, angular=zero),
            covariance=np.zeros(36)))


def odometry_pose(msg) -> np.ndarray:
    """The pose [4, 4] float64 held by a nav_msgs/Odometry."""
    from hregnet_ros.node.config import quaternion_pose

    return quaternion_pose(msg.pose.pose.position, msg.pose.pose.orientation)


def static_transform(pose: np.ndarray, stamp: int, parent: str, child: str):
    """tf2_msgs/TFMessage with one transform: ``child``'s pose [4, 4] in ``parent``."""
    types = typestore().types
    translation, rotation = _translation_rotation(pose, "geometry_msgs/msg/Vector3")
    transform = types["geometry_msgs/msg/Transform"](translation=translation, rotation=rotation)
    stamped = types["geometry_msgs/msg/TransformStamped"](
        header=header(stamp, parent), child_frame_id=child, transform=transform)
    return types[TF_TYPE](transforms=[stamped])
