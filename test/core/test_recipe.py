"""The recipe of the shipped weights: its steps run in order, each from the one before, with
the arguments that built the shipped file; its splits of simulated drives are disjoint and
simulated in a resumable step."""
import argparse
import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from hregnet_core import kitti
from hregnet_core.simulator import kitti_typical_calibration
from hregnet_core.training import recipe


def _value(args, flag):
    return args[args.index(flag) + 1] if flag in args else None


def _sequences(args, flag, end):
    return args[args.index(flag) + 1:args.index(end)]


def _best(work, run):
    return work / run / "best.safetensors"


SOUP_BLEND = f"{recipe.SOUP_RUN}_coarse1.00_fine0.20"
FINE_RUN = recipe.ALL_DRIVES_FINE_RUN


def _run_recipe(monkeypatch, tmp_path, *argv, recall=lambda split, run: 0.9,
                real_pair=lambda run: 71):
    """``recipe.main(--work tmp_path *argv)`` with simulation, training, blends, the real-pair
    sweep and the benchmarks stubbed; returns its steps in order and the training calls
    ``{run folder: (args, processes)}``. ``recall(split, run)``: a benchmark's recall."""
    steps, trains = [], {}

    def train(*args, processes=1):
        out = Path(_value(list(args), "--out")).name
        steps.append(("train", out))
        trains[out] = (list(args), processes)

    def benchmark(*args):
        root, weights = Path(args[1]), Path(_value(list(args), "--weights"))
        sequences = _sequences(list(args), "--sequences", "--gaps")
        splits = recipe.SPLITS if root.name == "validation" else recipe.SIMULATED_SPLITS
        assert sequences == [d.sequence for d in splits[root.name]]
        assert _value(list(args), "--gaps") == "10"
        steps.append((root.name, weights.parent.name))
        return {"overall": {"recall": recall(root.name, weights.parent.name),
                            "rte_mean_m": 0.1}}

    monkeypatch.setattr(recipe, "hregnet_train", train)
    monkeypatch.setattr(recipe, "hregnet", lambda *args: steps.append(
        (args[0], Path(_value(list(args), "--weights")).parent.name)))
    monkeypatch.setattr(recipe, "hregnet_json", benchmark)
    monkeypatch.setattr(recipe, "simulate", lambda root, drives: steps.append(
        ("simulate", root.name, [d[0] for d in drives])))
    monkeypatch.setattr(recipe, "simulate_split", lambda root, drives: steps.append(
        ("simulate", root.name, [d.sequence for d in drives])))
    monkeypatch.setattr(recipe, "blend_checkpoints", lambda start, tuned, fraction, out, *parts:
                        steps.append(("blend", start, tuned, fraction, out, *parts)))
    monkeypatch.setattr(recipe, "real_pair_registered", lambda weights: steps.append(
        ("real pair", weights.parent.name)) or real_pair(weights.parent.name))
    monkeypatch.setattr(recipe, "DEFAULT_WEIGHTS", tmp_path / "installed.safetensors")
    monkeypatch.setattr(recipe.shutil, "copyfile", lambda src, dst: steps.append(
        ("install", Path(src).parent.name, dst)))
    assert recipe.main(["--work", str(tmp_path), *argv]) == 0
    return steps, trains


