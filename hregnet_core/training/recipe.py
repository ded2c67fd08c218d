"""The recipe of the shipped weights: ``make weights`` (``python -m
hregnet_core.training.recipe``) rebuilds ``hregnet_core/weights/hregnet_sim.safetensors`` from
nothing, in ``--work`` (default ``runs/recipe``).

1. **Heads on the authors' frozen features**: the first drives simulated (``TRAIN_DRIVES``,
   ``HELD_OUT_DRIVES``); the registration heads on the authors' KITTI feature weights with the
   paper's loss, pairs ``(i, i + 10 +- 2)``, half of them backwards, +-30 deg of source yaw:
   9 epochs on eight drives (``run``), then 5 at half the learning rate on sixteen
   (``run_finetune``); the paper's pair protocol on the held-out drives.
2. **Run 3**: the splits simulated (``SIMULATED_SPLITS``, under ``WORK/splits``); the heads 2
   epochs further on the 162 base training drives (``SPLIT_RUN_ARGS``, ``run_splits``).
3. **Detectors, then heads**: run 3's detectors one epoch with the paper's chamfer loss, the
   heads one epoch on them (``run_splits_detector``, ``run_splits_detector_heads``); every
   tensor then blended halfway with run 3 (``DETECTOR_BLEND``).
4. **Sharp turns**: from that blend, the heads one epoch with the training drives' sharp turns
   oversampled, at two seeds (``BLEND_TURN_RUNS``); the two runs averaged (``SOUP_RUN``); the
   blend moved towards the average, its coarse head all the way and the rest a fifth
   (``SOUP_SHARES``).
5. **Fine heads on every drive**: step 4's two fine heads one epoch on all 183 training drives
   (``ALL_DRIVES_FINE_ARGS``), and that run blended halfway with step 4's file.
6. **Choice**: step 5's run and its blend must register as many of the real pair's tries as
   run 3 (``real_pair_gate``); of those and step 4's file, the best recall on the 35
   validation drives wins (``choose_on_validation``). It is reported on the test drives and
   the fresh test drives, and installed.

Every step resumes: finished drives, runs and blends are kept, an interrupted run goes on from
its last epoch. The arms that lost are recorded, with their settings, in
``docs/experiments/recipe-arms.md``.

The authors' feature weights come from ``$HREGNET_SHARED/weights/official/kitti_feats.pth``
(MIT); real KITTI trajectories from ``$HREGNET_SHARED/data/kitti_poses``.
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

# The first drives: (sequence, frames, seed, trajectory poses file or None for procedural urban
# driving, first pose of the trajectory)
TRAIN_DRIVES = [("00", 200, 11, None, 0), ("01", 200, 12, None, 0), ("02", 200, 13, "05.txt", 0),
                ("03", 200, 14, None, 0), ("04", 200, 15, "00.txt", 0), ("05", 200, 16, None, 0),
                ("10", 200, 17, None, 0), ("11", 200, 18, "07.txt", 0), ("06", 60, 21, None, 0),
                # the fine-tuning run's eight more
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


# The three splits (``--simulate-splits``), each drive randomised from its seed
# (simulator.randomisation). Training drives train; validation drives make every choice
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
# Sharp turns, in the training and validation splits: the base splits hold 22 gap-10 pairs
# turning by 30 deg or more in training and 25 in validation, too few to learn from or to
# choose on, and those are where the network fails. KITTI windows (outside 02, 04 and 06)
# with the most such pairs, disjoint from every other window, dealt in turn to validation and
# training (TURN_MIN_DEG; 114 and 135 such pairs). Run 3 trains on BASE_SPLITS only.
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
# 32-beam highway drives, in the training and validation splits: the base and sharp-turn
# validation drives hold no 32-beam highway, the kind of the test drive tek04, so a loss there
# would go unseen. Drive seeds: the first from HIGHWAY_SEEDS whose randomisation is a highway
# with HIGHWAY_BEAMS beams; procedural highways and KITTI 01 windows (its highway, outside
# every other window).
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


# Fresh test drives, in their own folder WORK/splits/fresh_test, reported apart and never
# chosen on: the sharp-turn and highway validation drives exist because test figures showed
# failures there (tek06, tek04), so the base test drives no longer test a recipe that nothing
# about them informed. These were fixed before any network ran on them: the next ten
# procedural seeds (whatever they randomise to) and the windows halfway between and beside the
# base test windows of KITTI 02 and 06 (04 has no room left).
FRESH_TEST_WINDOWS = {"02.txt": (570, 1710, 2850, 3990), "06.txt": (100, 495, 880)}
FRESH_TEST_SPLITS = {"fresh_test": _split("tf", TEST_FRAMES, range(3100, 3110),
                                          itertools.count(3600), FRESH_TEST_WINDOWS)}

# Sharp turns in dense towns, validation drives in their own folder WORK/splits/dense_turns,
# for the Registrar's retry settings: the test drive tek06 (KITTI 06, a town of density 0.74)
# fails at 30-50 deg turns, and the validation split registers every one of its pairs turning
# by 30-60 deg at gaps 11 and 12 (six of its eight sharp-turn drives in towns under 0.4), so
# nothing could be chosen for such turns on it.
# The twelve KITTI windows (outside 02, 04 and 06, disjoint from every other window and from
# the first drives, drivable) with the most pairs turning by TURN_MIN_DEG or more at gaps
# 10-12 (22-41 each); each drive's seed the next from DENSE_TURN_SEED whose randomisation is a
# town (no highway) of at least DENSE_TOWN density. No run trains or stops on them.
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


# Every drive of the three splits: the base drives first, then the sharp-turn and highway ones.
SPLITS = _joined(BASE_SPLITS, TURN_SPLITS, HIGHWAY_SPLITS)
SIMULATED_SPLITS = {**SPLITS, **FRESH_TEST_SPLITS,  # what --simulate-splits simulates
                    **DENSE_TURN_SPLITS}
# Pairs of the splits: the paper's gap 10 with jitter, plus one pair at a gap of 1-12 per
# source frame; yaw augmentation and backward pairs as in the first runs (training only).
SPLIT_PAIRS = {"gap": 10, "gap_jitter": 2, "extra_gaps": tuple(range(1, 13)),
               "rotation_aug_deg": 30.0, "reverse_fraction": 0.5}


def split_run_args(epochs: int, stride: int, lr: str, seed: int) -> list[str]:
    """``hregnet train`` options of a run on the splits, with ``SPLIT_PAIRS``."""
    return ["--epochs", str(epochs), "--batch-size", "4", "--gap", str(SPLIT_PAIRS["gap"]),
            "--gap-jitter", str(SPLIT_PAIRS["gap_jitter"]),
            "--extra-gaps", *map(str, SPLIT_PAIRS["extra_gaps"]),
            "--rotation-aug-deg", str(SPLIT_PAIRS["rotation_aug_deg"]),
            "--reverse-fraction", str(SPLIT_PAIRS["reverse_fraction"]), "--stride", str(stride),
            "--lr", lr, "--lr-halve-every", "1", "--seed", str(seed)]


# Step 2, run 3: the first runs' heads (authors' features frozen) trained further on every
# third source frame of the 162 base training drives.
SPLIT_RUN_ARGS = split_run_args(epochs=2, stride=3, lr="5e-4", seed=6)
# Step 3, from run 3: the three detectors (descriptors frozen, BatchNorm statistics kept) one
# epoch with the paper's probabilistic chamfer loss on every 27th source frame (a detector step
# extracts features), then the three heads one epoch on every ninth source frame of the new
# features. Alone it wins the validation drives and fails the real-pair gate (its detectors
# move away from the authors', trained on real KITTI); blended with run 3, DETECTOR_BLEND of
# the way from run 3's tensors to the arm's (WiSE-FT, Wortsman et al., CVPR 2022), it keeps
# both: of the fractions 0.3-0.7 measured, 0.5 has the most validation successes among those
# that pass the gate.
SPLIT_DETECTOR_ARGS = ["--stage", "detector", "--freeze-batchnorm",
                       *split_run_args(epochs=1, stride=27, lr="2e-4", seed=10)]
SPLIT_DETECTOR_HEADS_ARGS = split_run_args(epochs=1, stride=9, lr="2.5e-4", seed=11)
DETECTOR_ARM_RUNS = ("run_splits_detector", "run_splits_detector_heads")
DETECTOR_BLEND = 0.5
# Step 4, from step 3's blend: its heads one epoch on every ninth source frame, plus every
# frame whose ten-scan motion turns by more than TURN_ARM_DEG, TURN_ARM_REPEAT times in all
# (--turn-deg, --turn-repeat), at the seeds of BLEND_TURN_RUNS (one epoch from a start moves
# validation recall by about a point either way, by seed); the second reads the first's
# feature cache.
TURN_ARM_DEG, TURN_ARM_REPEAT = 20.0, 2
BLEND_TURN_RUNS = {"run_splits_blend_turns": 12, "run_splits_blend_turns_seed13": 13}


def split_turn_args(seed: int) -> list[str]:
    """``hregnet train`` options of a sharp turns' run at ``seed`` (step 4)."""
    return [*split_run_args(epochs=1, stride=9, lr="2.5e-4", seed=seed),
            "--turn-deg", str(TURN_ARM_DEG), "--turn-repeat", str(TURN_ARM_REPEAT)]


