"""The recipe of the shipped default weights: ``make weights`` (or ``python -m
hregnet_core.training.recipe``) rebuilds them from nothing.

1. Simulate the training drives and the held-out drives (fixed seeds; held-out drives use
   other seeds and other trajectories than training).
2. Train the registration heads on the authors' KITTI feature weights (frozen), with the
   paper's loss, pairs ``(i, i + 10 +- 2)`` (half of them backwards, ``i + 10`` into ``i``,
   as the odometry node registers) and +-30 deg source yaw augmentation: 9 epochs on the
   first eight drives, then 5 epochs at half the learning rate on all sixteen, starting
   from the first run's best checkpoint.
3. Evaluate the paper's pair protocol on the held-out drives.
4. Simulate issue 14's three splits (``SPLITS``: training, validation and test drives, each
   randomised from its seed) under ``WORK/splits``, and train the second run's heads further
   on the training split (``SPLIT_RUN_ARGS``: every third source frame, pairs at gap 10 +- 2
   and at a gap of 1-12, 2 epochs, best epoch by the validation split's loss); then, from that
   run, the arm "descriptors, then heads" (``SPLIT_DESCRIPTOR_ARGS``: the three descriptors
   fine-tuned on every ninth source frame, then ``SPLIT_DESCRIPTOR_HEADS_ARGS``: the heads on
   them; ``--no-descriptor-arm`` skips it, ``--descriptor-arm-loss contrastive`` trains it with
   the contrastive descriptor loss instead of the paper's matching loss); and, from the splits
   run, the arm "wider yaw" (``SPLIT_WIDE_YAW_ARGS``: the heads one epoch further with the
   source yaw within +-45 deg; ``--no-wide-yaw-arm`` skips it); and the arm "supervised fine
   matchers" (``SPLIT_FINE_SUPERVISED_ARGS``: the two fine heads three epochs further with a
   loss on their virtual points and confidences added; ``--no-fine-supervised-arm`` skips it),
   and from that arm's last run the arm "fine layers from moved starts"
   (``SPLIT_FINE_START_ARGS``: one epoch more, the fine layers also run from the truth moved
   by up to 1 m and 2 deg; ``--no-fine-start-arm`` skips it); and, from the splits run, the
   arm "detector, then heads" (``SPLIT_DETECTOR_ARGS``: the detectors fine-tuned with the
   paper's chamfer loss, then ``SPLIT_DETECTOR_HEADS_ARGS``: the heads on them;
   ``--no-detector-arm`` skips it), and its blend with the splits run (``DETECTOR_BLEND`` of
   the way from the splits run's tensors to the arm's); and, from that blend, the sharp turns'
   run at two seeds (``BLEND_TURN_RUNS``), each blended back halfway (``TURN_BLEND``), and the
   two runs averaged (``SOUP_RUN``), the blend moved towards that average by each of
   ``SOUP_FRACTIONS``, and with its heads apart by each of ``SOUP_HEAD_PARTS``
   (``--no-blend-turn-arm`` skips these).
5. Gate the candidates (the second run's best, the splits run's best, the descriptor arm's,
   the wider yaw's, the supervised fine matchers', the moved starts', the detector arm's and
   its blend's, with ``--turn-arm`` the sharp turns' and its control's, the sharp turns' runs
   from the blend, their blends, their average and its blends, whole and heads apart) on the
   one real scan pair moved by 12 motions (``real_pair_gate``: each must register at least
   as many of its 72 tries as the splits run); benchmark those left on the base validation
   drives (``BASE_SPLITS``) and keep the one with the highest recall.
6. From that winner, the arm "sharp-turn drives" (``TURN_DRIVES_ARGS``: its coarse head on the
   sharp-turn training drives of ``TURN_SPLITS``) and its blend with the winner; gate them as
   in step 5 and keep the highest recall among the winner and those left on the whole
   validation split's base and sharp-turn drives (``--no-turn-drives-arm`` skips this step
   and the ones after it).
7. From the same winner, the arm "sharp-turn and highway drives" (``HIGHWAY_DRIVES_ARGS``:
   the arm of step 6 with the 32-beam highway drives of ``HIGHWAY_SPLITS`` added) and its
   blend; gate them and keep the highest recall among the winner, step 6's arms and these
   on every validation drive, highways included (``--no-highway-drives-arm`` skips this
   step).
8. With ``--all-drives-arm`` only (a comparison arm), from the same winner, the arm "every
   drive together" (``ALL_DRIVES_ARGS``: its coarse head on the training drives of every
   kind at once) and its blend; gated and chosen as in step 7.
9. From the same winner, the arm "fine heads on every drive" (``ALL_DRIVES_FINE_ARGS``: step
   8's pairs, its two fine heads instead) and its blend; gated and chosen as in step 7
   (``--no-all-drives-fine-arm`` skips this step). Benchmark the kept one once on the test
   drives, then on the fresh test drives, to report; install it as
   ``hregnet_core/weights/hregnet_sim.safetensors``.

Every step resumes: finished drives and finished training runs are skipped, an interrupted
run goes on from its last epoch. ``--no-splits`` stops after step 3; ``--simulate-splits``
only simulates the splits.

Two comparison arms, measured in MODEL_CARD.md and not installed: ``--scratch-features``
(the feature extractor trained from random weights instead of the authors') and
``--coarse-descriptor`` (the layer-3 descriptor fine-tuned on the simulator, then the coarse
head retrained on it). ``--detector-arm-variant`` trains the detector arm with the coarse
detector only, or all three at a smaller step, in their own run folders.

The authors' feature weights come from ``$HREGNET_SHARED/weights/official/kitti_feats.pth``
(MIT); real KITTI trajectories for two drives from ``$HREGNET_SHARED/data/kitti_poses``.
"""
from __future__ import annotations

import argparse
import itertools
import json
import os
import shutil
import subprocess
import sys
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from pathlib import Path

from hregnet_core.checkpoint import DEFAULT_WEIGHTS, blend_checkpoints

# (sequence, frames, seed, trajectory poses file or None for procedural urban driving,
#  first pose of the trajectory)
TRAIN_DRIVES = [("00", 200, 11, None, 0), ("01", 200, 12, None, 0), ("02", 200, 13, "05.txt", 0),
                ("03", 200, 14, None, 0), ("04", 200, 15, "00.txt", 0), ("05", 200, 16, None, 0),
                ("10", 200, 17, None, 0), ("11", 200, 18, "07.txt", 0), ("06", 60, 21, None, 0),
                # added for the fine-tuning run
                ("12", 200, 41, None, 0), ("13", 200, 42, None, 0), ("14", 200, 43, None, 0),
                ("15", 200, 44, None, 0), ("16", 200, 45, "01.txt", 0),
                ("17", 200, 46, "10.txt", 0), ("18", 200, 47, "09.txt", 0),
                ("19", 200, 48, "03.txt", 0)]
TRAIN_SEQUENCES, VAL_SEQUENCES = ["00", "01", "02", "03", "04", "05", "10", "11"], ["06"]
FINETUNE_SEQUENCES = TRAIN_SEQUENCES + ["12", "13", "14", "15", "16", "17", "18", "19"]
# KITTI 08 from its pose 100: its ground truth climbs 16 m at walking pace in frames 12-65,
# which no simulated road can explain (see simulator.drive.implausible_motion).
HELD_OUT_DRIVES = [("08", 110, 31, "08.txt", 100), ("09", 110, 32, None, 0)]
PAIRS = ["--batch-size", "4", "--gap", "10", "--gap-jitter", "2", "--rotation-aug-deg", "30",
         "--reverse-fraction", "0.5"]
PAIR_ARGS = [*PAIRS, "--stride", "2"]
TRAIN_ARGS = ["--epochs", "9", *PAIR_ARGS, "--lr", "1e-3", "--lr-halve-every", "3", "--seed", "0"]
FINETUNE_ARGS = ["--epochs", "5", *PAIR_ARGS, "--lr", "5e-4", "--lr-halve-every", "2",
                 "--seed", "1"]
