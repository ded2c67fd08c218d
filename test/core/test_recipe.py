"""The recipe: its comparison arm chains the paper's three stages from random weights; its
three splits of simulated drives are disjoint and simulated in a resumable step."""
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


def test_scratch_arm_trains_detector_then_descriptor_then_heads_without_the_authors_features(
        monkeypatch, tmp_path):
    calls = []
    monkeypatch.setattr(recipe, "hregnet", lambda *args: calls.append(list(args)))
    best = recipe.train_scratch_features(tmp_path / "sim_train", tmp_path)
    # None: the registration run, which has no --stage
    assert [_value(c, "--stage") for c in calls] == ["detector", "descriptor", None]
    assert not any("--init-features" in c for c in calls)
    outs = [Path(_value(c, "--out")) for c in calls]
    assert _value(calls[0], "--init-weights") is None
    assert [Path(_value(c, "--init-weights")) for c in calls[1:]] == \
        [o / "best.safetensors" for o in outs[:2]]
    assert best == outs[2] / "best.safetensors"
    # the heads use the default recipe's first run, so the two arms differ only in their features
    assert calls[2][calls[2].index("--epochs"):] == recipe.TRAIN_ARGS
    assert all(_value(c, "--train-sequences") == recipe.TRAIN_SEQUENCES[0] for c in calls)


def test_default_recipe_chains_its_runs_and_installs_the_second(monkeypatch, tmp_path):
    calls = []
    monkeypatch.setattr(recipe, "hregnet", lambda *args: calls.append(list(args)))
    monkeypatch.setattr(recipe, "simulate", lambda root, drives: None)
    installed = tmp_path / "installed.safetensors"
    monkeypatch.setattr(recipe, "DEFAULT_WEIGHTS", installed)
    monkeypatch.setattr(recipe.shutil, "copyfile",
                        lambda src, dst: calls.append(["copy", src, dst]))
    assert recipe.main(["--work", str(tmp_path), "--coarse-descriptor", "--no-splits"]) == 0
    trains = [c for c in calls if c[0] == "train"]
    assert [Path(_value(c, "--out")).name for c in trains] == ["run", "run_finetune",
                                                               "run_descriptor3", "run_coarse"]
    assert _value(trains[0], "--init-features").endswith("kitti_feats.pth")
    for earlier, later in zip(trains, trains[1:]):
        assert Path(_value(later, "--init-weights")) == \
            Path(_value(earlier, "--out")) / "best.safetensors"
    assert _value(trains[2], "--stage") == "descriptor" \
        and _value(trains[2], "--feature-layers") == "3"
    assert _value(trains[3], "--heads") == "coarse"
    benched = [Path(_value(c, "--weights")).parent.name for c in calls if c[0] == "benchmark"]
    assert benched == ["run_finetune", "run_coarse"]
    [copy] = [c for c in calls if c[0] == "copy"]
    assert Path(copy[1]) == tmp_path / "run_finetune" / "best.safetensors" and copy[2] == installed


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
    # The shipped weights' drives may share trajectories with training, never with the others.
    named["shipped recipe"] = _legacy_drives()
    for a in named:
        for b in named:
            if a >= b or {a, b} == {"shipped recipe", "training"}:
                continue
            assert not {d.seed for d in named[a]} & {d.seed for d in named[b]}, (a, b)
            if "shipped recipe" not in (a, b):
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

    # before them no validation drive was a 32-beam highway, the kind of the test drive tek04
    assert (True, 32) not in {kind(d) for d in recipe.TURN_STEP_SPLITS["validation"]}
    assert kind(next(d for d in recipe.SPLITS["test"] if d.sequence == "tek04")) == (True, 32)
    for split, drives in recipe.HIGHWAY_SPLITS.items():
        assert recipe.SPLITS[split] == recipe.TURN_STEP_SPLITS[split] + drives  # appended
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
    drives = [recipe.SplitDrive(f"p{k}", recipe.SPLIT_FRAMES, k) for k in range(3)]
    _fake_root(tmp_path, drives)
    pairs = recipe.split_pairs(tmp_path, drives, training=True)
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
    validation = recipe.split_pairs(tmp_path, drives, training=False)
    assert all(p.source_yaw_deg == 0.0 for p in validation)


def test_simulate_splits_simulates_the_three_splits_and_trains_nothing(monkeypatch, tmp_path):
    simulated, calls = [], []
    monkeypatch.setattr(recipe, "simulate_split",
                        lambda root, drives: simulated.append((root, drives)))
    monkeypatch.setattr(recipe, "hregnet", lambda *args: calls.append(args))
    assert recipe.main(["--work", str(tmp_path), "--simulate-splits"]) == 0
    assert [(root.name, drives) for root, drives in simulated] == \
        list(recipe.SPLITS.items()) + list(recipe.FRESH_TEST_SPLITS.items()) + \
        list(recipe.DENSE_TURN_SPLITS.items())
    assert calls == []


