"""The LiDAR simulator: KITTI layout, determinism, consistent ground truth, realistic scans."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from hregnet_core import kitti
from hregnet_core.pointio import read_points
from hregnet_core.simulator import (
    ScannerConfig,
    Simulator,
    kitti_typical_calibration,
    simulate_drive,
)
from hregnet_core.simulator.trajectory import procedural_trajectory

COARSE = ScannerConfig(azimuth_steps=500)  # a quarter of the firings: same geometry, faster


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    root = tmp_path_factory.mktemp("sim")
    simulate_drive(root, sequence="03", frames=12, seed=4, progress=False, scanner=COARSE)
    return root, Simulator(seed=4, frames=12, scanner=COARSE)


def test_drive_is_written_in_kitti_odometry_layout(written):
    root, _ = written
    seq = root / "sequences" / "03"
    assert sorted(p.name for p in (seq / "velodyne").iterdir()) == \
        [f"{i:06d}.bin" for i in range(12)]
    assert sorted(p.name for p in seq.iterdir()) == ["calib.txt", "times.txt", "velodyne"]
    assert [p.name for p in (root / "poses").iterdir()] == ["03.txt"]
    calib_lines = (seq / "calib.txt").read_text().splitlines()
    assert [line.split(":")[0] for line in calib_lines] == ["P0", "P1", "P2", "P3", "Tr"]
    assert all(len(line.split()) == 13 for line in calib_lines)
    assert all(len(line.split()) == 12
               for line in (root / "poses" / "03.txt").read_text().splitlines())
    assert (seq / "velodyne" / "000000.bin").stat().st_size % 16 == 0


def test_written_drive_reads_back_as_simulated(written):
    root, sim = written
    seq = kitti.KittiSequence(root, "03")
    assert len(seq) == len(sim) == 12
    for i in (0, 7):
        assert seq.scan(i).tobytes() == sim.scan(i).tobytes()
    _, tr = kitti_typical_calibration()
    np.testing.assert_allclose(seq.tr, tr, atol=1e-12)
    np.testing.assert_allclose(seq.poses_lidar, sim.poses_lidar, atol=1e-6)
    np.testing.assert_allclose(seq.poses_camera, kitti.lidar_to_camera(sim.poses_lidar, tr),
                               atol=1e-6)
    np.testing.assert_allclose(seq.times, sim.times, atol=1e-6)


def test_same_seed_gives_the_same_drive_and_another_seed_another():
    a, b = (Simulator(seed=11, frames=3, scanner=COARSE),
            Simulator(seed=11, frames=3, scanner=COARSE))
    c = Simulator(seed=12, frames=3, scanner=COARSE)
    assert a.scan(2).tobytes() == b.scan(2).tobytes()
    np.testing.assert_array_equal(a.poses_lidar, b.poses_lidar)
    assert a.world.box_centers.tobytes() != c.world.box_centers.tobytes()
    assert a.scan(2).tobytes() != c.scan(2).tobytes()
    assert not np.allclose(a.poses_lidar, c.poses_lidar)


def test_ground_truth_moves_a_scan_onto_the_scan_ten_frames_later():
    sim = Simulator(seed=21, frames=11,
                    scanner=ScannerConfig(azimuth_steps=1000, range_noise_m=0.0))
    (_, _, t_rel), = kitti.gap_pairs(sim.poses_lidar[[0, 10]], gap=1)
    assert np.linalg.norm(t_rel[:3, 3]) > 3.0  # the car has moved: the test is not trivial
    # Structure above the ground (facades, cars, poles, trees) within 30 m, where the
    # beams sample surfaces densely enough for nearest-neighbour distances to mean much.
    source, target = sim.scan(0)[:, :3], sim.scan(10)[:, :3]
    source = source[(source[:, 2] > -1.3) & (np.linalg.norm(source, axis=1) < 30)]
    tree = cKDTree(target[target[:, 2] > -1.5])

    def median_gap_m(transform):
        return np.median(tree.query(source @ transform[:3, :3].T + transform[:3, 3])[0])

    sideways, turn = np.eye(4), np.eye(4)
    sideways[1, 3] = 0.3
    turn[:2, :2] = [[np.cos(0.0175), -np.sin(0.0175)], [np.sin(0.0175), np.cos(0.0175)]]
    assert median_gap_m(t_rel) < 0.1
    # 0.3 m across the street or 1 deg away from the ground truth, the scans visibly disagree.
    assert median_gap_m(sideways @ t_rel) > 2 * median_gap_m(t_rel)
    assert median_gap_m(turn @ t_rel) > 2 * median_gap_m(t_rel)


def test_procedural_driving_turns_stops_and_keeps_to_15_mps():
    poses, times = procedural_trajectory(frames=1500, seed=2)
    np.testing.assert_allclose(np.diff(times), 0.1)
    speed_mps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1) / 0.1
    heading = np.unwrap(np.arctan2(poses[:, 1, 0], poses[:, 0, 0]))
    assert speed_mps.max() <= 15.0 + 1e-6
    assert (speed_mps < 0.05).sum() >= 10  # it waited at a stop
    assert np.ptp(heading) > np.radians(80)  # it turned a corner
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-12)


def test_drive_along_a_kitti_trajectory_keeps_its_poses_and_calibration(shared_dir, tmp_path):
    poses_file = shared_dir / "data" / "kitti_poses" / "07.txt"
    calib_file = shared_dir / "data" / "kitti_poses" / "calib_00-02.txt"
    simulate_drive(tmp_path, "07", frames=3, seed=1, trajectory=poses_file, progress=False,
                   calib=calib_file, scanner=ScannerConfig(azimuth_steps=200))
    seq = kitti.KittiSequence(tmp_path, "07")
    expected = kitti.read_poses_kitti(poses_file)[:3]
    np.testing.assert_allclose(seq.poses_camera, np.linalg.inv(expected[0]) @ expected, atol=1e-6)
    np.testing.assert_allclose(seq.tr, kitti.read_calib(calib_file)["Tr"], atol=1e-12)
    assert len(read_points(seq.scan_paths[2])) > 5000


def test_trajectory_window_starts_at_its_own_origin_and_implausible_climbs_are_refused(
        shared_dir, tmp_path):
    from hregnet_core.errors import DataError
    from hregnet_core.simulator.drive import implausible_motion

    poses_file = shared_dir / "data" / "kitti_poses" / "08.txt"
    truth = kitti.read_poses_kitti(poses_file)
    # KITTI 08's ground truth climbs 16 m at walking pace in frames 12-65
    assert "climbs" in implausible_motion(truth[:110])
    assert implausible_motion(truth[100:210]) == ""
    with pytest.raises(DataError, match="climbs"):
        simulate_drive(tmp_path, "08", frames=40, seed=1, trajectory=poses_file, progress=False,
                       scanner=ScannerConfig(azimuth_steps=200))
    simulate_drive(tmp_path, "08", frames=3, seed=1, trajectory=poses_file, progress=False,
                   scanner=ScannerConfig(azimuth_steps=200), start=100)
    seq = kitti.KittiSequence(tmp_path, "08")
    np.testing.assert_allclose(seq.poses_camera, np.linalg.inv(truth[100]) @ truth[100:103],
                               atol=1e-6)
    with pytest.raises(DataError, match="start"):
        simulate_drive(tmp_path, "08", frames=3, seed=1, trajectory=poses_file, progress=False,
                       start=len(truth))


def test_scan_resembles_a_real_kitti_scan():
    points = Simulator(seed=8, frames=30).scan(25)  # the HDL-64E defaults
    r = np.linalg.norm(points[:, :3], axis=1)
    # Loose bounds around KITTI_SCANS.md (124k points, median range 10.3 m, median z -1.6 m).
    assert 95_000 < len(points) < 135_000
    assert 7.0 < np.median(r) < 14.0
    assert np.mean(r < 40) > 0.9 and np.mean(r > 80) < 0.01 and r.max() <= 120.0
    assert -1.85 < np.median(points[:, 2]) < -1.4
    assert np.percentile(points[:, 2], 95) > 0.0  # facades and trees rise above the sensor
    assert 0.05 < np.mean(points[:, 3] == 0) < 0.2 and 0.2 < np.median(points[:, 3]) < 0.4
    elevation = np.degrees(np.arcsin(points[:, 2] / r))
    assert elevation.min() > -25.5 and np.percentile(elevation, 99.9) < 2.5


def test_tunnel_and_flat_scenes_are_degenerate():
    tunnel = Simulator(seed=3, scene="tunnel", frames=5, scanner=COARSE).scan(4)
    lateral_m = np.abs(tunnel[:, 1])
    assert np.all(lateral_m < 5.6) and np.all(tunnel[:, 2] < 6.1 - 1.73)  # walls and ceiling only
    flat = Simulator(seed=3, scene="flat", frames=5, scanner=COARSE).scan(4)
    assert np.all(np.abs(flat[:, 2] + 1.73) < 0.15)  # nothing but the ground


def test_unknown_scene_is_refused():
    with pytest.raises(ValueError, match="scene"):
        Simulator(seed=0, scene="forest", frames=2, scanner=COARSE)


def test_ray_culling_misses_no_surface_within_range(monkeypatch):
    from hregnet_core.simulator import scanner as scanner_module

    # Without see-through surfaces the nearest hit does not depend on the random stream.
    monkeypatch.setattr(scanner_module, "OPACITY", np.ones_like(scanner_module.OPACITY))
    sim = Simulator(seed=6, frames=40, scanner=ScannerConfig(azimuth_steps=180))
    culled_windows = sim.world.windows

    def everything(kind, origin_xy):  # every primitive in every direction at every range
        az, half, _, d_far = culled_windows(kind, origin_xy)
        return az, np.full_like(half, np.pi), np.full_like(d_far, 1e-6), d_far

    def nearest_hits(index):
        pose = sim.poses_lidar[index]
        dirs = sim.scanner.cast_directions @ pose[:3, :3].T.astype(np.float32)
        t = sim.scanner._cast(sim.world, pose[:3, :3], pose[:3, 3], dirs,
                              np.random.default_rng(0))[0]
        return np.where(t < sim.scanner.config.max_range_m, t, np.inf)

    for index in (5, 39):
        culled = nearest_hits(index)
        monkeypatch.setattr(sim.world, "windows", everything)
        brute_force = nearest_hits(index)
        monkeypatch.setattr(sim.world, "windows", culled_windows)
        assert np.isfinite(culled).sum() > 5000
        np.testing.assert_allclose(culled, brute_force, atol=1e-4)


def test_motion_distortion_records_each_azimuth_from_where_the_sensor_was():
    still = Simulator(seed=9, frames=20, scanner=ScannerConfig(azimuth_steps=400))
    moving = Simulator(seed=9, frames=20,
                       scanner=ScannerConfig(azimuth_steps=400, motion_distortion=True))
    instant, distorted = still.scan(10), moving.scan(10)
    motion = np.linalg.inv(still.poses_lidar[10]) @ still.poses_lidar[11]
    # Firing starts behind the car and turns clockwise; the pose is the forward-facing instant.
    fraction = (np.pi - np.arctan2(instant[:, 1], instant[:, 0])) / (2 * np.pi) - 0.5
    partial = Rotation.from_rotvec(fraction[:, None]
                                   * Rotation.from_matrix(motion[:3, :3]).as_rotvec())
    expected = partial.inv().apply(instant[:, :3] - fraction[:, None] * motion[:3, 3])
    np.testing.assert_allclose(distorted[:, :3], expected, atol=2e-3)
    shift_m = np.linalg.norm(distorted[:, :3] - instant[:, :3], axis=1)
    assert shift_m.max() > 0.2 and shift_m[np.abs(fraction) < 0.01].max() < 0.02
    np.testing.assert_array_equal(distorted[:, 3], instant[:, 3])


def test_drive_yields_scans_with_their_lidar_poses_and_refuses_frames_it_has_not_built():
    sim = Simulator(seed=5, frames=3, scanner=ScannerConfig(azimuth_steps=120))
    drive = list(sim.drive())
    assert len(drive) == 3
    for index, (points, pose) in enumerate(drive):
        assert points.dtype == np.float32 and points.shape[1] == 4
        np.testing.assert_array_equal(pose, sim.poses_lidar[index])
    with pytest.raises(ValueError, match="3 frames"):
        next(sim.drive(4))


def test_point_times_are_each_firings_share_of_the_scan_period_written_beside_the_scans(
        tmp_path):
    """With motion distortion each point's time (s from the mid-revolution stamp) is its
    azimuth column's share of the scan period; ``--point-times`` writes them and the KITTI
    reader gives them back beside their scan; a rerun without drops them."""
    scanner = ScannerConfig(azimuth_steps=400, motion_distortion=True)
    sim = Simulator(seed=9, frames=4, scanner=scanner)
    points, times_s = sim.timed_scan(1)
    np.testing.assert_array_equal(points, sim.scan(1))
    period_s = sim.times[2] - sim.times[1]
    assert times_s.dtype == np.float32 and len(times_s) == len(points)
    assert -period_s / 2 <= times_s.min() < -0.45 * period_s
    assert 0.45 * period_s < times_s.max() <= period_s / 2
    still = Simulator(seed=9, frames=4, scanner=ScannerConfig(azimuth_steps=400))
    azimuth = np.arctan2(still.scan(1)[:, 1], still.scan(1)[:, 0])
    np.testing.assert_allclose(times_s, -azimuth / (2 * np.pi) * period_s, atol=1e-3 * period_s)
    assert not still.timed_scan(1)[1].any()  # a scan at one instant: every time 0

    simulate_drive(tmp_path, "05", frames=4, seed=9, progress=False, scanner=scanner,
                   point_times=True)
    seq = kitti.KittiSequence(tmp_path, "05")
    read, read_times = seq.timed_scan(1)
    np.testing.assert_array_equal(read, points)
    np.testing.assert_array_equal(read_times, times_s)
    simulate_drive(tmp_path, "05", frames=4, seed=9, progress=False, scanner=scanner)
    assert not seq.has_point_times and seq.point_times(1) is None
