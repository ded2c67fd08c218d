"""research/retry_sweep.py's replay: policies played on recorded pairs as the Registrar
plays them."""
import json

import numpy as np
import pytest

from research import retry_sweep as tool


def record(gap, rte, rre, overlap, **moves):
    return {"gap": gap, "rte": rte, "rre": rre, "overlap": overlap,
            "moves": {name.replace("m", "-"): value for name, value in moves.items()}}


SWEEP = {"moves": ["t20", "t-20", "s8"], "doubt_below": 0.7, "pairs": [
    record(10, 0.1, 0.2, 0.9),  # lands: never retried
    # missed; turning +20 lands a good pose, turning -20 a wrong one that lands less
    record(10, 6.0, 20.0, 0.3, t20=[0.2, 0.4, 0.8], tm20=[5.0, 9.0, 0.5], s8=[9.0, 1.0, 0.2]),
    # missed; only the shift mends it
    record(12, 12.0, 1.0, 0.25, t20=[9.0, 1.0, 0.3], tm20=[8.0, 2.0, 0.2], s8=[0.3, 0.5, 0.75]),
    # registered but doubtful: a wrong move that lands more would replace it
    record(12, 0.3, 0.6, 0.5, t20=[7.0, 20.0, 0.55], tm20=[0.3, 0.6, 0.5], s8=[0.3, 0.6, 0.4]),
]}


def cells(row, gap):
    return row["by_gap"][str(gap)]


def test_replay_counts_what_each_policy_registers_and_retries():
    none, turns, all_moves, low = tool.replay(SWEEP, ["@0", "t20,t-20@0.6", "t20,t-20,s8@0.6",
                                                      "s8@0.4"])
    assert cells(none, 10) == [2, 1, 0] and cells(none, 12) == [2, 1, 0]
    assert cells(turns, 10) == [2, 2, 1]      # +20 lands 0.8: -20 is never tried
    assert cells(turns, 12) == [2, 0, 2]      # the wrong turn (0.55) replaces the good pose
    assert cells(all_moves, 12) == [2, 1, 2]  # the shift mends the far pair, not the other
    assert (all_moves["registered"], all_moves["retried"]) == (3, 3)
    assert cells(low, 12) == [2, 2, 1]        # under 0.4 only the far pair is retried
    assert low["registered"] == 3 and low["pairs"] == 4
    # the runs each policy costs: +20 ends the first miss (1); the others run every move
    assert (turns["moved_source_runs"], all_moves["moved_source_runs"]) == (1 + 2 + 2, 1 + 3 + 3)
    assert turns["fine_layer_runs"] == all_moves["fine_layer_runs"] == 0


def test_replay_counts_the_fine_layer_runs_of_along_track_starts_apart():
    sweep = {"moves": ["a8", "t20"], "doubt_below": 0.7, "pairs": [
        record(10, 6.0, 1.0, 0.3, a8=[0.2, 0.3, 0.8], t20=[0.3, 0.3, 0.8]),  # a8 mends it
        record(10, 6.0, 1.0, 0.3, a8=[6.0, 1.0, 0.3], t20=[0.3, 0.3, 0.8])]}  # t20 does
    [row] = tool.replay(sweep, ["a8,t20@0.6"])
    assert (row["registered"], row["fine_layer_runs"], row["moved_source_runs"]) == (2, 2, 1)