def test_splits_run_trains_on_training_chooses_on_validation_and_only_reports_test(monkeypatch,
                                                                                    tmp_path):
    calls, simulated, benchmarked = [], [], []
    monkeypatch.setattr(recipe, "hregnet", lambda *args: calls.append(list(args)))
    monkeypatch.setattr(recipe, "simulate", lambda root, drives: None)
    monkeypatch.setattr(recipe, "simulate_split", lambda root, drives: simulated.append(root.name))
    gated = []  # every candidate registers as many real-pair tries as the splits run
    monkeypatch.setattr(recipe, "real_pair_registered",
                        lambda weights: gated.append(Path(weights).parent.name) or 71)
    installed = tmp_path / "installed.safetensors"
    monkeypatch.setattr(recipe, "DEFAULT_WEIGHTS", installed)
    monkeypatch.setattr(recipe.shutil, "copyfile",
                        lambda src, dst: calls.append(["copy", src, dst]))
    monkeypatch.setattr(recipe, "blend_checkpoints", lambda *args: calls.append(["blend", *args]))
    # The shipped recipe's run wins on test, the splits run on validation: validation decides.
    recall = {("validation", "run_finetune"): 0.95, ("validation", "run_splits"): 0.99,
              ("validation", "run_splits_descriptor_heads"): 0.97,
              ("validation", "run_splits_yaw45"): 0.98,
              ("validation", "run_splits_fine_sup01"): 0.985,
              ("validation", "run_splits_fine_start"): 0.98,
              ("validation", "run_splits_detector_heads"): 0.985,
              ("validation", "run_splits_detector_heads_blend"): 0.98,
              ("test", "run_finetune"): 1.0, ("test", "run_splits"): 0.9,
              ("test", "run_splits_descriptor_heads"): 1.0, ("test", "run_splits_yaw45"): 1.0,
              ("test", "run_splits_fine_sup01"): 1.0, ("test", "run_splits_fine_start"): 1.0}

    # With the sharp-turn validation drives the sharp-turn drives' arm beats the splits run.
    turns_recall = {"run_splits": 0.97, recipe.TURN_DRIVES_RUN: 0.98,
                    f"{recipe.TURN_DRIVES_RUN}_blend": 0.975}
    sharp = {d.sequence for d in recipe.TURN_SPLITS["validation"]}
    recall[("test", recipe.TURN_DRIVES_RUN)] = 0.9
    # With the highway drives too, the blend of the arm that trains on them wins; then the
    # arm trained on every drive together beats it, and the fine heads' arm beats that.
    highway_run, all_run = recipe.HIGHWAY_DRIVES_RUN, recipe.ALL_DRIVES_RUN
    fine_run = recipe.ALL_DRIVES_FINE_RUN
    all_recall = {"run_splits": 0.96, recipe.TURN_DRIVES_RUN: 0.965,
                  f"{recipe.TURN_DRIVES_RUN}_blend": 0.97, highway_run: 0.968,
                  f"{highway_run}_blend": 0.975, all_run: 0.98, f"{all_run}_blend": 0.972,
                  fine_run: 0.985, f"{fine_run}_blend": 0.982}
    highways = {d.sequence for d in recipe.HIGHWAY_SPLITS["validation"]}
    recall[("test", fine_run)], recall[("fresh_test", fine_run)] = 0.9, 0.8

    def benchmark(*args):
        root, weights = Path(args[1]), Path(_value(list(args), "--weights"))
        sequences = list(args[args.index("--sequences") + 1:args.index("--gaps")])
        assert sequences in [[d.sequence for d in splits[root.name]] for splits in (
            recipe.SPLITS, recipe.TURN_STEP_SPLITS, recipe.BASE_SPLITS,
            recipe.FRESH_TEST_SPLITS) if root.name in splits]
        assert _value(list(args), "--gaps") == "10"
        with_turns, with_all = bool(sharp & set(sequences)), bool(highways & set(sequences))
        assert with_turns or not with_all
        benchmarked.append((root.name + ("+all" if with_all else "+turns" if with_turns else ""),
                            weights.parent.name))
        if with_all:
            return {"overall": {"recall": all_recall[weights.parent.name], "rte_mean_m": 0.1}}
        if with_turns:
            return {"overall": {"recall": turns_recall[weights.parent.name], "rte_mean_m": 0.1}}
        # the sharp turns' runs from the blend and their soup score below the splits run
        score = recall.get((root.name, weights.parent.name))
        if score is None and weights.parent.name.startswith("run_splits_blend_turns"):
            score = 0.9
        return {"overall": {"recall": score, "rte_mean_m": 0.1}}

    monkeypatch.setattr(recipe, "hregnet_json", benchmark)
    assert recipe.main(["--work", str(tmp_path), "--processes", "1", "--all-drives-arm"]) == 0
    # the three splits, then the sharp-turn drives', the highway drives' and every drive's
    # (twice: both heads' arms) training and validation drives (simulate_split skips those
    # simulated before)
    assert simulated == ["training", "validation", "test", "fresh_test", "dense_turns"] + \
        ["training", "validation"] * 4
    soup = recipe.SOUP_RUN
    assert gated == ["run_splits", "run_finetune", "run_splits_descriptor_heads",
                     "run_splits_yaw45", "run_splits_fine_sup01", "run_splits_fine_start",
                     "run_splits_detector_heads", "run_splits_detector_heads_blend",
                     "run_splits_blend_turns", "run_splits_blend_turns_blend",
                     "run_splits_blend_turns_seed13", "run_splits_blend_turns_seed13_blend",
                     f"{soup}_0.20", f"{soup}_0.30", f"{soup}_0.40", f"{soup}_0.50",
                     f"{soup}_0.67", soup, f"{soup}_coarse1.00_fine0.00",
                     f"{soup}_coarse1.00_fine0.20", f"{soup}_coarse1.00_fine0.30",
                     f"{soup}_coarse0.20_fine0.50", f"{soup}_coarse0.20_fine1.00",
                     "run_splits", recipe.TURN_DRIVES_RUN, f"{recipe.TURN_DRIVES_RUN}_blend",
                     "run_splits", highway_run, f"{highway_run}_blend",
                     "run_splits", all_run, f"{all_run}_blend",
                     "run_splits", fine_run, f"{fine_run}_blend"]
    [splits_run] = [c for c in calls if c[0] == "train" and Path(_value(c, "--out")).name
                    == "run_splits"]
    assert [Path(r).name for r in splits_run[1:3]] == ["training", "validation"]
    assert Path(_value(splits_run, "--init-weights")) == \
        tmp_path / "run_finetune" / "best.safetensors"
    sequences = splits_run[splits_run.index("--train-sequences") + 1:
                           splits_run.index("--val-sequences")]
    assert sequences == [d.sequence for d in recipe.BASE_SPLITS["training"]]
    assert _value(splits_run, "--val-sequences") == recipe.SPLITS["validation"][0].sequence
    assert not {d.sequence for d in recipe.TURN_SPLITS["training"]} & set(sequences)
    extra = splits_run[splits_run.index("--extra-gaps") + 1:][:12]
    assert extra == [str(g) for g in range(1, 13)]
    # the descriptor arm: descriptors from the splits run, then heads on those descriptors
    by_out = {Path(_value(c, "--out")).name: c for c in calls if c[0] == "train"}
    descriptors, heads = by_out["run_splits_descriptors"], by_out["run_splits_descriptor_heads"]
    assert _value(descriptors, "--stage") == "descriptor" and "--feature-layers" not in descriptors
    assert _value(descriptors, "--descriptor-loss") == "matching"
    assert Path(_value(descriptors, "--init-weights")) == \
        tmp_path / "run_splits" / "best.safetensors"
    assert _value(heads, "--stage") is None and Path(_value(heads, "--init-weights")) == \
        tmp_path / "run_splits_descriptors" / "best.safetensors"
    assert [Path(r).name for r in heads[1:3]] == ["training", "validation"]
    # the detector arm: detectors from the splits run, then heads on them; then its blend
    detector, detector_heads = (by_out[name] for name in recipe.DETECTOR_ARM_RUNS)
    assert Path(_value(detector, "--init-weights")) == tmp_path / "run_splits" / "best.safetensors"
    blend = next(c for c in calls if c[0] == "blend")
    assert blend[1:] == [tmp_path / "run_splits" / "best.safetensors",
                         tmp_path / "run_splits_detector_heads" / "best.safetensors",
                         recipe.DETECTOR_BLEND,
                         tmp_path / "run_splits_detector_heads_blend" / "best.safetensors"]
    # the wider yaw: the splits run's heads further, with the wider source yaw
    wide = by_out["run_splits_yaw45"]
    assert Path(_value(wide, "--init-weights")) == tmp_path / "run_splits" / "best.safetensors"
    assert float(_value(wide, "--rotation-aug-deg")) == recipe.WIDE_YAW_DEG > \
        float(_value(splits_run, "--rotation-aug-deg"))
    assert _value(wide, "--stage") is None and [Path(r).name for r in wide[1:3]] == \
        ["training", "validation"]
    # the supervised fine matchers: the splits run's fine heads only, with the matcher loss,
    # on the wider yaw's pairs and its feature cache; each run from the one before at a
    # tighter inlier distance, the last the candidate
    runs = [by_out[name] for name in ("run_splits_fine_sup", "run_splits_fine_sup02",
                                      "run_splits_fine_sup01")]
    starts = [Path(_value(run, "--init-weights")) for run in runs]
    assert starts == [tmp_path / name / "best.safetensors"
                      for name in ("run_splits", "run_splits_fine_sup", "run_splits_fine_sup02")]
    inliers = [float(_value(run, "--matcher-inlier-m")) for run in runs]
    assert inliers == sorted(inliers, reverse=True) and len(set(inliers)) == 3
    for run in runs:
        assert run[run.index("--heads") + 1:][:3] == ["fine2", "fine1", "--matcher-loss-weight"]
        assert float(_value(run, "--matcher-loss-weight")) > 0
        assert Path(_value(run, "--cache-dir")) == \
            tmp_path / "run_splits_yaw45" / "feature_cache"
        assert _value(run, "--rotation-aug-deg") == _value(wide, "--rotation-aug-deg")
        assert [Path(r).name for r in run[1:3]] == ["training", "validation"]
    assert "--matcher-loss-weight" not in wide
    # the moved starts: one more run of the fine heads, from the supervised arm's last run,
    # on the same pairs and cache, with the fine layers also started from a moved truth
    start = by_out["run_splits_fine_start"]
    assert Path(_value(start, "--init-weights")) == \
        tmp_path / "run_splits_fine_sup01" / "best.safetensors"
    noise = start[start.index("--fine-start-noise") + 1:][:2]
    assert [float(v) for v in noise] == list(recipe.FINE_START_NOISE) and min(
        recipe.FINE_START_NOISE) > 0
    assert _value(start, "--cache-dir") == _value(runs[-1], "--cache-dir")
    assert _value(start, "--matcher-inlier-m") == _value(runs[-1], "--matcher-inlier-m")
    assert start[start.index("--heads") + 1:][:2] == ["fine2", "fine1"]
    assert all("--fine-start-noise" not in run for run in runs)
    # every candidate on validation first; test once, for the chosen one, after the choice
    assert benchmarked == [("validation", "run_finetune"), ("validation", "run_splits"),
                           ("validation", "run_splits_descriptor_heads"),
                           ("validation", "run_splits_yaw45"),
                           ("validation", "run_splits_fine_sup01"),
                           ("validation", "run_splits_fine_start"),
                           ("validation", "run_splits_detector_heads"),
                           *[("validation", run) for run in gated[7:-12]],
                           ("validation+turns", "run_splits"),
                           ("validation+turns", recipe.TURN_DRIVES_RUN),
                           ("validation+turns", f"{recipe.TURN_DRIVES_RUN}_blend"),
                           *[("validation+all", run) for run in (
                               "run_splits", recipe.TURN_DRIVES_RUN,
                               f"{recipe.TURN_DRIVES_RUN}_blend", highway_run,
                               f"{highway_run}_blend")],
                           *[("validation+all", run) for run in (
                               "run_splits", recipe.TURN_DRIVES_RUN,
                               f"{recipe.TURN_DRIVES_RUN}_blend", highway_run,
                               f"{highway_run}_blend", all_run, f"{all_run}_blend")],
                           *[("validation+all", run) for run in (
                               "run_splits", recipe.TURN_DRIVES_RUN,
                               f"{recipe.TURN_DRIVES_RUN}_blend", highway_run,
                               f"{highway_run}_blend", all_run, f"{all_run}_blend", fine_run,
                               f"{fine_run}_blend")],
                           ("test", fine_run), ("fresh_test", fine_run)]
    # the sharp-turn drives' arm: the winner's coarse head on the sharp-turn drives only, its
    # best epoch by the sharp-turn validation drives' loss, then blended with the winner
    turn_run = by_out[recipe.TURN_DRIVES_RUN]
    assert Path(_value(turn_run, "--init-weights")) == tmp_path / "run_splits" / "best.safetensors"
    assert turn_run[turn_run.index("--heads") + 1:] == ["coarse"]
    trained_on = turn_run[turn_run.index("--train-sequences") + 1:
                          turn_run.index("--val-sequences")]
    assert trained_on == [d.sequence for d in recipe.TURN_SPLITS["training"]]
    assert turn_run[turn_run.index("--val-sequences") + 1:turn_run.index("--out")] == \
        [d.sequence for d in recipe.TURN_SPLITS["validation"]]
    assert _value(turn_run, "--stride") == "1"
    # the highway drives' arm: the same from the same winner, the highway drives added after
    # the sharp-turn ones (so the same seed draws their pairs again, from the same cache)
    highway = by_out[highway_run]
    assert Path(_value(highway, "--init-weights")) == tmp_path / "run_splits" / "best.safetensors"
    assert highway[highway.index("--train-sequences") + 1:highway.index("--val-sequences")] == \
        trained_on + [d.sequence for d in recipe.HIGHWAY_SPLITS["training"]]
    assert highway[highway.index("--val-sequences") + 1:highway.index("--out")] == \
        [d.sequence for d in recipe.TURN_SPLITS["validation"] + recipe.HIGHWAY_SPLITS["validation"]]
    assert Path(_value(highway, "--cache-dir")) == \
        tmp_path / recipe.TURN_DRIVES_RUN / "feature_cache"
    start = highway.index("--init-weights") + 2
    assert highway[start:] == ["--cache-dir", _value(highway, "--cache-dir"), *turn_run[
        turn_run.index("--init-weights") + 2:]]  # the same options, seed and heads
    # every drive together: the same winner's coarse head on the training drives of all three
    # kinds, validated on every validation drive, with the sharp-turn arm's cache, every
    # ALL_DRIVES_STRIDE-th frame plus the sharp turns twice, one epoch
    together = by_out[all_run]
    assert Path(_value(together, "--init-weights")) == \
        tmp_path / "run_splits" / "best.safetensors"
    assert together[together.index("--train-sequences") + 1:
                    together.index("--val-sequences")] == \
        [d.sequence for d in recipe.SPLITS["training"]]
    assert together[together.index("--val-sequences") + 1:together.index("--out")] == \
        [d.sequence for d in recipe.SPLITS["validation"]]
    assert _value(together, "--cache-dir") == _value(highway, "--cache-dir")
    assert together[together.index("--heads") + 1:] == ["coarse"]
    assert _value(together, "--epochs") == "1"
    assert int(_value(together, "--stride")) == recipe.ALL_DRIVES_STRIDE > 1
    assert float(_value(together, "--turn-deg")) == recipe.TURN_ARM_DEG
    assert int(_value(together, "--turn-repeat")) == recipe.TURN_ARM_REPEAT > 1
    assert _value(together, "--seed") not in {_value(turn_run, "--seed"),
                                              _value(splits_run, "--seed")}
    # the fine heads on every drive: the same from the same winner, its fine heads instead
    fine = by_out[fine_run]
    assert fine[fine.index("--heads") + 1:] == ["fine2", "fine1"]
    assert fine[:fine.index("--out")] == together[:together.index("--out")]
    assert fine[fine.index("--init-weights"):fine.index("--heads")] == \
        together[together.index("--init-weights"):together.index("--heads")]
    turn_blend, highway_blend, all_blend, fine_blend = \
        [c for c in calls if c[0] == "blend"][-4:]
    for blend, run in ((turn_blend, recipe.TURN_DRIVES_RUN), (highway_blend, highway_run),
                       (all_blend, all_run), (fine_blend, fine_run)):
        assert blend[1:] == [tmp_path / "run_splits" / "best.safetensors",
                             tmp_path / run / "best.safetensors", recipe.TURN_BLEND,
                             tmp_path / f"{run}_blend" / "best.safetensors"]
    [copy] = [c for c in calls if c[0] == "copy"]
    assert Path(copy[1]) == tmp_path / fine_run / "best.safetensors"
    assert (tmp_path / f"benchmark_test_{fine_run}.json").is_file()
    # the chosen one is reported on the base test drives, then apart on the fresh ones
    fresh = json.loads((tmp_path / f"benchmark_fresh_test_{fine_run}.json").read_text())
    assert fresh["overall"]["recall"] == 0.8
    assert (tmp_path / "benchmark_validation_turns_run_splits.json").is_file()
    assert (tmp_path / "benchmark_validation_all_run_splits.json").is_file()
    assert not any(c[0] == "train" and any("test" == Path(a).name for a in c) for c in calls)


