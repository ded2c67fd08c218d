"""The paper's training recipe, staged: detector, descriptor, then registration heads.

Stages:
- ``detector``: probabilistic chamfer loss on each layer's keypoints (descriptors unused).
- ``descriptor``: matching loss on each layer's descriptors, the detector frozen.

``feature_layers`` limits a feature stage to some layers (their modules train, their losses
count): ``[3]`` fine-tunes only the coarse layer's descriptor, for instance; ``heads`` limits
the registration stage to some of its heads (``coarse``, ``fine2``, ``fine1``).
- ``registration``: transformation loss over the three layers (alpha 1.8), the feature
  extractor frozen; its pyramids are cached on disk so each step costs only the heads.
  ``matcher_loss_weight`` adds this project's supervised loss on the fine matchers
  (``losses.fine_matcher_loss``). ``fine_start_noise`` (M, DEG) also runs the fine layers
  from the truth moved by up to M m and DEG deg (``losses.perturbed_poses``) and adds the
  loss of their poses (and the fine-matcher loss where weighted): this project's, so that
  the fine layers learn to pull a start that the coarse layer missed back to the truth.

Adam, lr 1e-3 halved every ``lr_halve_every`` epochs. A checkpoint every epoch
(``last.safetensors`` + ``last_state.pt`` for ``resume``) and the best by validation loss
(``best.safetensors``). Under ``torchrun`` it trains with DistributedDataParallel (gloo on
CPU, NCCL on CUDA), each rank on its own share of the pairs.
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
from torch import nn

from hregnet_core.checkpoint import load_weights, save_checkpoint
from hregnet_core.errors import HRegNetError
from hregnet_core.network import HRegNet
from hregnet_core.runtime import resolve_device
from hregnet_core.training.config import DESCRIPTOR_LOSSES, HEADS, STAGES, TrainConfig
from hregnet_core.training.data import (
    FeatureCache,
    PairSpec,
    collate,
    list_pairs,
    network_input,
    refine_ground_truth,
)
from hregnet_core.training.losses import (
    FINE_INLIER_M,
    descriptor_contrastive_loss,
    descriptor_matching_loss,
    fine_matcher_loss,
    perturbed_poses,
    probabilistic_chamfer_loss,
    transformation_loss,
)

# The functions of the descriptor losses, by their names in config.DESCRIPTOR_LOSSES.
DESCRIPTOR_LOSS_FUNCTIONS = dict(zip(DESCRIPTOR_LOSSES, (descriptor_matching_loss,
                                                         descriptor_contrastive_loss)))

PATH_FIELDS = ("roots", "out_dir", "init_features", "init_weights", "cache_dir")


def _names(paths) -> list[str]:
    return [Path(p).name for p in paths]


def portable_config(config: TrainConfig) -> dict:
    """``config`` as a dict with each path reduced to its last component: a checkpoint
    shipped to others must not carry the training machine's folders."""
    values = asdict(config)
    for name in PATH_FIELDS:
        value = values[name]
        if isinstance(value, list):
            values[name] = _names(value)
        elif value:
            values[name] = Path(value).name
    return values


class _Objective(nn.Module):
    """The trainable computation of a stage, as one module so DDP can wrap it."""

    def __init__(self, model: HRegNet, stage: str, alpha: float, layers=(1, 2, 3),
                 descriptor_loss: str = "matching", matcher_loss_weight: float = 0.0,
                 matcher_inlier_m: float = FINE_INLIER_M, fine_start_noise=()):
        super().__init__()
        self.model, self.stage, self.alpha, self.layers = model, stage, alpha, tuple(layers)
        self.descriptor_loss = DESCRIPTOR_LOSS_FUNCTIONS[descriptor_loss]
        self.matcher_loss_weight, self.matcher_inlier_m = matcher_loss_weight, matcher_inlier_m
        self.fine_start_noise = tuple(fine_start_noise)
        self.start_generator: torch.Generator | None = None  # None: torch's global one

    def _registration_loss(self, out: dict, src: dict, rot_gt, trans_gt, layers) -> torch.Tensor:
        loss = transformation_loss(out, rot_gt, trans_gt, self.alpha, layers)
        if self.matcher_loss_weight:
            loss = loss + self.matcher_loss_weight * fine_matcher_loss(
                out, src, rot_gt, trans_gt, self.matcher_inlier_m)
        return loss

    def forward(self, src, dst, rot_gt, trans_gt):
        if self.stage == "registration":
            out = self.model.match(src, dst)
            loss = self._registration_loss(out, src, rot_gt, trans_gt, (3, 2, 1))
            if self.fine_start_noise:
                rot, trans = perturbed_poses(rot_gt, trans_gt, *self.fine_start_noise,
                                             generator=self.start_generator)
                started = {}
                self.model.fine_layers(src, dst, rot, trans, (2, 1), started)
                loss = loss + self._registration_loss(started, src, rot_gt, trans_gt, (2, 1))
            return loss
        src, dst = self.model.feature_extraction(src), self.model.feature_extraction(dst)
        loss_fn = (probabilistic_chamfer_loss if self.stage == "detector"
                   else self.descriptor_loss)
        return sum(loss_fn(src, dst, rot_gt, trans_gt, layer)
                   for layer in self.layers) / len(self.layers)


