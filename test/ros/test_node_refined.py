"""registration_node on its default, refined path, over DDS: the published pose covariance
against the registration's information and turned into odom's axes, the mount looked up
again after ``~/reset``, ``~/registered_scan`` under an offset, rotated mount.

The registrar is ``CorridorRegistrar``, a GICP-like stand-in with ``refine``: it answers each
pair with the true motion of a LiDAR at ``mount`` on the base, and reports information that
differs by direction, as GICP does in a corridor (weak along the sensor's x). Every
expectation is computed here from the truth, the stand-in's information and the node's
parameters; none is read back from the node.
"""
from __future__ import annotations

from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np
import pytest
from test_node import (  # (needs rclpy)
    DT_S,
    START_S,
    in_process_node,
    rclpy_context,
    reset,
    true_pose,
    world_points,
)
from test_node_tf import MOUNT, publish_static_mount, tf2_msgs
from test_node_views import Views

from hregnet_core.odometry import FrameGapOdometry, VerificationLimits, se3_adjoint
from hregnet_core.online import OnlineOdometry
from hregnet_core.refinement import Refined
from hregnet_core.registrar import Registration
from hregnet_ros.bags.messages import odometry_pose
from hregnet_ros.harness.client import stamp_s, to_time
from hregnet_ros.node.config import pose_matrix
from hregnet_ros.node.pointcloud2 import cloud_to_xyz, xyz_to_cloud

__all__ = ["rclpy_context", "tf2_msgs"]  # fixtures of these tests

# GICP's information [6, 6] (sensor frame, translation first) of the consecutive pair: a
# corridor along the sensor's x (1.6 cm there, 5 mm across); of the frame-gap pair: a cross
# street, firm along x. Both pass the online front end's observability check (0.025).
CORRIDOR = np.diag([4e3, 4e4, 4e4, 1e6, 1e6, 1e6])
CROSS_STREET = np.diag([2e4, 8e3, 2e4, 4e5, 4e5, 4e5])
# the node's own floors, set below the registration's variances so that those show
FLOORS = dict(position_covariance=1e-5, orientation_covariance=1e-7)
# a heading that makes odom's axes differ from the base's (the drive turns on from there)
INITIAL_POSE = [3.0, -1.0, 0.2, 0.0, 0.0, 0.9]
# a second mount for after the reset: elsewhere, turned the other way
OTHER_MOUNT = [-0.5, 0.4, 1.2, 0.0, 0.05, -0.6]


@dataclass
class Scan:
    index: int
    pyramid: dict | None = None
    observability: None = None
    refine_input: None = None  # no GICP cloud: ~/registered_scan shows the points given


class CorridorRegistrar:
    """Scan k is a cloud whose first point's x is k. Every registration (GICP's and the
    network's) returns the true motion of a LiDAR at ``mount`` [4, 4] on the base, with
    CORRIDOR as the consecutive pair's information and CROSS_STREET as any other pair's."""

    refinement, device, weights_description = "gicp", "cpu", "corridor stand-in"

    def __init__(self, mount):
        self.mount, self.retry_budget_ms = pose_matrix(mount), 0.0

    def truth(self, source: Scan, target: Scan) -> np.ndarray:
        sensor = [true_pose(s.index) @ self.mount for s in (target, source)]
        return np.linalg.inv(sensor[0]) @ sensor[1]

    @staticmethod
    def information(source: Scan, target: Scan) -> np.ndarray:
        return CORRIDOR if source.index - target.index == 1 else CROSS_STREET

    def preprocess(self, points):
        return points

    def extract(self, points):
        return Scan(int(round(points[0, 0])))

    def extract_front(self, points, exclusive=None):
        return self.extract(points)

    def extract_pyramid(self, features):
        features.pyramid = {}
        return features

    def refine(self, source, target, initial):
        return Refined(self.truth(source, target), 0.8, self.information(source, target), True)

    def register(self, source, target, guesses=None):
        refined = self.refine(source, target, None)
        return Registration(refined.transform, [refined.transform] * 3, 0.9,
                            fitness=refined.fitness, information=refined.information)

    def best_refined(self, source, target, guesses):
        return self.refine(source, target, None), "network"

    def network_registration(self, source, target):
        transform = self.truth(source, target)
        return SimpleNamespace(layers=[transform] * 3, transform=transform, confidence=0.9)

    def sweep(self, source, target, guess, moves):
        return ""


def marked_cloud(k: int, points: np.ndarray | None = None):
    """Scan k: a first point (k, 0, 0) that names it, then ``points`` [N, 3] (sensor frame)."""
    marked = np.vstack([[k, 0.0, 0.0], np.zeros((9, 3)) if points is None else points])
    return xyz_to_cloud(marked, frame_id="velodyne", stamp=to_time(START_S + k * DT_S))


def odom_pose(k: int, first: int = 0) -> np.ndarray:
    """The true base pose [4, 4] of scan k in odom, for a drive (re)started at scan ``first``."""
    return pose_matrix(INITIAL_POSE) @ np.linalg.inv(true_pose(first)) @ true_pose(k)