def test_recipe_resumes_training_without_redoing_finished_runs_or_epochs(monkeypatch, tmp_path):
    import torch

    calls = []
    monkeypatch.setattr(recipe, "hregnet", lambda *args: calls.append(list(args)))
    monkeypatch.setattr(recipe, "simulate", lambda root, drives: None)
    # the first run finished all 9 epochs; the fine-tuning run was stopped after 2 of 5
    for name, epoch in (("run", 9), ("run_finetune", 2)):
        (tmp_path / name).mkdir()
        torch.save({"epoch": epoch}, tmp_path / name / "last_state.pt")
        (tmp_path / name / "best.safetensors").touch()
    assert recipe.main(["--work", str(tmp_path), "--no-splits", "--no-install"]) == 0
    [train] = [c for c in calls if c[0] == "train"]
    assert Path(_value(train, "--out")).name == "run_finetune" and train[-1] == "--resume"


def _stubbed_recipe(monkeypatch, tmp_path, *argv, recall=lambda run: 0.9,
                    real_pair=lambda run: 71, turn_drives=False):
    """``recipe.main(--work tmp_path --processes 1 --no-turn-drives-arm *argv)`` (the arms
    before the sharp-turn drives' one; ``turn_drives``: without ``--no-turn-drives-arm``)
    with training, simulation and benchmarks stubbed
    (``recall(run folder)`` scores a benchmark, ``real_pair(run folder)`` counts its real-pair
    sweep): the ``hregnet`` calls it made and the (root, run folder) of each benchmark, in
    order."""
    calls, benchmarked = [], []
    monkeypatch.setattr(recipe, "real_pair_registered",
                        lambda weights: real_pair(Path(weights).parent.name))
    monkeypatch.setattr(recipe, "hregnet", lambda *args: calls.append(list(args)))
    monkeypatch.setattr(recipe, "simulate", lambda root, drives: None)
    monkeypatch.setattr(recipe, "simulate_split", lambda root, drives: None)
    monkeypatch.setattr(recipe, "blend_checkpoints", lambda *args: calls.append(["blend", *args]))

    def benchmark(*args):
        run = Path(_value(list(args), "--weights")).parent.name
        benchmarked.append((Path(args[1]).name, run))
        return {"overall": {"recall": recall(run), "rte_mean_m": 0.1}}

    monkeypatch.setattr(recipe, "hregnet_json", benchmark)
    skip = [] if turn_drives else ["--no-turn-drives-arm"]
    assert recipe.main(["--work", str(tmp_path), "--processes", "1", *skip, *argv]) == 0
    return calls, benchmarked