# The comparison arm (--coarse-descriptor): from the default, the coarse layer's descriptor
# (only it: layers 1-2 keep the authors' weights) with the paper's matching loss, then the
# coarse head on it (the fine heads stay as trained).
DESCRIPTOR3_ARGS = ["--stage", "descriptor", "--feature-layers", "3", "--epochs", "2", *PAIRS,
                    "--stride", "10", "--lr", "2e-4", "--lr-halve-every", "1", "--seed", "4"]
COARSE_ARGS = ["--heads", "coarse", "--epochs", "1", *PAIRS, "--stride", "4", "--lr", "5e-4",
               "--lr-halve-every", "1", "--seed", "5"]
# The comparison arm (--scratch-features): the paper's feature stages from random weights on
# the same eight drives (every fifth source frame, 2 epochs each), then the first run's heads
# recipe on those features.
FEATURE_STAGE_ARGS = ["--epochs", "2", *PAIRS, "--stride", "5", "--lr", "1e-3",
                      "--lr-halve-every", "1"]


# The three splits of issue 14's data (``--simulate-splits``), each drive randomised from its
# seed (simulator.randomisation). Training drives train; validation drives make every choice
# (epochs, arms, thresholds, learning rates); test drives are looked at only to report. The
# KITTI trajectories 02, 04 and 06 are kept for test drives. 70 scans a drive leave 58 source
# frames for the largest gap (10 + 2 of jitter); test drives are 100 scans, for the
# benchmark's 80 pairs at gap 10.
TEST_ONLY_TRAJECTORIES = ("02.txt", "04.txt", "06.txt")
SPLIT_FRAMES, TEST_FRAMES = 70, 100
TRAINING_WINDOWS = {"00.txt": (490, 990, 1490, 1980, 2480, 2980, 3470, 3970),
                    "01.txt": (250, 510, 770), "03.txt": (180, 360, 540),
                    "05.txt": (380, 760, 1150, 1530, 1920, 2300),
                    "08.txt": (500, 1000, 1500, 2000, 2500, 3000, 3500),
                    "09.txt": (250, 500, 760, 1010, 1260)}
VALIDATION_WINDOWS = {"07.txt": (250, 510, 770), "10.txt": (280, 560, 840)}
TEST_WINDOWS = {"02.txt": (1140, 2280, 3420), "04.txt": (0, 150), "06.txt": (330, 660)}


@dataclass(frozen=True)
class SplitDrive:
    """One drive of a split: ``frames`` scans, its world, noise and randomisation from
    ``seed``, along the KITTI poses file ``trajectory`` from pose ``start`` (None: procedural)."""

    sequence: str
    frames: int
    seed: int
    trajectory: str | None = None
    start: int = 0

    def window(self) -> tuple[str, int, int] | None:
        """``(poses file, first pose, last pose + 1)`` of a KITTI drive, None if procedural."""
        if self.trajectory is None:
            return None
        return self.trajectory, self.start, self.start + self.frames


def _split(prefix: str, frames: int, procedural_seeds: Iterable[int],
           kitti_seeds: Iterable[int], windows: dict[str, tuple[int, ...]]) -> list[SplitDrive]:
    drives = [SplitDrive(f"{prefix}{k:03d}", frames, seed)
              for k, seed in enumerate(procedural_seeds)]
    starts = [(poses, start) for poses, firsts in windows.items() for start in firsts]
    for k, ((poses, start), seed) in enumerate(zip(starts, kitti_seeds)):
        drives.append(SplitDrive(f"{prefix}k{k:02d}", frames, seed, poses, start))
    return drives


BASE_SPLITS = {
    "training": _split("tr", SPLIT_FRAMES, range(1000, 1130), itertools.count(1500),
                       TRAINING_WINDOWS),
    "validation": _split("va", SPLIT_FRAMES, range(2000, 2016), itertools.count(2500),
                         VALIDATION_WINDOWS),
    "test": _split("te", TEST_FRAMES, range(3000, 3010), itertools.count(3500), TEST_WINDOWS),
}
# Sharp turns, added to the training and validation splits after a default had been chosen:
# the base splits held 22 gap-10 pairs turning by 30 deg or more in training and 25 in
# validation, too few to learn from or to choose on, and those are where the network fails.
# KITTI windows (outside 02, 04 and 06) with the most such pairs, disjoint from every other
# window, dealt in turn to validation and training (TURN_MIN_DEG; 114 and 135 such pairs).
# The runs before the sharp-turns arm train and choose on BASE_SPLITS only, as they did.
TURN_MIN_DEG = 30.0
TURN_VALIDATION_WINDOWS = {"00.txt": (405, 570, 920, 1215, 2410, 3665), "08.txt": (3385,),
                           "09.txt": (1495,)}
TURN_TRAINING_WINDOWS = {"00.txt": (200, 725, 1110, 1395, 2105, 2680, 3090, 3265, 3375, 3540),
                         "05.txt": (515,)}
TURN_SPLITS = {
    "training": _split("trt", SPLIT_FRAMES, range(0), itertools.count(1600),
                       TURN_TRAINING_WINDOWS),
    "validation": _split("vat", SPLIT_FRAMES, range(0), itertools.count(2600),
                         TURN_VALIDATION_WINDOWS),
}
# 32-beam highway drives, added to the training and validation splits after the default of
# the sharp-turn drives: with it the test drive tek04 (KITTI 04, a 32-beam highway) lost 7
# pairs, and the validation split held no 32-beam highway drive to show such a loss. Drive
# seeds: the first from HIGHWAY_SEEDS whose randomisation is a highway with HIGHWAY_BEAMS
# beams; procedural highways and KITTI 01 windows (its highway, outside every other window).
HIGHWAY_BEAMS = 32
HIGHWAY_SEEDS = {"training": 1700, "validation": 2700}
HIGHWAY_PROCEDURAL = {"training": 6, "validation": 3}
HIGHWAY_WINDOWS = {"training": {"01.txt": (330, 420, 590, 680)},
                   "validation": {"01.txt": (900, 1020)}}


def seeds_where(first: int, count: int, wanted) -> list[int]:
    """The first ``count`` seeds from ``first`` whose randomised drive
    (``simulator.randomisation.randomised_drive``) is ``wanted`` (a predicate)."""
    from hregnet_core.simulator.randomisation import randomised_drive

    seeds, seed = [], first
    while len(seeds) < count:
        if wanted(randomised_drive(seed)):
            seeds.append(seed)
        seed += 1
    return seeds


def highway_seeds(first: int, count: int) -> list[int]:
    """The first ``count`` seeds from ``first`` whose drive is a ``HIGHWAY_BEAMS``-beam
    highway."""
    return seeds_where(first, count, lambda d: d.highway and d.beams == HIGHWAY_BEAMS)


def _highway_split(split: str, prefix: str) -> list[SplitDrive]:
    procedural, windows = HIGHWAY_PROCEDURAL[split], HIGHWAY_WINDOWS[split]
    seeds = highway_seeds(HIGHWAY_SEEDS[split], procedural + sum(map(len, windows.values())))
    return _split(prefix, SPLIT_FRAMES, seeds[:procedural], seeds[procedural:], windows)


HIGHWAY_SPLITS = {"training": _highway_split("training", "trh"),
                  "validation": _highway_split("validation", "vah")}


# Fresh test drives, added after the default of the highway drives: two kinds of validation
# drive (sharp turns, 32-beam highways) were added after looking at test figures, so the base
# test drives no longer test a recipe that nothing about them informed. These were fixed
# before any network ran on them: the next ten procedural seeds (whatever they randomise to)
# and the windows halfway between and beside the base test windows of KITTI 02 and 06 (04 has
# no room left); in their own folder WORK/splits/fresh_test, reported apart, never chosen on.
FRESH_TEST_WINDOWS = {"02.txt": (570, 1710, 2850, 3990), "06.txt": (100, 495, 880)}
FRESH_TEST_SPLITS = {"fresh_test": _split("tf", TEST_FRAMES, range(3100, 3110),
                                          itertools.count(3600), FRESH_TEST_WINDOWS)}