def test_make_weights_runs_the_shipped_recipe_in_order_each_step_from_the_one_before(
        monkeypatch, tmp_path):
    steps, trains = _run_recipe(monkeypatch, tmp_path, "--processes", "2")
    w = tmp_path
    first = [("simulate", "sim_train", [d[0] for d in recipe.TRAIN_DRIVES]),
             ("simulate", "sim_test", ["08", "09"]),
             ("train", "run"), ("train", "run_finetune"), ("benchmark", "run_finetune")]
    splits = [("simulate", name, [d.sequence for d in drives])
              for name, drives in recipe.SIMULATED_SPLITS.items()]
    assert [name for _, name, _ in splits] == ["training", "validation", "test", "fresh_test",
                                               "dense_turns"]
    detector = [("train", "run_splits"), ("train", "run_splits_detector"),
                ("train", "run_splits_detector_heads"),
                ("blend", _best(w, "run_splits"), _best(w, "run_splits_detector_heads"), 0.5,
                 _best(w, "run_splits_detector_heads_blend"))]
    blend = _best(w, "run_splits_detector_heads_blend")
    soup = _best(w, recipe.SOUP_RUN)
    turns = [("train", "run_splits_blend_turns"), ("train", "run_splits_blend_turns_seed13"),
             ("blend", _best(w, "run_splits_blend_turns"),
              _best(w, "run_splits_blend_turns_seed13"), 0.5, soup),
             ("blend", blend, soup, 0.2, _best(w, SOUP_BLEND), {"coarse_corres.": 1.0})]
    fine = [("train", FINE_RUN),
            ("blend", _best(w, SOUP_BLEND), _best(w, FINE_RUN), 0.5,
             _best(w, f"{FINE_RUN}_blend"))]
    choice = [("real pair", "run_splits"), ("real pair", FINE_RUN),
              ("real pair", f"{FINE_RUN}_blend"), ("validation", SOUP_BLEND),
              ("validation", FINE_RUN), ("validation", f"{FINE_RUN}_blend"),
              ("test", SOUP_BLEND), ("fresh_test", SOUP_BLEND),  # all tie: the first wins
              ("install", SOUP_BLEND, recipe.DEFAULT_WEIGHTS)]
    assert steps == first + splits + detector + turns + fine + choice
    # each run starts from the file of the step before; the first from the authors' features
    starts = {"run_finetune": _best(w, "run"), "run_splits": _best(w, "run_finetune"),
              "run_splits_detector": _best(w, "run_splits"),
              "run_splits_detector_heads": _best(w, "run_splits_detector"),
              "run_splits_blend_turns": blend, "run_splits_blend_turns_seed13": blend,
              FINE_RUN: _best(w, SOUP_BLEND)}
    assert {run: Path(_value(args, "--init-weights")) for run, (args, _) in trains.items()
            if run != "run"} == starts
    assert _value(trains["run"][0], "--init-features").endswith("kitti_feats.pth")
    assert "--init-weights" not in trains["run"][0]
    # the first runs on one process, the runs on the splits on --processes
    assert {run: processes for run, (_, processes) in trains.items()} == {
        run: 1 if run in ("run", "run_finetune") else 2 for run in trains}
    # feature caches: the fine-tuning run reads the first run's, the second turns run the first's
    assert Path(_value(trains["run_finetune"][0], "--cache-dir")) == w / "run" / "feature_cache"
    for run in recipe.BLEND_TURN_RUNS:
        assert Path(_value(trains[run][0], "--cache-dir")) == \
            w / "run_splits_blend_turns" / "feature_cache"


# The training settings of each step: epochs, stride, learning rate, seed and what trains.
SETTINGS = {"run": ("9", "2", "1e-3", "0", None, None),
            "run_finetune": ("5", "2", "5e-4", "1", None, None),
            "run_splits": ("2", "3", "5e-4", "6", None, None),
            "run_splits_detector": ("1", "27", "2e-4", "10", "detector", None),
            "run_splits_detector_heads": ("1", "9", "2.5e-4", "11", None, None),
            "run_splits_blend_turns": ("1", "9", "2.5e-4", "12", None, None),
            "run_splits_blend_turns_seed13": ("1", "9", "2.5e-4", "13", None, None),
            FINE_RUN: ("1", "6", "2.5e-4", "15", None, "fine2")}