def test_no_highway_drives_arm_installs_the_choice_with_the_sharp_turn_drives(monkeypatch,
                                                                             tmp_path):
    # the sharp-turn arm scores best; without the highway step (and without --all-drives-arm)
    # nothing else is trained or benchmarked on the highway drives, and the sharp-turn step's
    # choice is the one tested
    calls, benchmarked = _stubbed_recipe(
        monkeypatch, tmp_path, "--no-descriptor-arm", "--no-wide-yaw-arm",
        "--no-fine-supervised-arm", "--no-detector-arm", "--no-highway-drives-arm",
        "--no-all-drives-fine-arm", "--no-install",
        recall=lambda run: 0.99 if run == recipe.TURN_DRIVES_RUN else 0.9, turn_drives=True)
    trained = [Path(_value(c, "--out")).name for c in calls if c[0] == "train"]
    assert recipe.TURN_DRIVES_RUN in trained and recipe.HIGHWAY_DRIVES_RUN not in trained
    assert benchmarked[-2:] == [(split, recipe.TURN_DRIVES_RUN) for split in ("test", "fresh_test")]
    assert not any(run.startswith(recipe.HIGHWAY_DRIVES_RUN) for _, run in benchmarked)
    assert recipe.ALL_DRIVES_RUN not in trained
    assert not list(tmp_path.glob("benchmark_validation_all_*.json"))


