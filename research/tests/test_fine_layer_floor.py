"""research/fine_layer_floor.py: the fine layers started from the truth, and the ideal floor."""
import shutil

import numpy as np
import torch

from research import fine_layer_floor as tool


def _motion(yaw_deg=12.0, shift=(6.0, -1.5, 0.2)):
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    motion = np.eye(4)
    motion[:2, :2] = [[c, -s], [s, c]]
    motion[:3, 3] = shift
    return motion


def test_ideal_matching_recovers_the_motion_from_repeated_keypoints_among_unrepeated_ones():
    rng = np.random.default_rng(0)
    src = rng.uniform(-30, 30, (200, 3))
    motion = _motion()
    repeated = src[:80] @ motion[:3, :3].T + motion[:3, 3]
    others = rng.uniform(-30, 30, (150, 3))  # target keypoints with no source counterpart
    dst = torch.from_numpy(np.vstack([repeated, others])).float()
    pose, spread = tool.ideal_pose(torch.from_numpy(src).float(), dst, motion)
    rte, rre = (float(e) for e in tool.rte_rre(pose, motion))
    assert rte < 0.01 and rre < 0.02
    assert spread > 1.0  # most source keypoints were not repeated, and the median says so
    # the pose follows the target keypoints: the repeated ones 0.2 m further along x move it
    moved = dst.clone()
    moved[:80, 0] += 0.2
    shifted, _ = tool.ideal_pose(torch.from_numpy(src).float(), moved, motion)
    assert abs(shifted[0, 3] - motion[0, 3] - 0.2) < 0.01


def test_no_fine_layer_keeps_the_start_and_the_report_names_every_pose(tmp_path):
    from hregnet_core.checkpoint import default_weights_path
    from hregnet_core.simulator import ScannerConfig, simulate_drive

    simulate_drive(tmp_path, "00", frames=11, seed=5, progress=False,
                   scanner=ScannerConfig(azimuth_steps=900))
    start = _motion()
    model = tool.HRegNet(knn_backend="kdtree").eval()
    assert np.allclose(tool.fine_from(model, {}, {}, start, layers=()), start, atol=1e-6)
    # the moved start lies off the truth, within MOVED_START, and repeats from its seed
    moved = tool.moved_truth(start, torch.Generator().manual_seed(0))
    rte, rre = (float(e) for e in tool.rte_rre(moved, start))
    assert 0.01 < rte < tool.MOVED_START[0] + 0.3 and 0.01 < rre <= tool.MOVED_START[1] + 1e-3
    assert np.array_equal(moved, tool.moved_truth(start, torch.Generator().manual_seed(0)))
    # two checkpoints of one file name (run folders' best.safetensors) keep their own entries
    copies = [tmp_path / run / "best.safetensors" for run in ("run_a", "run_b")]
    for copy in copies:
        copy.parent.mkdir()
        shutil.copyfile(default_weights_path(), copy)
    report = tool.measure(str(tmp_path), [str(copy) for copy in copies], every=1, show=False)
    assert list(report) == [str(copy) for copy in copies]
    entry = report[str(copies[0])]
    assert entry == report[str(copies[1])]
    assert entry["pairs"] == 1 and set(entry["poses"]) == set(tool.POSES)
    poses = entry["poses"]
    assert poses["ideal_layer1"]["rte_mean_m"] < 0.1 and poses["network"]["rte_mean_m"] < 2
    assert all(np.isfinite(list(f.values())).all() for f in poses.values())
    assert set(entry["repeatability_m"]) == {1, 2, 3}
    assert all(value > 0 for value in entry["repeatability_m"].values())
    parts = entry["network_error_components"]
    assert parts["successful"] == 1  # the one pair registers (RTE < 2 m above)
    assert np.isclose(np.hypot(np.hypot(parts["along_m"]["mean"], parts["cross_m"]["mean"]),
                               parts["vertical_m"]["mean"]), poses["network"]["rte_mean_m"])
    assert "ideal_layer1" in tool.table(report) and "layers 1 / 2 / 3" in tool.table(report)
    assert "vertical m" in tool.table(report)


def test_error_components_count_only_the_registered_pairs():
    truth = np.stack([_motion(), _motion()])
    est = truth.copy()
    est[0, 2, 3] += 0.3  # 0.3 m too high: registered
    est[1, 0, 3] += 5.0  # 5 m off: a failure, left out
    parts = tool.component_figures(est, truth)
    assert parts["successful"] == 1
    assert np.isclose(parts["vertical_m"]["mean"], 0.3)
    assert np.isclose(parts["along_m"]["mean_abs"], 0.0)
