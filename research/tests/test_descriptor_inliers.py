"""research/descriptor_inliers.py: the mutual-nearest-neighbour inlier ratio of descriptors."""

import numpy as np
import pytest
import torch

from research import descriptor_inliers as tool


def _scene(n=50, seed=0):
    rng = np.random.default_rng(seed)
    xyz = torch.from_numpy(rng.uniform(-20, 20, (n, 3))).float()
    desc = torch.from_numpy(rng.normal(size=(n, 16))).float()
    return xyz, desc


def test_matching_descriptors_under_the_true_motion_are_all_inliers():
    xyz, desc = _scene()
    motion = np.eye(4)
    motion[:3, 3] = [3.0, -1.0, 0.2]
    moved = xyz + torch.tensor([3.0, -1.0, 0.2])
    assert tool.match_statistics(xyz, desc, moved, desc, motion, 1.0)["ratio"] == 1.0
    # the same keypoints under a wrong motion (5 m off) are no inliers
    assert tool.match_statistics(xyz, desc, xyz + 5.0, desc, motion, 1.0)["ratio"] == 0.0


def test_shuffled_descriptors_give_few_inliers():
    xyz, desc = _scene()
    shuffled = desc[torch.randperm(len(desc), generator=torch.Generator().manual_seed(1))]
    ratio = tool.match_statistics(xyz, desc, xyz, shuffled, np.eye(4), 0.5)["ratio"]
    assert ratio < 0.2


def test_recall_counts_only_keypoints_with_a_counterpart():
    xyz, desc = _scene()
    # the second scan keeps keypoints 0-29 in place and moves 30-49 40 m away: those have no
    # counterpart; the descriptors of 0-9 are shuffled among themselves, so 10-29 match
    far = xyz.clone()
    far[30:] += 40.0
    dst_desc = desc.clone()
    dst_desc[:10] = desc[torch.tensor([1, 2, 3, 4, 5, 6, 7, 8, 9, 0])]
    stats = tool.match_statistics(xyz, desc, far, dst_desc, np.eye(4), 1.0)
    assert stats["recall"] == pytest.approx(20 / 30)
    # all 50 are mutual nearest neighbours (identical descriptors), 20 of them true
    assert stats["inliers"] == 20.0 and stats["ratio"] == pytest.approx(20 / 50)


def test_a_turned_source_is_measured_under_the_turned_ground_truth(tmp_path, official_feats):
    from hregnet_core.simulator import ScannerConfig, simulate_drive

    simulate_drive(tmp_path, "00", frames=11, seed=5, progress=False,
                   scanner=ScannerConfig(azimuth_steps=900))
    report = {yaw: tool.measure(str(tmp_path), [str(official_feats)], 1, 1.0, show=False,
                                yaw_deg=yaw)
              for yaw in (0.0, 25.0)}
    [name] = report[0.0]["ratio"]
    # the authors' descriptors find true matches on a turned scan too, if the truth is turned;
    # under the unturned truth a 25 deg turn would put almost every match metres off
    assert report[0.0]["pairs"] == 1 and report[0.0]["ratio"][name]["3"] > 0.2
    assert report[25.0]["ratio"][name]["3"] > 0.5 * report[0.0]["ratio"][name]["3"]