def test_no_highway_drives_arm_still_trains_every_drive_together_and_chooses_on_all(
        monkeypatch, tmp_path):
    # without the highway arm, the all-drives arm (when asked for) still trains from the
    # winner and competes with the winner and the sharp-turn candidates on every validation drive
    calls, benchmarked = _stubbed_recipe(
        monkeypatch, tmp_path, "--no-descriptor-arm", "--no-wide-yaw-arm",
        "--no-fine-supervised-arm", "--no-detector-arm", "--no-highway-drives-arm",
        "--all-drives-arm", "--no-all-drives-fine-arm", "--no-install",
        recall=lambda run: 0.99 if run == f"{recipe.ALL_DRIVES_RUN}_blend" else 0.9,
        turn_drives=True)
    trained = [Path(_value(c, "--out")).name for c in calls if c[0] == "train"]
    assert recipe.HIGHWAY_DRIVES_RUN not in trained and trained[-1] == recipe.ALL_DRIVES_RUN
    assert benchmarked[-2:] == [(split, f"{recipe.ALL_DRIVES_RUN}_blend")
                                for split in ("test", "fresh_test")]
    # (the first choice is the shipped recipe's run: with every score equal the first wins)
    assert [run for _, run in benchmarked[-7:-2]] == [
        "run_finetune", recipe.TURN_DRIVES_RUN, f"{recipe.TURN_DRIVES_RUN}_blend",
        recipe.ALL_DRIVES_RUN, f"{recipe.ALL_DRIVES_RUN}_blend"]
    assert [p.name for p in sorted(tmp_path.glob("benchmark_validation_all_*.json"))] == [
        f"benchmark_validation_all_{run}.json" for run in sorted([
            "run_finetune", recipe.TURN_DRIVES_RUN, f"{recipe.TURN_DRIVES_RUN}_blend",
            recipe.ALL_DRIVES_RUN, f"{recipe.ALL_DRIVES_RUN}_blend"])]


def test_the_fine_heads_arm_trains_them_on_the_coarse_arms_pairs_and_chooses_on_all(
        monkeypatch, tmp_path):
    # with the coarse head's arm asked for: it, then the fine heads' (the default) on the same
    # pairs (seed, strides, sharp turns and cache alike) from the same winner; its blend scores
    # best on every validation drive, so it is installed and reported on test, then fresh test
    fine_run = recipe.ALL_DRIVES_FINE_RUN
    calls, benchmarked = _stubbed_recipe(
        monkeypatch, tmp_path, "--no-descriptor-arm", "--no-wide-yaw-arm",
        "--no-fine-supervised-arm", "--no-detector-arm", "--no-highway-drives-arm",
        "--all-drives-arm", "--no-install",
        recall=lambda run: 0.99 if run == f"{fine_run}_blend" else 0.9, turn_drives=True)
    runs = {Path(_value(c, "--out")).name: c for c in calls if c[0] == "train"}
    assert list(runs)[-2:] == [recipe.ALL_DRIVES_RUN, fine_run]
    coarse, fine = runs[recipe.ALL_DRIVES_RUN], runs[fine_run]
    assert _value(fine, "--init-weights") == _value(coarse, "--init-weights")
    assert fine[fine.index("--heads") + 1:] == ["fine2", "fine1"]
    assert coarse[coarse.index("--heads") + 1:] == ["coarse"]
    # everything but the run folder and the heads is the coarse arm's
    strip = [fine_run, recipe.ALL_DRIVES_RUN, "coarse", "fine2", "fine1"]
    assert [a for a in fine if Path(a).name not in strip] == \
        [a for a in coarse if Path(a).name not in strip]
    assert benchmarked[-2:] == [(split, f"{fine_run}_blend") for split in ("test", "fresh_test")]
    assert [run for _, run in benchmarked[-9:-2]] == [
        "run_finetune", recipe.TURN_DRIVES_RUN, f"{recipe.TURN_DRIVES_RUN}_blend",
        recipe.ALL_DRIVES_RUN, f"{recipe.ALL_DRIVES_RUN}_blend", fine_run, f"{fine_run}_blend"]
    # --no-all-drives-fine-arm leaves it out
    (tmp_path / "without").mkdir()
    calls, _ = _stubbed_recipe(
        monkeypatch, tmp_path / "without", "--no-descriptor-arm", "--no-wide-yaw-arm",
        "--no-fine-supervised-arm", "--no-detector-arm", "--no-highway-drives-arm",
        "--all-drives-arm", "--no-all-drives-fine-arm", "--no-install", turn_drives=True)
    assert fine_run not in [Path(_value(c, "--out")).name for c in calls if c[0] == "train"]


