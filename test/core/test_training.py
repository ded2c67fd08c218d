"""A tiny training run lowers the loss, writes a loadable checkpoint and resumes."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from hregnet_core.checkpoint import read_state_dict
from hregnet_core.errors import HRegNetError
from hregnet_core.registrar import Registrar
from hregnet_core.simulator import ScannerConfig, simulate_drive
from hregnet_core.training.trainer import TrainConfig, Trainer


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny_kitti")
    simulate_drive(root, "00", frames=9, seed=5, progress=False,
                   scanner=ScannerConfig(azimuth_steps=900))
    return root


def config(tiny_root, out, official_feats, **kw):
    base = dict(roots=[str(tiny_root)], out_dir=str(out), train_sequences=["00"],
                val_sequences=["00"], init_features=str(official_feats), epochs=3, batch_size=2,
                gap=4, stride=2,
                max_pairs=2, num_points=4096, lr=2e-3)
    base.update(kw)
    return TrainConfig(**base)


def changed_by_a_run(trainer, part_of) -> set[str]:
    """Run ``trainer``; the names ``part_of(key)`` of the floating-point tensors it changed."""
    before = {k: v.clone() for k, v in trainer.model.state_dict().items()}
    trainer.run(progress=False)
    return {part_of(k) for k, v in trainer.model.state_dict().items()
            if v.is_floating_point() and not before[k].equal(v)}


def test_tiny_registration_run_lowers_loss_and_writes_loadable_checkpoint(tiny_root, tmp_path,
                                                                          official_feats):
    history = Trainer(config(tiny_root, tmp_path / "run", official_feats)).run(progress=False)
    assert history[-1]["train_loss"] < history[0]["train_loss"]
    best = tmp_path / "run" / "best.safetensors"
    _, meta = read_state_dict(best)
    assert meta["stage"] == "registration" and json.loads(meta["num_points"]) == 4096
    registrar = Registrar(weights=best, num_points=4096)
    assert registrar.metadata["kind"] == "full"


def test_resume_continues_from_the_last_epoch(tiny_root, tmp_path, official_feats):
    cache = tmp_path / "cache"
    Trainer(config(tiny_root, tmp_path / "run", official_feats, epochs=1,
                   cache_dir=str(cache))).run(progress=False)
    resumed = Trainer(config(tiny_root, tmp_path / "run", official_feats, epochs=2, resume=True,
                             cache_dir=str(cache)))
    assert resumed.epoch == 1 and len(resumed.history) == 1
    history = resumed.run(progress=False)
    assert [h["epoch"] for h in history] == [1, 2]


def test_a_checkpoint_names_the_roots_it_trained_on_not_those_it_only_validated_on(
        tiny_root, tmp_path, official_feats):
    validation = tmp_path / "validation"
    (validation / "sequences").mkdir(parents=True)
    (validation / "sequences" / "v0").symlink_to(tiny_root / "sequences" / "00")
    (validation / "poses").mkdir()
    (validation / "poses" / "v0.txt").symlink_to(tiny_root / "poses" / "00.txt")
    trainer = Trainer(config(tiny_root, tmp_path / "run", official_feats, epochs=1,
                             roots=[str(tiny_root), str(validation)], val_sequences=["v0"]))
    assert trainer.val_pairs and {p.root for p in trainer.val_pairs} == {str(validation)}
    trainer.run(progress=False)
    _, meta = read_state_dict(tmp_path / "run" / "best.safetensors")
    assert meta["trained_on"] == tiny_root.name


@pytest.mark.parametrize("stage, descriptor_loss", [("detector", "matching"),
                                                     ("descriptor", "matching"),
                                                     ("descriptor", "contrastive")])
def test_feature_stages_take_a_step(tiny_root, tmp_path, official_feats, stage, descriptor_loss):
    trainer = Trainer(config(tiny_root, tmp_path / stage, official_feats, stage=stage, epochs=1,
                             max_pairs=1, batch_size=1, val_sequences=[],
                             descriptor_loss=descriptor_loss))
    changed = changed_by_a_run(trainer, lambda k: k.split(".")[1].rsplit("_", 1)[0])
    assert changed == {"detector" if stage == "detector" else "desc_extractor"}


def test_torchrun_two_cpu_processes_on_gloo(tiny_root, tmp_path, official_feats):
    torchrun = os.path.join(os.path.dirname(sys.executable), "torchrun")
    out = tmp_path / "ddp"
    cmd = [torchrun, "--nproc_per_node", "2", "--master_port", str(29500 + os.getpid() % 1000),
           "-m", "hregnet_core.cli", "train", str(tiny_root), "--out", str(out),
           "--train-sequences", "00", "--val-sequences", "00",
           "--init-features", str(official_feats),
           "--epochs", "1", "--batch-size", "1", "--gap", "4", "--stride", "2", "--max-pairs", "2",
           "--num-points", "4096", "--device", "cpu", "--no-progress"]
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=600,
                            env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert result.returncode == 0, result.stderr[-2000:]
    assert (out / "best.safetensors").is_file()
    assert result.stdout.count('"epoch": 1') == 1  # only rank 0 reports and saves


def test_pairs_backwards_and_yawed_carry_the_matching_ground_truth(tiny_root):
    from hregnet_core.kitti import KittiSequence
    from hregnet_core.training.data import list_pairs
    from hregnet_core.transforms import yaw_matrix

    poses = KittiSequence(tiny_root, "00").poses_lidar
    forward = list_pairs([str(tiny_root)], ["00"], gap=4)
    backward = list_pairs([str(tiny_root)], ["00"], gap=4, reverse_fraction=1.0,
                          rotation_aug_deg=30)
    assert all(p.source < p.target for p in forward) and all(p.source > p.target for p in backward)
    for p in backward:
        expected = np.linalg.inv(poses[p.target]) @ poses[p.source] \
            @ np.linalg.inv(yaw_matrix(p.source_yaw_deg))
        np.testing.assert_allclose(p.transform, expected)
    assert len({round(p.source_yaw_deg, 3) for p in backward}) == len(backward)


def test_chamfer_gradient_stays_finite_where_keypoints_coincide():
    import torch

    from hregnet_core.training.losses import probabilistic_chamfer_loss

    # Far from the origin the quadratic expansion rounds a zero distance to +-1e-3 m^2.
    xyz = (torch.randn(1, 64, 3) * 2 + torch.tensor([60.0, -40.0, 1.0])).requires_grad_(True)
    sigmas = torch.full((1, 64), 0.5, requires_grad=True)
    cloud = {"xyz_1": xyz, "sigmas_1": sigmas}
    eye, zero = torch.eye(3)[None], torch.zeros(1, 3)
    probabilistic_chamfer_loss(cloud, cloud, eye, zero, 1).backward()
    assert torch.isfinite(xyz.grad).all() and torch.isfinite(sigmas.grad).all()


def test_detector_from_random_weights_trains_with_finite_weights(tiny_root, tmp_path,
                                                                  official_feats):
    import torch

    trainer = Trainer(config(tiny_root, tmp_path / "scratch", official_feats, stage="detector",
                             init_features=None, epochs=2, max_pairs=2, batch_size=1,
                             val_sequences=[]))
    history = trainer.run(progress=False)
    assert all(np.isfinite(h["train_loss"]) for h in history)
    assert all(torch.isfinite(v).all() for v in trainer.model.state_dict().values()
               if v.is_floating_point())


def test_a_non_finite_loss_stops_the_run_before_it_reaches_the_weights(tiny_root, tmp_path,
                                                                       official_feats, monkeypatch):
    import torch

    from hregnet_core.errors import HRegNetError

    trainer = Trainer(config(tiny_root, tmp_path / "nan", official_feats, epochs=1,
                             val_sequences=[]))
    before = {k: v.detach().clone() for k, v in trainer.model.named_parameters()}
    objective = trainer.step_module.forward
    monkeypatch.setattr(trainer.step_module, "forward", lambda *a: objective(*a) * float("nan"))
    with pytest.raises(HRegNetError, match="non-finite"):
        trainer.run(progress=False)
    assert all(torch.equal(before[k], v) for k, v in trainer.model.named_parameters())
    assert not (tmp_path / "nan" / "last.safetensors").exists()


def _noisy_copy(tiny_root, tmp_path, rng):
    """The tiny drive with decimetre, degree-level noise on its ground-truth poses."""
    import shutil

    from hregnet_core.kitti import KittiSequence, save_poses_kitti
    from hregnet_core.transforms import yaw_matrix

    noisy = tmp_path / "noisy"
    shutil.copytree(tiny_root, noisy)
    poses = KittiSequence(tiny_root, "00").poses_camera.copy()
    for pose in poses[1:]:
        pose[:3, 3] += rng.uniform(-0.3, 0.3, 3)
        pose[:] = pose @ yaw_matrix(rng.uniform(-1.5, 1.5))
    save_poses_kitti(noisy / "poses" / "00.txt", poses)
    return noisy


def test_icp_refined_ground_truth_undoes_pose_noise(tiny_root, tmp_path, official_feats):
    from hregnet_core.metrics import rte_rre

    noisy = _noisy_copy(tiny_root, tmp_path, np.random.default_rng(3))
    kw = dict(stage="detector", val_sequences=[], gap=4, stride=1, max_pairs=None,
              rotation_aug_deg=30, reverse_fraction=0.5)
    truth = Trainer(config(tiny_root, tmp_path / "truth", official_feats, **kw)).train_pairs
    given = Trainer(config(noisy, tmp_path / "given", official_feats, **kw)).train_pairs
    refined = Trainer(config(noisy, tmp_path / "icp", official_feats, refine_gt_icp=True,
                             **kw)).train_pairs
    assert [(p.source, p.target, p.source_yaw_deg) for p in refined] == \
        [(p.source, p.target, p.source_yaw_deg) for p in truth]

    def errors(pairs):
        return rte_rre(np.stack([p.transform for p in pairs]),
                       np.stack([p.transform for p in truth]))

    (given_m, given_deg), (icp_m, icp_deg) = errors(given), errors(refined)
    assert given_m.mean() > 0.2 and given_deg.mean() > 0.5
    assert icp_m.max() < 0.05 and icp_deg.max() < 0.2
    assert (tmp_path / "icp" / "gt_icp.json").is_file()


def test_icp_keeps_the_given_pose_where_it_cannot_confirm_it(tiny_root, tmp_path):
    from dataclasses import replace

    from hregnet_core.training.data import list_pairs, refine_ground_truth

    pair = list_pairs([str(tiny_root)], ["00"], gap=4)[0]
    far = pair.transform.copy()
    far[:3, 3] += [25.0, 0.0, 0.0]  # no overlap left for ICP to lock on to
    [kept] = refine_ground_truth([replace(pair, transform=far)], tmp_path / "gt_icp.json")
    np.testing.assert_array_equal(kept.transform, far)


def _keypoint_pair(n=48, seed=0):
    """Two clouds of ``n`` keypoints, the second the first moved by a known motion, with
    random unit descriptors; keypoint i of one is keypoint i of the other."""
    import torch

    gen = torch.Generator().manual_seed(seed)
    xyz = torch.rand(1, n, 3, generator=gen) * 40.0
    angle = torch.tensor(0.3)
    rot = torch.tensor([[angle.cos(), -angle.sin(), 0.0], [angle.sin(), angle.cos(), 0.0],
                        [0.0, 0.0, 1.0]])[None]
    trans = torch.tensor([[2.0, -1.0, 0.1]])
    moved = xyz @ rot.transpose(1, 2) + trans[:, None]
    desc = torch.nn.functional.normalize(torch.randn(1, 16, n, generator=gen), dim=1)
    return xyz, moved, desc, rot, trans


def test_contrastive_descriptor_loss_rewards_matching_descriptors_and_needs_a_counterpart():
    import torch

    from hregnet_core.training.losses import descriptor_contrastive_loss

    xyz, moved, desc, rot, trans = _keypoint_pair()

    def loss(src_desc, dst_desc, dst_xyz=moved):
        return descriptor_contrastive_loss({"xyz_1": xyz, "desc_1": src_desc},
                                           {"xyz_1": dst_xyz, "desc_1": dst_desc}, rot, trans, 1)

    order = torch.randperm(desc.shape[2], generator=torch.Generator().manual_seed(1))
    shuffled = desc[:, :, order]
    assert loss(desc, desc) < 0.5 * loss(desc, shuffled)
    # Positions choose only which keypoint is the counterpart, and whether there is one:
    # moved 0.9 m every keypoint keeps its counterpart (they lie metres apart), moved 1.1 m
    # none has one, and a pair with no counterparts gives no loss and no gradient.
    shift = torch.tensor([0.0, 0.0, 1.0])
    assert torch.allclose(loss(desc, shuffled, moved + 0.9 * shift), loss(desc, shuffled))
    lonely = desc.clone().requires_grad_(True)
    empty = loss(lonely, shuffled, moved + 1.1 * shift)
    empty.backward()
    assert empty.item() == 0.0 and not lonely.grad.any()


def test_a_feature_stage_limited_to_layer_3_trains_only_that_layer(tiny_root, tmp_path,
                                                                   official_feats):
    trainer = Trainer(config(tiny_root, tmp_path / "layer3", official_feats, stage="descriptor",
                             epochs=1, max_pairs=1, batch_size=1, val_sequences=[],
                             feature_layers=[3]))
    assert changed_by_a_run(trainer, lambda k: k.split(".")[1]) == {"desc_extractor_3"}
    with pytest.raises(Exception, match="feature layers"):
        Trainer(config(tiny_root, tmp_path / "bad", official_feats, stage="descriptor",
                       feature_layers=[4]))


def test_a_registration_stage_limited_to_the_coarse_head_trains_only_it(tiny_root, tmp_path,
                                                                        official_feats):
    trainer = Trainer(config(tiny_root, tmp_path / "coarse", official_feats, epochs=1, max_pairs=1,
                             batch_size=1, val_sequences=[], heads=["coarse"]))
    assert changed_by_a_run(trainer, lambda k: k.split(".")[0]) == {"coarse_corres"}
    with pytest.raises(Exception, match="heads must be"):
        Trainer(config(tiny_root, tmp_path / "bad", official_feats, heads=["fine3"]))


def test_extra_gaps_add_a_pair_per_source_frame_at_those_gaps(tiny_root, tmp_path,
                                                              official_feats):
    plain = Trainer(config(tiny_root, tmp_path / "a", official_feats, max_pairs=None))
    extra = Trainer(config(tiny_root, tmp_path / "b", official_feats, max_pairs=None,
                           extra_gaps=[1]))
    gaps = sorted({abs(p.target - p.source) for p in extra.train_pairs})
    assert {abs(p.target - p.source) for p in plain.train_pairs} == {4}
    assert gaps == [1, 4] and len(extra.train_pairs) > len(plain.train_pairs)


@pytest.mark.parametrize("freeze", [False, True])
def test_freeze_batchnorm_keeps_the_running_statistics_while_the_weights_train(
        tiny_root, tmp_path, official_feats, freeze):
    trainer = Trainer(config(tiny_root, tmp_path / "bn", official_feats, stage="descriptor",
                             epochs=1, max_pairs=1, batch_size=1, val_sequences=[],
                             feature_layers=[3], freeze_batchnorm=freeze))
    changed = changed_by_a_run(trainer, lambda k: k.rsplit(".", 1)[1])
    assert "weight" in changed
    assert ("running_mean" in changed) is not freeze


def test_fine_matcher_loss_rewards_points_at_the_truth_and_confidence_in_inliers_only():
    import torch

    from hregnet_core.training.losses import FINE_INLIER_M, fine_matcher_loss

    xyz, moved, _, rot, trans = _keypoint_pair()
    n = xyz.shape[1]
    src = {"xyz_1": xyz, "xyz_2": xyz}

    def loss(offset_m, confidence):
        offset = torch.zeros(1, n, 3)
        offset[..., 0] = offset_m
        out = {f"{name}_{layer}": value for layer in (1, 2)
               for name, value in (("corres", moved + offset), ("weights", confidence))}
        return fine_matcher_loss(out, src, rot, trans)

    sure = torch.full((1, n), 0.99)
    assert loss(torch.zeros(n), sure) < 0.1 < loss(torch.full((n,), 1.0), sure)
    # The distance is capped: a keypoint with no counterpart pulls no harder at 10 m than at 5.
    assert torch.allclose(loss(torch.full((n,), 5.0), sure), loss(torch.full((n,), 10.0), sure))
    # Half the virtual points lie off the truth by more than the inlier distance: the loss
    # asks for more confidence in the others and less in them.
    offsets = torch.where(torch.arange(n) % 2 == 0, 0.0, 2 * FINE_INLIER_M)
    confidence = torch.full((1, n), 0.5, requires_grad=True)
    loss(offsets, confidence).backward()
    grad = confidence.grad[0]
    assert (grad[offsets == 0] < 0).all() and (grad[offsets > 0] > 0).all()


@pytest.mark.parametrize("pairs", [9, 17, 18, 25])
def test_every_process_takes_as_many_steps_and_no_pair_twice(pairs):
    from hregnet_core.training.trainer import epoch_batches

    shares = [epoch_batches(pairs, 4, rank, 2, np.random.default_rng(3)) for rank in (0, 1)]
    assert len(shares[0][1]) == len(shares[1][1])
    assert len(shares[0][0]) == len(shares[1][0]) == pairs // 2
    taken = np.concatenate([order for order, _ in shares])
    assert len(set(taken.tolist())) == len(taken) == pairs - pairs % 2
    [(order, batches)] = [epoch_batches(pairs, 4, 0, 1, np.random.default_rng(3))]
    assert sorted(order.tolist()) == list(range(pairs))  # one process: every pair
    assert np.array_equal(np.concatenate(batches), order)


def test_perturbed_poses_stay_within_their_ranges_near_yaw_and_repeat_from_their_seed():
    import torch

    from hregnet_core.training.losses import perturbed_poses

    _, _, _, rot, trans = _keypoint_pair()
    rot, trans = rot.expand(500, 3, 3), trans.expand(500, 3)

    def draw(seed, max_m=1.0, max_deg=2.0):
        return perturbed_poses(rot, trans, max_m, max_deg, torch.Generator().manual_seed(seed))

    moved_rot, moved_trans = draw(0)
    delta = moved_rot @ rot.transpose(1, 2)  # the motion the start adds to the pose
    assert torch.allclose(delta @ delta.transpose(1, 2), torch.eye(3).expand(500, 3, 3),
                          atol=1e-5) and (torch.det(delta) > 0.999).all()
    angle = torch.rad2deg(torch.acos(((delta.diagonal(dim1=1, dim2=2).sum(-1) - 1) / 2)
                                     .clamp(-1, 1)))
    assert angle.max() <= 2.0 + 1e-3 and angle.max() > 1.8 and angle.mean() > 0.7
    shift = moved_trans - (delta @ trans.unsqueeze(-1)).squeeze(-1)
    length = torch.linalg.norm(shift, dim=-1)
    assert length.max() <= 1.0 + 1e-5 and length.max() > 0.9
    # Mostly a yaw about the vertical, mostly a shift along the ground.
    axis = torch.stack([delta[:, 2, 1] - delta[:, 1, 2], delta[:, 0, 2] - delta[:, 2, 0],
                        delta[:, 1, 0] - delta[:, 0, 1]], dim=-1)
    assert axis[:, 2].abs().mean() > 2 * axis[:, :2].abs().mean()
    assert shift[:, :2].abs().mean() > 2 * shift[:, 2].abs().mean()
    assert all(torch.equal(a, b) for a, b in zip(draw(0), (moved_rot, moved_trans)))
    assert not torch.equal(draw(1)[0], moved_rot)
    # No noise: the truth itself.
    still_rot, still_trans = draw(0, 0.0, 0.0)
    assert torch.allclose(still_rot, rot, atol=1e-6) and torch.allclose(still_trans, trans)


def test_fine_start_noise_adds_the_fine_layers_from_perturbed_truth_and_trains_them(
        tiny_root, tmp_path, official_feats):
    import torch

    from hregnet_core.training.losses import (
        fine_matcher_loss,
        perturbed_poses,
        transformation_loss,
    )

    trainer = Trainer(config(tiny_root, tmp_path / "start", official_feats, epochs=1,
                             matcher_loss_weight=1.0, fine_start_noise=[1.0, 2.0],
                             heads=["fine2", "fine1"]))
    src, dst, rot_gt, trans_gt = trainer._batch(trainer.train_pairs[:1])
    with torch.no_grad():
        out = trainer.model.match(src, dst)
        base = (transformation_loss(out, rot_gt, trans_gt, trainer.cfg.alpha)
                + fine_matcher_loss(out, src, rot_gt, trans_gt))
        rot, trans = perturbed_poses(rot_gt, trans_gt, 1.0, 2.0,
                                     torch.Generator().manual_seed(5))
        started = {}
        trainer.model.fine_layers(src, dst, rot, trans, (2, 1), started)
        extra = (transformation_loss(started, rot_gt, trans_gt, trainer.cfg.alpha, (2, 1))
                 + fine_matcher_loss(started, src, rot_gt, trans_gt))
        trainer.objective.start_generator = torch.Generator().manual_seed(5)
        assert torch.allclose(trainer.objective(src, dst, rot_gt, trans_gt), base + extra)
        trainer.objective.start_generator = None
    # Validation draws the same starts each time, so its loss compares across epochs.
    assert trainer.validate()["val_loss"] == trainer.validate()["val_loss"]
    assert changed_by_a_run(trainer, lambda k: k.split(".")[0]) == {"fine_corres_1",
                                                                    "fine_corres_2"}


@pytest.mark.parametrize("noise, stage", [([1.0], "registration"), ([1.0, -2.0], "registration"),
                                          ([1.0, 2.0], "detector")])
def test_fine_start_noise_needs_metres_and_degrees_and_the_registration_stage(
        tiny_root, tmp_path, official_feats, noise, stage):
    with pytest.raises(HRegNetError, match="--fine-start-noise"):
        Trainer(config(tiny_root, tmp_path / "bad", official_feats, fine_start_noise=noise,
                       stage=stage))


def test_matcher_loss_weight_adds_the_fine_matcher_loss_to_the_registration_loss(
        tiny_root, tmp_path, official_feats):
    import torch

    from hregnet_core.training.losses import fine_matcher_loss, transformation_loss

    trainer = Trainer(config(tiny_root, tmp_path / "sup", official_feats, epochs=1,
                             matcher_loss_weight=2.0, matcher_inlier_m=0.2,
                             heads=["fine2", "fine1"]))
    batch = trainer._batch(trainer.train_pairs[:1])
    with torch.no_grad():
        out = trainer.model.match(batch[0], batch[1])
        expected = (transformation_loss(out, *batch[2:], trainer.cfg.alpha)
                    + 2.0 * fine_matcher_loss(out, batch[0], *batch[2:], inlier_m=0.2))
        assert torch.allclose(trainer.objective(*batch), expected)
    assert changed_by_a_run(trainer, lambda k: k.split(".")[0]) == {"fine_corres_1",
                                                                    "fine_corres_2"}


def _turning_poses(frames: int = 40, turn_from: int = 16, turn_to: int = 24,
                   deg_per_frame: float = 8.0) -> np.ndarray:
    """A drive at 1 m a frame that turns by ``deg_per_frame`` on frames [turn_from, turn_to)."""
    from hregnet_core.transforms import yaw_matrix

    poses, pose = [], np.eye(4)
    for i in range(frames):
        poses.append(pose.copy())
        step = yaw_matrix(deg_per_frame if turn_from <= i < turn_to else 0.0)
        step[0, 3] = 1.0
        pose = pose @ step
    return np.array(poses)


def test_turning_frames_are_taken_whatever_the_stride_and_repeated(tmp_path, monkeypatch):
    import hregnet_core.kitti
    from hregnet_core.metrics import rotation_angle_deg
    from hregnet_core.training.data import list_pairs
    from hregnet_core.transforms import yaw_matrix

    poses = _turning_poses()
    (tmp_path / "sequences" / "00").mkdir(parents=True)
    monkeypatch.setattr(hregnet_core.kitti, "KittiSequence",
                        lambda root, seq: type("Seq", (), {"poses_lidar": poses})())
    turning = {i for i in range(len(poses) - 4)
               if rotation_angle_deg(np.linalg.inv(poses[i])[:3, :3] @ poses[i + 4][:3, :3]) > 20}
    assert turning and not turning <= set(range(0, 40, 4))  # some lie between the stride's frames

    def pairs(**kw):
        return list_pairs([str(tmp_path)], ["00"], gap=4, stride=4, rotation_aug_deg=30, **kw)

    plain, oversampled = pairs(), pairs(turn_deg=20, turn_repeat=3)
    assert [p.source for p in plain] == list(range(0, 36, 4))
    counts = {i: [p.source for p in oversampled].count(i) for i in range(40)}
    for i, count in counts.items():
        assert count == (3 if i in turning else 1 if i % 4 == 0 and i < 36 else 0), i
    again = [p for p in oversampled if p.source in turning]
    assert len({round(p.source_yaw_deg, 6) for p in again}) == len(again)  # a yaw each time
    for p in oversampled:
        expected = np.linalg.inv(poses[p.target]) @ poses[p.source] \
            @ np.linalg.inv(yaw_matrix(p.source_yaw_deg))
        np.testing.assert_allclose(p.transform, expected)
    # off by default: the same pairs, drawn the same way, as without the option
    assert [(p.source, p.source_yaw_deg) for p in pairs(turn_deg=0, turn_repeat=3)] == \
        [(p.source, p.source_yaw_deg) for p in plain]


def test_only_training_pairs_are_oversampled_at_turns(tiny_root, tmp_path, official_feats):
    from hregnet_core.kitti import KittiSequence
    from hregnet_core.metrics import rotation_angle_deg

    poses = KittiSequence(tiny_root, "00").poses_lidar
    turns = [float(rotation_angle_deg(np.linalg.inv(poses[i])[:3, :3] @ poses[i + 4][:3, :3]))
             for i in range(len(poses) - 4)]
    turn_deg = sorted(turns)[len(turns) // 2] - 1e-6  # half of the frames count as turning
    kw = dict(max_pairs=None, stride=3)
    plain = Trainer(config(tiny_root, tmp_path / "a", official_feats, **kw))
    oversampled = Trainer(config(tiny_root, tmp_path / "b", official_feats, turn_deg=turn_deg,
                                 turn_repeat=2, **kw))
    assert len(oversampled.train_pairs) > len(plain.train_pairs)
    assert [p.source for p in oversampled.val_pairs] == [p.source for p in plain.val_pairs]


@pytest.mark.parametrize("turn_deg, turn_repeat", [(-5.0, 2), (20.0, 0)])
def test_turn_oversampling_refuses_negative_degrees_and_fewer_than_one_repeat(
        tiny_root, tmp_path, official_feats, turn_deg, turn_repeat):
    with pytest.raises(HRegNetError, match="--turn-deg"):
        Trainer(config(tiny_root, tmp_path / "bad", official_feats, turn_deg=turn_deg,
                       turn_repeat=turn_repeat))
