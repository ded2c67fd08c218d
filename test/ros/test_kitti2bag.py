"""``hregnet kitti2bag``: every point, stamp and pose of a KITTI folder, read back from the bag."""
from __future__ import annotations

import numpy as np
import pytest
from rosbags.rosbag2 import Reader

from hregnet_core import cli
from hregnet_core.kitti import (
    camera_to_lidar,
    read_calib,
    read_poses_kitti,
    read_times,
    save_poses_kitti,
    write_calib,
    write_times,
)
from hregnet_core.pointio import read_points, write_points
from hregnet_ros.bags import messages as msgs
from hregnet_ros.bags.topics import START_EPOCH_NS

FRAMES = 6


def _random_pose(rng: np.random.Generator) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_rotvec(rng.normal(scale=0.3, size=3)).as_matrix()
    pose[:3, 3] = rng.normal(scale=20.0, size=3)
    return pose


@pytest.fixture()
def kitti_root(tmp_path):
    """A tiny KITTI-format sequence 04: random scans of varying size, poses, calib, times."""
    rng = np.random.default_rng(4)
    root = tmp_path / "kitti"
    seq = root / "sequences" / "04"
    (seq / "velodyne").mkdir(parents=True)
    (root / "poses").mkdir()
    for i in range(FRAMES):
        points = rng.normal(scale=15.0, size=(500 + 37 * i, 4)).astype(np.float32)
        write_points(seq / "velodyne" / f"{i:06d}.bin", points)
    poses = np.stack([_random_pose(rng) for _ in range(FRAMES)])
    save_poses_kitti(root / "poses" / "04.txt", poses)
    write_calib(seq / "calib.txt", {f"P{k}": np.eye(3, 4) for k in range(4)}, _random_pose(rng))
    write_times(seq / "times.txt", 0.1036 * np.arange(FRAMES) + 0.0003)
    return root


def _read_bag(path):
    """``{topic: [(log time, message)]}`` and ``{topic: msgtype}`` of a rosbag2 folder."""
    store, topics = msgs.typestore(), {}
    with Reader(path) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        for connection, timestamp, raw in reader.messages():
            message = store.deserialize_cdr(raw, connection.msgtype)
            topics.setdefault(connection.topic, []).append((timestamp, message))
    return topics, types