def test_each_step_trains_with_its_settings_on_its_drives(monkeypatch, tmp_path):
    _, trains = _run_recipe(monkeypatch, tmp_path, "--processes", "1")
    assert list(trains) == list(SETTINGS)
    for run, (args, _) in trains.items():
        assert tuple(_value(args, flag) for flag in (
            "--epochs", "--stride", "--lr", "--seed", "--stage", "--heads")) == SETTINGS[run], run
    constants = {"run": recipe.TRAIN_ARGS, "run_finetune": recipe.FINETUNE_ARGS,
                 "run_splits": recipe.SPLIT_RUN_ARGS,
                 "run_splits_detector": recipe.SPLIT_DETECTOR_ARGS,
                 "run_splits_detector_heads": recipe.SPLIT_DETECTOR_HEADS_ARGS,
                 "run_splits_blend_turns": recipe.split_turn_args(12),
                 "run_splits_blend_turns_seed13": recipe.split_turn_args(13),
                 FINE_RUN: recipe.ALL_DRIVES_FINE_ARGS}
    for run, tail in constants.items():
        assert trains[run][0][-len(tail):] == tail, run
    # the first runs: eight drives, then sixteen, validated on drive 06
    for run, sequences in (("run", recipe.TRAIN_SEQUENCES),
                           ("run_finetune", recipe.FINETUNE_SEQUENCES)):
        args = trains[run][0]
        assert _sequences(args, "--train-sequences", "--val-sequences") == sequences
        assert len(sequences) == (8 if run == "run" else 16) and _value(args, "--val-sequences") \
            == "06"
    # on the splits: the base drives, except the last step's every drive; never a test drive
    for run, (args, _) in trains.items():
        if run in ("run", "run_finetune"):
            continue
        splits = recipe.SPLITS if run == FINE_RUN else recipe.BASE_SPLITS
        assert [Path(a).name for a in args[:2]] == ["training", "validation"]
        assert _sequences(args, "--train-sequences", "--val-sequences") == \
            [d.sequence for d in splits["training"]], run
        assert _sequences(args, "--val-sequences", "--out") == \
            [d.sequence for d in splits["validation"]], run
    assert len(_sequences(trains[FINE_RUN][0], "--train-sequences", "--val-sequences")) == 183
    # the detector stage keeps BatchNorm; the sharp turns' runs and the last step oversample
    assert "--freeze-batchnorm" in trains["run_splits_detector"][0]
    for run in (*recipe.BLEND_TURN_RUNS, FINE_RUN):
        args = trains[run][0]
        assert (_value(args, "--turn-deg"), _value(args, "--turn-repeat")) == ("20.0", "2"), run
    assert trains[FINE_RUN][0][-3:] == ["--heads", "fine2", "fine1"]
    tested = {d.sequence for name in ("test", "fresh_test")
              for d in recipe.SIMULATED_SPLITS[name]}
    assert not any(tested & set(args) for args, _ in trains.values())


def test_the_last_step_is_the_run_the_shipped_weights_record(monkeypatch, tmp_path,
                                                             shipped_weights):
    """The shipped file's metadata hold its training run's settings: the recipe's last step
    parses, through ``hregnet train``'s options, to exactly those."""
    from hregnet_core.checkpoint import read_state_dict
    from hregnet_core.commands import train
    from hregnet_core.config import from_arguments
    from hregnet_core.training.config import TrainConfig
    from hregnet_core.training.trainer import portable_config

    _, trains = _run_recipe(monkeypatch, tmp_path, "--processes", "2")
    parser = argparse.ArgumentParser()
    train.add_arguments(parser)
    config = from_arguments(TrainConfig, parser.parse_args(trains[FINE_RUN][0]))
    shipped = read_state_dict(shipped_weights)[1]
    assert portable_config(config) == json.loads(shipped["config"])
    assert "blend" not in shipped  # the run itself, not its blend


def test_validation_chooses_among_the_last_candidates_and_test_only_reports(monkeypatch,
                                                                            tmp_path):
    # the fine heads' run wins on validation, its start on test: validation decides
    scores = {("validation", FINE_RUN): 0.962, ("validation", f"{FINE_RUN}_blend"): 0.961,
              ("validation", SOUP_BLEND): 0.959, ("test", SOUP_BLEND): 1.0}
    steps, _ = _run_recipe(monkeypatch, tmp_path, "--processes", "1",
                           recall=lambda split, run: scores.get((split, run), 0.9))
    assert steps[-3:] == [("test", FINE_RUN), ("fresh_test", FINE_RUN),
                          ("install", FINE_RUN, recipe.DEFAULT_WEIGHTS)]
    assert [s for s in steps if s[0] == "test"] == [("test", FINE_RUN)]