# Then the runs averaged, every tensor (a uniform "model soup": Wortsman et al., ICML 2022;
# runs fine-tuned from one start at other seeds average in weight space), in SOUP_RUN, and the
# blend moved towards that average: the coarse head (SOUP_COARSE_HEAD) by the first of
# SOUP_SHARES, every other tensor by the second. The validation gain sits in the coarse head;
# the fine heads' move costs real-pair tries.
SOUP_RUN = "run_splits_blend_turns_soup"
SOUP_COARSE_HEAD = "coarse_corres."
SOUP_SHARES = (1.0, 0.2)  # (coarse head, the rest)
# Step 5, from step 4's file: its two fine heads one epoch on every ALL_DRIVES_STRIDE-th source
# frame of every training drive of SPLITS, plus the sharp turns as in step 4; validated on
# every validation drive. The fine layers set the RTE and RRE floor of the registered pairs;
# the coarse head and the feature layers stay step 4's. The run and its blend with step 4's
# file (ALL_DRIVES_FINE_BLEND of the way) are the candidates of step 6.
ALL_DRIVES_FINE_RUN = "run_splits_all_drives_fine"
ALL_DRIVES_STRIDE = 6
ALL_DRIVES_FINE_ARGS = [*split_run_args(epochs=1, stride=ALL_DRIVES_STRIDE, lr="2.5e-4",
                                        seed=15),
                        "--turn-deg", str(TURN_ARM_DEG), "--turn-repeat", str(TURN_ARM_REPEAT),
                        "--heads", "fine2", "fine1"]
