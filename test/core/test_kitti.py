"""KITTI dataset IO: poses in both frames, calibration, times, pair lists, clear errors."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hregnet_core import kitti
from hregnet_core.errors import DataError
from hregnet_core.pointio import write_points


def random_poses(count: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    poses = np.tile(np.eye(4), (count, 1, 1))
    poses[:, :3, :3] = Rotation.random(count, random_state=seed).as_matrix()
    poses[:, :3, 3] = rng.uniform(-50, 50, (count, 3))
    return poses


def write_sequence(root, name="04", frames=3, tr=None):
    """A minimal KITTI sequence written by hand, independent of the simulator."""
    tr = random_poses(1, seed=9)[0] if tr is None else tr
    folder = root / "sequences" / name
    (folder / "velodyne").mkdir(parents=True)
    for i in range(frames):
        write_points(folder / "velodyne" / f"{i:06d}.bin", np.full((5, 4), i, np.float32))
    (folder / "calib.txt").write_text(
        "".join(f"P{k}: " + " ".join(["1"] * 12) + "\n" for k in range(4))
        + "Tr: " + " ".join(f"{v:.17g}" for v in tr[:3].ravel()) + "\n")
    (folder / "times.txt").write_text("".join(f"{0.1 * i:e}\n" for i in range(frames)))
    (root / "poses").mkdir()
    camera = random_poses(frames, seed=3)
    (root / "poses" / f"{name}.txt").write_text(
        "".join(" ".join(f"{v:.17g}" for v in p[:3].ravel()) + "\n" for p in camera))
    return camera, tr


def test_sequence_gives_scans_and_poses_in_lidar_and_camera_frames(tmp_path):
    camera, tr = write_sequence(tmp_path)
    seq = kitti.KittiSequence(tmp_path, 4)
    assert len(seq) == 3 and seq.name == "04"
    assert seq.scan(2).shape == (5, 4) and np.all(seq.scan(2) == 2)
    np.testing.assert_allclose(seq.poses_camera, camera, atol=1e-12)
    np.testing.assert_allclose(seq.tr, tr, atol=1e-12)
    # x_cam = Tr x_lidar, so a LiDAR pose is the camera pose seen through Tr.
    for p_lidar, p_cam in zip(seq.poses_lidar, camera):
        np.testing.assert_allclose(tr @ p_lidar, p_cam @ tr, atol=1e-9)
    np.testing.assert_allclose(kitti.lidar_to_camera(seq.poses_lidar, tr), camera, atol=1e-9)
    np.testing.assert_allclose(seq.times, [0.0, 0.1, 0.2])


def test_a_sequence_without_times_txt_is_timed_at_kittis_10_hz(tmp_path):
    write_sequence(tmp_path, frames=4)
    times = tmp_path / "sequences" / "04" / "times.txt"
    times.write_text("0\n0.5\n1.5\n2\n")
    np.testing.assert_allclose(kitti.KittiSequence(tmp_path, 4).times_or_nominal(),
                               [0, 0.5, 1.5, 2])
    times.unlink()
    np.testing.assert_allclose(kitti.KittiSequence(tmp_path, 4).times_or_nominal(),
                               [0, 0.1, 0.2, 0.3])


def test_gap_pairs_map_source_scan_into_target_scan():
    poses = random_poses(6)
    pairs = kitti.gap_pairs(poses, gap=2)
    assert [(i, j) for i, j, _ in pairs] == [(0, 2), (1, 3), (2, 4), (3, 5)]
    point_in_source = np.array([1.0, -2.0, 3.0, 1.0])
    for i, j, t_rel in pairs:
        # The same world point, seen from scan i and from scan j.
        world = poses[i] @ point_in_source
        np.testing.assert_allclose(t_rel @ point_in_source, np.linalg.inv(poses[j]) @ world,
                                   atol=1e-9)


def test_pair_list_round_trip_in_official_format(tmp_path):
    pairs = kitti.gap_pairs(random_poses(5), gap=1)
    path = tmp_path / "pairs.txt"
    kitti.write_pair_list(path, pairs)
    first_line = path.read_text().splitlines()[0].split()
    assert first_line[:2] == ["0", "1"] and len(first_line) == 14
    back = kitti.read_pair_list(path)
    assert [(i, j) for i, j, _ in back] == [(i, j) for i, j, _ in pairs]
    for (_, _, a), (_, _, b) in zip(back, pairs):
        np.testing.assert_allclose(a, b, rtol=1e-8, atol=1e-8)


def test_load_poses_detects_kitti_and_tum(tmp_path):
    poses = random_poses(4, seed=5)
    times = np.array([0.0, 0.1, 0.25, 0.3])
    kitti.save_poses_kitti(tmp_path / "k.txt", poses)
    kitti.save_poses_tum(tmp_path / "t.txt", poses, times)
    loaded, no_times = kitti.load_poses(tmp_path / "k.txt")
    assert no_times is None
    np.testing.assert_allclose(loaded, poses, atol=1e-7)
    loaded, loaded_times = kitti.load_poses(tmp_path / "t.txt")
    np.testing.assert_allclose(loaded_times, times)
    np.testing.assert_allclose(loaded, poses, atol=1e-7)


def test_calibration_round_trip(tmp_path):
    tr = random_poses(1, seed=2)[0]
    projections = {f"P{k}": np.arange(12.0).reshape(3, 4) + k for k in range(4)}
    kitti.write_calib(tmp_path / "calib.txt", projections, tr)
    calib = kitti.read_calib(tmp_path / "calib.txt")
    np.testing.assert_allclose(calib["Tr"], tr, atol=1e-11)
    np.testing.assert_allclose(calib["P3"], projections["P3"])


@pytest.mark.parametrize("damage, named", [
    (lambda root: (root / "sequences/04/calib.txt").unlink(), "calib.txt"),
    (lambda root: (root / "poses/04.txt").write_text("1 2 3\n"), "04.txt"),
    (lambda root: (root / "poses/04.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 x\n" * 3), "04.txt"),
    (lambda root: (root / "poses/04.txt").unlink(), "04.txt"),
    (lambda root: (root / "sequences/04/times.txt").write_text("0\n0.1\n"), "times.txt"),
    (lambda root: (root / "sequences/04/calib.txt").write_text("P0: 1 2 3\n"), "calib.txt"),
])
def test_incomplete_or_malformed_sequence_names_the_file(tmp_path, damage, named):
    write_sequence(tmp_path)
    damage(tmp_path)
    seq = kitti.KittiSequence(tmp_path, "04")
    with pytest.raises(DataError, match=named):
        _ = (seq.poses_lidar, seq.times)


def test_missing_velodyne_folder_and_truncated_scan_are_named(tmp_path):
    with pytest.raises(DataError, match="velodyne"):
        kitti.KittiSequence(tmp_path, "04")
    write_sequence(tmp_path)
    scan = tmp_path / "sequences/04/velodyne/000001.bin"
    scan.write_bytes(scan.read_bytes()[:-3])
    with pytest.raises(DataError, match="000001.bin"):
        kitti.KittiSequence(tmp_path, "04").scan(1)


def test_load_poses_names_a_file_that_is_neither_kitti_nor_tum(tmp_path):
    (tmp_path / "odd.txt").write_text("1 2 3 4 5\n")
    with pytest.raises(DataError, match="odd.txt.*KITTI.*TUM"):
        kitti.load_poses(tmp_path / "odd.txt")
