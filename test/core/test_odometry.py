"""Frame-gap odometry, driven by a fake registrar that knows the true poses."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hregnet_core.odometry import FrameGapOdometry, PlausibilityLimits, body_twist

DT_S = 0.1


def pose(x, y=0.0, yaw=0.0, z=0.0):
    m = np.eye(4)
    m[:3, :3] = Rotation.from_euler("z", yaw).as_matrix()
    m[:3, 3] = x, y, z
    return m


@dataclass
class FakeResult:
    transform: np.ndarray
    confidence: float


class FakeRegistrar:
    """Scan i is ``scan(i)``; its true sensor pose is ``sensor_poses[i]``."""

    def __init__(self, sensor_poses):
        self.sensor_poses = sensor_poses
        self.extracted, self.pairs, self.override = [], [], {}

    def extract(self, points):
        if len(points) < 3:
            raise ValueError("too few points")
        self.extracted.append(int(points[0, 0]))
        return int(points[0, 0])

    def register(self, source, target):
        self.pairs.append((source, target))
        if source in self.override:
            return self.override[source]()
        truth = np.linalg.inv(self.sensor_poses[target]) @ self.sensor_poses[source]
        return FakeResult(truth, 0.9)


def scan(i):
    return np.full((10, 3), float(i))


def drive(n):
    """A car at 10 m/s, turning at 0.2 rad/s."""
    return [pose(10 * DT_S * i * math.cos(0.1 * DT_S * i), 10 * DT_S * i * math.sin(0.1 * DT_S * i),
                 0.2 * DT_S * i) for i in range(n)]


def test_each_scan_is_registered_against_the_scan_frame_gap_earlier():
    truth = drive(12)
    registrar = FakeRegistrar(truth)
    odometry = FrameGapOdometry(registrar, frame_gap=4, initial_pose=truth[0])
    steps = [odometry.process(scan(i), i * DT_S) for i in range(12)]
    # the oldest scan while fewer than frame_gap are held, then exactly k - frame_gap
    assert registrar.pairs == [(k, 0) for k in range(1, 5)] + [(k, k - 4) for k in range(5, 12)]
    assert registrar.extracted == list(range(12))  # each scan's features computed once
    for step, true_pose in zip(steps, truth):
        np.testing.assert_allclose(step.pose, true_pose, atol=1e-9)
        assert not step.fallback
    assert [s.target_index for s in steps] == [None, 0, 0, 0, 0] + list(range(1, 8))


def test_poses_are_of_the_base_frame_when_the_sensor_is_mounted_elsewhere():
    base_to_lidar = pose(1.2, 0.3, yaw=0.5, z=1.7)
    truth = drive(8)
    registrar = FakeRegistrar([p @ base_to_lidar for p in truth])
    odometry = FrameGapOdometry(registrar, frame_gap=3, initial_pose=truth[0],
                                base_to_sensor=base_to_lidar)
    last = [odometry.process(scan(i), i * DT_S) for i in range(8)][-1]
    np.testing.assert_allclose(last.pose, truth[-1], atol=1e-9)


@pytest.mark.parametrize("failure, reason", [
    (lambda: FakeResult(np.full((4, 4), np.nan), 0.9), "non-finite"),
    (lambda: FakeResult(np.eye(4), 0.01), "confidence"),
    (lambda: FakeResult(pose(100.0), 0.9), "speed"),
    (lambda: FakeResult(pose(0.0, yaw=2.0), 0.9), "rotation rate"),
    (lambda: (_ for _ in ()).throw(RuntimeError("SVD did not converge")), "RuntimeError"),
])
def test_implausible_registration_falls_back_to_constant_velocity(failure, reason):
    truth = [pose(1.0 * i) for i in range(6)]  # 10 m/s in a straight line
    registrar = FakeRegistrar(truth)
    registrar.override[4] = failure
    odometry = FrameGapOdometry(registrar, frame_gap=2, initial_pose=truth[0],
                                limits=PlausibilityLimits(min_confidence=0.1, max_speed_mps=40.0,
                                                          max_yaw_rate_radps=1.0))
    steps = [odometry.process(scan(i), i * DT_S) for i in range(6)]
    assert steps[4].fallback and reason in steps[4].reason
    np.testing.assert_allclose(steps[4].pose, truth[4], atol=1e-9)  # predicted, not registered
    assert not steps[5].fallback
    np.testing.assert_allclose(steps[5].pose, truth[5], atol=1e-9)


def test_prediction_scales_with_the_time_since_the_last_scan():
    truth = {0: pose(0.0), 1: pose(1.0), 3: pose(3.0)}
    registrar = FakeRegistrar(truth)
    registrar.override[3] = lambda: FakeResult(np.eye(4), 0.0)
    odometry = FrameGapOdometry(registrar, frame_gap=5, limits=PlausibilityLimits(0.5))
    for i in (0, 1, 3):  # scan 2 was dropped: twice the time, twice the motion
        step = odometry.process(scan(i), i * DT_S)
    assert step.fallback
    np.testing.assert_allclose(step.pose, truth[3], atol=1e-9)


def test_reset_starts_again_at_the_initial_pose():
    truth = drive(5)
    odometry = FrameGapOdometry(FakeRegistrar(truth), frame_gap=2, initial_pose=pose(5.0))
    for i in range(3):
        odometry.process(scan(i), i * DT_S)
    odometry.reset()
    step = odometry.process(scan(3), 0.0)  # earlier stamps are fine after a reset
    assert step.index == 0 and step.target_index is None
    np.testing.assert_allclose(step.pose, pose(5.0))


def test_bad_scans_raise_value_error_and_leave_the_state_alone():
    truth = drive(4)
    registrar = FakeRegistrar(truth)
    odometry = FrameGapOdometry(registrar, frame_gap=2, initial_pose=truth[0])
    odometry.process(scan(0), 0.0)
    odometry.process(scan(1), DT_S)
    with pytest.raises(ValueError, match="too few"):
        odometry.process(np.zeros((2, 3)), 2 * DT_S)
    with pytest.raises(ValueError, match="not after the last"):
        odometry.process(scan(2), DT_S)
    step = odometry.process(scan(2), 2 * DT_S)
    assert step.index == 2 and step.target_index == 0
    np.testing.assert_allclose(step.pose, truth[2], atol=1e-9)


def test_body_twist_is_the_velocity_in_the_later_frame():
    # 1 m along the earlier frame's x while turning by 0.1 rad: in the later (child) frame the
    # velocity points 0.1 rad to the right of its own x axis
    linear, angular = body_twist(pose(0.0, yaw=np.pi / 2), pose(0.0, 1.0, yaw=np.pi / 2 + 0.1),
                                 0.5)
    np.testing.assert_allclose(linear, [2.0 * math.cos(0.1), -2.0 * math.sin(0.1), 0.0],
                               atol=1e-9)
    np.testing.assert_allclose(angular, [0.0, 0.0, 0.2], atol=1e-9)