def test_without_the_arms_the_two_head_runs_are_the_candidates(monkeypatch, tmp_path):
    calls, benchmarked = _stubbed_recipe(monkeypatch, tmp_path, "--no-descriptor-arm",
                                         "--no-wide-yaw-arm", "--no-fine-supervised-arm",
                                         "--no-detector-arm", "--no-install")
    outs = [Path(_value(c, "--out")).name for c in calls if c[0] == "train"]
    assert outs == ["run", "run_finetune", "run_splits"]
    assert [b for b in benchmarked if b[0] == "validation"] == \
        [("validation", "run_finetune"), ("validation", "run_splits")]


def test_no_fine_start_arm_keeps_the_supervised_fine_matchers_as_the_last_candidate(
        monkeypatch, tmp_path):
    calls, benchmarked = _stubbed_recipe(monkeypatch, tmp_path, "--no-descriptor-arm",
                                         "--no-wide-yaw-arm", "--no-fine-start-arm",
                                         "--no-detector-arm", "--no-install")
    outs = [Path(_value(c, "--out")).name for c in calls if c[0] == "train"]
    assert outs[-1] == "run_splits_fine_sup01" and recipe.FINE_START_RUN not in outs
    assert [b for b in benchmarked if b[0] == "validation"][-1] == \
        ("validation", "run_splits_fine_sup01")


def test_the_detector_arm_is_gated_out_and_its_blend_with_the_splits_run_is_chosen(
        monkeypatch, tmp_path):
    monkeypatch.setattr(recipe, "DEFAULT_WEIGHTS", tmp_path / "installed.safetensors")
    copies = []
    monkeypatch.setattr(recipe.shutil, "copyfile", lambda src, dst: copies.append(Path(src)))
    # as measured (MODEL_CARD.md): the arm scores best on validation and registers fewer
    # real-pair tries than the splits run; its blend registers as many and scores next
    recalls = {"run_splits_detector_heads": 1.0, "run_splits_detector_heads_blend": 0.95}
    sweeps = {"run_splits_detector_heads": 59, "run_splits_detector_heads_blend": 71}
    calls, benchmarked = _stubbed_recipe(
        monkeypatch, tmp_path, "--no-descriptor-arm", "--no-wide-yaw-arm",
        "--no-fine-supervised-arm", "--no-blend-turn-arm",
        recall=lambda run: recalls.get(run, 0.9), real_pair=lambda run: sweeps.get(run, 71))
    by_out = {Path(_value(c, "--out")).name: c for c in calls if c[0] == "train"}
    detector, heads = (by_out[name] for name in recipe.DETECTOR_ARM_RUNS)
    # the detectors from the splits run (their BatchNorms kept), then all three heads on
    # those features, in their own feature cache
    assert _value(detector, "--stage") == "detector" and "--freeze-batchnorm" in detector
    assert Path(_value(detector, "--init-weights")) == tmp_path / "run_splits" / "best.safetensors"
    assert _value(heads, "--stage") is None and "--heads" not in heads
    assert "--cache-dir" not in heads
    assert Path(_value(heads, "--init-weights")) == \
        tmp_path / "run_splits_detector" / "best.safetensors"
    assert [Path(r).name for r in heads[1:3]] == ["training", "validation"]
    # the blend: after the heads, from the splits run towards the arm
    [blend] = [c for c in calls if c[0] == "blend"]
    assert calls.index(blend) > calls.index(heads)
    assert blend[1:3] == [tmp_path / "run_splits" / "best.safetensors",
                          tmp_path / "run_splits_detector_heads" / "best.safetensors"]
    assert 0 < blend[3] == recipe.DETECTOR_BLEND < 1
    # the arm is out at the gate, never benchmarked; the blend wins validation, goes to test
    # and is installed
    assert not any(run == "run_splits_detector_heads" for _, run in benchmarked)
    assert benchmarked[-3:] == [("validation", "run_splits_detector_heads_blend"),
                                ("test", "run_splits_detector_heads_blend"),
                                ("fresh_test", "run_splits_detector_heads_blend")]
    assert copies == [tmp_path / "run_splits_detector_heads_blend" / "best.safetensors"]


def test_no_detector_arm_trains_neither_the_arm_nor_its_blend(monkeypatch, tmp_path):
    calls, benchmarked = _stubbed_recipe(monkeypatch, tmp_path, "--no-install",
                                         "--no-detector-arm")
    outs = {Path(_value(c, "--out")).name for c in calls if c[0] == "train"}
    assert not set(recipe.DETECTOR_ARM_RUNS) & outs
    assert not any(c[0] == "blend" for c in calls)
    assert not any(run.startswith("run_splits_detector") for _, run in benchmarked)


def test_the_turn_arm_and_its_control_differ_only_in_the_oversampling_and_are_candidates(
        monkeypatch, tmp_path):
    calls, benchmarked = _stubbed_recipe(
        monkeypatch, tmp_path, "--no-descriptor-arm", "--no-wide-yaw-arm",
        "--no-fine-supervised-arm", "--no-install", "--turn-arm",
        recall=lambda run: 1.0 if run == recipe.TURN_ARM_RUN else 0.9)
    by_out = {Path(_value(c, "--out")).name: c for c in calls if c[0] == "train"}
    arm, control = by_out[recipe.TURN_ARM_RUN], by_out[recipe.TURN_CONTROL_RUN]
    for run in arm, control:
        assert Path(_value(run, "--init-weights")) == tmp_path / "run_splits" / "best.safetensors"
        assert Path(_value(run, "--cache-dir")) == \
            tmp_path / recipe.TURN_ARM_RUN / "feature_cache"
    assert float(_value(arm, "--turn-deg")) == recipe.TURN_ARM_DEG
    assert int(_value(arm, "--turn-repeat")) == recipe.TURN_ARM_REPEAT
    assert "--turn-deg" not in control
    def without(run, *options):  # the run's arguments less these options and their values
        drop = {i + k for i, a in enumerate(run) if a in options for k in (0, 1)}
        return [a for i, a in enumerate(run) if i not in drop]

    assert without(arm, "--out", "--turn-deg", "--turn-repeat") == without(control, "--out")
    validated = [run for split, run in benchmarked if split == "validation"]
    assert {recipe.TURN_ARM_RUN, recipe.TURN_CONTROL_RUN} <= set(validated)
    assert ("test", recipe.TURN_ARM_RUN) in benchmarked  # the best on validation goes to test