ALL_DRIVES_FINE_BLEND = 0.5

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


# The network's inference with which the recipe's choices are made and recorded (the model
# card): the paper's, a single weighted SVD per layer and no retries, so that the weights are
# compared by the network alone and not by the Registrar's other solves (the candidate solve,
# layer 1 point-to-plane, the retries), which would choose otherwise.
CHOICE_INFERENCE = {"refinement": "paper"}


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
    told); the report is also kept as ``WORK/benchmark_<split>[_all]_<run>.json`` (``_all``:
    every drive of ``SPLITS``)."""
    sequences = [d.sequence for d in splits[split]]
    report = hregnet_json("benchmark", str(work / "splits" / split), "--sequences", *sequences,
                          "--gaps", *map(str, gaps), "--weights", str(weights),
                          *choice_inference_options())
    tag = split + ("_all" if splits is SPLITS else "")
    (work / f"benchmark_{tag}_{weights.parent.name}.json").write_text(json.dumps(report, indent=1))
    return report


def split_data_args(work: Path, splits: dict = BASE_SPLITS) -> list[str]:
    """The data of a run on the splits: ``hregnet train``'s training and validation roots under
    ``WORK/splits`` and the sequences of ``splits`` (the base splits unless told)."""
    roots = work / "splits"
    return [str(roots / "training"), str(roots / "validation"),
            "--train-sequences", *[d.sequence for d in splits["training"]],
            "--val-sequences", *[d.sequence for d in splits["validation"]]]


def train_first_runs(work: Path) -> Path:
    """Step 1: simulate the first drives and train the heads on the authors' features, then
    fine-tune them on sixteen drives; returns the fine-tuned checkpoint."""
    train_root, run, finetune = work / "sim_train", work / "run", work / "run_finetune"
    simulate(train_root, TRAIN_DRIVES)
    simulate(work / "sim_test", HELD_OUT_DRIVES)
    hregnet_train(str(train_root), "--out", str(run), "--train-sequences", *TRAIN_SEQUENCES,
                  "--val-sequences", *VAL_SEQUENCES, "--init-features",
                  str(shared_dir() / "weights" / "official" / "kitti_feats.pth"), *TRAIN_ARGS)
    hregnet_train(str(train_root), "--out", str(finetune),
                  "--train-sequences", *FINETUNE_SEQUENCES, "--val-sequences", *VAL_SEQUENCES,
                  "--init-weights", str(run / "best.safetensors"),
                  "--cache-dir", str(run / "feature_cache"), *FINETUNE_ARGS)
    return finetune / "best.safetensors"


def evaluate(test_root: Path, weights: Path, plot: Path) -> None:
    """The paper's pair protocol on the held-out drives, with a recall plot."""
    hregnet("benchmark", str(test_root), "--sequences", *[d[0] for d in HELD_OUT_DRIVES],
            "--weights", str(weights), "--plot", str(plot), *choice_inference_options())