def test_a_candidate_that_registers_fewer_real_pair_tries_than_run_3_is_not_chosen(
        monkeypatch, tmp_path):
    sweeps = {"run_splits": 71, FINE_RUN: 70, f"{FINE_RUN}_blend": 71}
    scores = {FINE_RUN: 1.0, f"{FINE_RUN}_blend": 0.96, SOUP_BLEND: 0.95}
    steps, _ = _run_recipe(monkeypatch, tmp_path, "--processes", "1", "--no-install",
                           recall=lambda split, run: scores.get(run, 0.9),
                           real_pair=lambda run: sweeps[run])
    # the fine heads' run, best on validation, is out before any benchmark; its blend wins
    validated = [run for split, *rest in steps if split == "validation" for run in rest]
    assert validated == [SOUP_BLEND, f"{FINE_RUN}_blend"]
    assert steps[-2:] == [("test", f"{FINE_RUN}_blend"), ("fresh_test", f"{FINE_RUN}_blend")]
    assert not any(step[0] == "install" for step in steps)


def test_recipe_resumes_training_without_redoing_finished_runs_or_epochs(monkeypatch, tmp_path):
    calls = []
    monkeypatch.setattr(recipe, "hregnet", lambda *args: calls.append(list(args)))
    # the first run finished all 9 epochs; the fine-tuning run was stopped after 2 of 5
    for name, epoch in (("run", 9), ("run_finetune", 2)):
        (tmp_path / name).mkdir()
        torch.save({"epoch": epoch}, tmp_path / name / "last_state.pt")
        (tmp_path / name / "best.safetensors").touch()
    recipe.hregnet_train(str(tmp_path / "sim_train"), "--out", str(tmp_path / "run"),
                         *recipe.TRAIN_ARGS)
    recipe.hregnet_train(str(tmp_path / "sim_train"), "--out", str(tmp_path / "run_finetune"),
                         *recipe.FINETUNE_ARGS)
    [train] = calls
    assert Path(_value(train, "--out")).name == "run_finetune" and train[-1] == "--resume"


def test_a_run_on_several_processes_runs_under_torchrun_one_thread_each(monkeypatch, tmp_path):
    runs = []
    monkeypatch.setattr(recipe.subprocess, "run", lambda cmd, **kwargs: runs.append(
        (cmd, kwargs)))
    recipe.hregnet_train("ROOT", "--out", str(tmp_path / "run_splits"), *recipe.SPLIT_RUN_ARGS,
                         processes=2)
    [(cmd, kwargs)] = runs
    assert Path(cmd[0]).name == "torchrun" and cmd[1:3] == ["--nproc_per_node", "2"]
    assert cmd[3:6] == ["-m", "hregnet_core.cli", "train"] and cmd[6:] == \
        ["ROOT", "--out", str(tmp_path / "run_splits"), *recipe.SPLIT_RUN_ARGS]
    assert kwargs["env"]["OMP_NUM_THREADS"] == "1" and kwargs["check"]


def _windows(drives):
    """``{poses file: [(first, last + 1), ...]}`` of the KITTI drives among ``drives``."""
    windows = {}
    for drive in drives:
        if drive.window() is not None:
            poses, first, end = drive.window()
            windows.setdefault(poses, []).append((first, end))
    return windows


def _legacy_drives():
    return [recipe.SplitDrive(seq, frames, seed, poses, start)
            for seq, frames, seed, poses, start in recipe.TRAIN_DRIVES + recipe.HELD_OUT_DRIVES]


