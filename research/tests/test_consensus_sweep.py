"""research/consensus_sweep.py: the coarse layer's consensus start at several hypothesis counts
and even shares, on the pairs that turn the most."""
import argparse
import json

import pytest
import torch

from hregnet_core import network, solvers
from hregnet_core.config import NetworkAlone
from hregnet_core.kitti import KittiSequence, gap_pairs
from hregnet_core.metrics import rte_rre
from hregnet_core.registrar import Registrar, to_matrix
from hregnet_core.simulator import ScannerConfig, simulate_drive
from hregnet_core.solvers import SHIPPED
from hregnet_core.training.card import EXACT
from research import consensus_sweep as tool


def test_each_arm_matches_the_pair_with_its_own_consensus(
        tmp_path, capsys, monkeypatch):
    simulate_drive(tmp_path, "00", frames=11, seed=5, progress=False,
                   scanner=ScannerConfig(azimuth_steps=900))
    drawn = []  # (hypotheses, even share) of each consensus the arms run
    real = solvers.consensus_pose

    def spy(*args, even_share, **kwargs):
        drawn.append((args[4], even_share))
        return real(*args, even_share=even_share, **kwargs)

    monkeypatch.setattr(solvers, "consensus_pose", spy)
    assert tool.main([str(tmp_path), "--gaps", "10", "--min-turn", "0", "--arms", "0:0",
                      "30:0", "30:1", "--json"]) == 0
    assert drawn == [(30, 0.0), (30, 1.0)]  # the first arm has the consensus off
    report = json.loads(capsys.readouterr().out)
    assert list(report["arms"]) == ["0:0", "30:0", "30:1"]
    (pair,) = report["pairs"]
    assert (pair["source"], pair["gap"]) == (0, 10)
    for s in report["arms"].values():
        assert s["pairs"] == 1
        assert s["registered"] - report["arms"]["0:0"]["registered"] == s["gained"] - s["lost"]
    # the first arm's errors are those of a Registrar built with the consensus off
    sequence = KittiSequence(tmp_path, "00")
    plain = Registrar(refinement="none", network_alone=NetworkAlone(coarse_hypotheses=0),
                      **EXACT)
    with torch.inference_mode():
        out = plain.model.match(plain.extract(sequence.scan(0)).pyramid,
                                plain.extract(sequence.scan(10)).pyramid)
    truth = gap_pairs(sequence.poses_lidar, 10)[0][2]
    final = rte_rre(to_matrix(out["rotation_1"], out["translation_1"]), truth)
    assert pair["arms"]["0:0"][2:] == pytest.approx([float(e) for e in final], abs=1e-6)


def test_the_consensus_settings_are_set_within_the_context_only():
    shipped = solvers.CandidateSolve(coarse_robust_m=6.0, coarse_hypotheses=2000)
    model = network.HRegNet(solve=shipped)
    with pytest.raises(RuntimeError):
        with tool.consensus_set(model, 10, 1.0):
            solve = model.solve
            assert (solve.coarse_hypotheses, solve.settings.consensus_even_share) == (10, 1.0)
            assert solve.coarse_robust_m == 6.0
            raise RuntimeError("an arm failed")
    assert model.solve is shipped and shipped.settings == SHIPPED
    assert SHIPPED.consensus_even_share == 0.5  # the shipped settings are never edited


def test_an_arm_is_a_count_and_a_share():
    assert tool.parse_arm("2000:0.25") == (2000, 0.25)
    assert tool.parse_arm("500") == (500, SHIPPED.consensus_even_share)
    for bad in ("-1:0.5", "100:1.5"):
        with pytest.raises(argparse.ArgumentTypeError, match="HYPOTHESES:SHARE"):
            tool.parse_arm(bad)