# Sharp turns in dense towns, validation drives in their own folder WORK/splits/dense_turns,
# added after the default of the along-track retries: the test drive tek06 (KITTI 06, a town
# of density 0.74) fails at 30-50 deg turns, and the validation split registered every one
# of its pairs turning by 30-60 deg at gaps 11 and 12 (six of its eight sharp-turn drives in
# towns under 0.4), so nothing could be chosen for such turns.
# The twelve KITTI windows (outside 02, 04 and 06, disjoint from every other window and from
# the shipped recipe's drives, drivable) with the most pairs turning by TURN_MIN_DEG or more
# at gaps 10-12 (22-41 each); each drive's seed the next from DENSE_TURN_SEED whose
# randomisation is a town (no highway) of at least DENSE_TOWN density. Only retry policies
# are chosen on them; no run trains or stops on them.
DENSE_TOWN, DENSE_TURN_SEED = 0.6, 2800
DENSE_TURN_WINDOWS = {"00.txt": (1910, 2855, 4360), "07.txt": (700, 440, 895, 320),
                      "08.txt": (2930, 1070, 785), "05.txt": (885, 1285)}


def dense_town_seeds(first: int, count: int) -> list[int]:
    """The first ``count`` seeds from ``first`` whose drive is a town of at least
    ``DENSE_TOWN`` density."""
    return seeds_where(first, count, lambda d: not d.highway and d.town_density >= DENSE_TOWN)


DENSE_TURN_SPLITS = {"dense_turns": _split(
    "vdt", SPLIT_FRAMES, range(0),
    dense_town_seeds(DENSE_TURN_SEED, sum(map(len, DENSE_TURN_WINDOWS.values()))),
    DENSE_TURN_WINDOWS)}


def _joined(*parts: dict) -> dict:
    return {name: [d for part in parts for d in part.get(name, [])] for name in BASE_SPLITS}


# The splits as each step sees them: the sharp-turn arm's step the base and sharp-turn
# drives (as when it was chosen), the highway step and --simulate-splits all of them.
TURN_STEP_SPLITS = _joined(BASE_SPLITS, TURN_SPLITS)
SPLITS = _joined(BASE_SPLITS, TURN_SPLITS, HIGHWAY_SPLITS)
SIMULATED_SPLITS = {**SPLITS, **FRESH_TEST_SPLITS,  # what --simulate-splits simulates
                    **DENSE_TURN_SPLITS}
# Pairs of the splits: the paper's gap 10 with jitter, plus one pair at a gap of 1-12 per
# source frame; yaw augmentation and backward pairs as the shipped recipe (training only).
SPLIT_PAIRS = {"gap": 10, "gap_jitter": 2, "extra_gaps": tuple(range(1, 13)),
               "rotation_aug_deg": 30.0, "reverse_fraction": 0.5}


def split_run_args(epochs: int, stride: int, lr: str, seed: int,
                   rotation_aug_deg: float = SPLIT_PAIRS["rotation_aug_deg"]) -> list[str]:
    """``hregnet train`` options of a run on the training split, with ``SPLIT_PAIRS`` (the
    source yaw augmentation ``rotation_aug_deg`` wide)."""
    return ["--epochs", str(epochs), "--batch-size", "4", "--gap", str(SPLIT_PAIRS["gap"]),
            "--gap-jitter", str(SPLIT_PAIRS["gap_jitter"]),
            "--extra-gaps", *map(str, SPLIT_PAIRS["extra_gaps"]),
            "--rotation-aug-deg", str(rotation_aug_deg),
            "--reverse-fraction", str(SPLIT_PAIRS["reverse_fraction"]), "--stride", str(stride),
            "--lr", lr, "--lr-halve-every", "1", "--seed", str(seed)]


# The run on the training split: the shipped recipe's heads (authors' features frozen)
# trained further on every third source frame of the 162 training drives, with the pairs above.
SPLIT_RUN_ARGS = split_run_args(epochs=2, stride=3, lr="5e-4", seed=6)
# The arm "descriptors, then heads" on the splits, from the splits run: the three descriptors
# (detector frozen) with the paper's matching loss on every ninth source frame (the descriptor
# stage extracts features at every step, 1.4 pairs/s here, so a third of the heads' pairs),
# then the three heads on those descriptors with the splits run's pairs.
SPLIT_DESCRIPTOR_ARGS = ["--stage", "descriptor",
                         *split_run_args(epochs=1, stride=9, lr="2e-4", seed=7)]
SPLIT_DESCRIPTOR_HEADS_ARGS = split_run_args(epochs=1, stride=3, lr="5e-4", seed=8)
# The arm "wider yaw", from the splits run: its heads one epoch further with the source yaw
# drawn within +-45 deg instead of +-30 (the validation drive vak05 fails where the car turns
# by more than 30 deg in ten scans), at the learning rate the splits run ended on.
WIDE_YAW_DEG = 45.0
SPLIT_WIDE_YAW_ARGS = split_run_args(epochs=1, stride=3, lr="2.5e-4", seed=9,
                                     rotation_aug_deg=WIDE_YAW_DEG)
WIDE_YAW_RUN = "run_splits_yaw45"
# The arm "supervised fine matchers", from the splits run: its two fine heads trained with
# the fine-matcher loss added to the paper's (--matcher-loss-weight; this project's): started
# from the truth, run 3's fine layers move the pose 0.18 m away, though their keypoints allow
# 2 cm. Three epochs over the wider-yaw arm's pairs (so the arms share one feature cache),
# each in its own run from the one before: inliers within 0.5 m, then 0.2 m, then 0.1 m.
FINE_SUPERVISED_RUNS = {"run_splits_fine_sup": 0.5, "run_splits_fine_sup02": 0.2,
                        "run_splits_fine_sup01": 0.1}  # run folder: inlier distance, m
SPLIT_FINE_SUPERVISED_ARGS = [*SPLIT_WIDE_YAW_ARGS, "--heads", "fine2", "fine1",
                              "--matcher-loss-weight", "1"]
# The arm "fine layers from moved starts", from the supervised fine matchers' last run: one
# epoch more of the two fine heads on the same pairs (inliers within 0.1 m), each pair's fine
# layers also run from the truth moved by up to FINE_START_NOISE (m, deg) with their own loss
# (--fine-start-noise; this project's): from the truth moved by 0.5 m, 1 deg, that run's
# layer 1 alone ends 0.29 m off, so it barely pulls a start back.
FINE_START_RUN = "run_splits_fine_start"
FINE_START_NOISE = (1.0, 2.0)
SPLIT_FINE_START_ARGS = [*SPLIT_FINE_SUPERVISED_ARGS, "--matcher-inlier-m",
                         str(FINE_SUPERVISED_RUNS["run_splits_fine_sup01"]),
                         "--fine-start-noise", *map(str, FINE_START_NOISE)]


def detector_stage_args(lr: str) -> list[str]:
    """The detector arm's detector stage at learning rate ``lr``."""
    return ["--stage", "detector", "--freeze-batchnorm",
            *split_run_args(epochs=1, stride=27, lr=lr, seed=10)]


# The arm "detector, then heads" (a candidate unless --no-detector-arm), from the splits run:
# the three detectors (descriptors frozen, BatchNorm statistics kept) one epoch with the
# paper's probabilistic chamfer loss on every 27th source frame (a detector step extracts
# features, 2 pairs/s here), then the three heads one epoch on every ninth source frame of the
# new features. Its descriptor stage is left out: the arm "descriptors, then heads" loses
# (MODEL_CARD.md). Alone it wins the validation drives and fails the real-pair gate; so the
# blend of it with the splits run, DETECTOR_BLEND of the way from the splits run's tensors to
# the arm's (``blend_checkpoints``), is a candidate too, in the heads' folder name + "_blend".
SPLIT_DETECTOR_ARGS = detector_stage_args("2e-4")
SPLIT_DETECTOR_HEADS_ARGS = split_run_args(epochs=1, stride=9, lr="2.5e-4", seed=11)
DETECTOR_ARM_RUNS = ("run_splits_detector", "run_splits_detector_heads")
# 0.5: of the fractions 0.3-0.7 measured on the validation drives, the one with the most
# successes among those that pass the real-pair gate (MODEL_CARD.md, "How the default was
# chosen").
DETECTOR_BLEND = 0.5
# Two more variants of it (--detector-arm-variant, in place of "all"): "coarse", only the
# layer-3 detector trains (--feature-layers 3; its validation gain is in the coarse layer);
# "small-step", all three at a quarter of the learning rate (the detectors stay nearer the
# authors', which were trained on real KITTI). Each in its own run folders.
DETECTOR_ARMS = {
    "all": (DETECTOR_ARM_RUNS, SPLIT_DETECTOR_ARGS),
    "coarse": (("run_splits_coarse_detector", "run_splits_coarse_detector_heads"),
               [*SPLIT_DETECTOR_ARGS, "--feature-layers", "3"]),
    "small-step": (("run_splits_detector_lr5e-5", "run_splits_detector_lr5e-5_heads"),
                   detector_stage_args("5e-5")),
}
# The arm "sharp turns" (--turn-arm; a candidate, as is its control), from the splits run:
# its heads one epoch on every ninth source frame, plus every frame whose ten-scan motion
# turns by more than TURN_ARM_DEG, twice (--turn-deg, --turn-repeat; this project's). Of the
# training split's gap-10 pairs 22 in 9720 turn by more than 30 deg, of the validation
# split's 25 in 1320, and those fail most (run 3 registers 9 of them). TURN_CONTROL_RUN: the
# same run without the oversampling, to tell its effect from that of one more epoch.
TURN_ARM_DEG, TURN_ARM_REPEAT = 20.0, 2