def test_splits_are_disjoint_and_kitti_02_04_06_are_only_in_test():
    splits = recipe.SPLITS
    assert set(splits) == {"training", "validation", "test"}
    assert len(splits["training"]) >= 150
    named = dict(recipe.SIMULATED_SPLITS)  # the fresh test drives too
    for name, drives in named.items():
        if name != "dense_turns":  # KITTI windows only, by design (below)
            assert any(d.trajectory is None for d in drives), name
        assert any(d.trajectory for d in drives), name
    # The first drives may share trajectories with training, never with the others.
    named["first drives"] = _legacy_drives()
    for a in named:
        for b in named:
            if a >= b or {a, b} == {"first drives", "training"}:
                continue
            assert not {d.seed for d in named[a]} & {d.seed for d in named[b]}, (a, b)
            if "first drives" not in (a, b):
                assert not {d.sequence for d in named[a]} & {d.sequence for d in named[b]}, (a, b)
            wa, wb = _windows(named[a]), _windows(named[b])
            for poses in set(wa) & set(wb):
                for first, end in wa[poses]:
                    assert all(end <= f or e <= first for f, e in wb[poses]), (a, b, poses, first)
    for name, drives in named.items():
        used = set(_windows(drives))
        if name == "test":
            assert used == set(recipe.TEST_ONLY_TRAJECTORIES)
        elif name == "fresh_test":
            assert used <= set(recipe.TEST_ONLY_TRAJECTORIES)
        else:
            assert not used & set(recipe.TEST_ONLY_TRAJECTORIES), name
    for drives in recipe.SIMULATED_SPLITS.values():  # nor one of its own split
        for poses, spans in _windows(drives).items():
            spans = sorted(spans)
            assert all(e <= f for (_, e), (f, _) in zip(spans, spans[1:])), poses


def test_every_kitti_window_of_the_splits_is_a_drivable_motion(shared_dir):
    from hregnet_core import kitti
    from hregnet_core.simulator.drive import implausible_motion

    for drives in recipe.SIMULATED_SPLITS.values():
        for drive in drives:
            if drive.trajectory is None:
                continue
            camera = kitti.load_poses(shared_dir / "data" / "kitti_poses" / drive.trajectory)[0]
            assert drive.start + drive.frames <= len(camera), drive
            window = camera[drive.start:drive.start + drive.frames]
            assert implausible_motion(window) == "", drive


def _sharp_pairs(shared_dir, drives, gap=10):
    """How many gap pairs of the KITTI drives among ``drives`` turn by TURN_MIN_DEG or more."""
    from hregnet_core.metrics import rotation_angle_deg

    count = 0
    for drive in drives:
        if drive.trajectory is None:
            continue
        camera = kitti.load_poses(shared_dir / "data" / "kitti_poses" / drive.trajectory)[0]
        window = camera[drive.start:drive.start + drive.frames]
        count += sum(rotation_angle_deg((np.linalg.inv(window[i + gap]) @ window[i])[:3, :3])
                     >= recipe.TURN_MIN_DEG for i in range(len(window) - gap))
    return count


def test_the_sharp_turn_drives_hold_the_turns_the_base_splits_lack(shared_dir):
    for split in ("training", "validation"):
        turns, base = recipe.TURN_SPLITS[split], recipe.BASE_SPLITS[split]
        assert all(d.trajectory for d in turns) and set(turns) <= set(recipe.SPLITS[split])
        assert recipe.SPLITS[split][:len(base)] == base  # the base drives kept, in order
        # the base KITTI drives hold a few dozen such pairs, the sharp-turn drives over 100
        assert _sharp_pairs(shared_dir, base) < 40 < 100 < _sharp_pairs(shared_dir, turns), split
        assert all(_sharp_pairs(shared_dir, [d]) >= 8 for d in turns), split


def test_the_highway_drives_are_the_32_beam_highways_the_validation_split_lacked():
    from hregnet_core.simulator.randomisation import randomised_drive

    def kind(drive):
        r = randomised_drive(drive.seed)
        return r.highway, r.beams

    # without them no validation drive is a 32-beam highway, the kind of the test drive tek04
    others = {split: recipe.BASE_SPLITS[split] + recipe.TURN_SPLITS[split]
              for split in recipe.HIGHWAY_SPLITS}
    assert (True, 32) not in {kind(d) for d in others["validation"]}
    assert kind(next(d for d in recipe.SPLITS["test"] if d.sequence == "tek04")) == (True, 32)
    for split, drives in recipe.HIGHWAY_SPLITS.items():
        assert recipe.SPLITS[split] == others[split] + drives  # appended
        assert all(kind(d) == (True, recipe.HIGHWAY_BEAMS) for d in drives), split
        assert any(d.trajectory is None for d in drives)
        assert {d.trajectory for d in drives if d.trajectory} == {"01.txt"}  # KITTI's highway
        # the seeds are the first highway_seeds finds: every seed it skipped is another kind
        seeds = [d.seed for d in drives]
        assert seeds == recipe.highway_seeds(recipe.HIGHWAY_SEEDS[split], len(drives))
        assert seeds == sorted(seeds) and seeds[0] >= recipe.HIGHWAY_SEEDS[split]
        skipped = set(range(recipe.HIGHWAY_SEEDS[split], seeds[-1])) - set(seeds)
        assert skipped and all(kind(recipe.SplitDrive("x", 1, s)) != (True, 32) for s in skipped)


