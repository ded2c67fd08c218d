"""``hregnet replay``: a short drive through the real ``registration_node`` over loopback DDS.

The fixture weights have random matching heads, so these tests check the replay's
bookkeeping and outputs, not accuracy. Each replay runs ``hregnet`` as a subprocess.
"""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import Reader

from hregnet_core.network import LAYERS
from hregnet_core.simulator import ScannerConfig, simulate_drive
from hregnet_ros.bags import messages as msgs
from hregnet_ros.bags.kitti2bag import convert

FRAMES = 14
FRAME_GAP = 5
OUTPUTS = ("odometry.mcap", "trajectory.kitti.txt", "trajectory.tum.txt", "summary.json",
           "trajectory.png", "errors.png")


def _fast_node(checkpoint: Path) -> list[str]:
    """Node parameters: few points per scan keep a registration well under a second."""
    return [f"weights={checkpoint}", "num_points=1024", "device=cpu", f"frame_gap={FRAME_GAP}"]


@pytest.fixture(scope="module")
def bag(tmp_path_factory) -> Path:
    """A short simulated urban drive with sparse scans (300 azimuth steps), as a bag."""
    root = tmp_path_factory.mktemp("drive")
    simulate_drive(root / "kitti", "00", frames=FRAMES, seed=3, progress=False,
                   scanner=ScannerConfig(azimuth_steps=300))
    return convert(root / "kitti", "00", root / "bag", progress=False)


def _replay(bag: Path, out: Path, env: dict, checkpoint: Path | None, *extra: str):
    """``hregnet replay`` as a subprocess, starting a fast node unless ``checkpoint`` is None."""
    assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    params = [] if checkpoint is None else _fast_node(checkpoint)
    command = [sys.executable, "-m", "hregnet_core.cli", "replay", str(bag), "--out", str(out),
               *[arg for p in params for arg in ("--param", p)], "--timeout", "60", *extra]
    return subprocess.run(command, env=env, capture_output=True, text=True, timeout=240)


def _bag_stamps(bag: Path) -> list[int]:
    with Reader(bag) as reader:
        clouds = [c for c in reader.connections if c.topic == "/kitti/velodyne_points"]
        return [t for _, t, _ in reader.messages(connections=clouds)]


def _check_consistent(out: Path, bag_stamps: list[int]) -> dict:
    """The summary agrees with itself and with the trajectory files and the MCAP."""
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == summary["published"] + summary["dropped"]
    kitti_rows = np.loadtxt(out / "trajectory.kitti.txt", ndmin=2)
    tum_rows = np.loadtxt(out / "trajectory.tum.txt", ndmin=2)
    assert kitti_rows.shape == (summary["published"], 12)
    assert tum_rows.shape == (summary["published"], 8)
    assert set(np.round(tum_rows[:, 0] * 1e9).astype(np.int64)) <= set(bag_stamps)
    np.testing.assert_allclose(kitti_rows[:, [3, 7, 11]], tum_rows[:, 1:4], atol=1e-6)
    store = msgs.typestore()
    with Reader(out / "odometry.mcap") as reader:
        topics = {}
        for connection, _, raw in reader.messages():
            topics.setdefault(connection.topic, []).append(
                store.deserialize_cdr(raw, connection.msgtype))
    assert len(topics["/odom"]) == summary["published"]
    np.testing.assert_allclose([msgs.odometry_pose(o)[:3, 3] for o in topics["/odom"]],
                               kitti_rows[:, [3, 7, 11]], atol=1e-6)
    assert len(topics.get("/kitti/ground_truth", [])) == summary["evaluated_frames"]
    # Foxglove shows the keypoints, placed by /tf (odom -> base -> LiDAR): of every scan in
    # lockstep; online of the scans the network reached, in order, the first among them
    odom_stamps = [msgs.stamp_ns(o.header) for o in topics["/odom"]]
    keypoints = topics.get("/registration_node/keypoints", [])
    keypoint_stamps = [msgs.stamp_ns(k.header) for k in keypoints]
    if summary["mode"] == "rate":
        assert keypoint_stamps[:1] == odom_stamps[:1] and set(keypoint_stamps) <= set(odom_stamps)
        assert keypoint_stamps == sorted(set(keypoint_stamps))
    else:
        assert keypoint_stamps == odom_stamps
    assert all(k.width == LAYERS[1][0] and k.header.frame_id == "velodyne" for k in keypoints)
    assert [msgs.stamp_ns(t.transforms[0].header) for t in topics["/tf"]] == odom_stamps
    if keypoints:
        (mount,) = topics["/tf_static"]
        assert (mount.transforms[0].header.frame_id,
                mount.transforms[0].child_frame_id) == ("base_link", "velodyne")
    node = summary["node"]  # the node's own counters agree
    assert node["received"] == summary["frames"] and node["processed"] == summary["published"]
    if summary["published"]:
        latency = summary["latency_ms"]
        assert 0 < latency["p50"] <= latency["p95"] <= latency["max"]
    return summary