def split_turn_args(seed: int, oversampled: bool = True) -> list[str]:
    """``hregnet train`` options of the sharp turns' run at ``seed`` (``split_run_args``), with
    the oversampling unless it is the control."""
    control = split_run_args(epochs=1, stride=9, lr="2.5e-4", seed=seed)
    if not oversampled:
        return control
    return [*control, "--turn-deg", str(TURN_ARM_DEG), "--turn-repeat", str(TURN_ARM_REPEAT)]


SPLIT_TURN_CONTROL_ARGS = split_turn_args(seed=12, oversampled=False)
SPLIT_TURN_ARGS = split_turn_args(seed=12)
TURN_ARM_RUN, TURN_CONTROL_RUN = "run_splits_turns", "run_splits_turns_control"
# The arm "sharp turns from the blend" (unless --no-blend-turn-arm; candidates, as are their
# blends): the sharp turns' run (SPLIT_TURN_ARGS) from the detector arm's blend instead of
# the splits run, so its heads train on the blend's detectors, at two seeds (one epoch from a
# start moves validation recall by about a point either way, by seed); the second reads the
# first's feature cache. Then each run blended back, TURN_BLEND of the way from the blend's
# tensors to the run's.
BLEND_TURN_RUNS = {"run_splits_blend_turns": 12, "run_splits_blend_turns_seed13": 13}
TURN_BLEND = 0.5
# Then the runs averaged, every tensor (a uniform "model soup": Wortsman et al., ICML 2022;
# runs fine-tuned from one start at other seeds average in weight space), in SOUP_RUN, and the
# blend moved towards that average by each of SOUP_FRACTIONS (1: the average itself), in
# SOUP_RUN + "_0.20" and so on; all candidates. The average keeps less of what one seed's
# epoch does by chance; the fractions trade the simulator's gain against the real pair's tries.
SOUP_RUN = "run_splits_blend_turns_soup"
SOUP_FRACTIONS = (0.2, 0.3, 0.4, 0.5, 2 / 3, 1.0)
# Then the heads apart: the blend moved towards the average with the coarse head
# (SOUP_COARSE_HEAD) at one fraction and the rest (the fine heads; the feature layers, which
# the sharp turns' runs do not train) at another, for each (coarse, rest) of SOUP_HEAD_PARTS,
# in SOUP_RUN + "_coarse1.00_fine0.20" and so on; all candidates. The real pair's lost tries
# came with the fine heads' move (coarse 0.2 with fine 0.5 or 1 registers fewer), the
# validation gain with the coarse head's.
SOUP_COARSE_HEAD = "coarse_corres."
SOUP_HEAD_PARTS = ((1.0, 0.0), (1.0, 0.2), (1.0, 0.3), (0.2, 0.5), (0.2, 1.0))
# The arm "sharp-turn drives" (unless --no-turn-drives-arm), from the base splits' winner:
# its coarse head only, TURN_DRIVES_EPOCHS epochs on every source frame of the training
# split's sharp-turn drives (TURN_SPLITS, SPLIT_PAIRS), the best epoch by the loss on the
# sharp-turn validation drives. Why the coarse head: with 20-30 deg of a turn left to it,
# the winner's coarse layer misses on the KITTI 06 window of the test drives, and its fine
# layers recover coarse errors under 10 deg only (research/coarse_turn_probe.py; a probe made on
# a test drive, as MODEL_CARD.md says); the base training split had 22 pairs at 30 deg or
# more. The arm and its blend with the winner (TURN_BLEND of the way) are then compared with
# the winner on the base and sharp-turn validation drives (TURN_STEP_SPLITS), by the same rule.
TURN_DRIVES_RUN = "run_splits_turn_drives"
TURN_DRIVES_EPOCHS = 2
TURN_DRIVES_ARGS = [*split_run_args(epochs=TURN_DRIVES_EPOCHS, stride=1, lr="2.5e-4", seed=14),
                    "--heads", "coarse"]
# The arm "sharp-turn and highway drives" (unless --no-highway-drives-arm): the arm above
# with the 32-beam highway drives (HIGHWAY_SPLITS) added to its training and validation
# drives, from the same winner; the same seed draws the same pairs of the sharp-turn drives
# (listed first), so their pyramids come from that arm's feature cache. It and its blend
# (TURN_BLEND) are compared with the winner and the arm above on every validation drive.
HIGHWAY_DRIVES_RUN = "run_splits_highway_drives"
HIGHWAY_DRIVES_ARGS = TURN_DRIVES_ARGS
# The arm "every drive together" (with --all-drives-arm; a comparison arm: on all 35
# validation drives it and its blend register fewer pairs than the winner, 1948 and 2001
# against 2014, so the default recipe leaves it out): the two arms above each
# trained the winner's coarse head on a few special drives and gave back pairs of the other
# kinds (the highway arm 29 base pairs). This one trains it, from the same winner, on the
# training drives of all three kinds at once (SPLITS: base, sharp-turn, highway), one epoch
# on every ALL_DRIVES_STRIDE-th source frame plus every frame turning by more than
# TURN_ARM_DEG, twice (the sharp turns stay a tenth of the pairs rather than a hundredth),
# with the sharp-turn arm's feature cache; validated on every validation drive. With the
# option it and its blend (TURN_BLEND) join the candidates of the step before, chosen on every
# validation drive.
ALL_DRIVES_RUN = "run_splits_all_drives"
ALL_DRIVES_STRIDE = 6
ALL_DRIVES_PAIRS = [*split_run_args(epochs=1, stride=ALL_DRIVES_STRIDE, lr="2.5e-4", seed=15),
                    "--turn-deg", str(TURN_ARM_DEG), "--turn-repeat", str(TURN_ARM_REPEAT)]
ALL_DRIVES_ARGS = [*ALL_DRIVES_PAIRS, "--heads", "coarse"]
# The arm "fine heads on every drive" (unless --no-all-drives-fine-arm; recipe step 9): the
# same pairs (seed and all, so the same cached pyramids), but the winner's two fine heads
# train and its coarse head stays: the fine layers set the RTE and RRE floor of the
# registered pairs (MODEL_CARD.md, "Where the RTE and RRE floor comes from"), and the coarse
# head trained on every drive gave back recall. It and its blend (TURN_BLEND) join the
# candidates of the steps before, chosen on every validation drive; it wins there (2020 of
# 2100 pairs against the winner's 2014) and is the default.
ALL_DRIVES_FINE_RUN = "run_splits_all_drives_fine"
ALL_DRIVES_FINE_ARGS = [*ALL_DRIVES_PAIRS, "--heads", "fine2", "fine1"]
# The run folders (descriptors, heads) of the arm for each descriptor loss.
DESCRIPTOR_ARM_RUNS = {
    "matching": ("run_splits_descriptors", "run_splits_descriptor_heads"),
    "contrastive": ("run_splits_contrastive_descriptors",
                    "run_splits_contrastive_descriptor_heads"),
}

SCAN_MB = 2.6  # the largest scan on disk (a 128-beam sensor), for the free-space check