def test_the_fresh_test_drives_share_nothing_with_the_drives_before_them():
    [fresh] = recipe.FRESH_TEST_SPLITS.values()
    before = [d for drives in recipe.SPLITS.values() for d in drives] + _legacy_drives()
    assert not {d.seed for d in fresh} & {d.seed for d in before}
    assert not {d.sequence for d in fresh} & {d.sequence for d in before}
    assert {d.trajectory for d in fresh if d.trajectory} == {"02.txt", "06.txt"}
    assert sum(d.trajectory is None for d in fresh) == 10
    assert all(d.frames == recipe.TEST_FRAMES for d in fresh)
    # the test split is still the one the earlier choices were reported on
    assert recipe.SPLITS["test"] == recipe.BASE_SPLITS["test"]
    assert recipe.SIMULATED_SPLITS == {**recipe.SPLITS, "fresh_test": fresh,
                                       **recipe.DENSE_TURN_SPLITS}


def test_the_dense_turn_drives_are_sharp_turns_in_dense_towns(shared_dir):
    from hregnet_core.simulator.randomisation import randomised_drive

    [drives] = recipe.DENSE_TURN_SPLITS.values()
    assert all(d.trajectory and d.frames == recipe.SPLIT_FRAMES for d in drives)
    for drive in drives:
        town = randomised_drive(drive.seed)
        assert not town.highway and town.town_density >= recipe.DENSE_TOWN, drive
        # every drive holds a few dozen pairs turning by 30 deg or more at gaps 10-12
        assert sum(_sharp_pairs(shared_dir, [drive], gap) for gap in (10, 11, 12)) >= 20, drive
    # the seeds are the first dense_town_seeds finds: every seed it skipped is another kind
    seeds = [d.seed for d in drives]
    assert seeds == recipe.dense_town_seeds(recipe.DENSE_TURN_SEED, len(drives))
    skipped = set(range(recipe.DENSE_TURN_SEED, seeds[-1])) - set(seeds)
    assert skipped and all(randomised_drive(s).highway
                           or randomised_drive(s).town_density < recipe.DENSE_TOWN
                           for s in skipped)
    # validation drives that no run trains or stops on: not in the splits training reads
    assert not {d.sequence for d in drives} & {d.sequence for split in recipe.SPLITS.values()
                                               for d in split}


def test_split_simulation_resumes_without_redoing_finished_drives(monkeypatch, tmp_path):
    from hregnet_core import simulator

    real, calls = simulator.simulate_drive, []

    def counted(root, sequence, **kwargs):
        calls.append(sequence)
        if sequence == "x02" and calls.count("x02") == 1:  # interrupted halfway through
            real(root, sequence, **{**kwargs, "frames": 1})
            raise KeyboardInterrupt
        return real(root, sequence, **kwargs)

    monkeypatch.setattr(simulator, "simulate_drive", counted)
    drives = [recipe.SplitDrive(f"x{k:02d}", 3, 9000 + k) for k in range(4)]
    root = tmp_path / "training"
    with pytest.raises(KeyboardInterrupt):
        recipe.simulate_split(root, drives, progress=False)
    assert calls == ["x00", "x01", "x02"]
    assert recipe.simulate_split(root, drives, progress=False) == 2
    assert calls[3:] == ["x02", "x03"]  # the interrupted drive again, then the rest
    for drive in drives:
        seq = kitti.KittiSequence(root, drive.sequence)
        assert len(seq) == len(seq.poses_lidar) == 3
    assert recipe.simulate_split(root, drives, progress=False) == 0 and len(calls) == 5
    changed = drives[:3] + [recipe.SplitDrive("x03", 4, 9003)]  # a drive's settings changed
    assert recipe.simulate_split(root, changed, progress=False) == 1 and calls[5:] == ["x03"]
    assert len(kitti.KittiSequence(root, "x03")) == 4


