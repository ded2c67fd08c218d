"""The recipe of the shipped default weights: ``make weights`` (or ``python -m
hregnet_core.training.recipe``) rebuilds them from nothing.

1. Simulate the training drives and the held-out drives (fixed seeds; held-out drives use
   other seeds and other trajectories than training).
2. Train the registration heads on the authors' KITTI feature weights (frozen), with the
   paper's loss, pairs ``(i, i + 10 +- 2)`` (half of them backwards, ``i + 10`` into ``i``,
   as the odometry node registers) and +-30 deg source yaw augmentation: 9 epochs on the
   first eight drives, then 5 epochs at half the learning rate on all sixteen, starting
   from the first run's best checkpoint.
3. Evaluate the paper's pair protocol on the held-out drives, then install the second
   run's best checkpoint as ``hregnet_core/weights/hregnet_sim.safetensors``.

Two comparison arms, measured in MODEL_CARD.md and not installed: ``--scratch-features``
(the feature extractor trained from random weights instead of the authors') and
``--coarse-descriptor`` (the layer-3 descriptor fine-tuned on the simulator, then the coarse
head retrained on it).

The authors' feature weights come from ``$HREGNET_SHARED/weights/official/kitti_feats.pth``
(MIT); real KITTI trajectories for two drives from ``$HREGNET_SHARED/data/kitti_poses``.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

from hregnet_core.checkpoint import DEFAULT_WEIGHTS

# (sequence, frames, seed, trajectory poses file or None for procedural urban driving,
#  first pose of the trajectory)
TRAIN_DRIVES = [("00", 200, 11, None, 0), ("01", 200, 12, None, 0), ("02", 200, 13, "05.txt", 0),
                ("03", 200, 14, None, 0), ("04", 200, 15, "00.txt", 0), ("05", 200, 16, None, 0),
                ("10", 200, 17, None, 0), ("11", 200, 18, "07.txt", 0), ("06", 60, 21, None, 0),
                # added for the fine-tuning run
                ("12", 200, 41, None, 0), ("13", 200, 42, None, 0), ("14", 200, 43, None, 0),
                ("15", 200, 44, None, 0), ("16", 200, 45, "01.txt", 0), ("17", 200, 46, "10.txt", 0),
                ("18", 200, 47, "09.txt", 0), ("19", 200, 48, "03.txt", 0)]
TRAIN_SEQUENCES, VAL_SEQUENCES = ["00", "01", "02", "03", "04", "05", "10", "11"], ["06"]
FINETUNE_SEQUENCES = TRAIN_SEQUENCES + ["12", "13", "14", "15", "16", "17", "18", "19"]
# KITTI 08 from its pose 100: its ground truth climbs 16 m at walking pace in frames 12-65,
# which no simulated road can explain (see simulator.drive.implausible_motion).
HELD_OUT_DRIVES = [("08", 110, 31, "08.txt", 100), ("09", 110, 32, None, 0)]
PAIRS = ["--batch-size", "4", "--gap", "10", "--gap-jitter", "2", "--rotation-aug-deg", "30",
         "--reverse-fraction", "0.5"]
PAIR_ARGS = [*PAIRS, "--stride", "2"]
TRAIN_ARGS = ["--epochs", "9", *PAIR_ARGS, "--lr", "1e-3", "--lr-halve-every", "3", "--seed", "0"]
FINETUNE_ARGS = ["--epochs", "5", *PAIR_ARGS, "--lr", "5e-4", "--lr-halve-every", "2", "--seed", "1"]
# The comparison arm (--coarse-descriptor): from the default, the coarse layer's descriptor
# (only it: layers 1-2 keep the authors' weights) with the paper's matching loss, then the
# coarse head on it (the fine heads stay as trained).
DESCRIPTOR3_ARGS = ["--stage", "descriptor", "--feature-layers", "3", "--epochs", "2", *PAIRS,
                    "--stride", "10", "--lr", "2e-4", "--lr-halve-every", "1", "--seed", "4"]
COARSE_ARGS = ["--heads", "coarse", "--epochs", "1", *PAIRS, "--stride", "4", "--lr", "5e-4",
               "--lr-halve-every", "1", "--seed", "5"]
# The comparison arm (--scratch-features): the paper's feature stages from random weights on
# the same eight drives (every fifth source frame, 2 epochs each, about 15 min here), then
# the first run's heads recipe on those features.
FEATURE_STAGE_ARGS = ["--epochs", "2", *PAIRS, "--stride", "5", "--lr", "1e-3", "--lr-halve-every", "1"]


def shared_dir() -> Path:
    return Path(os.environ.get("HREGNET_SHARED", Path(__file__).resolve().parents[2].parent / "shared"))


def simulate(root: Path, drives) -> None:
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


def hregnet(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "hregnet_core.cli", *args], check=True)


def evaluate(test_root: Path, weights: Path, plot: Path) -> None:
    """The paper's pair protocol on the held-out drives, with a recall plot."""
    hregnet("benchmark", str(test_root), "--sequences", *[d[0] for d in HELD_OUT_DRIVES],
            "--weights", str(weights), "--plot", str(plot))


