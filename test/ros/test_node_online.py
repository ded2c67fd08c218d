"""The node's online schedule over DDS: every scan's odometry while the network is busy,
the network's constraint fused later (diagnostics say how many and how late), the retries'
budget from the scan period, and lockstep on request.

The registrar is a stand-in that knows the true motion: its consecutive GICP is off by
1 cm a scan (so that a frame-gap correction shows), its network can be held inside a
registration for as long as a test wants, as a network slower than the LiDAR is.
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np
import pytest
from test_node import (  # (needs rclpy)
    BASE_TO_LIDAR,
    DT_S,
    START_S,
    in_process_node,
    rclpy_context,  # noqa: F401  (a fixture)
    true_pose,
)

from hregnet_core.odometry import FrameGapOdometry, se3_adjoint
from hregnet_core.online import OnlineOdometry
from hregnet_core.refinement import Refined
from hregnet_ros.bags.messages import odometry_pose
from hregnet_ros.harness.client import stamp_s, to_time
from hregnet_ros.node.config import pose_matrix
from hregnet_ros.node.pointcloud2 import xyz_to_cloud

BIAS = np.eye(4)
BIAS[0, 3] = 0.01


@dataclass
class Scan:
    index: int
    pyramid: dict | None = None
    observability: None = None
    refine_input: None = None


class HeldNetworkRegistrar:
    """Scan k is a cloud whose values are all k. ``gate``: the network waits inside every
    registration until it opens."""

    refinement, device, weights_description = "gicp", "cpu", "stand-in"

    def __init__(self):
        self.sensor_poses = [true_pose(k) @ pose_matrix(BASE_TO_LIDAR) for k in range(200)]
        self.gate, self.inside = threading.Event(), threading.Event()
        self.retry_budget_ms = 0.0

    def preprocess(self, points):
        return points

    def truth(self, source, target):
        return np.linalg.inv(self.sensor_poses[target.index]) @ self.sensor_poses[source.index]

    def extract_front(self, points, exclusive=None):
        return Scan(int(round(points[0, 0])))

    def extract_pyramid(self, features):
        features.pyramid = {}
        return features

    def sweep(self, source, target, guess, moves):
        return ""

    def refine(self, source, target, initial):
        truth = self.truth(source, target)
        if source.index - target.index == 1:
            return Refined(truth @ BIAS, 0.8, np.diag([1e2] * 3 + [1e4] * 3), True)
        return Refined(truth, 0.8, np.diag([1e5] * 3 + [1e7] * 3), True)

    def best_refined(self, source, target, guesses):
        return self.refine(source, target, next(iter(guesses.values()))), "network"

    def network_registration(self, source, target):
        self.inside.set()
        assert self.gate.wait(30), "the test never opened the gate"
        transform = self.truth(source, target)
        return SimpleNamespace(layers=[transform] * 3, transform=transform, confidence=0.9)


def cloud(k: int):
    return xyz_to_cloud(np.full((10, 3), float(k)), frame_id="velodyne",
                        stamp=to_time(START_S + k * DT_S))


@pytest.fixture
def held():
    return HeldNetworkRegistrar()


def test_every_scan_has_odometry_while_the_network_is_held_and_its_constraint_comes_later(
        rclpy_context, held):  # noqa: F811
    with in_process_node("online", held, base_to_lidar=BASE_TO_LIDAR,
                         frame_gap=4) as (node, client):
        assert isinstance(node.odometry, OnlineOdometry)
        client.publish(cloud(0))
        client.wait(lambda: node.status.frame_gap_coverage is not None, 10.0,
                    "the network's first pyramid")
        client.publish(cloud(1))
        assert held.inside.wait(10)  # the network is now held inside a registration
        for k in range(2, 12):
            client.publish(cloud(k))  # each waits for its odometry
        assert node.status.counts["processed"] == 12 and node.status.counts["dropped"] == 0
        assert node.odometry.counts["frame_gap_constraints"] == 0
        drifted = odometry_pose(client.odom[-1])
        held.gate.set()
        client.wait(lambda: node.odometry.counts["frame_gap_constraints"] >= 1, 10.0,
                    "the network's constraint")
        values = client.status_values()
        assert float(values["frame_gap_coverage"]) > 0
        assert int(values["network_lag_max"]) == 10  # scan 1's arrived after scan 11's
        assert int(values["network_fused"]) >= 1
        client.publish(cloud(12))
        # 1 cm a scan drifted before the correction; it starts to be taken up at once
        assert (np.linalg.norm(odometry_pose(client.odom[-1])[:3, 3] - true_pose(12)[:3, 3])
                < np.linalg.norm(drifted[:3, 3] - true_pose(11)[:3, 3]))


def test_the_retries_may_take_one_scan_period_unless_set(rclpy_context, held):  # noqa: F811
    held.gate.set()
    with in_process_node("budget", held, base_to_lidar=BASE_TO_LIDAR,
                         frame_gap=4) as (node, client):
        for k in range(3):
            client.publish(cloud(k))
        assert held.retry_budget_ms == pytest.approx(DT_S * 1e3)
    with in_process_node("budget_set", held, base_to_lidar=BASE_TO_LIDAR, frame_gap=4,
                         retry_budget_ms=250.0) as (node, client):
        for k in range(3):
            client.publish(cloud(k))
        assert held.retry_budget_ms == 250.0


def test_the_twist_covariance_is_the_consecutive_registrations_over_dt_squared(
        rclpy_context, held):  # noqa: F811
    held.gate.set()
    floor = [0.002, 0.0003]
    with in_process_node("twist", held, base_to_lidar=BASE_TO_LIDAR, frame_gap=4,
                         twist_covariance=floor) as (node, client):
        for k in range(4):
            client.publish(cloud(k))
    # GICP's information of scan k against k - 1 (the stand-in's), in the base frame
    adjoint = se3_adjoint(pose_matrix(BASE_TO_LIDAR))
    motion = adjoint @ np.diag([1e-2] * 3 + [1e-4] * 3) @ adjoint.T
    for m in client.odom[2:]:  # the first has no velocity; the second's came from a sweep
        twist = np.reshape(m.twist.covariance, (6, 6))
        # (the pose covariance over dt^2 would be twice as large: position_covariance 0.01)
        np.testing.assert_allclose(twist, motion / DT_S ** 2 + np.diag(np.repeat(floor, 3)),
                                   rtol=1e-6,
                                   atol=1e-12)


def test_lockstep_on_request(rclpy_context, held):  # noqa: F811
    held.gate.set()
    with in_process_node("lockstep", held, schedule="lockstep") as (node, client):
        assert type(node.odometry) is FrameGapOdometry


class SlowFrontRegistrar(HeldNetworkRegistrar):
    """Its front end takes 1.5 scan periods a scan (as a heavy scan or a busy CPU does)."""

    def refine(self, source, target, initial):
        if source.index - target.index == 1:
            time.sleep(1.5 * DT_S)
        return super().refine(source, target, initial)


def test_clouds_that_come_while_the_front_end_works_wait_and_each_is_placed(
        rclpy_context):  # noqa: F811
    slow = SlowFrontRegistrar()
    slow.gate.set()
    with in_process_node("queued", slow, base_to_lidar=BASE_TO_LIDAR,
                         frame_gap=4) as (node, client):
        client.publish(cloud(0))
        for k in range(1, 5):  # a burst (DDS delivers late clouds together), the front end
            client.publish(cloud(k), wait_for_odom_s=None)  # three periods behind at its end
            time.sleep(0.5 * DT_S)
        client.wait(lambda: len(client.odom) == 5, 10.0, "every cloud's odometry")
        assert node.status.counts["dropped"] == 0
        assert [round(stamp_s(m) - START_S, 3) for m in client.odom] == [
            round(k * DT_S, 3) for k in range(5)]

