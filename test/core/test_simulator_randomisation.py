"""The simulator's moving objects and per-drive randomisation; the default drive as shipped."""
from __future__ import annotations

import hashlib

import numpy as np
import pytest
from scipy.spatial import cKDTree

from hregnet_core.simulator import ScannerConfig, Simulator, Traffic
from hregnet_core.simulator.world import Primitives

# Bit-reproducibility is the promise here, so golden hashes are the test: `hregnet simulate`
# (seed 0, 200 frames) and `make demo` (seed 7, 300 frames) give, bit for bit, the scans that
# the published figures were made from; a change here changes those figures. (Every other
# drive is specified by what it must show, not by its bits.)
DEFAULT_DRIVE_SHA256 = "15847d17c9e8e9411a29c264abf37e4f4b2f5dbf72b9d4d4b23b8534c69e2e73"
DEMO_DRIVE_SHA256 = "f94b30132b3d453bd31970525c168393082584f7d9ccc3026b85ae7ee9d499de"


def _drive_digest(seed: int, frames: int, scans: tuple[int, ...]) -> str:
    sim = Simulator(seed=seed, frames=frames)
    digest = hashlib.sha256(sim.poses_lidar.tobytes())
    for index in scans:
        digest.update(sim.scan(index).tobytes())
    return digest.hexdigest()


def test_default_drives_of_simulate_and_demo_are_unchanged():
    assert _drive_digest(0, 200, (0, 150)) == DEFAULT_DRIVE_SHA256
    assert _drive_digest(7, 300, (299,)) == DEMO_DRIVE_SHA256
    assert Simulator(seed=0, frames=5).world.movers == ()


def _inside(points_world: np.ndarray, prims: Primitives, margin_m: float = 0.15) -> np.ndarray:
    """Which world points ``[N, 3]`` lie in one of ``prims``' boxes or cylinders (grown a bit)."""
    inside = np.zeros(len(points_world), bool)
    for cx, cy, cz, hx, hy, hz, yaw, _ in prims.boxes:
        rel = points_world - (cx, cy, cz)
        c, s = np.cos(yaw), np.sin(yaw)
        local = np.column_stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1],
                                 rel[:, 2]])
        inside |= np.all(np.abs(local) <= np.array([hx, hy, hz]) + margin_m, axis=1)
    for cx, cy, radius, z0, z1, _ in prims.cylinders:
        near = np.hypot(points_world[:, 0] - cx, points_world[:, 1] - cy) <= radius + margin_m
        z = points_world[:, 2]
        inside |= near & (z >= z0 - margin_m) & (z <= z1 + margin_m)
    return inside


def _placed(movers, time_s: float) -> Primitives:
    prims = Primitives()
    for mover in movers:
        mover.place(prims, time_s)
    return prims


@pytest.fixture(scope="module")
def busy_street():
    traffic = Traffic(cars=8, pedestrians=8)
    scanner = ScannerConfig(azimuth_steps=1000, range_noise_m=0.0)
    return Simulator(seed=21, frames=11, scanner=scanner, traffic=traffic), scanner


def test_moving_objects_move_between_scans_and_the_ground_truth_stays_the_sensors(busy_street):
    sim, scanner = busy_street
    quiet = Simulator(seed=21, frames=11, scanner=scanner)
    np.testing.assert_array_equal(sim.poses_lidar, quiet.poses_lidar)
    kinds = [m.kind for m in sim.world.movers]
    assert kinds.count("car") == 8 and kinds.count("pedestrian") == 8
    for mover in sim.world.movers:
        moved_m = np.linalg.norm(mover.pose_at(sim.times[10])[0] - mover.pose_at(sim.times[0])[0])
        expected_m = abs(mover.speed_mps) * (sim.times[10] - sim.times[0])
        assert moved_m == pytest.approx(expected_m, rel=0.05)
        low, high = (3.0, 14.0) if mover.kind == "car" else (0.5, 1.8)
        assert low <= abs(mover.speed_mps) <= high  # pedestrians are slower than cars
    seeds_apart = Simulator(seed=22, frames=11, scanner=scanner, traffic=Traffic(cars=8))
    assert [m.s0_m for m in seeds_apart.world.movers] != [m.s0_m for m in sim.world.movers[:8]]


def test_static_world_registers_to_the_truth_and_moving_cars_do_not(busy_street):
    sim, _ = busy_street
    source, target = sim.scan(0)[:, :3], sim.scan(10)[:, :3]
    world_source = source @ sim.poses_lidar[0][:3, :3].T + sim.poses_lidar[0][:3, 3]
    world_target = target @ sim.poses_lidar[10][:3, :3].T + sim.poses_lidar[10][:3, 3]
    cars = [m for m in sim.world.movers if m.kind == "car"]
    on_cars_then = _inside(world_source, _placed(cars, sim.times[0]))
    on_cars_later = _inside(world_target, _placed(cars, sim.times[10]))
    assert on_cars_then.sum() > 200 and on_cars_later.sum() > 200  # the cars were seen
    tree = cKDTree(world_target)
    near = np.linalg.norm(source, axis=1) < 30
    moving = _inside(world_source, _placed(sim.world.movers, sim.times[0]))
    static = near & (source[:, 2] > -1.3) & ~moving
    # The ground truth (the sensor's poses) moves the static world onto itself...
    assert np.median(tree.query(world_source[static])[0]) < 0.1
    # ...but not the moving cars, which were elsewhere when the later scan was taken.
    assert np.median(tree.query(world_source[on_cars_then])[0]) > 0.5