def test_split_simulation_refuses_to_start_without_the_disk_space(monkeypatch, tmp_path):
    from hregnet_core.errors import DataError

    ten_mb = SimpleNamespace(total=10 * 2 ** 20, used=0, free=10 * 2 ** 20)
    monkeypatch.setattr(recipe.shutil, "disk_usage", lambda path: ten_mb)
    with pytest.raises(DataError, match="GB"):
        recipe.simulate_split(tmp_path / "training", recipe.SPLITS["training"], progress=False)
    assert not (tmp_path / "training" / "sequences").exists()


def _fake_root(root, drives):
    """A KITTI root with the drives' folders: straight-line poses, empty scans."""
    _, tr = kitti_typical_calibration()
    for drive in drives:
        folder = root / "sequences" / drive.sequence / "velodyne"
        folder.mkdir(parents=True)
        for i in range(drive.frames):
            (folder / f"{i:06d}.bin").touch()
        kitti.write_calib(folder.parent / "calib.txt", {}, tr)
        poses = np.tile(np.eye(4), (drive.frames, 1, 1))
        poses[:, 0, 3] = np.arange(drive.frames)
        (root / "poses").mkdir(exist_ok=True)
        kitti.save_poses_kitti(root / "poses" / f"{drive.sequence}.txt",
                               kitti.lidar_to_camera(poses, tr))


def test_split_pairs_take_gap_10_with_jitter_and_every_gap_from_1_to_12(tmp_path):
    from hregnet_core.training.data import list_pairs

    drives = [recipe.SplitDrive(f"p{k}", recipe.SPLIT_FRAMES, k) for k in range(3)]
    _fake_root(tmp_path, drives)
    sequences = [d.sequence for d in drives]
    pairs = list_pairs([str(tmp_path)], sequences, seed=0, **recipe.SPLIT_PAIRS)
    gaps = np.array([abs(p.target - p.source) for p in pairs])
    assert set(gaps) == set(range(1, 13))
    per_source = {}
    for p in pairs:
        earlier = min(p.source, p.target)
        per_source.setdefault((p.sequence, earlier), []).append(abs(p.target - p.source))
    assert sum(any(8 <= g <= 12 for g in v) for v in per_source.values()) >= 3 * 50
    assert np.mean([len(v) == 2 for v in per_source.values()]) > 0.8  # jittered + small gap
    assert 0.35 < np.mean([p.source > p.target for p in pairs]) < 0.65  # backwards, as odometry
    assert max(abs(p.source_yaw_deg) for p in pairs) > 20
    # the training runs get these pairs: split_run_args passes every one of SPLIT_PAIRS
    options = recipe.split_run_args(epochs=1, stride=1, lr="1e-4", seed=0)
    assert options[options.index("--extra-gaps") + 1:][:12] == [str(g) for g in range(1, 13)]
    assert [_value(options, f"--{name.replace('_', '-')}") for name in recipe.SPLIT_PAIRS
            if name != "extra_gaps"] == ["10", "2", "30.0", "0.5"]


def test_simulate_splits_simulates_the_three_splits_and_trains_nothing(monkeypatch, tmp_path):
    simulated, calls = [], []
    monkeypatch.setattr(recipe, "simulate_split",
                        lambda root, drives: simulated.append((root, drives)))
    monkeypatch.setattr(recipe, "hregnet", lambda *args: calls.append(args))
    monkeypatch.setattr(recipe, "hregnet_train", lambda *args, **kwargs: calls.append(args))
    assert recipe.main(["--work", str(tmp_path), "--simulate-splits"]) == 0
    assert [(root, drives) for root, drives in simulated] == \
        [(tmp_path / "splits" / name, drives) for name, drives in (
            list(recipe.SPLITS.items()) + list(recipe.FRESH_TEST_SPLITS.items())
            + list(recipe.DENSE_TURN_SPLITS.items()))]
    assert calls == []