def shared_dir() -> Path:
    """The shared data folder (``hregnet_core.config.shared_folder``)."""
    from hregnet_core.config import shared_folder

    return shared_folder()


def simulate(root: Path, drives) -> None:
    """Simulate ``drives`` under ``root``, except those done before with the same settings."""
    from hregnet_core.simulator import simulate_drive

    poses_dir = shared_dir() / "data" / "kitti_poses"
    for drive in drives:
        sequence, frames, seed, trajectory, start = drive
        marker = root / "sequences" / sequence / "drive.json"
        if marker.is_file() and json.loads(marker.read_text()) == list(drive):
            continue  # simulated before with the same settings
        simulate_drive(root, sequence, frames=frames, seed=seed,
                       trajectory=poses_dir / trajectory if trajectory else None, start=start)
        marker.write_text(json.dumps(list(drive)))


def simulate_split(root: Path, drives: list[SplitDrive], progress: bool = True) -> int:
    """Simulate the drives of a split under ``root``, skipping finished ones; returns how many
    were simulated.

    A drive is finished when its ``drive.json`` (written last, after every scan) records the
    same drive and randomisation; an interrupted drive has none and is simulated again.
    """
    from hregnet_core.errors import DataError
    from hregnet_core.progress import progress as show_progress
    from hregnet_core.simulator import randomised_drive, simulate_drive

    def record(drive):
        return {"drive": asdict(drive), "randomisation": randomised_drive(drive.seed).as_dict()}

    def finished(drive):
        marker = root / "sequences" / drive.sequence / "drive.json"
        return marker.is_file() and json.loads(marker.read_text()) == record(drive)

    todo = [d for d in drives if not finished(d)]
    root.mkdir(parents=True, exist_ok=True)
    needed_mb = SCAN_MB * sum(d.frames for d in todo)
    free_mb = shutil.disk_usage(root).free / 2 ** 20
    if needed_mb > free_mb:
        raise DataError(f"{len(todo)} drives to simulate need up to {needed_mb / 1024:.1f} GB, "
                        f"{root} has {free_mb / 1024:.1f} GB free: free some space or use "
                        f"--work on a larger disk")
    poses_dir = shared_dir() / "data" / "kitti_poses"
    bar = show_progress(todo, desc=f"simulating {root.name}", unit="drive", enabled=progress)
    for drive in bar:
        trajectory = poses_dir / drive.trajectory if drive.trajectory else None
        simulate_drive(root, drive.sequence, frames=drive.frames, seed=drive.seed,
                       trajectory=trajectory, start=drive.start, progress=False,
                       **randomised_drive(drive.seed).simulate_kwargs())
        marker = root / "sequences" / drive.sequence / "drive.json"
        marker.write_text(json.dumps(record(drive)))
    return len(todo)


def split_pairs(root: Path, drives: list[SplitDrive], training: bool, seed: int = 0):
    """The pairs of a simulated split (``SPLIT_PAIRS``); augmented only for ``training``."""
    from hregnet_core.training.data import list_pairs

    options = dict(SPLIT_PAIRS) if training else {**SPLIT_PAIRS, "rotation_aug_deg": 0.0}
    return list_pairs([str(root)], [d.sequence for d in drives], seed=seed, **options)


def hregnet(*args: str) -> None:
    """Run ``hregnet ARGS`` with this Python; raises CalledProcessError on failure."""
    subprocess.run([sys.executable, "-m", "hregnet_core.cli", *args], check=True)


def finished_epochs(out: Path) -> int:
    """How many epochs the training run in ``out`` has checkpointed (0: none)."""
    state = out / "last_state.pt"
    if not state.is_file():
        return 0
    import torch

    return int(torch.load(state, map_location="cpu", weights_only=True)["epoch"])


def hregnet_train(*args: str, processes: int = 1) -> None:
    """``hregnet train ARGS``, resumable: a run whose ``--out`` holds all its ``--epochs`` is
    skipped, one interrupted after some epochs goes on from its last (``--resume``).

    With ``processes`` > 1 it runs under torchrun, one thread each (gloo DDP: each process
    caches its share of the features and trains on its share of the pairs; on this 2-core
    machine 2 processes cache 1.4 times as fast as one)."""
    args = list(args)
    out, epochs = Path(args[args.index("--out") + 1]), int(args[args.index("--epochs") + 1])
    done = finished_epochs(out)
    if done >= epochs and (out / "best.safetensors").is_file():
        print(f"{out.name}: its {epochs} epochs were trained before; skipped", flush=True)
        return
    if done:
        args.append("--resume")
    if processes <= 1:
        hregnet("train", *args)
        return
    torchrun = Path(sys.executable).with_name("torchrun")
    subprocess.run([str(torchrun), "--nproc_per_node", str(processes), "-m", "hregnet_core.cli",
                    "train", *args], check=True, env={**os.environ, "OMP_NUM_THREADS": "1"})


# The network's inference with which the recipe's choices were made and recorded (the model
# card): the paper's single weighted SVD per layer and no retries. The Registrar's defaults
# since (the candidate solve, layer 1 point-to-plane, the retries) came after the weights and
# would choose otherwise.
CHOICE_INFERENCE = {"coarse_robust_m": 0.0, "fine_robust_m": 0.0, "plane_m": 0.0,
                    "retry_below_overlap": 0.0}


def choice_inference_options() -> list[str]:
    """``CHOICE_INFERENCE`` as ``hregnet benchmark`` options."""
    return [item for name, value in CHOICE_INFERENCE.items()
            for item in ("--" + name.replace("_", "-"), str(value))]


def hregnet_json(*args: str) -> dict:
    """``hregnet ARGS --json``'s report (its progress goes to this process's stderr)."""
    done = subprocess.run([sys.executable, "-m", "hregnet_core.cli", *args, "--json"],
                          check=True, stdout=subprocess.PIPE, text=True)
    return json.loads(done.stdout)


def split_benchmark(work: Path, split: str, weights: Path, gaps=(10,),
                    splits: dict = BASE_SPLITS) -> dict:
    """The paper's pair protocol on every drive of ``splits[split]`` (the base splits unless
    told); the report is also kept as ``WORK/benchmark_<split>[_turns]_<run>.json``."""
    sequences = [d.sequence for d in splits[split]]
    report = hregnet_json("benchmark", str(work / "splits" / split), "--sequences", *sequences,
                          "--gaps", *map(str, gaps), "--weights", str(weights),
                          *choice_inference_options())
    tag = split + {id(BASE_SPLITS): "", id(TURN_STEP_SPLITS): "_turns",
                   id(FRESH_TEST_SPLITS): ""}.get(id(splits), "_all")
    name = f"benchmark_{tag}_{weights.parent.name}.json"
    (work / name).write_text(json.dumps(report, indent=1))
    return report


def split_data_args(work: Path, splits: dict = BASE_SPLITS) -> list[str]:
    """The data of a run on the splits: ``hregnet train``'s training and validation roots under
    ``WORK/splits`` and the sequences of ``splits`` (the base splits unless told)."""
    roots = work / "splits"
    return [str(roots / "training"), str(roots / "validation"),
            "--train-sequences", *[d.sequence for d in splits["training"]],
            "--val-sequences", *[d.sequence for d in splits["validation"]]]


def train_on_splits(work: Path, start: Path, processes: int = 1) -> Path:
    """Simulate the splits and the fresh test drives, then train ``start``'s heads further on
    the training split, the best epoch chosen on the validation split's loss; returns that
    checkpoint."""
    splits = work / "splits"
    for name, drives in SIMULATED_SPLITS.items():
        simulate_split(splits / name, drives)
    run = work / "run_splits"
    hregnet_train(*split_data_args(work), "--out", str(run), "--init-weights", str(start),
                  *SPLIT_RUN_ARGS, processes=processes)
    return run / "best.safetensors"