def test_the_blend_turn_arm_trains_the_turns_run_from_the_blend_at_two_seeds_and_blends_each(
        monkeypatch, tmp_path):
    first, second = recipe.BLEND_TURN_RUNS
    recalls = {f"{second}_blend": 1.0}
    calls, benchmarked = _stubbed_recipe(
        monkeypatch, tmp_path, "--no-descriptor-arm", "--no-wide-yaw-arm",
        "--no-fine-supervised-arm", "--no-install",
        recall=lambda run: recalls.get(run, 0.9))
    by_out = {Path(_value(c, "--out")).name: c for c in calls if c[0] == "train"}
    detector_blend = tmp_path / "run_splits_detector_heads_blend" / "best.safetensors"
    blends = [c for c in calls if c[0] == "blend"]
    for name, seed in recipe.BLEND_TURN_RUNS.items():
        arm = by_out[name]
        # from the detector arm's blend, on the sharp turns' pairs at its own seed, in the
        # first run's feature cache (the blend's detectors are not the splits run's)
        assert Path(_value(arm, "--init-weights")) == detector_blend
        assert Path(_value(arm, "--cache-dir")) == tmp_path / first / "feature_cache"
        assert _value(arm, "--seed") == str(seed)
        rest = arm[arm.index("--cache-dir") + 2:]
        assert rest == recipe.split_turn_args(seed)
        # then blended back from the detector arm's blend towards it
        [back] = [b for b in blends if b[2] == tmp_path / name / "best.safetensors"
                  and b[1] == detector_blend]
        assert back[1:] == [detector_blend, tmp_path / name / "best.safetensors",
                            recipe.TURN_BLEND, tmp_path / f"{name}_blend" / "best.safetensors"]
        assert calls.index(back) > calls.index(arm)
    assert by_out[first] != by_out[second]
    # the two runs averaged after both trained, then the blend moved towards the average
    soup = tmp_path / recipe.SOUP_RUN / "best.safetensors"
    [average] = [b for b in blends if b[-1] == soup]
    assert average[1:4] == [tmp_path / first / "best.safetensors",
                            tmp_path / second / "best.safetensors", 0.5]
    assert calls.index(average) > calls.index(by_out[second])
    towards = [b for b in blends if b[2] == soup]
    whole, apart = (towards[:len(recipe.SOUP_FRACTIONS) - 1],
                    towards[len(recipe.SOUP_FRACTIONS) - 1:])
    assert [b[1] for b in towards] == [detector_blend] * len(towards)
    assert [b[3] for b in whole] == list(recipe.SOUP_FRACTIONS[:-1])
    assert all(len(b) == 5 for b in whole)
    # heads apart: the coarse head at its own fraction, the rest at the blend's fraction
    assert [(b[5], b[3]) for b in apart] == [({recipe.SOUP_COARSE_HEAD: coarse}, rest)
                                             for coarse, rest in recipe.SOUP_HEAD_PARTS]
    assert len({b[4] for b in towards} | {soup}) == len(towards) + 1
    validated = [run for split, run in benchmarked if split == "validation"]
    assert {first, f"{first}_blend", second, f"{second}_blend"} <= set(validated)
    assert {Path(b[4]).parent.name for b in towards} | {recipe.SOUP_RUN} <= set(validated)
    assert benchmarked[-2:] == [("test", f"{second}_blend"), ("fresh_test", f"{second}_blend")]


@pytest.mark.parametrize("skip", ["--no-detector-arm", "--no-blend-turn-arm"])
def test_no_detector_arm_or_no_blend_turn_arm_trains_no_turns_run_from_the_blend(
        monkeypatch, tmp_path, skip):
    calls, benchmarked = _stubbed_recipe(monkeypatch, tmp_path, "--no-install", skip)
    outs = {Path(_value(c, "--out")).name for c in calls if c[0] == "train"}
    assert not set(recipe.BLEND_TURN_RUNS) & outs
    assert not any(run.startswith("run_splits_blend_turns") for _, run in benchmarked)
    assert ("run_splits_detector_heads" in outs) == (skip == "--no-blend-turn-arm")


def test_the_soup_is_the_mean_of_the_runs_and_its_candidates_lie_between_it_and_the_blend(
        tmp_path):
    from hregnet_core.checkpoint import read_state_dict, save_checkpoint
    from hregnet_core.network import HRegNet

    torch.manual_seed(0)
    models = [HRegNet() for _ in range(4)]  # the blend, then three runs
    paths = [save_checkpoint(tmp_path / f"m{i}" / "best.safetensors", m, {"epoch": i})
             for i, m in enumerate(models)]
    blend, runs = paths[0], paths[1:]
    candidates = recipe.soup_candidates(tmp_path, blend, runs)
    whole = candidates[:len(recipe.SOUP_FRACTIONS)]
    assert len(candidates) == len(recipe.SOUP_FRACTIONS) + len(recipe.SOUP_HEAD_PARTS) \
        == len(set(candidates))
    states = [read_state_dict(p)[0] for p in paths]
    soup = read_state_dict(whole[-1])[0]
    floats = [k for k in soup if soup[k].is_floating_point()]
    for k in floats:
        mean = sum(state[k].double() for state in states[1:]) / len(runs)
        assert torch.allclose(soup[k].double(), mean, atol=1e-6)
    for fraction, candidate in zip(recipe.SOUP_FRACTIONS, whole):
        state = read_state_dict(candidate)[0]
        for k in floats:
            expected = (1 - fraction) * states[0][k].double() + fraction * soup[k].double()
            assert torch.allclose(state[k].double(), expected, atol=1e-6)
    coarse_keys = [k for k in floats if k.startswith(recipe.SOUP_COARSE_HEAD)]
    assert coarse_keys and len(coarse_keys) < len(floats)
    for (coarse, rest), candidate in zip(recipe.SOUP_HEAD_PARTS,
                                         candidates[len(recipe.SOUP_FRACTIONS):]):
        state = read_state_dict(candidate)[0]
        for k in floats:
            fraction = coarse if k in coarse_keys else rest
            expected = (1 - fraction) * states[0][k].double() + fraction * soup[k].double()
            assert torch.allclose(state[k].double(), expected, atol=1e-6)
    assert any(not torch.equal(soup[k], states[1][k]) for k in floats)
    # kept once written: a second call rewrites nothing
    stamps = [c.stat().st_mtime_ns for c in candidates]
    assert recipe.soup_candidates(tmp_path, blend, runs) == candidates
    assert [c.stat().st_mtime_ns for c in candidates] == stamps
    # one run: its average is itself
    one_run = recipe.soup_candidates(tmp_path / "one", blend, runs[:1])
    one = read_state_dict(one_run[len(recipe.SOUP_FRACTIONS) - 1])[0]
    assert all(torch.equal(one[k], states[1][k]) for k in floats)