def epoch_batches(pairs: int, batch_size: int, rank: int, world: int,
                  rng: np.random.Generator) -> tuple[np.ndarray, list[np.ndarray]]:
    """One epoch's shuffled pair indices for process ``rank`` of ``world``, and their batches.

    Every process gets as many pairs, hence as many steps: DDP's collectives would wait for
    ever, or fail, if one process took a step more than another. The last ``pairs % world``
    pairs of the shuffled order sit that epoch out."""
    order = rng.permutation(pairs)
    order = order[:pairs - pairs % world][rank::world]
    return order, [order[i:i + batch_size] for i in range(0, len(order), batch_size)]


def _distributed() -> tuple[int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not torch.distributed.is_initialized():
        backend = "nccl" if torch.cuda.is_available() else "gloo"
        torch.distributed.init_process_group(backend)
    return (torch.distributed.get_rank() if world > 1 else 0), world


def _set_trainable(model: HRegNet, stage: str, layers=(1, 2, 3), heads=tuple(HEADS)) -> None:
    model.requires_grad_(False)
    if stage == "registration":
        for head in heads:
            getattr(model, HEADS[head]).requires_grad_(True)
        return
    for layer in layers:
        if stage == "detector":
            getattr(model.feature_extraction, f"detector_{layer}").requires_grad_(True)
        else:
            getattr(model.feature_extraction, f"desc_extractor_{layer}").requires_grad_(True)


def _set_modes(model: HRegNet, stage: str, training: bool,
               freeze_batchnorm: bool = False) -> None:
    """Training mode for the modules that train (with ``freeze_batchnorm``, not for their
    BatchNorms: they keep normalising with, and keeping, their running statistics)."""
    model.eval()
    if training:
        for module in model.modules():
            if freeze_batchnorm and isinstance(module, nn.modules.batchnorm._BatchNorm):
                continue
            if any(p.requires_grad for p in module.parameters(recurse=False)):
                module.train()


class Trainer:
    """Runs one stage of training as configured (see module docstring)."""

    def __init__(self, config: TrainConfig):
        if config.stage not in STAGES:
            raise HRegNetError(f"unknown stage '{config.stage}' "
                               f"(expected one of {', '.join(STAGES)})")
        self.cfg = config
        self.rank, self.world = _distributed()
        self.device = resolve_device(config.device)
        if self.device.type == "cuda" and self.world > 1:
            self.device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
        torch.manual_seed(config.seed)
        self.out = Path(config.out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        self.model = HRegNet(knn_backend="kdtree" if self.device.type == "cpu" else "torch")
        if config.init_weights:
            load_weights(self.model, config.init_weights, allow_features_only=True)
        if config.init_features:
            load_weights(self.model, config.init_features, allow_features_only=True)
        self.model.to(self.device)
        if not config.feature_layers or set(config.feature_layers) - {1, 2, 3}:
            raise HRegNetError("feature layers must be among 1, 2, 3 "
                               f"(got {config.feature_layers})")
        if not config.heads or set(config.heads) - set(HEADS):
            raise HRegNetError(f"heads must be among {', '.join(HEADS)} (got {config.heads})")
        if config.fine_start_noise and (len(config.fine_start_noise) != 2
                                        or config.stage != "registration"
                                        or min(config.fine_start_noise) < 0):
            raise HRegNetError("--fine-start-noise takes two values, metres and degrees, not "
                               "negative, and only for the registration stage (got "
                               f"{config.fine_start_noise}, stage {config.stage})")
        if config.turn_deg < 0 or config.turn_repeat < 1:
            raise HRegNetError("--turn-deg takes degrees, not negative, and --turn-repeat at "
                               f"least 1 (got {config.turn_deg}, {config.turn_repeat})")
        _set_trainable(self.model, config.stage, config.feature_layers, config.heads)
        self.objective = _Objective(self.model, config.stage, config.alpha, config.feature_layers,
                                    config.descriptor_loss, config.matcher_loss_weight,
                                    config.matcher_inlier_m, config.fine_start_noise)
        self.step_module: nn.Module = self.objective
        if self.world > 1:
            self.step_module = nn.parallel.DistributedDataParallel(
                self.objective,
                device_ids=[self.device.index] if self.device.type == "cuda" else None)
        params = [p for p in self.model.parameters() if p.requires_grad]
        self.optimizer = torch.optim.Adam(params, lr=config.lr)
        self.scheduler = torch.optim.lr_scheduler.StepLR(self.optimizer, config.lr_halve_every, 0.5)
        self.cache = None
        if config.stage == "registration":
            self.cache = FeatureCache(config.cache_dir or self.out / "feature_cache",
                                      self.model.feature_extraction.eval(), config.num_points,
                                      config.voxel_size, self.device)
        self.train_pairs = self._pairs(config.train_sequences, config.rotation_aug_deg, config.seed,
                                       config.turn_deg, config.turn_repeat)
        self.val_pairs = self._pairs(config.val_sequences, 0.0, config.seed + 1)
        if not self.train_pairs:
            raise HRegNetError(f"no training pairs in {config.roots} "
                               f"for sequences {config.train_sequences}")
        self.epoch, self.best_val, self.history = 0, float("inf"), []
        if config.resume:
            self._resume()

    def _pairs(self, sequences, rotation_deg, seed, turn_deg=0.0, turn_repeat=1) -> list[PairSpec]:
        pairs = list_pairs(self.cfg.roots, sequences, self.cfg.gap, self.cfg.gap_jitter,
                           rotation_deg, self.cfg.stride, seed, self.cfg.reverse_fraction,
                           self.cfg.extra_gaps, turn_deg, turn_repeat)
        pairs = pairs[: self.cfg.max_pairs] if self.cfg.max_pairs else pairs
        if self.cfg.refine_gt_icp:
            pairs = refine_ground_truth(pairs, self.out / "gt_icp.json", write=self.rank == 0)
        return pairs

    def _scan_input(self, root, seq, frame, yaw) -> torch.Tensor:
        return torch.from_numpy(network_input(root, seq, frame, yaw, self.cfg.num_points,
                                              self.cfg.voxel_size))

    def _batch(self, pairs: list[PairSpec]):
        if self.cache is not None:
            src = collate([self.cache.get(p.root, p.sequence, p.source, p.source_yaw_deg)
                           for p in pairs], self.device)
            dst = collate([self.cache.get(p.root, p.sequence, p.target) for p in pairs],
                          self.device)
        else:
            src = torch.stack([self._scan_input(p.root, p.sequence, p.source, p.source_yaw_deg)
                               for p in pairs]).to(self.device)
            dst = torch.stack([self._scan_input(p.root, p.sequence, p.target, 0.0)
                               for p in pairs]).to(self.device)
        gt = torch.from_numpy(np.stack([p.transform for p in pairs])).float().to(self.device)
        return src, dst, gt[:, :3, :3], gt[:, :3, 3]

    def warm_cache(self, progress: bool = True) -> int:
        """Compute every cached pyramid up front (its own progress bar); returns the count."""
        if self.cache is None:
            return 0
        from hregnet_core.progress import progress as show_progress

        pairs = self.train_pairs + self.val_pairs
        keys = sorted({(p.root, p.sequence, p.source, p.source_yaw_deg) for p in pairs}
                      | {(p.root, p.sequence, p.target, 0.0) for p in pairs})
        keys = keys[self.rank::self.world]
        for key in show_progress(keys, desc="caching features", unit="scan",
                                 enabled=progress and not self.rank):
            self.cache.get(*key)
        if self.world > 1:
            torch.distributed.barrier()
        return len(keys)

    def run(self, progress: bool = True) -> list[dict]:
        """Train the remaining epochs, validating and checkpointing each; returns the history."""
        from hregnet_core.progress import progress as show_progress

        self.warm_cache(progress)
        rng = np.random.default_rng(self.cfg.seed + self.epoch)
        for epoch in range(self.epoch, self.cfg.epochs):
            order, batches = epoch_batches(len(self.train_pairs), self.cfg.batch_size,
                                           self.rank, self.world, rng)
            _set_modes(self.model, self.cfg.stage, training=True,
                       freeze_batchnorm=self.cfg.freeze_batchnorm)
            losses, start = [], time.perf_counter()
            bar = show_progress(batches, desc=f"epoch {epoch + 1}/{self.cfg.epochs}", unit="it",
                                enabled=progress and not self.rank)
            for batch in bar:
                loss = self.step_module(*self._batch([self.train_pairs[i] for i in batch]))
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                self._check_finite(loss, epoch, len(losses))
                self.optimizer.step()
                losses.append(loss.item())
                bar.set_postfix(loss=f"{np.mean(losses[-20:]):.3f}")
            self.scheduler.step()
            elapsed = time.perf_counter() - start
            record = {"epoch": epoch + 1, "train_loss": float(np.mean(losses)),
                      "iterations_per_s": len(batches) / elapsed,
                      "pairs_per_s": len(order) / elapsed, **self.validate()}
            self.history.append(record)
            self.epoch = epoch + 1
            if self.rank == 0:
                self._save(record)
                print(json.dumps(record), flush=True)
        return self.history

    def _check_finite(self, loss: torch.Tensor, epoch: int, step: int) -> None:
        """Stop before a non-finite loss or gradient reaches the weights and the checkpoints."""
        grads = [p.grad for p in self.optimizer.param_groups[0]["params"] if p.grad is not None]
        if torch.isfinite(loss) and all(torch.isfinite(g).all() for g in grads):
            return
        raise HRegNetError(f"non-finite loss or gradient in epoch {epoch + 1}, step {step + 1} "
                           f"of stage '{self.cfg.stage}' (loss {loss.item():.4g}); "
                           "the weights were not updated. "
                           "Try a lower --lr, or --resume from the last checkpoint")

    @torch.no_grad()
    def validate(self) -> dict:
        """Validation loss, and for the registration stage RTE/RRE recall on the pairs."""
        from hregnet_core.metrics import registration_summary, rte_rre

        if not self.val_pairs:
            return {"val_loss": None}
        _set_modes(self.model, self.cfg.stage, training=False)
        # The same perturbed starts at every validation, so that epochs compare.
        self.objective.start_generator = torch.Generator().manual_seed(self.cfg.seed + 1)
        losses, estimates, truths = [], [], []
        for i in range(0, len(self.val_pairs), self.cfg.batch_size):
            pairs = self.val_pairs[i:i + self.cfg.batch_size]
            src, dst, rot_gt, trans_gt = self._batch(pairs)
            losses.append(self.objective(src, dst, rot_gt, trans_gt).item() * len(pairs))
            if self.cfg.stage == "registration":
                out = self.model.match(src, dst)
                est = np.tile(np.eye(4), (len(pairs), 1, 1))
                est[:, :3, :3] = out["rotation_1"].double().cpu().numpy()
                est[:, :3, 3] = out["translation_1"].double().cpu().numpy()
                estimates.append(est)
                truths.append(np.stack([p.transform for p in pairs]))
        self.objective.start_generator = None
        result = {"val_loss": float(np.sum(losses) / len(self.val_pairs))}
        if estimates:
            rte, rre = rte_rre(np.concatenate(estimates), np.concatenate(truths))
            summary = registration_summary(rte, rre)
            result.update({f"val_{k}": v for k, v in summary.items()})
        return result

    def _metadata(self, record: dict) -> dict:
        """What a checkpoint says about its run: folder names, never this machine's paths."""
        return {"num_points": self.cfg.num_points, "voxel_size": self.cfg.voxel_size,
                "stage": self.cfg.stage, "trained_on": ",".join(_names(self._training_roots())),
                "config": portable_config(self.cfg), "epoch": record["epoch"],
                "val_loss": record.get("val_loss")}

    def _training_roots(self) -> list[str]:
        """The roots that the training pairs come from (not those that only validate)."""
        used = {pair.root for pair in self.train_pairs}
        return [root for root in self.cfg.roots if str(root) in used]

    def _save(self, record: dict) -> None:
        save_checkpoint(self.out / "last.safetensors", self.model, self._metadata(record))
        val = record.get("val_loss")
        if val is None or val < self.best_val:
            self.best_val = val if val is not None else self.best_val
            save_checkpoint(self.out / "best.safetensors", self.model, self._metadata(record))
        state = {"optimizer": self.optimizer.state_dict(),
                 "scheduler": self.scheduler.state_dict(), "epoch": self.epoch,
                 "best_val": self.best_val, "history": json.dumps(self.history)}
        tmp = self.out / "last_state.pt.tmp"
        torch.save(state, tmp)
        tmp.replace(self.out / "last_state.pt")

    def _resume(self) -> None:
        state_path = self.out / "last_state.pt"
        if not state_path.is_file():
            raise HRegNetError(f"--resume: no {state_path} to resume from")
        load_weights(self.model, self.out / "last.safetensors")
        state = torch.load(state_path, map_location="cpu", weights_only=True)
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.epoch, self.best_val = int(state["epoch"]), float(state["best_val"])
        self.history = json.loads(state["history"])