def train_descriptor_arm(work: Path, start: Path, processes: int = 1,
                         loss: str = "matching") -> Path:
    """The arm "descriptors, then heads" on the splits (``SPLIT_DESCRIPTOR_ARGS`` with the
    descriptor ``loss``, then ``SPLIT_DESCRIPTOR_HEADS_ARGS``), from ``start``, in the run
    folders ``DESCRIPTOR_ARM_RUNS[loss]``; returns its heads' best checkpoint."""
    descriptors, heads = (work / name for name in DESCRIPTOR_ARM_RUNS[loss])
    hregnet_train(*split_data_args(work), "--out", str(descriptors), "--init-weights",
                  str(start), *SPLIT_DESCRIPTOR_ARGS, "--descriptor-loss", loss,
                  processes=processes)
    hregnet_train(*split_data_args(work), "--out", str(heads),
                  "--init-weights", str(descriptors / "best.safetensors"),
                  *SPLIT_DESCRIPTOR_HEADS_ARGS, processes=processes)
    return heads / "best.safetensors"


def train_detector_arm(work: Path, start: Path, processes: int = 1,
                       variant: str = "all") -> Path:
    """The arm "detector, then heads" (``DETECTOR_ARMS[variant]``'s detector stage, then
    ``SPLIT_DETECTOR_HEADS_ARGS``) from ``start``; returns the heads' best checkpoint."""
    runs, detector_args = DETECTOR_ARMS[variant]
    detector, heads = (work / name for name in runs)
    hregnet_train(*split_data_args(work), "--out", str(detector), "--init-weights", str(start),
                  *detector_args, processes=processes)
    hregnet_train(*split_data_args(work), "--out", str(heads),
                  "--init-weights", str(detector / "best.safetensors"),
                  *SPLIT_DETECTOR_HEADS_ARGS, processes=processes)
    return heads / "best.safetensors"


def blend_once(start: Path, tuned: Path, fraction: float, out: Path,
               parts: dict[str, float] | None = None) -> Path:
    """``blend_checkpoints`` into ``out``, unless a finished run of the recipe wrote it."""
    if not out.is_file():
        if parts:
            blend_checkpoints(start, tuned, fraction, out, parts)
        else:
            blend_checkpoints(start, tuned, fraction, out)
    return out


def blend_arm(start: Path, arm: Path, fraction: float) -> Path:
    """``arm`` blended with ``start``, ``fraction`` of the way from ``start``, in the arm's
    folder name + "_blend" (kept once written); returns its checkpoint."""
    return blend_once(start, arm, fraction,
                      arm.parent.with_name(arm.parent.name + "_blend") / "best.safetensors")


def blend_detector_arm(start: Path, arm: Path) -> Path:
    """``arm`` blended with ``start`` (the splits run), ``DETECTOR_BLEND`` of the way."""
    return blend_arm(start, arm, DETECTOR_BLEND)


def average_runs(runs: list[Path], out: Path) -> Path:
    """The tensor-by-tensor mean of ``runs`` (checkpoints trained from one start), as a
    running mean of blends (the k-th run blended in at 1/k), in ``out`` (kept once written)."""
    if not out.is_file():
        if len(runs) == 1:
            blend_checkpoints(runs[0], runs[0], 1.0, out)  # a copy, in the blend's format
        mean = runs[0]
        for k, run in enumerate(runs[1:], start=2):
            blend_checkpoints(mean, run, 1.0 / k, out)
            mean = out
    return out


def soup_candidates(work: Path, blend: Path, runs: list[Path]) -> list[Path]:
    """``runs`` averaged (``SOUP_RUN``) and ``blend`` moved towards that average by each of
    ``SOUP_FRACTIONS``, then by each (coarse head, rest) of ``SOUP_HEAD_PARTS``; returns their
    checkpoints in that order (kept once written)."""
    soup = average_runs(runs, work / SOUP_RUN / "best.safetensors")
    whole = [soup if fraction == 1.0 else blend_once(
        blend, soup, fraction, work / f"{SOUP_RUN}_{fraction:.2f}" / "best.safetensors")
        for fraction in SOUP_FRACTIONS]
    return whole + [blend_once(
        blend, soup, rest, work / f"{SOUP_RUN}_coarse{coarse:.2f}_fine{rest:.2f}"
        / "best.safetensors", {SOUP_COARSE_HEAD: coarse}) for coarse, rest in SOUP_HEAD_PARTS]


def train_blend_turn_arm(work: Path, blend: Path, processes: int = 1) -> list[Path]:
    """The arm "sharp turns from the blend" (``split_turn_args`` from ``blend``, at each seed
    of ``BLEND_TURN_RUNS``, one feature cache), each run blended back with ``blend``
    (``TURN_BLEND``), and the runs' average blended with ``blend`` (``soup_candidates``);
    returns the checkpoints: each run's followed by its blend's, then the soup's."""
    cache = work / next(iter(BLEND_TURN_RUNS)) / "feature_cache"
    candidates, runs = [], []
    for name, seed in BLEND_TURN_RUNS.items():
        hregnet_train(*split_data_args(work), "--out", str(work / name), "--init-weights",
                      str(blend), "--cache-dir", str(cache),
                      *split_turn_args(seed), processes=processes)
        runs.append(work / name / "best.safetensors")
        candidates.extend([runs[-1], blend_arm(blend, runs[-1], TURN_BLEND)])
    return candidates + soup_candidates(work, blend, runs)


def train_turn_arm(work: Path, start: Path, processes: int = 1) -> tuple[Path, Path]:
    """The arm "sharp turns" (``SPLIT_TURN_ARGS``) and its control (``SPLIT_TURN_CONTROL_ARGS``)
    from ``start``, sharing one feature cache; returns their best checkpoints."""
    runs = {TURN_ARM_RUN: SPLIT_TURN_ARGS, TURN_CONTROL_RUN: SPLIT_TURN_CONTROL_ARGS}
    cache = work / TURN_ARM_RUN / "feature_cache"
    for name, run_args in runs.items():
        hregnet_train(*split_data_args(work), "--out", str(work / name), "--init-weights",
                      str(start), "--cache-dir", str(cache), *run_args, processes=processes)
    return tuple(work / name / "best.safetensors" for name in runs)


def _train_drives_arm(work: Path, start: Path, run: Path, splits: dict, run_args: list[str],
                      processes: int, simulated: dict, cache: tuple[str, ...] = ()) -> list[Path]:
    """A run of ``run_args`` on the drives of ``splits`` from ``start`` in ``run`` (after
    simulating ``simulated``, the drives it adds); returns its best checkpoint and its blend
    with ``start`` (``TURN_BLEND`` of the way)."""
    for name, drives in simulated.items():
        simulate_split(work / "splits" / name, drives)
    hregnet_train(*split_data_args(work, splits), "--out", str(run), "--init-weights",
                  str(start), *cache, *run_args, processes=processes)
    arm = run / "best.safetensors"
    return [arm, blend_arm(start, arm, TURN_BLEND)]


def _turn_drives_cache(work: Path) -> tuple[str, str]:
    """``--cache-dir`` of the arm "sharp-turn drives"'s feature cache, which the later
    coarse-head arms read too."""
    return "--cache-dir", str(work / TURN_DRIVES_RUN / "feature_cache")


def train_turn_drives_arm(work: Path, start: Path, processes: int = 1) -> list[Path]:
    """The arm "sharp-turn drives" (``TURN_DRIVES_ARGS`` on ``TURN_SPLITS``) from ``start``, in
    ``WORK/TURN_DRIVES_RUN``; returns its best checkpoint and its blend with ``start``."""
    return _train_drives_arm(work, start, work / TURN_DRIVES_RUN, TURN_SPLITS, TURN_DRIVES_ARGS,
                             processes, TURN_SPLITS)


def train_highway_drives_arm(work: Path, start: Path, processes: int = 1) -> list[Path]:
    """The arm "sharp-turn and highway drives" (``HIGHWAY_DRIVES_ARGS`` on ``TURN_SPLITS`` and
    ``HIGHWAY_SPLITS``) from ``start``, in ``WORK/HIGHWAY_DRIVES_RUN``, with the arm
    "sharp-turn drives"'s feature cache; returns its best checkpoint and its blend."""
    return _train_drives_arm(work, start, work / HIGHWAY_DRIVES_RUN,
                             _joined(TURN_SPLITS, HIGHWAY_SPLITS), HIGHWAY_DRIVES_ARGS,
                             processes, HIGHWAY_SPLITS, _turn_drives_cache(work))