def train_scratch_features(train_root: Path, work: Path) -> Path:
    """Detector, then descriptor (detector frozen), then heads, all from random weights."""
    split = ["--train-sequences", *TRAIN_SEQUENCES, "--val-sequences", *VAL_SEQUENCES]
    detector, descriptor, heads = work / "scratch_detector", work / "scratch_descriptor", work / "scratch_heads"
    hregnet("train", str(train_root), "--out", str(detector), "--stage", "detector", *split,
            *FEATURE_STAGE_ARGS, "--seed", "2")
    hregnet("train", str(train_root), "--out", str(descriptor), "--stage", "descriptor", *split,
            "--init-weights", str(detector / "best.safetensors"), *FEATURE_STAGE_ARGS, "--seed", "3")
    hregnet("train", str(train_root), "--out", str(heads), *split,
            "--init-weights", str(descriptor / "best.safetensors"), *TRAIN_ARGS)
    return heads / "best.safetensors"


def train_coarse_descriptor(train_root: Path, work: Path, start: Path) -> Path:
    """The layer-3 descriptor fine-tuned from ``start``, then the coarse head retrained on it."""
    split = ["--train-sequences", *FINETUNE_SEQUENCES, "--val-sequences", *VAL_SEQUENCES]
    descriptor3, coarse = work / "run_descriptor3", work / "run_coarse"
    hregnet("train", str(train_root), "--out", str(descriptor3), *split, "--init-weights", str(start),
            *DESCRIPTOR3_ARGS)
    hregnet("train", str(train_root), "--out", str(coarse), *split,
            "--init-weights", str(descriptor3 / "best.safetensors"), *COARSE_ARGS)
    return coarse / "best.safetensors"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--work", type=Path, default=Path("runs/recipe"), help="data and run folder")
    parser.add_argument("--no-install", action="store_true", help="do not replace the shipped weights")
    parser.add_argument("--scratch-features", action="store_true",
                        help="train the comparison arm instead: features from random weights, not the "
                             "authors'; evaluates it on the held-out drives and installs nothing")
    parser.add_argument("--coarse-descriptor", action="store_true",
                        help="also train the comparison arm with the layer-3 descriptor fine-tuned and "
                             "the coarse head retrained on it; evaluates it, installs the default")
    args = parser.parse_args(argv)
    train_root, test_root, run = args.work / "sim_train", args.work / "sim_test", args.work / "run"
    simulate(train_root, TRAIN_DRIVES)
    simulate(test_root, HELD_OUT_DRIVES)
    if args.scratch_features:
        best = train_scratch_features(train_root, args.work)
        evaluate(test_root, best, args.work / "recall_scratch.png")
        return 0
    hregnet("train", str(train_root), "--out", str(run), "--train-sequences", *TRAIN_SEQUENCES,
            "--val-sequences", *VAL_SEQUENCES, "--init-features",
            str(shared_dir() / "weights" / "official" / "kitti_feats.pth"), *TRAIN_ARGS)
    finetune = args.work / "run_finetune"
    hregnet("train", str(train_root), "--out", str(finetune), "--train-sequences", *FINETUNE_SEQUENCES,
            "--val-sequences", *VAL_SEQUENCES, "--init-weights", str(run / "best.safetensors"),
            "--cache-dir", str(run / "feature_cache"), *FINETUNE_ARGS)
    best = finetune / "best.safetensors"
    evaluate(test_root, best, args.work / "recall.png")
    if args.coarse_descriptor:
        arm = train_coarse_descriptor(train_root, args.work, best)
        evaluate(test_root, arm, args.work / "recall_coarse_descriptor.png")
    if not args.no_install:
        DEFAULT_WEIGHTS.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(best, DEFAULT_WEIGHTS)
        print(f"installed {DEFAULT_WEIGHTS}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
