"""``hregnet odometry``: the node's odometry over a KITTI folder, with pure JSON on stdout."""
import json

import numpy as np
import pytest

from hregnet_core import kitti
from hregnet_core.commands.odometry import FIGURES
from hregnet_core.simulator import simulate_drive

# The task's bound for a 10 Hz drive (issue targets): no one-frame error above 0.3 m; a
# simulated town drive with the shipped weights and GICP must also keep ATE within 0.1 m
MAX_ONE_FRAME_M, MAX_ATE_M = 0.3, 0.1


@pytest.fixture
def run_odometry(hregnet_cli):
    """``hregnet odometry ARG...``, which must succeed."""
    def run(*args):
        result = hregnet_cli("odometry", *args)
        assert result.returncode == 0, result.stderr[-3000:]
        return result

    return run


def test_odometry_json_is_the_only_stdout_and_names_every_figure(tmp_path, run_odometry):
    simulate_drive(tmp_path / "kitti", "00", frames=16, seed=913, progress=False)
    out = tmp_path / "out"
    result = run_odometry(str(tmp_path / "kitti"), "--sequence", "00", "--out", str(out),
                          "--frame-gap", "4", "--compare", "kiss-icp", "--json",
                          "--precision", "float32")
    report = json.loads(result.stdout)  # the whole of stdout, nothing else
    for run in ("hregnet", "kiss_icp"):
        for figure in (*FIGURES, "latency_p50_ms", "latency_p95_ms", "fallbacks"):
            assert figure in report[run], (run, figure)
    ours = report["hregnet"]
    assert ours["fallbacks"] == 0 and ours["jumps_over_0p5_m"] == 0
    assert ours["rpe1_trans_max_m"] < MAX_ONE_FRAME_M and ours["ate_m"] < MAX_ATE_M
    # the trajectory: one LiDAR pose per scan, relative to the first, matching the report
    poses = kitti.read_poses_kitti(out / "trajectory.kitti.txt")
    assert len(poses) == 16 and np.allclose(poses[0], np.eye(4))
    seq = kitti.KittiSequence(tmp_path / "kitti", "00")
    gt = np.linalg.inv(seq.poses_lidar[0]) @ seq.poses_lidar
    assert np.linalg.norm(poses[-1, :3, 3] - gt[-1, :3, 3]) < MAX_ATE_M * 3
    assert (out / "trajectory.png").stat().st_size > 0
    assert json.loads((out / "summary.json").read_text())["hregnet"] == ours


def test_stride_keeps_every_sth_scan(tmp_path, run_odometry):
    simulate_drive(tmp_path / "kitti", "00", frames=13, seed=914, progress=False)
    result = run_odometry(str(tmp_path / "kitti"), "--sequence", "00", "--out",
                          str(tmp_path / "out"), "--stride", "3", "--frame-gap", "2",
                          "--refinement", "none", "--num-points", "4096", "--json")
    report = json.loads(result.stdout)
    assert report["scans"] == 5 and report["hregnet"]["frames"] == 5  # scans 0, 3, 6, 9, 12
    assert len(kitti.read_poses_kitti(tmp_path / "out" / "trajectory.kitti.txt")) == 5
    # the network alone, chained: every scan after the first published from its registration
    assert report["hregnet"]["sources"].get("published_network") == 4