def test_a_candidate_that_registers_fewer_real_pair_tries_than_the_splits_run_is_not_chosen(
        monkeypatch, tmp_path):
    monkeypatch.setattr(recipe, "DEFAULT_WEIGHTS", tmp_path / "installed.safetensors")
    copies = []
    monkeypatch.setattr(recipe.shutil, "copyfile", lambda src, dst: copies.append(Path(src)))
    recalls = {recipe.TURN_ARM_RUN: 1.0, recipe.TURN_CONTROL_RUN: 0.95}
    sweeps = {recipe.TURN_ARM_RUN: 70, recipe.TURN_CONTROL_RUN: 71, "run_splits": 71}
    _, benchmarked = _stubbed_recipe(
        monkeypatch, tmp_path, "--no-descriptor-arm", "--no-wide-yaw-arm",
        "--no-fine-supervised-arm", "--turn-arm", recall=lambda run: recalls.get(run, 0.9),
        real_pair=lambda run: sweeps.get(run, 60))
    # the turn arm, best on validation, registers one try fewer: out before any benchmark;
    # the control ties the splits run and wins; run 2 registers fewer too
    assert (("validation", recipe.TURN_ARM_RUN) not in benchmarked
            and ("validation", "run_finetune") not in benchmarked)
    assert [run for split, run in benchmarked] == \
        ["run_splits", recipe.TURN_CONTROL_RUN, recipe.TURN_CONTROL_RUN,
         recipe.TURN_CONTROL_RUN]
    assert copies == [tmp_path / recipe.TURN_CONTROL_RUN / "best.safetensors"]


@pytest.mark.parametrize("variant", ["coarse", "small-step"])
def test_a_detector_arm_variant_trains_its_own_detector_stage_in_its_own_folders(
        monkeypatch, tmp_path, variant):
    calls, benchmarked = _stubbed_recipe(
        monkeypatch, tmp_path, "--no-descriptor-arm", "--no-wide-yaw-arm",
        "--no-fine-supervised-arm", "--no-install", "--detector-arm-variant", variant)
    by_out = {Path(_value(c, "--out")).name: c for c in calls if c[0] == "train"}
    runs, _ = recipe.DETECTOR_ARMS[variant]
    assert not set(recipe.DETECTOR_ARM_RUNS) & set(by_out)  # the full arm's folders untouched
    detector, heads = (by_out[name] for name in runs)
    full = recipe.DETECTOR_ARMS["all"][1]
    assert _value(detector, "--stage") == "detector" and "--freeze-batchnorm" in detector
    assert Path(_value(detector, "--init-weights")) == tmp_path / "run_splits" / "best.safetensors"
    if variant == "coarse":
        assert detector[detector.index("--feature-layers") + 1:][:1] == ["3"]
        assert _value(detector, "--lr") == _value(full, "--lr")
    else:
        assert "--feature-layers" not in detector
        assert float(_value(detector, "--lr")) == float(_value(full, "--lr")) / 4
    assert Path(_value(heads, "--init-weights")) == tmp_path / runs[0] / "best.safetensors"
    # only its blend: the sharp turns' runs follow the full arm's blend, not a variant's
    assert not set(recipe.BLEND_TURN_RUNS) & set(by_out)
    [blend] = [c for c in calls if c[0] == "blend"]
    assert blend[2] == tmp_path / runs[1] / "best.safetensors"
    assert blend[4] == tmp_path / f"{runs[1]}_blend" / "best.safetensors"
    assert ("validation", runs[1]) in benchmarked and ("test", runs[1]) not in benchmarked


def test_the_descriptor_arm_can_use_the_contrastive_loss_in_its_own_run_folders(monkeypatch,
                                                                               tmp_path):
    calls, _ = _stubbed_recipe(monkeypatch, tmp_path, "--no-install",
                               "--descriptor-arm-loss", "contrastive")
    by_out = {Path(_value(c, "--out")).name: c for c in calls if c[0] == "train"}
    descriptors = by_out["run_splits_contrastive_descriptors"]
    heads = by_out["run_splits_contrastive_descriptor_heads"]
    assert _value(descriptors, "--stage") == "descriptor"
    assert _value(descriptors, "--descriptor-loss") == "contrastive"
    assert Path(_value(heads, "--init-weights")) == \
        tmp_path / "run_splits_contrastive_descriptors" / "best.safetensors"
    assert "run_splits_descriptors" not in by_out


def test_a_written_blend_is_kept_on_resume(monkeypatch, tmp_path):
    blends = []
    monkeypatch.setattr(recipe, "blend_checkpoints", lambda *args: blends.append(args))
    arm = tmp_path / "run_splits_detector_heads" / "best.safetensors"
    out = recipe.blend_detector_arm(tmp_path / "run_splits" / "best.safetensors", arm)
    assert out == tmp_path / "run_splits_detector_heads_blend" / "best.safetensors"
    assert len(blends) == 1
    out.parent.mkdir()
    out.touch()
    assert recipe.blend_detector_arm(tmp_path / "run_splits" / "best.safetensors", arm) == out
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
    assert (parsed.coarse_robust_m, parsed.fine_robust_m, parsed.plane_m,
            parsed.retry_below_overlap) == (0, 0, 0, 0)
    swept = {}
    monkeypatch.setattr("hregnet_core.training.card.real_pair_sweep",
                        lambda weights, shared, **settings: swept.update(settings)
                        or {"successful": 7})
    assert recipe.real_pair_registered(tmp_path / "w.safetensors") == 7
    assert swept == recipe.CHOICE_INFERENCE
