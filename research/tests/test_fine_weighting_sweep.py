"""research/fine_weighting_sweep.py: its knobs on the fine matchers, and the sweep."""
import json

import numpy as np
import pytest
import torch

from hregnet_core.checkpoint import default_weights_path, load_weights
from hregnet_core.kabsch import weighted_kabsch
from hregnet_core.network import HRegNet, transform_points
from hregnet_core.registrar import to_matrix
from hregnet_core.simulator import ScannerConfig, simulate_drive
from research import fine_weighting_sweep as tool


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    root = tmp_path_factory.mktemp("sweep")
    simulate_drive(root, "00", frames=11, seed=5, progress=False,
                   scanner=ScannerConfig(azimuth_steps=900))
    return root


@pytest.fixture(scope="module")
def pyramids(drive):
    model = HRegNet(knn_backend="kdtree")
    load_weights(model, default_weights_path())
    model.eval()
    pair = tool.floor.gap10_pairs(str(drive), 1)[0]
    with torch.inference_mode():
        src, dst = tool.floor.pair_pyramids(model, str(drive), pair)
        coarse = model.match(src, dst)
    return model, src, dst, coarse


@torch.inference_mode()
def test_the_knobs_at_one_are_the_network_and_each_changes_what_it_says(pyramids):
    model, src, dst, coarse = pyramids
    start = coarse["rotation_3"], coarse["translation_3"]
    paper = to_matrix(coarse["rotation_1"], coarse["translation_1"])
    with tool.reweighted(model, 1.0, 1.0):
        assert np.array_equal(to_matrix(*model.fine_layers(src, dst, *start, (2, 1))), paper)
    # weight power 0: layer 2's SVD counts every virtual point alike
    out = {}
    with tool.reweighted(model, 1.0, 0.0):
        flat = to_matrix(*model.fine_layers(src, dst, *start, (2,), out))
    moved = transform_points(src["xyz_2"], *start)
    d_rot, d_trans = weighted_kabsch(moved, out["corres_2"], torch.ones_like(out["weights_2"]))
    expected = to_matrix(d_rot, d_trans) @ to_matrix(*start)
    assert np.allclose(flat, expected, atol=1e-5)
    assert not np.allclose(flat, to_matrix(*model.fine_layers(src, dst, *start, (2,))),
                           atol=1e-4)
    # a very sharp attention puts nearly every virtual point on one of the target's keypoints
    out = {}
    with tool.reweighted(model, 1e4, 1.0):
        model.fine_layers(src, dst, *start, (1,), out)

    def on_a_keypoint(corres):  # the share of virtual points within 1 mm of a target keypoint
        nearest = torch.cdist(corres[0], dst["xyz_1"][0]).min(dim=1).values
        return float((nearest < 1e-3).float().mean())

    assert on_a_keypoint(out["corres_1"]) > 0.85  # (the rest: candidates tied at the top)
    out_paper = {}
    model.fine_layers(src, dst, *start, (1,), out_paper)  # outside: the matchers' own again
    assert on_a_keypoint(out_paper["corres_1"]) < 0.1  # the paper blends its candidates


def test_the_sweep_reports_every_combination_and_its_first_is_the_networks_pose(drive, pyramids,
                                                                               capsys):
    model, _, _, coarse = pyramids
    report = tool.measure(str(drive), str(default_weights_path()), [1.0, 2.0], [1.0, 0.0],
                          every=1, show=False)
    assert report["pairs"] == 1
    assert [(v["sharpness"], v["weight_power"]) for v in report["variants"]] == [
        (1.0, 1.0), (1.0, 0.0), (2.0, 1.0), (2.0, 0.0)]
    pair = tool.floor.gap10_pairs(str(drive), 1)[0]
    own = tool.registration_summary(*tool.rte_rre(
        to_matrix(coarse["rotation_1"], coarse["translation_1"])[None], pair.transform[None]))
    first = report["variants"][0]
    assert {k: first[k] for k in own} == own
    assert len({v["rte_median_all_m"] for v in report["variants"]}) > 1  # the knobs act
    assert "| 2 | 0 |" in tool.table(report)
    assert tool.main([str(drive), "--weights", str(default_weights_path()), "--sharpness", "1",
                      "--weight-power", "1", "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["variants"][0]["rte_median_all_m"] == first["rte_median_all_m"]
    with pytest.raises(SystemExit):
        tool.main([str(drive), "--weights", "w", "--weight-power", "-1"])
