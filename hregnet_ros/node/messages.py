"""OdometryStep -> nav_msgs/Odometry and geometry_msgs/TransformStamped (REP 105 frames), and
the point clouds shown beside them (keypoints, the registered scan)."""
from __future__ import annotations

import numpy as np
from geometry_msgs.msg import Quaternion, TransformStamped, Vector3
from nav_msgs.msg import Odometry

from hregnet_core.odometry import OdometryStep, body_twist
from hregnet_ros.node.config import quaternion_pose

UNKNOWN_VARIANCE = 1e6  # twist of the first scan after a (re)start: no velocity known yet


def quaternion(rotation: np.ndarray) -> Quaternion:
    """Rotation matrix [3, 3] -> geometry_msgs/Quaternion."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(rotation).as_quat()
    return Quaternion(x=float(x), y=float(y), z=float(z), w=float(w))


def transform_message(pose: np.ndarray, stamp, parent: str, child: str) -> TransformStamped:
    """Pose [4, 4] of ``child`` in ``parent`` -> TransformStamped."""
    msg = TransformStamped()
    msg.header.stamp, msg.header.frame_id, msg.child_frame_id = stamp, parent, child
    x, y, z = (float(v) for v in pose[:3, 3])
    msg.transform.translation = Vector3(x=x, y=y, z=z)
    msg.transform.rotation = quaternion(pose[:3, :3])
    return msg


def transform_matrix(transform) -> np.ndarray:
    """geometry_msgs/Transform -> [4, 4] (the inverse of :func:`transform_message`'s)."""
    return quaternion_pose(transform.translation, transform.rotation)


def step_covariance(step: OdometryStep, config) -> np.ndarray:
    """Covariance [6, 6] (x y z roll pitch yaw) of the scan's motion in the base frame.

    A refined registration carries its own (GICP's information, plus the configured
    variances as a floor); the network alone gets the configured variances; a fallback
    gets them times ``config.fallback_covariance_scale``.
    """
    floor = np.diag(np.repeat([config.position_covariance, config.orientation_covariance], 3))
    if step.fallback:
        return floor * config.fallback_covariance_scale
    if step.covariance is None:
        return floor
    return step.covariance + floor


def twist_covariance(step: OdometryStep, config, dt_s: float) -> np.ndarray:
    """Covariance [6, 6] of the twist over the ``dt_s`` since the previous scan, base frame.

    Where GICP registered the scan against the previous one, that registration's own
    covariance over dt^2 plus ``config.twist_covariance`` (linear, angular) on the diagonal
    (a fused or frame-gap pose keeps the fused estimate's pose covariance; the twist is the
    consecutive motion's); elsewhere (a fallback, the network alone) the pose covariance
    over dt^2.
    """
    if step.fallback or step.motion_covariance is None:
        return step_covariance(step, config) / dt_s ** 2
    return step.motion_covariance / dt_s ** 2 + np.diag(np.repeat(config.twist_covariance, 3))


def odometry_message(step: OdometryStep, previous: OdometryStep | None, stamp, config) -> Odometry:
    """Odometry of ``config.base_frame`` in ``config.odom_frame`` at ``stamp``.

    The pose covariance is that of this scan's registration, turned into the odom frame's
    axes (header.frame_id); the twist and its covariance are in the base frame
    (child_frame_id, REP 105), from the motion since ``previous``.
    """
    msg = Odometry()
    msg.header.stamp, msg.header.frame_id = stamp, config.odom_frame
    msg.child_frame_id = config.base_frame
    pose = msg.pose.pose
    pose.position.x, pose.position.y, pose.position.z = (float(v) for v in step.pose[:3, 3])
    pose.orientation = quaternion(step.pose[:3, :3])
    body_cov = step_covariance(step, config)
    rotate = np.kron(np.eye(2), step.pose[:3, :3])  # both blocks into the odom axes
    msg.pose.covariance = (rotate @ body_cov @ rotate.T).ravel().tolist()
    if previous is None:
        msg.twist.covariance = np.diag(np.full(6, UNKNOWN_VARIANCE)).ravel().tolist()
        return msg
    dt_s = step.stamp_s - previous.stamp_s
    linear, angular = body_twist(previous.pose, step.pose, dt_s)
    msg.twist.twist.linear = Vector3(**dict(zip("xyz", map(float, linear))))
    msg.twist.twist.angular = Vector3(**dict(zip("xyz", map(float, angular))))
    msg.twist.covariance = twist_covariance(step, config, dt_s).ravel().tolist()
    return msg


KEYPOINT_FIELDS = ("x", "y", "z", "sigma")


def keypoints_message(features, header):
    """The network's layer-1 keypoints of a scan -> PointCloud2 (x y z sigma) in its frame.

    ``features`` is the scan's ScanFeatures (``pyramid["xyz_1"] [1, M, 3]`` and
    ``pyramid["sigmas_1"] [1, M]``, the detector's uncertainty); None for a registrar
    without a feature pyramid.
    """
    from hregnet_ros.node.pointcloud2 import float32_cloud

    pyramid = getattr(features, "pyramid", None)
    if pyramid is None:
        return None
    xyz = pyramid["xyz_1"][0].float().cpu().numpy()
    sigma = pyramid["sigmas_1"][0].float().cpu().numpy()
    return float32_cloud(np.c_[xyz, sigma], KEYPOINT_FIELDS, frame_id=header.frame_id,
                         stamp=header.stamp)


def registered_scan_message(points: np.ndarray, sensor_pose: np.ndarray, stamp, odom_frame: str):
    """Points [N, 3] of the sensor frame moved by ``sensor_pose`` [4, 4] -> PointCloud2 in
    ``odom_frame``."""
    from hregnet_ros.node.pointcloud2 import xyz_to_cloud

    moved = points[:, :3] @ sensor_pose[:3, :3].T + sensor_pose[:3, 3]
    return xyz_to_cloud(moved, frame_id=odom_frame, stamp=stamp)
