"""The refined, verified odometry: candidates, gating, continuity, covariance, warm-up.

Driven by a fake registrar that knows the true sensor poses and behaves like the real
one where it matters: its GICP converges to the truth from a start inside a basin and
stays in a wrong optimum (with a low inlier share) from outside it; its network can be
told to fail on a chosen scan.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hregnet_core.odometry import FrameGapOdometry, VerificationLimits
from hregnet_core.refinement import Refined

DT_S = 0.1
BASIN_M, BASIN_RAD = 1.0, math.radians(8)  # GICP's convergence region in this fake


def pose(x, y=0.0, yaw=0.0):
    c, s = math.cos(yaw), math.sin(yaw)
    m = np.eye(4)
    m[:2, :2] = [[c, -s], [s, c]]
    m[:2, 3] = x, y
    return m


def error(a, b):
    d = np.linalg.inv(a) @ b
    return float(np.linalg.norm(d[:3, 3])), abs(math.atan2(d[1, 0], d[0, 0]))


@dataclass
class FakeRegistration:
    transform: np.ndarray
    confidence: float
    fitness: float
    information: np.ndarray
    candidate: str


class RefiningRegistrar:
    """Scan i is ``scan(i)``; ``sensor_poses[i]`` its true pose. ``network_error[i]`` [4, 4]
    corrupts the network's answer for source scan i."""

    refinement = "gicp"

    def __init__(self, sensor_poses, information=None):
        self.sensor_poses = sensor_poses
        self.network_error: dict[int, np.ndarray] = {}
        self.information = np.diag([1e4] * 3 + [1e6] * 3) if information is None else information
        self.network_pairs, self.refined_pairs = [], []

    def extract(self, points):
        return int(points[0, 0])

    def truth(self, source, target):
        return np.linalg.inv(self.sensor_poses[target]) @ self.sensor_poses[source]

    def refine(self, source, target, initial):
        self.refined_pairs.append((source, target))
        truth = self.truth(source, target)
        metres, rad = error(initial, truth)
        if metres < BASIN_M and rad < BASIN_RAD:
            return Refined(truth, 0.8, self.information, True)
        return Refined(initial, 0.1, self.information, True)  # a wrong optimum fits badly

    def register(self, source, target, guesses=None):
        self.network_pairs.append((source, target))
        network = self.truth(source, target) @ self.network_error.get(source, np.eye(4))
        best, name = self.refine(source, target, network), "network"
        for guess_name, guess in (guesses or {}).items():
            candidate = self.refine(source, target, guess)
            if candidate.fitness > best.fitness:
                best, name = candidate, guess_name
        return FakeRegistration(best.transform, 0.5, best.fitness, best.information, name)


def scan(i):
    return np.full((10, 3), float(i))


def curve(n, speed_mps=10.0, yaw_rate=0.3):
    """A car at ``speed_mps`` turning at ``yaw_rate`` rad/s, one pose per DT_S."""
    poses = [np.eye(4)]
    step = pose(speed_mps * DT_S, yaw=yaw_rate * DT_S)
    for _ in range(n - 1):
        poses.append(poses[-1] @ step)
    return poses


def run(registrar, stamps, frame_gap=4, scans=None):
    odometry = FrameGapOdometry(registrar, frame_gap)
    indices = range(len(stamps)) if scans is None else scans
    return [odometry.process(scan(i), stamps[k]) for k, i in enumerate(indices)]


def test_the_first_scans_are_registered_against_the_previous_scan():
    truth = curve(9)
    registrar = RefiningRegistrar(truth)
    run(registrar, [i * DT_S for i in range(9)], frame_gap=4)
    # warm-up (fewer than frame_gap scans held): the network only at gap 1, never to scan 0
    assert registrar.network_pairs[:3] == [(1, 0), (2, 1), (3, 2)]
    # then the frame-gap backbone
    assert registrar.network_pairs[3:] == [(k, k - 4) for k in range(4, 9)]


def test_every_scan_is_linked_to_the_previous_one_and_to_the_frame_gap():
    truth = curve(12)
    registrar = RefiningRegistrar(truth)
    steps = run(registrar, [i * DT_S for i in range(12)], frame_gap=4)
    for k in range(5, 12):
        assert (k, k - 1) in registrar.refined_pairs and (k, k - 4) in registrar.network_pairs
        assert steps[k].source == "fused" and not steps[k].fallback
    for step, true_pose in zip(steps, truth):
        metres, rad = error(step.pose, true_pose)
        assert metres < 1e-9 and rad < 1e-9


def test_a_corrupted_registration_is_gated_not_accepted():
    truth = curve(12)
    registrar = RefiningRegistrar(truth)
    corrupt = pose(5.0, 0.0, yaw=math.radians(10))  # 5 m / 10 deg off: far outside GICP's basin
    registrar.network_error[8] = corrupt
    steps = run(registrar, [i * DT_S for i in range(12)], frame_gap=4)
    # the prior's candidate wins the frame-gap pair: the network's answer is never published
    assert steps[8].candidates["frame_gap"] == "prior"
    assert error(steps[8].pose, truth[8])[0] < 1e-9


class BadFitRegistrar(RefiningRegistrar):
    """Every registration of ``bad_source`` against ``bad_target`` (network or GICP from
    any start) ends far off, with few inliers: the scans do not overlap."""

    bad_source, bad_target = 8, 4

    def refine(self, source, target, initial):
        refined = super().refine(source, target, initial)
        if (source, target) == (self.bad_source, self.bad_target):
            return Refined(refined.transform @ pose(5.0, yaw=0.2), 0.1, refined.information, True)
        return refined


