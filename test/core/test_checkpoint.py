"""Checkpoints load safely; every bad file gives one clear CheckpointError naming it."""
import json
import pickle

import pytest
import torch

from hregnet_core.checkpoint import (
    blend_checkpoints,
    load_weights,
    read_state_dict,
    save_checkpoint,
)
from hregnet_core.errors import CheckpointError
from hregnet_core.network import HRegNet


class Payload:
    """Unpickling this would create a marker file: the loader must never run it."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (open, (str(self.marker), "w"))


def test_pickle_payload_is_refused_without_running(tmp_path):
    marker = tmp_path / "pwned"
    bad = tmp_path / "evil.pth"
    torch.save({"feature_extraction.x": torch.zeros(1), "payload": Payload(marker)}, bad)
    with pytest.raises(CheckpointError, match="evil.pth"):
        read_state_dict(bad)
    assert not marker.exists()


def test_missing_truncated_and_garbage_files_are_named(tmp_path, fixture_checkpoint):
    with pytest.raises(CheckpointError, match="no such weights file"):
        read_state_dict(tmp_path / "absent.pth")
    truncated = tmp_path / "truncated.pth"
    truncated.write_bytes(fixture_checkpoint.read_bytes()[:100_000])
    with pytest.raises(CheckpointError, match="truncated.pth"):
        read_state_dict(truncated)
    garbage = tmp_path / "garbage.pth"
    garbage.write_bytes(pickle.dumps([1, 2, 3]))
    with pytest.raises(CheckpointError, match="garbage.pth"):
        read_state_dict(garbage)


def test_wrong_architecture_names_the_first_offending_keys(tmp_path):
    other = tmp_path / "other.pth"
    torch.save({"feature_extraction.detector_1.convs.0.weight": torch.zeros(16, 4, 1, 1),
                "encoder.layer.weight": torch.zeros(3)}, other)
    with pytest.raises(CheckpointError) as info:
        load_weights(HRegNet(), other)
    message = str(info.value)
    assert "other.pth" in message and "wrong shape" in message and "encoder.layer.weight" in message


def test_features_only_file_needs_explicit_permission(official_feats):
    with pytest.raises(CheckpointError, match="only the feature extractor"):
        load_weights(HRegNet(), official_feats)


def test_project_checkpoint_round_trips_with_metadata(tmp_path, fixture_checkpoint):
    model = HRegNet()
    load_weights(model, fixture_checkpoint)
    path = save_checkpoint(tmp_path / "mine.safetensors", model,
                           {"num_points": 16384, "trained_on": "test"})
    fresh = HRegNet()
    meta = load_weights(fresh, path)
    assert meta["format"] == "hregnet_core/1" and meta["trained_on"] == "test" \
        and meta["num_points"] == "16384"
    for key, value in model.state_dict().items():
        assert torch.equal(fresh.state_dict()[key], value)


def test_corrupt_safetensors_is_named(tmp_path):
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{not json")
    with pytest.raises(CheckpointError, match="bad.safetensors"):
        read_state_dict(bad)


def test_a_state_dict_wrapped_in_a_training_checkpoint_loads(tmp_path):
    # Training scripts save {"state_dict": ..., "epoch": ...}; the tensors are the model.
    trained = HRegNet()
    wrapped = tmp_path / "checkpoint.pth"
    torch.save({"state_dict": trained.state_dict(), "epoch": 3}, wrapped)
    fresh = HRegNet()
    assert load_weights(fresh, wrapped)["kind"] == "full"
    for key, value in trained.state_dict().items():
        assert torch.equal(fresh.state_dict()[key], value), key


def _strings(value):
    if isinstance(value, str):
        try:
            decoded = json.loads(value)
        except ValueError:
            yield value
            return
        yield from _strings(decoded) if not isinstance(decoded, str) else [decoded]
    elif isinstance(value, dict):
        for item in value.values():
            yield from _strings(item)
    elif isinstance(value, list):
        for item in value:
            yield from _strings(item)


def test_shipped_weights_carry_no_path_of_the_machine_they_were_trained_on(shipped_weights):
    from hregnet_core.checkpoint import read_state_dict

    _, metadata = read_state_dict(shipped_weights)
    assert metadata["format"] == "hregnet_core/1"
    assert not [s for s in _strings(metadata) if "/" in s and s != "hregnet_core/1"]


def test_training_metadata_keeps_folder_names_only(tmp_path):
    from hregnet_core.training.config import TrainConfig
    from hregnet_core.training.trainer import portable_config

    config = portable_config(TrainConfig(roots=[str(tmp_path / "data" / "sim_train"),
                                                "runs/kitti"],
                                         out_dir=str(tmp_path / "runs" / "heads"),
                                         init_weights=str(tmp_path / "w" / "start.safetensors")))
    assert config["roots"] == ["sim_train", "kitti"] and config["out_dir"] == "heads"
    assert config["init_weights"] == "start.safetensors" and config["init_features"] is None


def _two_checkpoints(tmp_path):
    """Two full checkpoints of the architecture: random heads, and the same moved by a step."""
    torch.manual_seed(0)
    start = HRegNet()
    tuned = HRegNet()
    tuned.load_state_dict(start.state_dict())
    with torch.no_grad():
        for tensor in tuned.state_dict().values():
            if tensor.is_floating_point():
                tensor.add_(torch.randn_like(tensor))
            else:
                tensor.add_(7)
    return (save_checkpoint(tmp_path / "start" / "best.safetensors", start, {"epoch": 2}),
            save_checkpoint(tmp_path / "tuned" / "best.safetensors", tuned,
                            {"epoch": 1, "trained_on": "training"}))


def test_a_blend_lies_the_fraction_of_the_way_from_start_to_tuned(tmp_path):
    start, tuned = _two_checkpoints(tmp_path)
    out = blend_checkpoints(start, tuned, 0.25, tmp_path / "blend" / "best.safetensors")
    (a, _), (b, _), (mix, meta) = (read_state_dict(p) for p in (start, tuned, out))
    floats = [k for k in a if a[k].is_floating_point()]
    assert floats and len(floats) < len(a)  # BatchNorm counters are integers
    for key in floats:
        assert torch.allclose(mix[key], 0.75 * a[key] + 0.25 * b[key], atol=1e-6)
        assert not torch.equal(mix[key], a[key]) or torch.equal(a[key], b[key])
    for key in set(a) - set(floats):
        assert torch.equal(mix[key], b[key]) and mix[key].dtype == b[key].dtype
    assert json.loads(meta["blend"]) == {"start": ["start", "best.safetensors"],
                                         "tuned": ["tuned", "best.safetensors"], "fraction": 0.25}
    assert meta["trained_on"] == "training" and meta["format"] == "hregnet_core/1"
    load_weights(HRegNet(), out)  # a blend loads like any checkpoint
    ends = [blend_checkpoints(start, tuned, f, tmp_path / f"end{f}.safetensors") for f in (0, 1)]
    for end, ref in zip(ends, (a, b)):
        blended = read_state_dict(end)[0]
        assert all(torch.equal(blended[k], ref[k]) for k in floats)


def test_a_blend_refuses_a_fraction_outside_0_1_and_checkpoints_that_differ(tmp_path,
                                                                           official_feats):
    start, tuned = _two_checkpoints(tmp_path)
    with pytest.raises(CheckpointError, match="outside"):
        blend_checkpoints(start, tuned, 1.5, tmp_path / "out.safetensors")
    with pytest.raises(CheckpointError, match="cannot be blended"):
        blend_checkpoints(official_feats, tuned, 0.5, tmp_path / "out.safetensors")
    assert not (tmp_path / "out.safetensors").exists()


def test_a_blend_gives_named_parts_their_own_fraction_the_longest_prefix_first(tmp_path):
    start, tuned = _two_checkpoints(tmp_path)
    parts = {"feature_extraction.": 1.0, "feature_extraction.detector_3.": 0.0}
    out = blend_checkpoints(start, tuned, 0.5, tmp_path / "parts.safetensors", parts=parts)
    (a, _), (b, _), (mix, meta) = (read_state_dict(p) for p in (start, tuned, out))
    floats = [k for k in a if a[k].is_floating_point()]
    groups = {"detector_3": [], "features": [], "heads": []}
    for key in floats:
        if key.startswith("feature_extraction.detector_3."):
            groups["detector_3"].append(torch.equal(mix[key], a[key]))
        elif key.startswith("feature_extraction."):
            groups["features"].append(torch.equal(mix[key], b[key]))
        else:
            groups["heads"].append(torch.allclose(mix[key], (a[key] + b[key]) / 2, atol=1e-6))
    assert all(groups.values()) and all(all(flags) for flags in groups.values())
    assert json.loads(meta["blend"])["parts"] == parts


def test_a_blend_refuses_a_part_that_names_no_tensor_or_a_part_fraction_outside_0_1(tmp_path):
    start, tuned = _two_checkpoints(tmp_path)
    with pytest.raises(CheckpointError, match="starts with feature_extractor"):
        blend_checkpoints(start, tuned, 0.5, tmp_path / "out.safetensors",
                          parts={"feature_extractor": 1.0})
    with pytest.raises(CheckpointError, match="outside"):
        blend_checkpoints(start, tuned, 0.5, tmp_path / "out.safetensors",
                          parts={"coarse_corres.": -0.1})
    assert not (tmp_path / "out.safetensors").exists()


def test_hregnet_blend_writes_the_blend_and_reports_it_as_json(tmp_path, hregnet_cli):
    start, tuned = _two_checkpoints(tmp_path)
    out = tmp_path / "cli" / "blend.safetensors"
    done = hregnet_cli("blend", start, tuned, "--out", out, "--fraction", "0.25",
                       "--part", "coarse_corres.=1", "--json")
    assert done.returncode == 0, done.stderr
    report = json.loads(done.stdout)  # stdout holds the JSON only
    assert report["out"] == str(out) and report["parts"] == {"coarse_corres.": 1.0}
    expected = blend_checkpoints(start, tuned, 0.25, tmp_path / "api.safetensors",
                                 parts={"coarse_corres.": 1.0})
    written, reference = read_state_dict(out)[0], read_state_dict(expected)[0]
    assert all(torch.equal(written[k], reference[k]) for k in reference)
    for bad, says in ((["--part", "coarse_corres."], "expected PREFIX=FRACTION"),
                      (["--fraction", "2"], "must lie in [0, 1]"),
                      (["--part", "no_such_module=1"], "starts with no_such_module")):
        failed = hregnet_cli("blend", start, tuned, "--out", tmp_path / "bad.safetensors", *bad)
        assert failed.returncode == 2 and failed.stdout == "" and says in failed.stderr
    assert not (tmp_path / "bad.safetensors").exists()