def _kitti_files(root):
    seq = root / "sequences" / "04"
    scans = [read_points(seq / "velodyne" / f"{i:06d}.bin") for i in range(FRAMES)]
    poses = camera_to_lidar(read_poses_kitti(root / "poses" / "04.txt"),
                            read_calib(seq / "calib.txt")["Tr"])
    return scans, poses, read_times(seq / "times.txt")


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_bag_holds_every_point_stamp_and_lidar_pose(kitti_root, tmp_path, storage):
    out = tmp_path / "bag"
    assert cli.main(["kitti2bag", str(kitti_root), "--sequence", "04", str(out),
                     "--storage", storage]) == 0
    topics, types = _read_bag(out)
    scans, poses_lidar, times_s = _kitti_files(kitti_root)
    stamps = [START_EPOCH_NS + round(t * 1e9) for t in times_s]

    assert types == {"/kitti/velodyne_points": msgs.CLOUD_TYPE,
                     "/kitti/ground_truth": msgs.ODOMETRY_TYPE, "/tf_static": msgs.TF_TYPE}
    clouds = topics["/kitti/velodyne_points"]
    assert len(clouds) == FRAMES
    for (log_time, cloud), scan, stamp in zip(clouds, scans, stamps):
        assert log_time == stamp == msgs.stamp_ns(cloud.header)
        assert cloud.header.frame_id == "velodyne"
        assert [(f.name, f.offset, f.datatype, f.count) for f in cloud.fields] == [
            ("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1), ("intensity", 12, 7, 1)]
        assert (cloud.point_step, cloud.height, cloud.width) == (16, 1, len(scan))
        assert not cloud.is_bigendian and cloud.row_step == 16 * len(scan)
        np.testing.assert_array_equal(np.frombuffer(cloud.data, "<f4").reshape(-1, 4), scan)

    truth = topics["/kitti/ground_truth"]
    assert len(truth) == FRAMES
    for (log_time, odom), pose, stamp in zip(truth, poses_lidar, stamps):
        assert log_time == stamp == msgs.stamp_ns(odom.header)
        assert (odom.header.frame_id, odom.child_frame_id) == ("world", "velodyne")
        np.testing.assert_allclose(msgs.odometry_pose(odom), pose, atol=1e-9)

    (_, tf), = topics["/tf_static"]
    (transform,), = [tf.transforms]
    assert (transform.header.frame_id, transform.child_frame_id) == ("base_link", "velodyne")


def test_frame_range_keeps_original_stamps(kitti_root, tmp_path):
    out = tmp_path / "bag"
    assert cli.main(["kitti2bag", str(kitti_root), "--sequence", "4", str(out),
                     "--start", "2", "--end", "5"]) == 0
    topics, _ = _read_bag(out)
    scans, _, times_s = _kitti_files(kitti_root)
    clouds = topics["/kitti/velodyne_points"]
    assert [t for t, _ in clouds] == [START_EPOCH_NS + round(t * 1e9) for t in times_s[2:5]]
    np.testing.assert_array_equal(np.frombuffer(clouds[0][1].data, "<f4").reshape(-1, 4),
                                  scans[2])


def test_a_stride_keeps_every_nth_scan_with_its_stamp_and_pose(kitti_root, tmp_path):
    out = tmp_path / "bag"
    assert cli.main(["kitti2bag", str(kitti_root), "--sequence", "4", str(out),
                     "--stride", "2"]) == 0
    topics, _ = _read_bag(out)
    scans, _, times_s = _kitti_files(kitti_root)
    clouds = topics["/kitti/velodyne_points"]
    assert [t for t, _ in clouds] == [START_EPOCH_NS + round(t * 1e9) for t in times_s[::2]]
    np.testing.assert_array_equal(np.frombuffer(clouds[1][1].data, "<f4").reshape(-1, 4),
                                  scans[2])
    assert len(topics["/kitti/ground_truth"]) == len(clouds)


def test_refuses_to_overwrite_an_existing_bag(kitti_root, tmp_path, capsys):
    out = tmp_path / "bag"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    assert cli.main(["kitti2bag", str(kitti_root), "--sequence", "04", str(out)]) == 2
    assert "exists already" in capsys.readouterr().err
    assert [p.name for p in out.iterdir()] == ["keep.txt"]


def test_missing_calibration_is_named_and_leaves_no_bag(kitti_root, tmp_path, capsys):
    (kitti_root / "sequences" / "04" / "calib.txt").unlink()
    out = tmp_path / "bag"
    assert cli.main(["kitti2bag", str(kitti_root), "--sequence", "04", str(out)]) == 2
    error = capsys.readouterr().err.strip()
    assert "calib.txt" in error and len(error.splitlines()) == 1
    assert list(tmp_path.iterdir()) == [kitti_root]


def test_sequence_without_poses_gives_a_bag_without_ground_truth(kitti_root, tmp_path):
    (kitti_root / "poses" / "04.txt").unlink()
    (kitti_root / "sequences" / "04" / "calib.txt").unlink()  # only needed for the poses
    out = tmp_path / "bag"
    assert cli.main(["kitti2bag", str(kitti_root), "--sequence", "04", str(out)]) == 0
    topics, _ = _read_bag(out)
    assert sorted(topics) == ["/kitti/velodyne_points", "/tf_static"]
    assert len(topics["/kitti/velodyne_points"]) == FRAMES


def test_scan_malformed_mid_sequence_leaves_nothing_that_looks_complete(kitti_root, tmp_path,
                                                                        capsys):
    bad = kitti_root / "sequences" / "04" / "velodyne" / "000004.bin"
    bad.write_bytes(bad.read_bytes()[:-6])
    out = tmp_path / "bag"
    assert cli.main(["kitti2bag", str(kitti_root), "--sequence", "04", str(out)]) == 2
    assert "000004.bin" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == [kitti_root]  # neither the bag nor its staging folder


def test_point_times_of_a_sequence_ride_in_each_cloud_as_its_time_field(kitti_root, tmp_path):
    """A sequence with ``point_times/`` (``hregnet simulate --point-times``): each cloud has a
    float32 ``time`` field, s from its stamp, that the node's decoder reads back."""
    from hregnet_core.kitti import POINT_TIMES, write_point_times
    from hregnet_ros.node.pointcloud2 import decode_points

    seq = kitti_root / "sequences" / "04"
    (seq / POINT_TIMES).mkdir()
    scans = _kitti_files(kitti_root)[0]
    point_times = [np.linspace(-0.05, 0.05, len(scan)) for scan in scans]
    for i, times in enumerate(point_times):
        write_point_times(seq / POINT_TIMES / f"{i:06d}.bin", times)
    out = tmp_path / "bag"
    assert cli.main(["kitti2bag", str(kitti_root), "--sequence", "04", str(out)]) == 0
    clouds = _read_bag(out)[0]["/kitti/velodyne_points"]
    for (_, cloud), scan, times in zip(clouds, scans, point_times):
        assert [f.name for f in cloud.fields] == ["x", "y", "z", "intensity", "time"]
        assert cloud.point_step == 20
        points, decoded = decode_points(
            cloud.fields, cloud.data, width=cloud.width, height=cloud.height,
            point_step=cloud.point_step, row_step=cloud.row_step,
            is_bigendian=cloud.is_bigendian, stamp_s=msgs.stamp_ns(cloud.header) * 1e-9)
        np.testing.assert_array_equal(points, scan[:, :3])
        np.testing.assert_allclose(decoded, times, atol=1e-7)