def test_moving_objects_need_a_street():
    with pytest.raises(ValueError, match="urban"):
        Simulator(seed=1, scene="tunnel", frames=3, traffic=Traffic(cars=1),
                  scanner=ScannerConfig(azimuth_steps=100))


def test_every_randomisation_is_reproducible_from_its_seed_and_lies_within_its_range():
    from hregnet_core.simulator.randomisation import BEAMS, RANGES, randomised_drive

    drives = [randomised_drive(seed) for seed in range(300)]
    assert drives == [randomised_drive(seed) for seed in range(300)]
    for drive in drives:
        for name, (low, high) in RANGES.items():
            assert low <= getattr(drive, name) <= high, (drive.seed, name)
        assert drive.beams in BEAMS
        assert drive.shake_deg == 0.0 or drive.shake_deg >= 0.5
        assert not (drive.highway and drive.pedestrians)
    # Every choice is taken on some drives and not on others.
    assert {d.beams for d in drives} == set(BEAMS)
    for flag in ("highway", "motion_distortion"):
        assert 0 < sum(getattr(d, flag) for d in drives) < len(drives)
    assert 0 < sum(d.shake_deg > 0 for d in drives) < len(drives)
    for name in RANGES:
        assert len({getattr(d, name) for d in drives}) > 5, name


def test_a_randomised_drive_is_simulated_as_drawn():
    from hregnet_core.simulator.randomisation import randomised_drive

    drives = [randomised_drive(seed) for seed in range(40)]
    for beams in (32, 128):
        drive = next(d for d in drives if d.beams == beams)
        sim = Simulator(seed=drive.seed, frames=3, **drive.simulate_kwargs())
        assert len(sim.scanner.elevations) == beams
        assert np.degrees(sim.scanner.elevations[[0, -1]]) == pytest.approx(
            [drive.upper_fov_deg, drive.lower_fov_deg])
        assert len(sim.world.movers) == drive.cars + drive.pedestrians
        again = Simulator(seed=drive.seed, frames=3, **drive.simulate_kwargs())
        assert sim.scan(2).tobytes() == again.scan(2).tobytes()


def test_fast_highway_driving_stays_within_25_mps():
    from hregnet_core.simulator.trajectory import DrivingStyle, procedural_trajectory

    poses, _ = procedural_trajectory(600, seed=3, style=DrivingStyle(25.0, 2.5, highway=True))
    speed_mps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1) / 0.1
    assert speed_mps.max() <= 25.0 + 1e-6 and np.percentile(speed_mps, 90) > 17.5
    assert (speed_mps < 1.0).sum() == 0  # a highway has no stops


def _road_height_m(points: np.ndarray, x_m: float) -> float:
    """Median height of the road points ``[N, 3+]`` about ``x_m`` ahead of the sensor."""
    band = points[(np.abs(points[:, 0] - x_m) < 1) & (np.abs(points[:, 1]) < 2)]
    return float(np.median(band[:, 2]))


def test_a_tilted_sensor_sees_the_road_tilted_and_its_poses_stay_the_truth():
    scanner = ScannerConfig(azimuth_steps=1000, range_noise_m=0.0, mount_tilt_deg=(0.0, 3.0))
    sim = Simulator(seed=21, frames=11, scanner=scanner)
    level = Simulator(seed=21, frames=11, scanner=ScannerConfig(azimuth_steps=1000))
    np.testing.assert_allclose(sim.poses_lidar[0], np.eye(4), atol=1e-12)
    source, target = sim.scan(0)[:, :3], sim.scan(10)[:, :3]
    rel = np.linalg.inv(sim.poses_lidar[10]) @ sim.poses_lidar[0]
    near = source[(np.linalg.norm(source, axis=1) < 30) & (source[:, 2] > -1.3)]
    assert np.median(cKDTree(target).query(near @ rel[:3, :3].T + rel[:3, 3])[0]) < 0.1
    # The road ahead is higher than the road behind for a sensor pitched down by 3 deg.
    tilted, flat = sim.scan(0), level.scan(0)
    drop = [_road_height_m(s, 8.0) - _road_height_m(s, -8.0) for s in (tilted, flat)]
    assert drop[0] - drop[1] == pytest.approx(16 * np.tan(np.radians(3.0)), abs=0.25)
