"""Every `--json` of the core commands prints one JSON object on stdout and nothing else;
progress and notes go to stderr, as plain lines when stderr is not a terminal."""
from __future__ import annotations

import json

import numpy as np
import pytest

from hregnet_core.kitti import save_poses_kitti, write_calib, write_times
from hregnet_core.pointio import write_points

FRAMES = 4


def _scene(rng: np.random.Generator, n: int = 6000) -> np.ndarray:
    """Ground, two walls and some poles, [n, 4] x y z intensity."""
    ground = np.c_[rng.uniform(-30, 30, (n // 2, 2)), rng.normal(-1.7, 0.02, n // 2)]
    wall_x = rng.uniform(-30, 30, n // 4)
    walls = np.c_[wall_x, rng.choice([-8.0, 8.0], n // 4), rng.uniform(-1.7, 4, n // 4)]
    rest = n - len(ground) - len(walls)
    poles = np.c_[rng.integers(-6, 6, rest) * 5.0 + rng.normal(0, .1, rest),
                  rng.normal(5.0, .1, rest), rng.uniform(-1.7, 3, rest)]
    points = np.concatenate([ground, walls, poles])
    return np.c_[points, rng.uniform(0, 1, len(points))].astype(np.float32)


@pytest.fixture
def hregnet_ok(hregnet_cli):
    """``hregnet`` in this process, which must succeed; file descriptors 1 and 2 captured."""
    def run(*args: str):
        result = hregnet_cli(*args)
        assert result.returncode == 0, result.stderr[-2000:]
        return result

    return run


@pytest.fixture(scope="module")
def kitti_root(tmp_path_factory):
    """A KITTI-format sequence 00 of FRAMES scans of one scene, 1 m apart along x."""
    rng = np.random.default_rng(0)
    root = tmp_path_factory.mktemp("kitti")
    seq = root / "sequences" / "00"
    (seq / "velodyne").mkdir(parents=True)
    (root / "poses").mkdir()
    scene = _scene(rng)
    poses = np.stack([np.eye(4)] * FRAMES)
    poses[:, 0, 3] = np.arange(FRAMES)
    for i in range(FRAMES):
        write_points(seq / "velodyne" / f"{i:06d}.bin", scene - [i, 0, 0, 0])
    save_poses_kitti(root / "poses" / "00.txt", poses)  # camera frame = LiDAR frame (Tr = I)
    write_calib(seq / "calib.txt", {f"P{k}": np.eye(3, 4) for k in range(4)}, np.eye(4))
    write_times(seq / "times.txt", 0.1 * np.arange(FRAMES))
    return root


def test_register_json_is_pure_json(kitti_root, fixture_checkpoint, hregnet_ok):
    velodyne = kitti_root / "sequences" / "00" / "velodyne"
    result = hregnet_ok("register", str(velodyne / "000001.bin"), str(velodyne / "000000.bin"),
                      "--weights", str(fixture_checkpoint), "--device", "cpu",
                      "--num-points", "1024", "--json")
    report = json.loads(result.stdout)
    assert np.asarray(report["transform"]).shape == (4, 4) and report["device"] == "cpu"


def test_evaluate_json_is_pure_json(kitti_root, hregnet_ok):
    poses = kitti_root / "poses" / "00.txt"
    result = hregnet_ok("evaluate", str(poses), str(poses), "--gap", "1", "--json")
    report = json.loads(result.stdout)
    assert report["ate_m"] == pytest.approx(0.0, abs=1e-9) and report["frames"] == FRAMES


def test_benchmark_json_is_pure_json_with_its_progress_as_lines_on_stderr(kitti_root,
                                                                          fixture_checkpoint,
                                                                          hregnet_ok):
    result = hregnet_ok("benchmark", str(kitti_root), "--sequences", "00", "--gap", "1",
                      "--limit", "2", "--weights", str(fixture_checkpoint), "--device", "cpu",
                      "--coarse-robust-m", "3.5", "--network-alone-coarse-hypotheses", "50",
                      "--network-alone-plane-m", "0", "--precision", "float32",
                      "--retry-below-overlap", "1", "--retry-along-m", "6",
                      "--retry-turns", "0.25",
                      "--retry-shifts-m", "--retry-budget-ms", "60000", "--json")
    report = json.loads(result.stdout)
    assert report["gaps"] == [1] and list(report["sequences"]) == ["00"]
    # the settings that change the figures are in the report, as they ran
    assert report["coarse_robust_m"] == 3.5
    assert report["precision"] == {"features": "float32", "matchers": "float32"}
    assert report["coarse_hypotheses"] == 50
    assert (report["plane_m"], report["deskew"], report["layer1_keypoints"]) == (0, False, 1024)
    assert report["retry"] == {"below_overlap": 1.0, "along_m": [6.0], "turns_rad": [0.25],
                               "shifts_m": [],
                               "budget_ms": 60000.0}
    # below an overlap of 1 every pair is retried; what was kept is counted
    assert report["overall"]["retried"] == report["sequences"]["00"]["retried"] == 2
    assert 0 <= report["overall"]["kept_moved"] <= 2
    assert "\r" not in result.stderr  # stderr is a pipe here: no progress bar frames
    assert "sequence 00: started of 2 pair" in result.stderr
    assert "sequence 00: 2 pair in " in result.stderr
