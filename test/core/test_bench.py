"""``hregnet bench`` streams a drive and reports every figure the README quotes."""
import json
import math

import pytest

from hregnet_core.simulator import ScannerConfig, simulate_drive


def test_bench_reports_latency_memory_and_both_comparisons(tmp_path, fixture_checkpoint,
                                                           hregnet_cli):
    simulate_drive(tmp_path, "00", frames=6, seed=3, progress=False,
                   scanner=ScannerConfig(azimuth_steps=900))
    result = hregnet_cli(
        "bench", "--root", tmp_path, "--frames", "6", "--frame-gap", "2", "--warmup", "1",
        "--num-points", "2048", "--weights", fixture_checkpoint, "--compare", "naive",
        "--naive-frames", "1", "--compare", "kiss-icp", "--json")
    assert result.returncode == 0, result.stderr[-2000:]
    report = json.loads(result.stdout)  # all of stdout: the simulator and progress go to stderr
    for key in ("p50_ms", "p95_ms", "max_ms", "scans_per_s", "peak_rss_mb",
                "cpu_ms_per_scan_p50", "naive_p50_ms", "speedup_vs_naive", "kiss_icp_p50_ms"):
        assert isinstance(report[key], float) and math.isfinite(report[key]), key
    assert report["device"] == "cpu" and report["frames"] == 6
    # the speed-up is the naive port's time over this one's, not the other way round
    assert report["speedup_vs_naive"] == pytest.approx(report["naive_p50_ms"] / report["p50_ms"])
    assert report["hregnet"]["frames"] == 6 and report["kiss_icp"]["frames"] == 6


def test_bench_online_reports_coverage_lag_and_the_neighbours_figures(tmp_path,
                                                                      fixture_checkpoint,
                                                                      hregnet_cli):
    simulate_drive(tmp_path, "00", frames=8, seed=4, progress=False,
                   scanner=ScannerConfig(azimuth_steps=900))
    # at a quarter of the rate, so that beside the busy process too the network (stopped
    # during each scan's GICP) finishes a frame-gap pair within the 8 scans
    result = hregnet_cli(
        "bench", "--root", tmp_path, "--frames", "8", "--frame-gap", "2", "--warmup", "1",
        "--num-points", "2048", "--weights", fixture_checkpoint, "--online", "--rate", "0.25",
        "--neighbour", "--json")
    assert result.returncode == 0, result.stderr[-2000:]
    report = json.loads(result.stdout)
    assert report["schedule"] == "online" and report["rate"] == 0.25
    assert 0 < report["frame_gap_coverage"] <= 1 and report["network_runs"] >= 1
    assert report["hregnet"]["frames"] == 8  # every scan placed
    near = report["neighbour"]
    assert near["p50_ratio"] == pytest.approx(near["p50_ms"] / report["p50_ms"])
    assert 0 < near["frame_gap_coverage"] <= 1
    assert "avx" in report["cpu_flags"] or report["cpu_flags"] == "unknown"