def train_on_splits(work: Path, start: Path, processes: int = 1) -> Path:
    """Step 2: simulate the splits, the fresh test drives and the dense-town validation
    drives, then train ``start``'s heads further on the base training drives, the best epoch
    chosen on the base validation drives' loss; returns that checkpoint (run 3)."""
    for name, drives in SIMULATED_SPLITS.items():
        simulate_split(work / "splits" / name, drives)
    run = work / "run_splits"
    hregnet_train(*split_data_args(work), "--out", str(run), "--init-weights", str(start),
                  *SPLIT_RUN_ARGS, processes=processes)
    return run / "best.safetensors"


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


def train_detector_arm(work: Path, start: Path, processes: int = 1) -> Path:
    """Step 3: the detectors (``SPLIT_DETECTOR_ARGS``), then the heads on them
    (``SPLIT_DETECTOR_HEADS_ARGS``), from ``start``; returns their blend with ``start``
    (``DETECTOR_BLEND``)."""
    detector, heads = (work / name for name in DETECTOR_ARM_RUNS)
    hregnet_train(*split_data_args(work), "--out", str(detector), "--init-weights", str(start),
                  *SPLIT_DETECTOR_ARGS, processes=processes)
    hregnet_train(*split_data_args(work), "--out", str(heads),
                  "--init-weights", str(detector / "best.safetensors"),
                  *SPLIT_DETECTOR_HEADS_ARGS, processes=processes)
    return blend_arm(start, heads / "best.safetensors", DETECTOR_BLEND)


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


def soup_blend(work: Path, blend: Path, runs: list[Path]) -> Path:
    """``runs`` averaged (``WORK/SOUP_RUN``), then ``blend`` moved towards that average by
    ``SOUP_SHARES`` (coarse head, the rest); returns that checkpoint (kept once written)."""
    soup = average_runs(runs, work / SOUP_RUN / "best.safetensors")
    coarse, rest = SOUP_SHARES
    out = work / f"{SOUP_RUN}_coarse{coarse:.2f}_fine{rest:.2f}" / "best.safetensors"
    return blend_once(blend, soup, rest, out, {SOUP_COARSE_HEAD: coarse})


def train_sharp_turns(work: Path, blend: Path, processes: int = 1) -> Path:
    """Step 4: the sharp turns' runs from ``blend`` (``split_turn_args`` at each seed of
    ``BLEND_TURN_RUNS``, one feature cache), then ``soup_blend``; returns its checkpoint."""
    cache = work / next(iter(BLEND_TURN_RUNS)) / "feature_cache"
    runs = []
    for name, seed in BLEND_TURN_RUNS.items():
        hregnet_train(*split_data_args(work), "--out", str(work / name), "--init-weights",
                      str(blend), "--cache-dir", str(cache), *split_turn_args(seed),
                      processes=processes)
        runs.append(work / name / "best.safetensors")
    return soup_blend(work, blend, runs)


