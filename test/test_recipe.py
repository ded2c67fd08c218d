"""The recipe's comparison arm chains the paper's three stages from random weights."""
from pathlib import Path

from hregnet_core.training import recipe


def _value(args, flag):
    return args[args.index(flag) + 1] if flag in args else None


def test_scratch_arm_trains_detector_then_descriptor_then_heads_without_the_authors_features(monkeypatch,
                                                                                             tmp_path):
    calls = []
    monkeypatch.setattr(recipe, "hregnet", lambda *args: calls.append(list(args)))
    best = recipe.train_scratch_features(tmp_path / "sim_train", tmp_path)
    assert [_value(c, "--stage") for c in calls] == ["detector", "descriptor", None]  # None: registration
    assert not any("--init-features" in c for c in calls)
    outs = [Path(_value(c, "--out")) for c in calls]
    assert _value(calls[0], "--init-weights") is None
    assert [Path(_value(c, "--init-weights")) for c in calls[1:]] == [o / "best.safetensors" for o in outs[:2]]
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
    monkeypatch.setattr(recipe.shutil, "copyfile", lambda src, dst: calls.append(["copy", src, dst]))
    assert recipe.main(["--work", str(tmp_path), "--coarse-descriptor"]) == 0
    trains = [c for c in calls if c[0] == "train"]
    assert [Path(_value(c, "--out")).name for c in trains] == ["run", "run_finetune", "run_descriptor3",
                                                               "run_coarse"]
    assert _value(trains[0], "--init-features").endswith("kitti_feats.pth")
    for earlier, later in zip(trains, trains[1:]):
        assert Path(_value(later, "--init-weights")) == Path(_value(earlier, "--out")) / "best.safetensors"
    assert _value(trains[2], "--stage") == "descriptor" and _value(trains[2], "--feature-layers") == "3"
    assert _value(trains[3], "--heads") == "coarse"
    benched = [Path(_value(c, "--weights")).parent.name for c in calls if c[0] == "benchmark"]
    assert benched == ["run_finetune", "run_coarse"]
    [copy] = [c for c in calls if c[0] == "copy"]
    assert Path(copy[1]) == tmp_path / "run_finetune" / "best.safetensors" and copy[2] == installed
