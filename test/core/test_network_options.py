"""tools/network_options.py: each way of running the network, timed and scored on the same
pairs; the MLP runs that the exported backends replace compute the same network."""
import copy
import importlib.util
import json
from pathlib import Path

import pytest
import torch

from hregnet_core.cli import main as hregnet
from hregnet_core.network import HRegNet, fold_batchnorm

_spec = importlib.util.spec_from_file_location(
    "network_options", Path(__file__).parents[2] / "tools" / "network_options.py")
tool = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(tool)

EXPORTED = ("onnxruntime", "openvino")  # need packages outside the project's dependencies


@pytest.fixture(scope="module")
def tiny_drive(tmp_path_factory):
    """Four sparse simulated scans: pairs (0, 2) and (1, 3) at gap 2."""
    root = tmp_path_factory.mktemp("tiny")
    assert hregnet(["simulate", str(root), "--frames", "4", "--seed", "3",
                    "--azimuth-steps", "700"]) == 0
    return root


def test_each_option_reports_latency_and_accuracy_on_both_paths_as_json_only(
        tiny_drive, tmp_path, capsys, monkeypatch):
    # one exported backend runs through the tool (each one's network: the MLP test below)
    options = ["eager", *[o for o in EXPORTED if tool.missing_package(o) is None][:1]]
    monkeypatch.setitem(tool.PACKAGES, "int8", ("no_such_package_for_the_test",))
    capsys.readouterr()
    assert tool.main([str(tiny_drive), "--gap", "2", "--warmup", "0", "--no-real", "--json",
                      "--workdir", str(tmp_path), "--options", *options, "int8"]) == 0
    report = json.loads(capsys.readouterr().out)  # stdout holds the JSON and nothing else
    assert [row["option"] for row in report["rows"]] == options
    assert "not installed" in report["skipped"]["int8"]
    assert report["pairs"] == 2 and "avx2" in report["cpu_flags"]
    for row in report["rows"]:
        assert row["pairs_timed"] == 2
        assert 0 < row["extract_p50_ms"] < row["p50_ms"] <= row["p95_ms"]
        assert row["match_p50_ms"] > 0
        for path in tool.PATHS:
            accuracy = row[f"validation_{path}"]
            assert accuracy["pairs"] == 2 and accuracy["recall"] == 1.0
            assert accuracy["rte_mean_m"] < 0.3 and accuracy["rre_mean_deg"] < 1.0
            if row["option"] != "eager":
                assert accuracy["success_flips"] == 0
                assert accuracy["rte_absdiff_median_m"] >= 0
    assert report["rows"][0]["p50_vs_eager"] == 1.0


def test_the_table_names_every_option_and_every_skipped_one(tiny_drive, tmp_path, capsys):
    assert tool.main([str(tiny_drive), "--gap", "2", "--limit", "1", "--no-real",
                      "--workdir", str(tmp_path), "--options", "eager", "points-8192"]) == 0
    out = capsys.readouterr().out
    assert "| eager |" in out and "| points-8192 |" in out
    assert "CPU flags:" in out and "1 pairs" in out


@pytest.mark.parametrize("backend", ["torch", *EXPORTED])
def test_mlp_runs_computed_by_a_backend_give_the_same_network(backend, tmp_path):
    if backend != "torch" and tool.missing_package(backend):
        pytest.skip(tool.missing_package(backend))
    torch.manual_seed(0)
    model = fold_batchnorm(HRegNet().eval())
    replaced = copy.deepcopy(model)
    make = {"torch": lambda: lambda ops: tool.flat_run(tool.torch_chain(ops),
                                                       tool.out_channels(ops)),
            "onnxruntime": lambda: tool.onnxruntime_run(1, tmp_path),
            "openvino": lambda: tool.openvino_run(1, tmp_path)}[backend]()
    # per layer: the detector's convs and head (3), the descriptor's convs and mlp2 (mlp1 is
    # its first conv alone); per matcher convs_1 after its first conv and the head; convs_2
    assert tool.mlp_runs(replaced, make) == 3 * (4 + 2) + 3 * 4 + 1
    points = torch.rand(1, 2048, 3) * 40
    moved = points + torch.tensor([0.5, 0.2, 0.0])
    with torch.inference_mode():
        ours, theirs = model.extract(points), replaced.extract(points)
        # layer 1 reads the MLPs only (its FPS is unweighted); an exported backend's float32
        # sums run in another order, which a later weighted FPS may turn into another index
        for key in ("xyz_1", "sigmas_1", "desc_1"):
            torch.testing.assert_close(theirs[key], ours[key], atol=1e-3, rtol=1e-3)
        if backend == "torch":
            ours = model.match(ours, model.extract(moved))
            theirs = replaced.match(theirs, replaced.extract(moved))
            for key in ("rotation_1", "translation_1", "weights_1"):
                torch.testing.assert_close(theirs[key], ours[key], atol=1e-4, rtol=1e-4)