def train_fine_heads_on_every_drive(work: Path, start: Path, processes: int = 1) -> list[Path]:
    """Step 5: ``ALL_DRIVES_FINE_ARGS`` on every training and validation drive of ``SPLITS``
    from ``start``, in ``WORK/ALL_DRIVES_FINE_RUN``; returns its best checkpoint and its blend
    with ``start`` (``ALL_DRIVES_FINE_BLEND``)."""
    run = work / ALL_DRIVES_FINE_RUN
    hregnet_train(*split_data_args(work, SPLITS), "--out", str(run), "--init-weights",
                  str(start), "--cache-dir", str(run / "feature_cache"), *ALL_DRIVES_FINE_ARGS,
                  processes=processes)
    arm = run / "best.safetensors"
    return [arm, blend_arm(start, arm, ALL_DRIVES_FINE_BLEND)]


def real_pair_registered(weights: Path) -> int:
    """How many of the real-pair sweep's tries ``weights`` registers
    (``training.card.real_pair_sweep``: the paper's criterion, the network alone, with the
    inference the choices are made with, ``CHOICE_INFERENCE``)."""
    from hregnet_core.training.card import real_pair_sweep

    return real_pair_sweep(weights, shared_dir(), **CHOICE_INFERENCE)["successful"]


def real_pair_gate(candidates: list[Path], reference: Path) -> list[Path]:
    """The candidates that register at least as many real-pair sweep tries as ``reference``
    (run 3, on the authors' feature weights): the simulated drives alone can choose weights
    that are worse on real scans."""
    counts = {weights: real_pair_registered(weights) for weights in dict.fromkeys(
        [reference, *candidates])}
    for weights, count in counts.items():
        print(f"real-pair sweep: {weights.parent.name} registers {count}", flush=True)
    return [weights for weights in candidates if counts[weights] >= counts[reference]]


def choose_on_validation(work: Path, candidates: list[Path]) -> Path:
    """The candidate with the highest recall on every validation drive of ``SPLITS`` (gap 10,
    the network alone), then the lowest mean RTE; the test drives play no part."""
    def score(weights):
        overall = split_benchmark(work, "validation", weights, splits=SPLITS)["overall"]
        return overall["recall"], -(overall["rte_mean_m"] or float("inf"))

    scores = {weights: score(weights) for weights in candidates}
    for weights, (recall, rte) in scores.items():
        print(f"validation: {weights.parent.name} recall {100 * recall:.2f} %, "
              f"mean RTE {-rte:.3f} m", flush=True)
    return max(candidates, key=lambda weights: scores[weights])


def report_test(work: Path, weights: Path) -> None:
    """The chosen checkpoint on the test drives, then apart on the fresh test drives."""
    for split, splits in (("test", BASE_SPLITS), ("fresh_test", FRESH_TEST_SPLITS)):
        report = split_benchmark(work, split, weights, splits=splits)["overall"]
        print(f"{split} drives (reported, never chosen on): recall "
              f"{100 * report['recall']:.2f} %", flush=True)


def main(argv: list[str] | None = None) -> int:
    """The recipe (see the module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--work", type=Path, default=Path("runs/recipe"),
                        help="data and run folder; a finished step in it is kept")
    parser.add_argument("--processes", type=int, default=min(2, os.cpu_count() or 1),
                        help="training processes of the runs on the splits (torchrun, one "
                             "thread each; default: 2, or 1 on a 1-core machine)")
    parser.add_argument("--no-install", action="store_true",
                        help="do not replace the shipped weights")
    parser.add_argument("--simulate-splits", action="store_true",
                        help="only simulate the training, validation and test drives, the "
                             "fresh test drives and the dense-town sharp-turn validation "
                             "drives (WORK/splits/NAME; finished drives are skipped)")
    args = parser.parse_args(argv)
    work, processes = args.work, args.processes
    if args.simulate_splits:
        for name, drives in SIMULATED_SPLITS.items():
            simulate_split(work / "splits" / name, drives)
        return 0
    first = train_first_runs(work)
    evaluate(work / "sim_test", first, work / "recall.png")
    splits_run = train_on_splits(work, first, processes)
    start = train_sharp_turns(work, train_detector_arm(work, splits_run, processes), processes)
    arms = real_pair_gate(train_fine_heads_on_every_drive(work, start, processes), splits_run)
    best = choose_on_validation(work, [start, *arms])
    print(f"chosen on validation: {best}", flush=True)
    report_test(work, best)
    if not args.no_install:
        DEFAULT_WEIGHTS.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(best, DEFAULT_WEIGHTS)
        print(f"installed {DEFAULT_WEIGHTS}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