def test_rate_replay_accounts_for_every_scan(bag, tmp_path, ros_env, fixture_checkpoint):
    out = tmp_path / "replay"
    # online, the network on the node's thread (its own process: test_node_lifecycle, stop_soak)
    result = _replay(bag, out, ros_env, fixture_checkpoint, "--rate", "2",
                     "--param", "network_process=false")
    assert result.returncode == 0, result.stderr[-2000:]
    stamps = _bag_stamps(bag)
    summary = _check_consistent(out, stamps)
    assert summary["mode"] == "rate" and summary["rate"] == 2.0
    assert summary["frames"] == FRAMES
    tum_rows = np.loadtxt(out / "trajectory.tum.txt", ndmin=2)
    assert round(tum_rows[-1, 0] * 1e9) == stamps[-1]  # the newest scan is never dropped


def test_attach_replays_through_a_node_already_running(bag, tmp_path, ros_env,
                                                       fixture_checkpoint):
    from hregnet_ros.bags.player import node_arguments
    from hregnet_ros.harness.process import find_node_executable

    node = subprocess.Popen([find_node_executable(), *node_arguments(
                                "/kitti/velodyne_points", "/odom",
                                [*_fast_node(fixture_checkpoint), "schedule=lockstep"])],
                            env=ros_env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        out = tmp_path / "replay"
        result = _replay(bag, out, ros_env, None, "--attach", "--param", "frame_gap=5")
    finally:
        node.terminate()
        node.wait(30)
    assert result.returncode == 0, result.stderr[-2000:]
    assert not (out / "node.log").exists()  # no node of its own
    summary = _check_consistent(out, _bag_stamps(bag))
    assert summary["published"] == FRAMES


def test_truncated_bag_reports_one_error_and_keeps_what_was_replayed(bag, tmp_path, ros_env,
                                                                     fixture_checkpoint):
    cut = tmp_path / "cut"
    cut.mkdir()
    (cut / "metadata.yaml").write_bytes((bag / "metadata.yaml").read_bytes())
    recording = (bag / "bag.mcap").read_bytes()
    (cut / "bag.mcap").write_bytes(recording[: len(recording) * 6 // 10])
    out = tmp_path / "replay"
    # (the network on a thread of the node's: a process of its own changes nothing here)
    result = _replay(cut, out, ros_env, fixture_checkpoint, "--param", "network_process=false")
    assert result.returncode == 2
    error = result.stderr.strip().splitlines()[-1]
    assert error.startswith("hregnet replay: error:") and "truncated" in error
    summary = _check_consistent(out, _bag_stamps(bag))
    assert not summary["complete"] and "truncated" in summary["error"]
    assert 0 < summary["frames"] < FRAMES


@pytest.mark.parametrize("topic, message", [
    ("/kitti/ground_truth", "carries nav_msgs/msg/Odometry, not sensor_msgs/msg/PointCloud2"),
    ("/velodyne_points", "has no topic /velodyne_points"),
])
def test_wrong_topic_fails_with_one_line_before_starting_anything(bag, tmp_path, hregnet_cli,
                                                                  topic, message):
    out = tmp_path / "replay"  # (in this process: nothing of ROS starts)
    result = hregnet_cli("replay", bag, "--out", out, "--topic", topic)
    assert result.returncode == 2
    assert result.stderr.strip().count("\n") == 0 and message in result.stderr
    assert not out.exists()


def test_poses_file_of_another_length_is_refused(bag, tmp_path, hregnet_cli):
    poses = tmp_path / "poses.txt"
    lines = (bag.parent / "kitti" / "poses" / "00.txt").read_text().splitlines()
    poses.write_text("\n".join(lines[2:]) + "\n")  # as for a bag made with --start 2
    result = hregnet_cli("replay", bag, "--out", tmp_path / "replay", "--poses", poses)
    assert result.returncode == 2
    assert f"has {FRAMES - 2} poses but bag" in result.stderr and result.stderr.count("\n") == 1


def test_node_that_cannot_start_is_reported_with_its_reason(bag, tmp_path, ros_env):
    missing = tmp_path / "no_such_weights.pth"
    result = _replay(bag, tmp_path / "replay", ros_env, missing)
    assert result.returncode == 2
    error = result.stderr.strip().splitlines()[-1]
    assert "registration_node exited" in error and str(missing) in error
    assert not (tmp_path / "replay" / "summary.json").exists()


def _offline_replay(bag: Path, ground_truth: dict, by_frame: bool, drop: int,
                    base_to_lidar: list | None = None, scale: float = 1.05):
    """A Replayed as if a node answered every scan but ``drop``, its translations scaled."""
    from hregnet_ros.bags.player import Received
    from hregnet_ros.bags.report import Replayed
    from hregnet_ros.bags.source import BagSource
    from hregnet_ros.node.config import pose_matrix

    with BagSource(bag) as source:
        truth_by_stamp = source.ground_truth()
    store, played = msgs.typestore(), Replayed(
        bag=str(bag), topic="/kitti/velodyne_points", rate=None,
        params=["frame_gap=4"] + ([f"base_to_lidar={base_to_lidar}"] if base_to_lidar else []),
        ground_truth=ground_truth, ground_truth_by_frame=by_frame,
        ground_truth_source="test" if ground_truth else None)
    for i, stamp in enumerate(_bag_stamps(bag)):
        played.sent.append((stamp, 10.0 * i))
        if i != drop:
            lidar = truth_by_stamp[stamp].copy()
            lidar[:3, 3] *= scale
            base = lidar @ np.linalg.inv(pose_matrix(base_to_lidar or [0.0] * 6))
            odom = msgs.odometry(base, stamp, "odom", "base_link")
            played.received[stamp] = Received(10.0 * i + 0.25,
                                              bytes(store.serialize_cdr(odom, msgs.ODOMETRY_TYPE)))
    return played


def test_camera_poses_with_calib_evaluate_like_the_bags_ground_truth(bag, tmp_path):
    from hregnet_ros.bags.report import ACCURACY_KEYS, ground_truth_from_file, write_results
    from hregnet_ros.bags.source import BagSource

    kitti = bag.parent / "kitti"
    from_file = ground_truth_from_file(kitti / "poses" / "00.txt",
                                       kitti / "sequences" / "00" / "calib.txt")
    with BagSource(bag) as source:
        from_bag = source.ground_truth()
    (tmp_path / "a").mkdir(), (tmp_path / "b").mkdir()
    by_stamp = write_results(tmp_path / "a", _offline_replay(bag, from_bag, False, drop=3))
    by_frame = write_results(tmp_path / "b", _offline_replay(bag, from_file, True, drop=3))
    assert by_stamp["frames"] == FRAMES and by_stamp["dropped"] == 1
    assert by_stamp["evaluated_frames"] == by_frame["evaluated_frames"] == FRAMES - 1
    assert by_stamp["latency_ms"]["max"] == pytest.approx(250.0)
    assert by_stamp["ate_m"] > 0.01  # the 5 % scale error is seen
    for key in ACCURACY_KEYS:
        assert by_frame[key] == pytest.approx(by_stamp[key], abs=1e-3), key


def test_base_frame_poses_are_compared_as_lidar_poses(bag, tmp_path):
    from hregnet_ros.bags.report import write_results
    from hregnet_ros.bags.source import BagSource

    with BagSource(bag) as source:
        truth = source.ground_truth()
    mount = [0.3, -0.1, 1.73, 0.02, -0.01, 0.4]  # the node's base_to_lidar parameter
    summary = write_results(tmp_path, _offline_replay(bag, truth, False, drop=-1,
                                                      base_to_lidar=mount, scale=1.0))
    assert summary["ate_m"] < 1e-6 and summary["rpe_trans_rmse_m"] < 1e-6
    assert summary["rpe_rot_mean_deg"] < 1e-3
    from hregnet_ros.node.config import pose_matrix

    first_base = np.loadtxt(tmp_path / "trajectory.kitti.txt")[0, [3, 7, 11]]
    lidar_start = next(iter(truth.values()))  # the files keep the node's base-frame poses
    np.testing.assert_allclose(first_base, (lidar_start @ np.linalg.inv(pose_matrix(mount)))[:3, 3],
                               atol=1e-6)


def test_without_ground_truth_accuracy_is_null_and_the_trajectory_is_kept(bag, tmp_path):
    from hregnet_ros.bags.report import ACCURACY_KEYS, write_results

    summary = write_results(tmp_path, _offline_replay(bag, {}, False, drop=0))
    assert all(summary[key] is None for key in ACCURACY_KEYS)
    assert summary["evaluated_frames"] == 0 and summary["published"] == FRAMES - 1
    assert np.loadtxt(tmp_path / "trajectory.kitti.txt").shape == (FRAMES - 1, 12)
    assert not (tmp_path / "trajectory.png").exists()


def test_replay_keeps_discovery_on_loopback_unless_the_user_chose(monkeypatch):
    from hregnet_ros.harness.process import ros_environment

    monkeypatch.delenv("ROS_AUTOMATIC_DISCOVERY_RANGE")
    assert ros_environment()["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "SUBNET")
    assert ros_environment()["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "SUBNET"


def test_demo_runs_the_whole_chain_and_prints_where_the_results_are(tmp_path, ros_env,
                                                                     fixture_checkpoint):
    out = tmp_path / "demo_out"
    result = subprocess.run(
        [sys.executable, "-m", "hregnet_ros.bags.demo", "--out", str(out), "--frames", "12",
         "--num-points", "1024", "--weights", str(fixture_checkpoint)],
        env=ros_env, capture_output=True, text=True, timeout=240)
    assert result.returncode == 0, result.stderr[-2000:]
    for line in ("12 replayed (lockstep), 12 with odometry, 0 dropped", "KITTI drift",
                 "ATE (RMSE)", "latency", str(out / "replay" / "trajectory.png")):
        assert line in result.stdout, line
    assert (out / "drive_bag" / "metadata.yaml").is_file()
    # the lockstep replay inside it wrote every output, consistently
    replayed = out / "replay"
    for name in OUTPUTS:
        assert (replayed / name).stat().st_size > 0, name
    assert not [p.name for p in replayed.iterdir() if p.name.startswith(".")]  # no staging left
    summary = _check_consistent(replayed, _bag_stamps(out / "drive_bag"))
    assert summary["complete"] and summary["error"] is None and summary["mode"] == "lockstep"
    assert summary["frames"] == summary["published"] == 12  # lockstep: nothing dropped
    assert summary["evaluated_frames"] == 12
    assert summary["ground_truth"] == "bag /kitti/ground_truth"
    assert summary["t_err_pct"] is None and summary["r_err_deg_per_100m"] is None  # a short drive
    assert np.isfinite(summary["ate_m"]) and summary["rpe_gap_frames"] == 10  # the frame gap
    assert np.isfinite(summary["rpe_trans_rmse_m"])