def test_a_frame_gap_registration_that_fits_badly_is_gated():
    truth = curve(12)
    steps = run(BadFitRegistrar(truth), [i * DT_S for i in range(12)], frame_gap=4)
    assert steps[8].gated == ("frame_gap",) and "fitness 0.10" in steps[8].reason
    assert steps[8].source == "consecutive" and not steps[8].fallback
    assert error(steps[8].pose, truth[8])[0] < 1e-9


def test_a_registration_that_fits_badly_is_gated_and_the_odometry_falls_back():
    truth = curve(10)
    registrar = RefiningRegistrar(truth)
    odometry = FrameGapOdometry(registrar, 3, verification=VerificationLimits(min_fitness=0.9))
    steps = [odometry.process(scan(i), i * DT_S) for i in range(3)]
    assert all(s.fallback for s in steps[1:])  # 0.8 < 0.9: every constraint is gated
    assert "fitness 0.80 below min_fitness 0.9" in steps[2].reason
    assert steps[2].gated == ("consecutive",)


def test_odom_stays_continuous_through_an_injected_failure_and_a_dropped_scan():
    truth = curve(30, speed_mps=12.0, yaw_rate=0.4)
    registrar = RefiningRegistrar(truth)
    for k in (12, 13, 14):  # the network fails for three scans in a row
        registrar.network_error[k] = pose(4.0, -3.0, yaw=0.3)
    kept = [i for i in range(30) if i not in (20, 21)]  # two scans lost by the driver
    steps = run(registrar, [i * DT_S for i in kept], frame_gap=5, scans=kept)
    for a, b, i, j in zip(steps, steps[1:], kept, kept[1:]):
        true_motion = np.linalg.inv(truth[i]) @ truth[j]
        jump_m, jump_rad = error(np.linalg.inv(a.pose) @ b.pose, true_motion)
        assert jump_m < 1e-6 and jump_rad < 1e-6, (i, j)
    assert not any(s.fallback for s in steps)


def test_disagreeing_constraints_are_settled_on_the_consecutive_pair():
    # the motion prior is wrong (a sudden swerve), so GICP from it lands in a wrong optimum;
    # the network's frame-gap answer is right, and GICP from it fits the consecutive pair
    truth = curve(8)
    swerve = truth[6] @ pose(1.0, 1.5, yaw=0.25)
    truth = truth[:7] + [swerve @ pose(1.0 * k) for k in range(1, 4)]
    registrar = RefiningRegistrar(truth)
    steps = run(registrar, [i * DT_S for i in range(10)], frame_gap=4)
    assert steps[7].candidates["consecutive"] == "frame_gap"
    assert error(steps[7].pose, truth[7])[0] < 1e-9


def test_the_prior_scales_with_the_stamps():
    # a scan lost (twice the time): the constant-velocity start is twice as far, and GICP
    # (basin 1 m) converges only because the prediction used the stamps
    truth = curve(6, speed_mps=15.0, yaw_rate=0.0)
    registrar = RefiningRegistrar(truth)
    registrar.network_error[4] = pose(6.0, 3.0, yaw=0.5)  # only the prior can place scan 4
    steps = run(registrar, [0.0, 0.1, 0.2, 0.4], frame_gap=10, scans=[0, 1, 2, 4])
    assert not steps[-1].fallback and steps[-1].candidates["consecutive"] == "prior"
    assert error(steps[-1].pose, truth[4])[0] < 1e-9


def test_constant_velocity_fallback_on_a_curve_twice_in_a_row_and_after_one_scan():
    truth = curve(8, speed_mps=10.0, yaw_rate=0.5)
    registrar = RefiningRegistrar(truth)
    odometry = FrameGapOdometry(registrar, 3, verification=VerificationLimits())
    steps = [odometry.process(scan(i), i * DT_S) for i in range(5)]
    odometry.verification = VerificationLimits(min_fitness=0.95)  # every later one is gated
    steps += [odometry.process(scan(i), i * DT_S) for i in (5, 6)]
    assert steps[5].fallback and steps[6].fallback
    # constant velocity on a curve: the same motion again, rotation included, twice
    for k in (5, 6):
        metres, rad = error(steps[k].pose, truth[k])
        assert metres < 1e-9 and rad < 1e-9
    # with one earlier scan there is no velocity yet: the fallback stays where it was
    lone = FrameGapOdometry(RefiningRegistrar(truth), 3,
                            verification=VerificationLimits(min_fitness=0.95))
    first, second = lone.process(scan(0), 0.0), lone.process(scan(1), DT_S)
    assert second.fallback and np.allclose(second.pose, first.pose)


def test_the_covariance_comes_from_the_information_and_is_in_the_base_frame():
    truth = curve(8)
    weak_x = np.diag([1.0, 1e4, 1e4, 1e6, 1e6, 1e6])  # a tunnel along the sensor's x
    strong = np.diag([1e4, 1e4, 1e4, 1e6, 1e6, 1e6])
    mount = pose(0.0, 0.0, yaw=math.pi / 2)  # sensor x = base y
    covariances = {}
    for name, info in (("tunnel", weak_x), ("town", strong)):
        registrar = RefiningRegistrar([p @ mount for p in truth], information=info)
        odometry = FrameGapOdometry(registrar, 3, base_to_sensor=mount)
        covariances[name] = [odometry.process(scan(i), i * DT_S) for i in range(6)][-1].covariance
    tunnel, town = covariances["tunnel"], covariances["town"]
    assert tunnel[1, 1] > 100 * town[1, 1]  # the weak axis, seen as the base's y
    assert tunnel[0, 0] < 2 * town[0, 0]
