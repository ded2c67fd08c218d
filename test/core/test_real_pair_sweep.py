"""The real-pair sweep (``training.card``, tools/real_pair_sweep.py): the real pair moved by a
grid of motions, counted by the paper's success criterion."""
import importlib.util
import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from hregnet_core.config import INFERENCE, RegistrarConfig
from hregnet_core.metrics import rte_rre
from hregnet_core.training import card


class Fixed:
    """A registrar that answers ``answer(target)`` for every pair."""

    def __init__(self, answer):
        self.answer = answer

    def register(self, source, target):
        return SimpleNamespace(transform=self.answer(target))


def test_the_grid_moves_the_target_by_its_motions_and_the_truth_with_it(shared_dir):
    source, target, truth = card.real_pair(shared_dir)
    pairs = list(card.moved_pairs(source, target, truth))
    assert [p[0] for p in pairs] == list(card.SWEEP_MOTIONS)
    assert (30.0, 8.0) in card.SWEEP_MOTIONS and (0.0, 0.0) in card.SWEEP_MOTIONS
    for (yaw, shift), src, moved, moved_truth in pairs:
        motion = card.sweep_motion(yaw, shift)
        np.testing.assert_allclose(moved, target[:, :3] @ motion[:3, :3].T + motion[:3, 3],
                                   atol=1e-3)
        np.testing.assert_allclose(moved_truth, motion @ truth)
        assert src is source
    yawed, shifted = card.sweep_motion(30.0, 0.0), card.sweep_motion(0.0, 8.0)
    assert np.isclose(np.degrees(np.arctan2(yawed[1, 0], yawed[0, 0])), 30.0)
    np.testing.assert_allclose(shifted[:3, 3], [8.0, 0.0, 0.0])
    np.testing.assert_allclose(shifted[:3, :3], np.eye(3), atol=1e-12)


def test_the_sweep_counts_the_truth_as_registered_and_staying_put_as_failing_large_motions(
        shared_dir):
    source, target, truth = card.real_pair(shared_dir)
    pairs = list(card.moved_pairs(source, target, truth))
    truths = {id(moved): t for _, _, moved, t in pairs}
    perfect = card.sweep(lambda seed: Fixed(lambda dst: truths[id(dst)]), pairs, seeds=2)
    assert perfect["registrations"] == perfect["successful"] == 2 * len(card.SWEEP_MOTIONS)
    assert perfect["rte_max_m"] < 1e-6 and perfect["failed"] == []
    still = card.sweep(lambda seed: Fixed(lambda dst: np.eye(4)), pairs, seeds=2)
    expected_failures = {(yaw, shift) for (yaw, shift), *_ , t in pairs
                         if not rte_rre(np.eye(4), t)[0] < 2.0
                         or not rte_rre(np.eye(4), t)[1] < 5.0}
    assert {(f["yaw_deg"], f["shift_m"]) for f in still["failed"]} == expected_failures
    assert (30.0, 8.0) in expected_failures and (0.0, 8.0) in expected_failures
    assert still["successful"] == 2 * (len(card.SWEEP_MOTIONS) - len(expected_failures))
    # a registrar right at one seed and wrong at the other fails each large motion once
    half = card.sweep(lambda seed: Fixed(lambda dst: truths[id(dst)] if seed == 0
                                         else np.eye(4)), pairs, seeds=2)
    motions = len(card.SWEEP_MOTIONS)
    assert half["successful"] == motions + motions - len(expected_failures)
    assert {f["seed"] for f in half["failed"]} == {1}


def test_the_shipped_weights_register_the_unmoved_real_pair(shared_dir):
    from hregnet_core.checkpoint import DEFAULT_WEIGHTS

    # one seed of the network input's sample (the model card's sweep runs several)
    report = card.real_pair_sweep(DEFAULT_WEIGHTS, shared_dir, seeds=1)
    assert report["registrations"] == len(card.SWEEP_MOTIONS)
    assert not [f for f in report["failed"] if (f["yaw_deg"], f["shift_m"]) == (0.0, 0.0)]
    assert report["successful"] == report["registrations"] - len(report["failed"])


_spec = importlib.util.spec_from_file_location(
    "real_pair_sweep", Path(__file__).parents[2] / "tools" / "real_pair_sweep.py")
tool = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(tool)


@pytest.mark.parametrize("as_json", [True, False])
def test_the_tool_reports_each_checkpoint_and_json_is_json_only(monkeypatch, capsys, as_json):
    calls = []

    def fake(weights, shared, seeds, **settings):
        calls.append((weights, seeds, settings))
        return {"registrations": 12, "successful": 11 if weights == "b" else 12,
                "rte_median_m": 0.3, "rre_median_deg": 1.0, "rte_max_m": 2.5,
                "rre_max_deg": 4.0, "failed": []}

    monkeypatch.setattr(tool, "real_pair_sweep", fake)
    assert tool.main(["--weights", "a", "b", "--seeds", "2", "--coarse-robust-m", "0",
                      *(["--json"] * as_json)]) == 0
    # the inference options reach the sweep; unset, each is the Registrar's default
    solver = {name: getattr(RegistrarConfig(), name) for name in INFERENCE}
    solver["coarse_robust_m"] = 0.0
    assert calls == [("a", 2, solver), ("b", 2, solver)]
    out = capsys.readouterr().out
    if as_json:
        assert {k: v["successful"] for k, v in json.loads(out).items()} == {"a": 12, "b": 11}
    else:
        assert "| a | 12/12 |" in out and "| b | 11/12 |" in out