def expected_covariance(information: np.ndarray | None, mount, orientation) -> np.ndarray:
    """The pose covariance [6, 6] the node must publish, in odom's axes: the inverse of the
    registration's information plus the odometry's floor, carried from the sensor's right
    perturbation to the base's (``mount``), the node's floors added, both 3x3 blocks turned
    by the base's ``orientation`` [3, 3] in odom. ``information`` None: the floors only."""
    floors = np.diag(np.repeat([FLOORS["position_covariance"],
                                FLOORS["orientation_covariance"]], 3))
    if information is None:
        base = floors
    else:
        odometry_floor = VerificationLimits()
        sensor = np.linalg.inv(information) + np.diag(np.repeat(
            [odometry_floor.position_variance_m2, odometry_floor.orientation_variance_rad2], 3))
        adjoint = se3_adjoint(pose_matrix(mount))
        base = adjoint @ sensor @ adjoint.T + floors
    turn = np.kron(np.eye(2), orientation)
    return turn @ base @ turn.T


SCHEDULES = {  # schedule -> (odometry class, frame_gap, information of scan k's pose)
    "lockstep": (FrameGapOdometry, 2,
                 lambda k: None if k == 0 else CORRIDOR if k == 1 else CORRIDOR + CROSS_STREET),
    "online": (OnlineOdometry, 4, lambda k: None if k == 0 else CORRIDOR),
}


@pytest.mark.parametrize("schedule", SCHEDULES)
def test_pose_covariance_is_the_registration_s_inverse_information_in_odom_axes(
        rclpy_context, schedule):  # noqa: F811
    # lockstep: from scan 2 on the consecutive and frame-gap constraints are fused, their
    # information adds up; online: each published pose is the front end's consecutive GICP
    kind, frame_gap, information = SCHEDULES[schedule]
    with in_process_node(f"covariance_{schedule}", CorridorRegistrar(MOUNT), schedule=schedule,
                         frame_gap=frame_gap, base_to_lidar=MOUNT, initial_pose=INITIAL_POSE,
                         **FLOORS) as (node, client):
        assert type(node.odometry) is kind
        for k in range(6):
            client.publish(marked_cloud(k))
    for k, m in enumerate(client.odom[-6:]):
        pose = odometry_pose(m)
        np.testing.assert_allclose(pose, odom_pose(k), atol=1e-6)
        published = np.reshape(m.pose.covariance, (6, 6))
        expected = expected_covariance(information(k), MOUNT, pose[:3, :3])
        np.testing.assert_allclose(published, expected, rtol=1e-5, atol=1e-12, err_msg=f"{k}")
        if k > 0:  # the check tells apart the floors alone, and the base frame's axes
            for wrong in (expected_covariance(None, MOUNT, pose[:3, :3]),
                          expected_covariance(information(k), MOUNT, np.eye(3))):
                assert np.abs(wrong - published).max() > 1e-2 * np.abs(published).max()


def test_the_mount_is_looked_up_again_after_reset(rclpy_context, tf2_msgs):  # noqa: F811
    # no base_to_lidar: the mount comes from /tf_static; after ~/reset another one is latched
    registrar = CorridorRegistrar(MOUNT)
    with in_process_node("remount", registrar, initial_pose=INITIAL_POSE) as (node, client):
        latches = []
        for first, mount in ((0, MOUNT), (10, OTHER_MOUNT)):
            latches.append(publish_static_mount(client, tf2_msgs, "base_link", "velodyne",
                                                mount))
            client.wait(lambda mount=mount: _latched(node, mount), 10.0,
                        "the node to receive the mount on /tf_static")
            registrar.mount = pose_matrix(mount)  # the LiDAR now sits there
            if first:
                reset(client, "/remount/registration_node/reset")
            for k in range(first, first + 4):
                client.publish(marked_cloud(k))
            assert node.mount_source == "tf"
            for k, m in zip(range(first, first + 4), client.odom[-4:]):
                np.testing.assert_allclose(odometry_pose(m), odom_pose(k, first), atol=1e-6,
                                           err_msg=f"scan {k} with mount {mount}")
        for latch in latches:
            client.node.destroy_publisher(latch)


def _latched(node, mount) -> bool:
    found = node.transforms.lookup("base_link", "velodyne")
    return found is not None and np.allclose(found, pose_matrix(mount), atol=1e-9)


def test_registered_scan_lands_in_odom_where_the_truth_says_under_an_offset_rotated_mount(
        rclpy_context):  # noqa: F811
    world = world_points()[::20]  # in odom: the frame of INITIAL_POSE
    with in_process_node("registered", CorridorRegistrar(MOUNT), base_to_lidar=MOUNT,
                         initial_pose=INITIAL_POSE) as (node, client):
        views = Views(node, client)
        visible = {}
        for k in range(4):
            sensor = odom_pose(k) @ pose_matrix(MOUNT)  # the LiDAR's true pose in odom
            seen = (world - sensor[:3, 3]) @ sensor[:3, :3]
            near = np.linalg.norm(seen, axis=1) < 60.0
            visible[k] = world[near]
            client.publish(marked_cloud(k, seen[near]))
        client.wait(lambda: len(views.scans) >= 4, 10.0, "the registered scan of every scan")
    for scan in views.scans[-4:]:
        k = round((stamp_s(scan) - START_S) / DT_S)
        assert scan.header.frame_id == "odom" and len(visible[k]) > 100
        sensor = odom_pose(k) @ pose_matrix(MOUNT)
        marker = sensor[:3, :3] @ [k, 0.0, 0.0] + sensor[:3, 3]  # the first point, (k, 0, 0)
        # every other point lands on the world point it was seen from
        np.testing.assert_allclose(cloud_to_xyz(scan), np.vstack([marker, visible[k]]),
                                   atol=1e-4)