def test_replay_refuses_a_move_or_threshold_the_sweep_did_not_record(tmp_path, capsys):
    with pytest.raises(ValueError, match="the sweep tried"):
        tool.replay(SWEEP, ["t40@0.6"])
    with pytest.raises(ValueError, match="the sweep tried"):
        tool.replay(SWEEP, ["t20@0.8"])
    path = tmp_path / "sweep.json"
    path.write_text(json.dumps(SWEEP))
    assert tool.main(["--replay", str(path), "--policies", "t20,t-20,s8@0.6", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert rows[0]["registered"] == 3 and rows[0]["by_gap"]["10"] == [2, 2, 1]


def test_a_move_is_a_turn_about_z_or_a_shift_along_x():
    np.testing.assert_allclose(tool.move_matrix("t90")[:3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(tool.move_matrix("s-16")[:3, 3], [-16, 0, 0])
    with pytest.raises(ValueError, match="tN"):
        tool.move_matrix("x3")


def test_the_sweep_registers_each_pair_alone_and_each_doubtful_one_from_every_move(
        tmp_path, monkeypatch):
    """A fake registrar that always answers the identity: each move's pose is then the move
    itself, and the sweep must record exactly that, for the pairs under --doubt-below."""
    from types import SimpleNamespace

    from hregnet_core import registrar as registrar_module
    from hregnet_core.cli import main
    from hregnet_core.kitti import KittiSequence, gap_pairs
    from hregnet_core.metrics import rte_rre

    root = tmp_path / "kitti"
    assert main(["simulate", str(root), "--sequence", "00", "--frames", "14", "--seed", "3",
                 "--azimuth-steps", "500"]) == 0
    built, moved_inputs = [], []

    class Fake:
        def __init__(self, config=None, **overrides):
            built.append(overrides)
            self.weights_description = "fake"

        def extract(self, points, preprocess=True):
            if not preprocess:
                moved_inputs.append(points)
            return SimpleNamespace(points=np.asarray(points, dtype=np.float32)[:50, :3])

        def register(self, source, target):
            return SimpleNamespace(transform=np.eye(4), layers=[np.eye(4)] * 3)

        def fine_from(self, source, target, start, name=""):  # with its overlap, as the real
            return SimpleNamespace(transform=start, overlap=self.overlap(source, target, start))

        def overlap(self, source, target, transform):
            return 0.9 if transform[0, 3] == 8.0 else 0.5  # only the shift by 8 m lands

    monkeypatch.setattr(registrar_module, "Registrar", Fake)
    out = tmp_path / "sweep.json"
    common = [str(root), "--gaps", "10", "11", "--turns-deg", "20", "--shifts-m", "8",
              "--out", str(out), "--json"]
    assert tool.main([*common, "--doubt-below", "0.4"]) == 0
    assert built[-1] == {"refinement": "none", "retry_below_overlap": 0.0}
    assert moved_inputs == [] and all(p["moves"] == {} for p in json.loads(out.read_text())[
        "pairs"])
    assert tool.main([*common, "--doubt-below", "0.65"]) == 0
    data = json.loads(out.read_text())
    poses = KittiSequence(root, "00").poses_lidar
    truths = [t for gap in (10, 11) for *_, t in gap_pairs(poses, gap)]
    assert [(p["i"], p["gap"]) for p in data["pairs"]] == [(i, 10) for i in range(4)] + [
        (i, 11) for i in range(3)]
    for pair, truth in zip(data["pairs"], truths):
        assert pair["rte"] == pytest.approx(float(rte_rre(np.eye(4), truth)[0]))
        for name, (rte, rre, overlap) in pair["moves"].items():
            expected = rte_rre(tool.move_matrix(name), truth)
            assert (rte, rre) == pytest.approx([float(e) for e in expected])
            assert overlap == (0.9 if name == "s8" else 0.5)
    assert len(moved_inputs) == 4 * 2  # each source moved once per move, whatever its gaps
    rows = tool.replay(data, ["t20,s8@0.6"])
    assert rows[0]["retried"] == 7
    # --extend adds the fine layers from the coarse pose 8 m on (here: the identity's, so
    # the same pose as the shift by 8 m) to every doubtful pair, registering nothing else
    moved_inputs.clear()
    extended = tmp_path / "extended.json"
    assert tool.main([str(root), "--gaps", "10", "11", "--turns-deg", "20", "--shifts-m",
                      "--along-m", "8", "--extend", str(out), "--out", str(extended),
                      "--json"]) == 0
    more = json.loads(extended.read_text())
    assert more["moves"] == ["t20", "s8", "a8"] and moved_inputs == []
    for before, after in zip(data["pairs"], more["pairs"]):
        assert after["moves"]["a8"][:2] == pytest.approx(before["moves"]["s8"][:2])
        assert {k: v for k, v in after["moves"].items() if k != "a8"} == before["moves"]
    assert tool.replay(more, ["a8@0.6"])[0]["retried"] == 7