def train_all_drives_arm(work: Path, start: Path, processes: int = 1,
                         fine: bool = False) -> list[Path]:
    """The arm "every drive together" (``ALL_DRIVES_ARGS`` on every drive of ``SPLITS``) from
    ``start``, in ``WORK/ALL_DRIVES_RUN``, with the arm "sharp-turn drives"'s feature cache;
    ``fine``: the arm "fine heads on every drive" instead (``ALL_DRIVES_FINE_ARGS``, in
    ``WORK/ALL_DRIVES_FINE_RUN``). Returns its best checkpoint and its blend."""
    training = {name: SPLITS[name] for name in ("training", "validation")}
    run, run_args = ((ALL_DRIVES_FINE_RUN, ALL_DRIVES_FINE_ARGS) if fine
                     else (ALL_DRIVES_RUN, ALL_DRIVES_ARGS))
    return _train_drives_arm(work, start, work / run, SPLITS, run_args, processes, training,
                             _turn_drives_cache(work))


def train_wide_yaw_arm(work: Path, start: Path, processes: int = 1) -> Path:
    """The arm "wider yaw" (``SPLIT_WIDE_YAW_ARGS``) from ``start``, in ``WORK/WIDE_YAW_RUN``;
    returns its best checkpoint."""
    run = work / WIDE_YAW_RUN
    hregnet_train(*split_data_args(work), "--out", str(run), "--init-weights", str(start),
                  *SPLIT_WIDE_YAW_ARGS, processes=processes)
    return run / "best.safetensors"


def train_fine_supervised_arm(work: Path, start: Path, processes: int = 1) -> Path:
    """The arm "supervised fine matchers" (``SPLIT_FINE_SUPERVISED_ARGS``, the runs of
    ``FINE_SUPERVISED_RUNS`` in turn) from ``start``, with the wider-yaw arm's feature cache;
    returns the last run's best checkpoint."""
    for name, inlier_m in FINE_SUPERVISED_RUNS.items():
        run = work / name
        hregnet_train(*split_data_args(work), "--out", str(run), "--init-weights", str(start),
                      "--cache-dir", str(work / WIDE_YAW_RUN / "feature_cache"),
                      *SPLIT_FINE_SUPERVISED_ARGS, "--matcher-inlier-m", str(inlier_m),
                      processes=processes)
        start = run / "best.safetensors"
    return start


def train_fine_start_arm(work: Path, start: Path, processes: int = 1) -> Path:
    """The arm "fine layers from moved starts" (``SPLIT_FINE_START_ARGS``) from ``start`` (the
    supervised fine matchers' last checkpoint), with the wider-yaw arm's feature cache, in
    ``WORK/FINE_START_RUN``; returns its best checkpoint."""
    run = work / FINE_START_RUN
    hregnet_train(*split_data_args(work), "--out", str(run), "--init-weights", str(start),
                  "--cache-dir", str(work / WIDE_YAW_RUN / "feature_cache"),
                  *SPLIT_FINE_START_ARGS, processes=processes)
    return run / "best.safetensors"


def real_pair_registered(weights: Path) -> int:
    """How many of the real-pair sweep's tries ``weights`` registers
    (``training.card.real_pair_sweep``: the paper's criterion, the network alone, with the
    inference the choices were made with, ``CHOICE_INFERENCE``)."""
    from hregnet_core.training.card import real_pair_sweep

    return real_pair_sweep(weights, shared_dir(), **CHOICE_INFERENCE)["successful"]


def real_pair_gate(candidates: list[Path], reference: Path) -> list[Path]:
    """The candidates that register at least as many real-pair sweep tries as ``reference``
    (the splits run, on the authors' feature weights): a rule fixed before the turn arm was
    measured, since the simulated drives alone had chosen weights worse on real scans."""
    counts = {weights: real_pair_registered(weights) for weights in dict.fromkeys(
        [reference, *candidates])}
    for weights, count in counts.items():
        print(f"real-pair sweep: {weights.parent.name} registers {count}", flush=True)
    return [weights for weights in candidates if counts[weights] >= counts[reference]]


def choose_on_validation(work: Path, candidates: list[Path], splits: dict = BASE_SPLITS) -> Path:
    """The candidate with the highest recall on the validation drives of ``splits`` (gap 10,
    the network alone), then the lowest mean RTE; the test drives play no part."""
    def score(weights):
        overall = split_benchmark(work, "validation", weights, splits=splits)["overall"]
        return overall["recall"], -(overall["rte_mean_m"] or float("inf"))

    scores = {weights: score(weights) for weights in candidates}
    for weights, (recall, rte) in scores.items():
        print(f"validation: {weights.parent.name} recall {100 * recall:.2f} %, "
              f"mean RTE {-rte:.3f} m", flush=True)
    return max(candidates, key=lambda weights: scores[weights])


def evaluate(test_root: Path, weights: Path, plot: Path) -> None:
    """The paper's pair protocol on the held-out drives, with a recall plot."""
    hregnet("benchmark", str(test_root), "--sequences", *[d[0] for d in HELD_OUT_DRIVES],
            "--weights", str(weights), "--plot", str(plot), *choice_inference_options())


def train_scratch_features(train_root: Path, work: Path) -> Path:
    """Detector, then descriptor (detector frozen), then heads, all from random weights."""
    split = ["--train-sequences", *TRAIN_SEQUENCES, "--val-sequences", *VAL_SEQUENCES]
    detector, descriptor = work / "scratch_detector", work / "scratch_descriptor"
    heads = work / "scratch_heads"
    hregnet_train(str(train_root), "--out", str(detector), "--stage", "detector", *split,
                  *FEATURE_STAGE_ARGS, "--seed", "2")
    hregnet_train(str(train_root), "--out", str(descriptor), "--stage", "descriptor", *split,
                  "--init-weights", str(detector / "best.safetensors"), *FEATURE_STAGE_ARGS,
                  "--seed", "3")
    hregnet_train(str(train_root), "--out", str(heads), *split,
                  "--init-weights", str(descriptor / "best.safetensors"), *TRAIN_ARGS)
    return heads / "best.safetensors"


def train_coarse_descriptor(train_root: Path, work: Path, start: Path) -> Path:
    """The layer-3 descriptor fine-tuned from ``start``, then the coarse head retrained on it."""
    split = ["--train-sequences", *FINETUNE_SEQUENCES, "--val-sequences", *VAL_SEQUENCES]
    descriptor3, coarse = work / "run_descriptor3", work / "run_coarse"
    hregnet_train(str(train_root), "--out", str(descriptor3), *split,
                  "--init-weights", str(start), *DESCRIPTOR3_ARGS)
    hregnet_train(str(train_root), "--out", str(coarse), *split,
                  "--init-weights", str(descriptor3 / "best.safetensors"), *COARSE_ARGS)
    return coarse / "best.safetensors"