def test_the_soup_is_the_mean_of_the_runs_and_the_blend_moves_to_it_head_by_head(tmp_path):
    from hregnet_core.checkpoint import read_state_dict, save_checkpoint
    from hregnet_core.network import HRegNet

    torch.manual_seed(0)
    models = [HRegNet() for _ in range(3)]  # the blend, then two runs
    paths = [save_checkpoint(tmp_path / f"m{i}" / "best.safetensors", m, {"epoch": i})
             for i, m in enumerate(models)]
    blend, runs = paths[0], paths[1:]
    out = recipe.soup_blend(tmp_path, blend, runs)
    assert out == tmp_path / SOUP_BLEND / "best.safetensors"
    states = [read_state_dict(p)[0] for p in paths]
    soup = read_state_dict(tmp_path / recipe.SOUP_RUN / "best.safetensors")[0]
    floats = [k for k in soup if soup[k].is_floating_point()]
    for k in floats:
        mean = (states[1][k].double() + states[2][k].double()) / 2
        assert torch.allclose(soup[k].double(), mean, atol=1e-6)
    coarse_keys = [k for k in floats if k.startswith(recipe.SOUP_COARSE_HEAD)]
    assert coarse_keys and len(coarse_keys) < len(floats)
    state = read_state_dict(out)[0]
    for k in floats:
        share = 1.0 if k in coarse_keys else 0.2  # the coarse head all the way, the rest a fifth
        expected = (1 - share) * states[0][k].double() + share * soup[k].double()
        assert torch.allclose(state[k].double(), expected, atol=1e-6)
    # kept once written: a second call rewrites nothing
    stamps = [p.stat().st_mtime_ns for p in (out, tmp_path / recipe.SOUP_RUN / "best.safetensors")]
    assert recipe.soup_blend(tmp_path, blend, runs) == out
    assert [p.stat().st_mtime_ns for p in (
        out, tmp_path / recipe.SOUP_RUN / "best.safetensors")] == stamps


def test_a_written_blend_is_kept_on_resume(monkeypatch, tmp_path):
    blends = []
    monkeypatch.setattr(recipe, "blend_checkpoints", lambda *args: blends.append(args))
    arm = tmp_path / "run_splits_detector_heads" / "best.safetensors"
    start = tmp_path / "run_splits" / "best.safetensors"
    out = recipe.blend_arm(start, arm, recipe.DETECTOR_BLEND)
    assert out == tmp_path / "run_splits_detector_heads_blend" / "best.safetensors"
    assert blends == [(start, arm, 0.5, out)]
    out.parent.mkdir()
    out.touch()
    assert recipe.blend_arm(start, arm, recipe.DETECTOR_BLEND) == out
    assert len(blends) == 1


def test_the_recipe_chooses_with_the_inference_its_recorded_choices_were_made_with(
        monkeypatch, tmp_path):
    """The paper's solve and no retries, whatever the Registrar's defaults are now: the
    benchmark's options parse to them, and the real-pair gate's sweep gets them."""
    import argparse

    from hregnet_core.commands import benchmark

    captured = []
    monkeypatch.setattr(recipe, "hregnet_json",
                        lambda *args: captured.append(list(args)) or {"overall": {}})
    recipe.split_benchmark(tmp_path, "validation", tmp_path / "run" / "best.safetensors")
    parser = argparse.ArgumentParser()
    benchmark.add_arguments(parser)
    [args] = captured
    assert args[0] == "benchmark"
    parsed = parser.parse_args(args[1:])
    assert parsed.refinement == "paper"  # the paper's solves, no retries
    swept = {}
    monkeypatch.setattr("hregnet_core.training.card.real_pair_sweep",
                        lambda weights, shared, **settings: swept.update(settings)
                        or {"successful": 7})
    assert recipe.real_pair_registered(tmp_path / "w.safetensors") == 7
    assert swept == recipe.CHOICE_INFERENCE
