"""tools/merge_benchmarks.py: benchmark reports of one split at disjoint gaps pooled as one."""
import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from hregnet_core.metrics import registration_summary

_spec = importlib.util.spec_from_file_location(
    "merge_benchmarks", Path(__file__).parents[2] / "tools" / "merge_benchmarks.py")
tool = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(tool)

SETTINGS = {"root": "runs/split", "weights": "w", "refinement": "none", "coarse_robust_m": 6.0,
            "coarse_hypotheses": 2000, "fine_robust_m": 16.0, "plane_m": 0.3, "deskew": True,
            "layer1_keypoints": 2048, "retry": {"below_overlap": 0.6}, "device": "cpu",
            "precision": {"features": "float32", "matchers": "float32"}}


def _errors(seed, count):
    rng = np.random.default_rng(seed)
    rte = rng.uniform(0.0, 2.6, count)  # some above the 2 m criterion
    rre = rng.uniform(0.0, 4.0, count)
    return rte, rre


def _report(gaps, pairs, retried):
    """A report as `hregnet benchmark --json` writes it, with the errors it summarises:
    {gap: {drive: (rte, rre)}}."""
    by_drive, by_gap = {}, {}
    for gap, drives in pairs.items():
        by_gap[str(gap)] = registration_summary(*map(np.concatenate, zip(*drives.values())))
        for drive, errors in drives.items():
            by_drive.setdefault(drive, []).append(errors)
    everything = [e for drives in pairs.values() for e in drives.values()]
    rte, rre = map(np.concatenate, zip(*everything))
    return {**SETTINGS, "gaps": gaps,
            "overall": {**registration_summary(rte, rre), "retried": retried, "kept_moved": 1},
            "by_gap": by_gap,
            "sequences": {d: registration_summary(*map(np.concatenate, zip(*e)))
                          for d, e in by_drive.items()},
            "by_speed_m_s": {"0-5": registration_summary(rte[::2], rre[::2]),
                             "5-10": registration_summary(rte[1::2], rre[1::2])},
            "by_turn_deg": {"0-10": registration_summary(rte, rre)}}


def test_pooled_figures_equal_those_of_all_pairs_at_once(tmp_path, capsys):
    a = {1: {"d0": _errors(1, 40), "d1": _errors(2, 30)}, 2: {"d0": _errors(3, 35)}}
    b = {3: {"d0": _errors(4, 25), "d1": _errors(5, 50)}}
    paths = []
    for name, (gaps, pairs, retried) in {"a": ([2, 1], a, 3), "b": ([3], b, 4)}.items():
        paths.append(tmp_path / f"{name}.json")
        paths[-1].write_text(json.dumps(_report(gaps, pairs, retried)))
    plot = tmp_path / "by_gap.png"

    assert tool.main([str(p) for p in paths] + ["--plot-breakdown", str(plot), "--json"]) == 0
    pooled = json.loads(capsys.readouterr().out)

    everything = [e for pairs in (a, b) for drives in pairs.values() for e in drives.values()]
    truth = registration_summary(*map(np.concatenate, zip(*everything)))
    for key in ("pairs", "successful", "recall", "rte_mean_m", "rte_std_m", "rre_mean_deg",
                "rre_std_deg"):
        assert pooled["overall"][key] == pytest.approx(truth[key], rel=1e-9), key
    assert 0 < truth["successful"] < truth["pairs"]  # the pooling of failures is exercised
    assert (pooled["overall"]["retried"], pooled["overall"]["kept_moved"]) == (7, 2)
    assert pooled["gaps"] == [1, 2, 3] and list(pooled["by_gap"]) == ["1", "2", "3"]
    d1 = registration_summary(*map(np.concatenate, zip(a[1]["d1"], b[3]["d1"])))
    assert pooled["sequences"]["d1"]["rre_std_deg"] == pytest.approx(d1["rre_std_deg"])
    assert pooled["sequences"]["d1"]["successful"] == d1["successful"]
    assert pooled["by_speed_m_s"]["0-5"]["pairs"] + pooled["by_speed_m_s"]["5-10"]["pairs"] \
        == truth["pairs"]
    assert "rte_median_all_m" not in pooled["overall"]  # medians cannot be pooled
    assert plot.stat().st_size > 0


@pytest.mark.parametrize("change, message", [({"gaps": [1]}, "more than one report"),
                                             ({"coarse_hypotheses": 1000}, "coarse_hypotheses"),
                                             ({"root": "runs/other"}, "root")])
def test_reports_of_other_settings_or_the_same_gap_are_refused(tmp_path, capsys, change,
                                                               message):
    first = _report([1], {1: {"d0": _errors(1, 20)}}, 0)
    second = {**_report([2], {2: {"d0": _errors(2, 20)}}, 0), **change}
    paths = []
    for name, report in (("first", first), ("second", second)):
        paths.append(tmp_path / f"{name}.json")
        paths[-1].write_text(json.dumps(report))
    with pytest.raises(ValueError, match=message):
        tool.merge([first, second])
    assert tool.main([str(p) for p in paths]) == 2
    assert message in capsys.readouterr().err