def main(argv: list[str] | None = None) -> int:
    """The recipe (see the module docstring), or one of its comparison arms."""
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--work", type=Path, default=Path("runs/recipe"),
                        help="data and run folder")
    parser.add_argument("--no-install", action="store_true",
                        help="do not replace the shipped weights")
    parser.add_argument("--scratch-features", action="store_true",
                        help="train the comparison arm instead: features from random weights, "
                             "not the authors'; evaluates it on the held-out drives and installs "
                             "nothing")
    parser.add_argument("--coarse-descriptor", action="store_true",
                        help="also train the comparison arm with the layer-3 descriptor "
                             "fine-tuned and the coarse head retrained on it; evaluates it, "
                             "installs the default")
    parser.add_argument("--processes", type=int, default=min(2, os.cpu_count() or 1),
                        help="training processes of the splits run (torchrun, one thread each; "
                             "default: 2, or 1 on a 1-core machine)")
    parser.add_argument("--no-splits", action="store_true",
                        help="stop after the shipped recipe's two runs: no training on issue "
                             "14's splits")
    parser.add_argument("--no-descriptor-arm", action="store_true",
                        help="do not train the candidate with the descriptors fine-tuned on the "
                             "training split (about 90 min on 2 cores)")
    parser.add_argument("--no-detector-arm", action="store_true",
                        help="do not train the arm with the detectors fine-tuned on the "
                             "training split, then the heads on them (about 35 min on 2 "
                             "cores); it and its blend with the splits run are candidates")
    parser.add_argument("--detector-arm-variant", choices=tuple(DETECTOR_ARMS), default="all",
                        help="that arm's detector stage (DETECTOR_ARMS): all three detectors, "
                             "the coarse one only, or all three at a quarter of the step; each "
                             "in its own run folders")
    parser.add_argument("--turn-arm", action="store_true",
                        help="also train the arm with the splits run's heads one epoch further "
                             "on pairs oversampled at sharp turns, and its control without the "
                             "oversampling (about 25 and 15 min on 2 cores); both candidates")
    parser.add_argument("--no-blend-turn-arm", action="store_true",
                        help="do not train the sharp turns' run from the detector arm's blend "
                             "at two seeds (about 45 min on 2 cores), nor its blends and the "
                             "soup of the two, which gives the default; it follows the full "
                             "detector arm only, so --no-detector-arm or another "
                             "--detector-arm-variant skips it too")
    parser.add_argument("--no-turn-drives-arm", action="store_true",
                        help="do not train the coarse head of the validation winner further on "
                             "the sharp-turn drives (TURN_SPLITS), nor compare it and its blend "
                             "with the winner on the validation drives with sharp turns")
    parser.add_argument("--no-highway-drives-arm", action="store_true",
                        help="after the arm 'sharp-turn drives', neither train the arm with "
                             "the 32-beam highway drives (HIGHWAY_SPLITS) added nor choose "
                             "again on every validation drive")
    parser.add_argument("--all-drives-arm", action="store_true",
                        help="after the sharp-turn (and highway) step, also train the winner's "
                             "coarse head one epoch on the training drives of every kind "
                             "together (ALL_DRIVES_ARGS; about 70 min on 2 cores) and choose "
                             "again on every validation drive with it and its blend among the "
                             "candidates (a comparison arm that loses to the winner on "
                             "validation: see MODEL_CARD.md)")
    parser.add_argument("--no-all-drives-fine-arm", action="store_true",
                        help="after the sharp-turn (and highway) step, do not train the "
                             "winner's two fine heads one epoch on the training drives of "
                             "every kind (ALL_DRIVES_FINE_ARGS; about 30 min on 2 cores, 36 "
                             "more to cache its pyramids if no arm did, and about 45 to "
                             "benchmark every candidate on every validation drive again), nor "
                             "choose again with it and its blend among the candidates")
    parser.add_argument("--no-wide-yaw-arm", action="store_true",
                        help="do not train the candidate with the splits run's heads one epoch "
                             f"further at +-{WIDE_YAW_DEG:g} deg of source yaw (60-90 min "
                             "on 2 cores)")
    parser.add_argument("--no-fine-supervised-arm", action="store_true",
                        help="do not train the candidate with the splits run's fine heads "
                             "three epochs further with the supervised fine-matcher loss (about "
                             "80 min on 2 cores after the wider-yaw arm, which caches its "
                             "features)")
    parser.add_argument("--no-fine-start-arm", action="store_true",
                        help="do not train the candidate with the supervised fine heads one "
                             "epoch further from moved starts too (about 35 min on 2 cores; "
                             "--no-fine-supervised-arm skips it as well)")
    parser.add_argument("--descriptor-arm-loss", choices=tuple(DESCRIPTOR_ARM_RUNS),
                        default="matching",
                        help="the descriptor stage's loss in that candidate: the paper's "
                             "matching loss, or contrastive (its own run folders; both measured "
                             "in MODEL_CARD.md)")
    parser.add_argument("--simulate-splits", action="store_true",
                        help="only simulate issue 14's training, validation and test drives, "
                             "the fresh test drives and the dense-town sharp-turn validation "
                             "drives (WORK/splits/NAME; resumable: finished drives are skipped)")
    args = parser.parse_args(argv)
    if args.simulate_splits:
        for name, drives in SIMULATED_SPLITS.items():
            simulate_split(args.work / "splits" / name, drives)
        return 0
    train_root, test_root, run = args.work / "sim_train", args.work / "sim_test", args.work / "run"
    simulate(train_root, TRAIN_DRIVES)
    simulate(test_root, HELD_OUT_DRIVES)
    if args.scratch_features:
        best = train_scratch_features(train_root, args.work)
        evaluate(test_root, best, args.work / "recall_scratch.png")
        return 0
    hregnet_train(str(train_root), "--out", str(run), "--train-sequences", *TRAIN_SEQUENCES,
                  "--val-sequences", *VAL_SEQUENCES, "--init-features",
                  str(shared_dir() / "weights" / "official" / "kitti_feats.pth"), *TRAIN_ARGS)
    finetune = args.work / "run_finetune"
    hregnet_train(str(train_root), "--out", str(finetune),
                  "--train-sequences", *FINETUNE_SEQUENCES, "--val-sequences", *VAL_SEQUENCES,
                  "--init-weights", str(run / "best.safetensors"),
                  "--cache-dir", str(run / "feature_cache"), *FINETUNE_ARGS)
    best = finetune / "best.safetensors"
    evaluate(test_root, best, args.work / "recall.png")
    if args.coarse_descriptor:
        arm = train_coarse_descriptor(train_root, args.work, best)
        evaluate(test_root, arm, args.work / "recall_coarse_descriptor.png")
    if not args.no_splits:
        splits_best = train_on_splits(args.work, best, args.processes)
        candidates = [best, splits_best]
        if not args.no_descriptor_arm:
            candidates.append(train_descriptor_arm(args.work, splits_best, args.processes,
                                                   args.descriptor_arm_loss))
        if not args.no_wide_yaw_arm:
            candidates.append(train_wide_yaw_arm(args.work, splits_best, args.processes))
        if not args.no_fine_supervised_arm:
            candidates.append(train_fine_supervised_arm(args.work, splits_best, args.processes))
            if not args.no_fine_start_arm:
                candidates.append(train_fine_start_arm(args.work, candidates[-1],
                                                       args.processes))
        if args.turn_arm:
            candidates.extend(train_turn_arm(args.work, splits_best, args.processes))
        if not args.no_detector_arm:
            arm = train_detector_arm(args.work, splits_best, args.processes,
                                     args.detector_arm_variant)
            candidates.extend([arm, blend_detector_arm(splits_best, arm)])
            if not args.no_blend_turn_arm and args.detector_arm_variant == "all":
                candidates.extend(train_blend_turn_arm(args.work, candidates[-1],
                                                       args.processes))
        best = choose_on_validation(args.work, real_pair_gate(candidates, splits_best))
        print(f"chosen on validation: {best}", flush=True)
        if not args.no_turn_drives_arm:
            winner = best
            arms = real_pair_gate(train_turn_drives_arm(args.work, winner, args.processes),
                                  splits_best)
            best = choose_on_validation(args.work, [winner, *arms], TURN_STEP_SPLITS)
            print(f"chosen on validation with the sharp-turn drives: {best}", flush=True)
            if not args.no_highway_drives_arm:
                arms += real_pair_gate(train_highway_drives_arm(args.work, winner,
                                                                args.processes), splits_best)
                best = choose_on_validation(args.work, [winner, *arms], SPLITS)
                print(f"chosen on validation with the highway drives: {best}", flush=True)
            for fine, asked in ((False, args.all_drives_arm),
                                (True, not args.no_all_drives_fine_arm)):
                if not asked:
                    continue
                arms += real_pair_gate(train_all_drives_arm(args.work, winner, args.processes,
                                                            fine), splits_best)
                best = choose_on_validation(args.work, [winner, *arms], SPLITS)
                heads = "fine heads" if fine else "coarse head"
                print(f"chosen on validation with the {heads} on every drive: {best}",
                      flush=True)
        for split, splits in (("test", BASE_SPLITS), ("fresh_test", FRESH_TEST_SPLITS)):
            report = split_benchmark(args.work, split, best, splits=splits)["overall"]
            print(f"{split} drives (reported, never chosen on): recall "
                  f"{100 * report['recall']:.2f} %", flush=True)
    if not args.no_install:
        DEFAULT_WEIGHTS.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(best, DEFAULT_WEIGHTS)
        print(f"installed {DEFAULT_WEIGHTS}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
