"""tools/retry_sweep.py's replay: policies played on recorded pairs as the Registrar plays them."""
import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

_spec = importlib.util.spec_from_file_location(
    "retry_sweep", Path(__file__).parents[2] / "tools" / "retry_sweep.py")
tool = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(tool)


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
