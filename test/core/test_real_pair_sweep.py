"""tools/real_pair_sweep.py: the real pair moved by a grid of motions, counted by the paper's
success criterion."""
import importlib.util
from pathlib import Path
from types import SimpleNamespace

import numpy as np

_spec = importlib.util.spec_from_file_location(
    "real_pair_sweep", Path(__file__).parents[2] / "tools" / "real_pair_sweep.py")
tool = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(tool)


class Fixed:
    """A registrar that answers ``answer(target)`` for every pair."""

    def __init__(self, answer):
        self.answer = answer

    def register(self, source, target):
        return SimpleNamespace(transform=self.answer(target))


def test_the_grid_moves_the_target_by_its_motions_and_the_truth_with_it(shared_dir):
    source, target, truth = tool.real_pair(shared_dir)
    pairs = list(tool.moved_pairs(source, target, truth))
    assert [p[0] for p in pairs] == list(tool.MOTIONS)
    assert (30.0, 8.0) in tool.MOTIONS and (0.0, 0.0) in tool.MOTIONS
    for (yaw, shift), src, moved, moved_truth in pairs:
        motion = tool.motion_matrix(yaw, shift)
        np.testing.assert_allclose(moved, target[:, :3] @ motion[:3, :3].T + motion[:3, 3],
                                   atol=1e-3)
        np.testing.assert_allclose(moved_truth, motion @ truth)
        assert src is source
    yawed, shifted = tool.motion_matrix(30.0, 0.0), tool.motion_matrix(0.0, 8.0)
    assert np.isclose(np.degrees(np.arctan2(yawed[1, 0], yawed[0, 0])), 30.0)
    np.testing.assert_allclose(shifted[:3, 3], [8.0, 0.0, 0.0])
    np.testing.assert_allclose(shifted[:3, :3], np.eye(3), atol=1e-12)


def test_the_sweep_counts_the_truth_as_registered_and_staying_put_as_failing_large_motions(
        shared_dir):
    source, target, truth = tool.real_pair(shared_dir)
    pairs = list(tool.moved_pairs(source, target, truth))
    truths = {id(moved): t for _, _, moved, t in pairs}
    perfect = tool.sweep(lambda seed: Fixed(lambda dst: truths[id(dst)]), pairs, seeds=2)
    assert perfect["registrations"] == perfect["successful"] == 2 * len(tool.MOTIONS)
    assert perfect["rte_max_m"] < 1e-6 and perfect["failed"] == []
    still = tool.sweep(lambda seed: Fixed(lambda dst: np.eye(4)), pairs, seeds=2)
    expected_failures = {(yaw, shift) for (yaw, shift), *_ , t in pairs
                         if not tool.rte_rre(np.eye(4), t)[0] < 2.0
                         or not tool.rte_rre(np.eye(4), t)[1] < 5.0}
    assert {(f["yaw_deg"], f["shift_m"]) for f in still["failed"]} == expected_failures
    assert (30.0, 8.0) in expected_failures and (0.0, 8.0) in expected_failures
    assert still["successful"] == 2 * (len(tool.MOTIONS) - len(expected_failures))
    # a registrar right at one seed and wrong at the other fails each large motion once
    half = tool.sweep(lambda seed: Fixed(lambda dst: truths[id(dst)] if seed == 0
                                         else np.eye(4)), pairs, seeds=2)
    assert half["successful"] == len(tool.MOTIONS) + len(tool.MOTIONS) - len(expected_failures)
    assert {f["seed"] for f in half["failed"]} == {1}
