"""``TrainConfig``: everything a training run depends on, saved next to its checkpoints.

``hregnet train`` takes its options from these fields (defaults, help and choices), so a
default exists once. Importing this module needs no torch.
"""
from __future__ import annotations

from dataclasses import dataclass, field

STAGES = ("detector", "descriptor", "registration")
DESCRIPTOR_LOSSES = ("matching", "contrastive")
HEADS = {"coarse": "coarse_corres", "fine2": "fine_corres_2", "fine1": "fine_corres_1"}


def option(default, help_: str, choices: tuple | None = None, *, flag: str | None = None,
           factory=None):
    """A field with its option's help, choices and flag (default ``--field-name``)."""
    metadata = {"help": help_, "choices": choices, "flag": flag}
    if factory is not None:
        return field(default_factory=factory, metadata=metadata)
    return field(default=default, metadata=metadata)


@dataclass
class TrainConfig:
    """A training run: data, stage, optimiser, pairs, network input, device, resumption."""

    roots: list[str] = option(None, "KITTI-format roots (real KITTI or `hregnet simulate` "
                                    "output)", factory=list)
    out_dir: str = option("", "run folder: checkpoints, state, feature cache", flag="--out")
    train_sequences: list[str] = option(None, "sequences to train on",
                                        factory=lambda: ["00", "01", "02", "03", "04", "05"])
    val_sequences: list[str] = option(None, "sequences to validate on (the best checkpoint is "
                                            "chosen on them)", factory=lambda: ["06", "07"])
    stage: str = option("registration", "what trains: the detector, the descriptor (detector "
                                        "frozen) or the registration heads (features frozen)",
                        STAGES)
    init_features: str | None = option(None, "feature weights to start from (e.g. the "
                                             "official kitti_feats.pth)")
    init_weights: str | None = option(None, "full checkpoint to start from (e.g. an earlier "
                                            "stage)")
    epochs: int = option(10, "epochs")
    batch_size: int = option(4, "pairs per step")
    lr: float = option(1e-3, "Adam's learning rate")
    lr_halve_every: int = option(10, "epochs between lr halvings")
    alpha: float = option(1.8, "rotation weight of the loss")
    matcher_loss_weight: float = option(0.0, "weight of a supervised loss on the fine matchers "
                                             "(this project's, not the paper's): each virtual "
                                             "point's distance to the truth, and its confidence "
                                             "against whether it lies within "
                                             "--matcher-inlier-m; 0: the paper's loss only")
    matcher_inlier_m: float = option(0.5, "the fine-matcher loss's inlier distance, m "
                                          "(training.losses.FINE_INLIER_M)")
    fine_start_noise: list[float] = option(None, "M DEG: the fine layers also run from the "
                                                 "truth moved by up to M metres and DEG degrees "
                                                 "(training.losses.perturbed_poses), with the "
                                                 "paper's loss on their poses (and the fine-"
                                                 "matcher loss where weighted); this "
                                                 "project's; default off", factory=list)
    gap: int = option(10, "frame gap of a pair")
    gap_jitter: int = option(0, "random gap in gap +- jitter")
    extra_gaps: list[int] = option(None, "each source frame also gets a pair at a gap drawn "
                                         "from these (e.g. 1 2 ... 12: the gaps odometry's "
                                         "warm-up registers at); default none",
                                   factory=list)
    turn_deg: float = option(0.0, "training source frames whose motion over --gap turns by "
                                  "more than this (deg) are taken whatever --stride, "
                                  "--turn-repeat times each (this project's; 0: off)")
    turn_repeat: int = option(1, "how many times each such turning frame is taken")
    rotation_aug_deg: float = option(0.0, "random source yaw in +- deg")
    reverse_fraction: float = option(0.0, "share of pairs registered backwards (later scan into "
                                          "earlier), as odometry does")
    stride: int = option(1, "take every n-th source frame")
    max_pairs: int | None = option(None, "cap the number of pairs per split")
    num_points: int = option(16384, "points fed to the network per scan")
    voxel_size: float = option(0.3, "voxel grid before sampling, m")
    seed: int = option(0, "seed of the pair order and augmentation")
    device: str = option("auto", "auto, cpu or cuda", ("auto", "cpu", "cuda"))
    cache_dir: str | None = option(None, "feature cache folder (default OUT/feature_cache)")
    resume: bool = option(False, "continue from OUT/last_state.pt")
    refine_gt_icp: bool = option(False, "refine each pair's ground truth by point-to-plane ICP "
                                         "first, as the paper did for KITTI (for real data; "
                                         "simulated poses are exact)")
    feature_layers: list[int] = option(None, "layers a detector or descriptor stage trains "
                                             "(default all three)", factory=lambda: [1, 2, 3])
    descriptor_loss: str = option("matching", "the descriptor stage's loss: the paper's soft "
                                              "matching, or contrastive (each keypoint with a "
                                              "counterpart within 1 m picks it)",
                                  DESCRIPTOR_LOSSES)
    freeze_batchnorm: bool = option(False, "keep the BatchNorms of what trains in inference "
                                           "mode: their running statistics stay those of the "
                                           "start (e.g. the authors', from real KITTI)")
    heads: list[str] = option(None, "heads the registration stage trains (default all three)",
                              tuple(HEADS), factory=lambda: list(HEADS))
