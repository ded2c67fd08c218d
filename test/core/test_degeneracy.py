"""Degenerate scenes (a tunnel, an empty field) are detected and the odometry falls back."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from conftest import require_modules

from hregnet_core.degeneracy import DEFAULT_MIN_OBSERVABILITY, Observability, observability
from hregnet_core.odometry import FrameGapOdometry, PlausibilityLimits
from hregnet_core.preprocess import preprocess_scan
from hregnet_core.simulator import Simulator


def network_input(points: np.ndarray, num_points: int = 16384) -> np.ndarray:
    """The Registrar's default preprocessing: [num_points, 3]."""
    return preprocess_scan(points, num_points, 0.3, 0.0, 120.0, 1024, 0)


@pytest.fixture(scope="module")
def tunnel():
    return Simulator(seed=5, scene="tunnel", frames=16)


def test_a_tunnel_is_degenerate_along_its_axis(tunnel):
    for index in (0, 7, 15):
        measured = observability(network_input(tunnel.scan(index)))
        assert measured.ratio < DEFAULT_MIN_OBSERVABILITY
        assert measured.weakest_axis == "x"  # the straight tunnel runs along the drive
        assert measured.num_normals > 500


def test_an_empty_field_is_degenerate_horizontally():
    field = Simulator(seed=3, scene="flat", frames=6)
    for index in (0, 5):
        measured = observability(network_input(field.scan(index)))
        assert measured.ratio < DEFAULT_MIN_OBSERVABILITY
        assert abs(measured.weakest_direction[2]) < 0.1


@pytest.mark.parametrize("seed", [0, 5, 11])
def test_town_scans_are_observable(seed):
    town = Simulator(seed=seed, scene="urban", frames=60)
    for index in (0, 30, 59):
        for num_points in (16384, 8192):
            measured = observability(network_input(town.scan(index), num_points))
            assert measured.ratio > 2 * DEFAULT_MIN_OBSERVABILITY, (seed, index, num_points)


def test_observability_of_too_few_points_is_zero():
    assert observability(np.zeros((5, 3))).ratio == 0.0


# --- odometry into a tunnel ------------------------------------------------------------------
@dataclass
class _Features:
    index: int
    observability: Observability


@dataclass
class _Result:
    transform: np.ndarray
    confidence: float


class TunnelRegistrar:
    """The true motion between observable scans, zero motion otherwise (what HRegNet
    returns in the tunnel, at an ordinary confidence)."""

    def __init__(self, sensor_poses):
        self.sensor_poses, self.extracted = sensor_poses, 0

    def extract(self, points):
        self.extracted += 1
        return _Features(self.extracted - 1, observability(network_input(points)))

    def register(self, source, target):
        if min(source.observability.ratio, target.observability.ratio) < DEFAULT_MIN_OBSERVABILITY:
            return _Result(np.eye(4), 0.27)
        truth = np.linalg.inv(self.sensor_poses[target.index]) @ self.sensor_poses[source.index]
        return _Result(truth, 0.3)


def drive_into_the_tunnel(tunnel, limits: PlausibilityLimits, town_scans: int = 6):
    """Town scans then tunnel scans along the tunnel drive's poses -> (steps, true poses)."""
    town = Simulator(seed=5, scene="urban", frames=town_scans)
    scans = [town.scan(i) for i in range(town_scans)]
    scans += [tunnel.scan(i) for i in range(town_scans, len(tunnel))]
    odometry = FrameGapOdometry(TunnelRegistrar(tunnel.poses_lidar), frame_gap=3, limits=limits)
    steps = [odometry.process(points, t) for points, t in zip(scans, tunnel.times)]
    return steps, tunnel.poses_lidar


def test_odometry_in_a_tunnel_falls_back_on_constant_velocity_without_a_jump(tunnel):
    steps, truth = drive_into_the_tunnel(tunnel, PlausibilityLimits())
    assert not any(step.fallback for step in steps[:6])
    for step in steps[6:]:
        assert step.fallback and "degenerate scene" in step.reason and "along x" in step.reason
    positions = np.array([step.pose[:3, 3] for step in steps])
    assert np.isfinite(positions).all()
    steps_m = np.linalg.norm(np.diff(positions, axis=0), axis=1)
    last_registered_m = steps_m[4]  # scan 4 -> 5, the last two registered poses
    assert np.all(steps_m[5:] <= last_registered_m + 1e-9)  # constant velocity, no jump
    travelled_m = np.linalg.norm(truth[-1][:3, 3] - truth[5][:3, 3])
    error_m = np.linalg.norm(positions[-1] - truth[-1][:3, 3])
    assert travelled_m > 5.0 and error_m < 0.2 * travelled_m


def test_without_the_check_the_tunnel_drags_the_pose_back(tunnel):
    steps, truth = drive_into_the_tunnel(tunnel, PlausibilityLimits(min_observability=0.0))
    assert not any(step.fallback for step in steps)  # zero motion looks plausible
    positions = np.array([step.pose[:3, 3] for step in steps])
    forward = truth[6][:3, 3] - truth[5][:3, 3]
    assert np.dot(positions[6] - positions[5], forward) < 0  # pose 6 = pose 3: a jump back
    travelled_m = np.linalg.norm(truth[-1][:3, 3] - truth[5][:3, 3])
    assert np.linalg.norm(positions[-1] - truth[-1][:3, 3]) > 0.5 * travelled_m


def test_registrar_measures_the_observability_of_its_input(tunnel, shipped_weights):
    from hregnet_core.registrar import Registrar

    registrar = Registrar(weights=shipped_weights, device="cpu", num_points=8192)
    town = Simulator(seed=2, scene="urban", frames=1)
    assert registrar.extract(town.scan(0)).observability.ratio > DEFAULT_MIN_OBSERVABILITY
    odometry = FrameGapOdometry(registrar, frame_gap=1)
    steps = [odometry.process(tunnel.scan(i), tunnel.times[i]) for i in range(3)]
    assert all(s.fallback and "degenerate scene" in s.reason for s in steps[1:])
    assert all(np.isfinite(s.pose).all() for s in steps)


# --- the node's parameter -------------------------------------------------------------------
def test_node_config_rejects_an_observability_outside_0_to_1():
    from hregnet_ros.node.config import NodeConfig

    assert NodeConfig().min_observability == DEFAULT_MIN_OBSERVABILITY
    with pytest.raises(ValueError, match="min_observability"):
        NodeConfig(min_observability=1.5).validate()


class _NodeRegistrar:
    device, weights_description = "cpu", "none"


def test_node_passes_min_observability_to_the_odometry():
    require_modules("ros", "rclpy")
    import rclpy
    from rclpy.parameter import Parameter

    from hregnet_ros.node.registration_node import RegistrationNode

    rclpy.init()
    try:
        node = RegistrationNode(registrar=_NodeRegistrar(), namespace="degeneracy",
                                parameter_overrides=[Parameter("min_observability", value=0.2)])
        try:
            assert node.odometry.limits.min_observability == 0.2
        finally:
            node.stop()
            node.destroy_node()
    finally:
        rclpy.try_shutdown()
