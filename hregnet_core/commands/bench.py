"""``hregnet bench``: per-scan latency of streaming odometry, optionally against baselines.

The drive is simulated in a child process first (so its memory does not count), then
streamed through ``FrameGapOdometry`` exactly as the node does: one feature extraction per
new scan, the target's features cached. ``--compare naive`` runs a reference-equivalent
path on the same scans (tensor-loop FPS, distance-matrix kNN, BatchNorm unfused, both
scans extracted for every pair); ``--compare kiss-icp`` runs KISS-ICP with its defaults.
"""
from __future__ import annotations

import argparse
import json

from hregnet_core.config import INFERENCE, RegistrarConfig, from_arguments
from hregnet_core.config import add_arguments as add_config_arguments

HELP = "benchmark streaming latency (p50/p95/max, scans/s, peak RSS) against naive and KISS-ICP"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_config_arguments(parser, RegistrarConfig, ["weights", "device", "num_points",
                                                   "fps_backend", "precision", "refinement",
                                                   "threads", *INFERENCE])
    parser.add_argument("--frames", type=int, default=60, help="scans streamed (default 60)")
    parser.add_argument("--warmup", type=int, default=3, help="scans not counted (default 3)")
    parser.add_argument("--frame-gap", type=int, default=10)
    parser.add_argument("--seed", type=int, default=7, help="simulated drive seed")
    parser.add_argument("--root", help="stream a KITTI-format root instead of simulating")
    parser.add_argument("--sequence", default="00")
    parser.add_argument("--compare", action="append", default=[], choices=["naive", "kiss-icp"])
    parser.add_argument("--naive-frames", type=int, default=4, help="scans for the slow naive path")
    parser.add_argument("--online", action="store_true",
                        help="stream the scans at their own rate (times --rate) with the "
                             "network on a process of its own, as the node's online schedule "
                             "does: the latency is the front end's, and the report adds the "
                             "share of scans that the network reached")
    parser.add_argument("--rate", type=float, default=1.0,
                        help="with --online: times real time (default 1)")
    parser.add_argument("--neighbour", action="store_true",
                        help="stream the scans a second time beside a process that keeps one "
                             "core busy, and report both (oversubscription shows as a ratio "
                             "far above 2)")
    parser.add_argument("--json", action="store_true", help="print only JSON on stdout")


def _percentiles(values_ms: list[float]) -> dict:
    from hregnet_core.metrics import latency_summary

    s = latency_summary(values_ms)
    return {"p50_ms": s["p50"], "p95_ms": s["p95"], "max_ms": s["max"],
            "scans_per_s": 1e3 / s["mean"]}


def _peak_rss_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _drive(args, tmp):
    """The scans ``[N, 4]``, LiDAR poses ``[F, 4, 4]`` and stamps ``[F]`` to stream."""
    import subprocess
    import sys

    from hregnet_core.kitti import KittiSequence

    root = args.root
    if root is None:
        root = tmp
        # the simulator's report goes to stderr: stdout is the benchmark's result (--json)
        subprocess.run([sys.executable, "-m", "hregnet_core.cli", "simulate", root, "--sequence",
                        args.sequence, "--frames", str(args.frames), "--seed", str(args.seed)],
                       check=True, stdout=sys.stderr)
    seq = KittiSequence(root, args.sequence)
    frames = min(args.frames, len(seq))
    return [seq.scan(i) for i in range(frames)], seq.poses_lidar[:frames], seq.times[:frames]


def _online(args, config, registrar, scans, times):
    """Stream online (see ``--online``) -> (the drive, the report's online figures)."""
    import numpy as np

    from hregnet_core.metrics import latency_summary
    from hregnet_core.network_worker import NetworkProcess
    from hregnet_core.online import HELD_GAPS, OnlineOdometry, stream_online

    registrar.warm_up(network=False)
    network = NetworkProcess(config, kept=HELD_GAPS * args.frame_gap + 1)
    try:
        period_ms = float(np.median(np.diff(times))) * 1e3 / args.rate
        registrar.retry_budget_ms = config.retry_budget_ms or period_ms  # as the node does
        drive = stream_online(OnlineOdometry(registrar, args.frame_gap, network=network),
                              scans, times, args.rate)
    finally:
        network.close()
    lags = [c.lag_scans for c in drive.corrections if c.source != "none"]
    network_ms = latency_summary(drive.network_ms)
    return drive, {"rate": args.rate, "frame_gap_coverage": drive.coverage,
                   "network_runs": len(drive.network_ms),
                   "network_p50_ms": network_ms["p50"], "network_p95_ms": network_ms["p95"],
                   "network_lag_p50_scans": float(np.median(lags)) if lags else None,
                   "network_lag_max_scans": max(lags, default=None)}


class _busy_neighbour:
    """A process that keeps one core busy while the block runs (a robot's other work)."""

    def __enter__(self):
        import subprocess
        import sys

        self._process = subprocess.Popen([sys.executable, "-c", "while True: pass"])
        return self

    def __exit__(self, *exc):
        self._process.kill()
        self._process.wait()


def cpu_flags() -> str:
    """The CPU's vector and matrix extensions that matter to the network (lscpu's flags
    among avx2, avx512*, amx*, *bf16*, *vnni*), and ONEDNN_MAX_CPU_ISA where set."""
    import os
    import re

    from hregnet_core.runtime import cpu_flags as all_flags

    every = all_flags()
    if every is None:
        return "unknown"
    flags = sorted(f for f in every
                   if re.fullmatch(r"avx2|avx512\w*|amx\w*|\w*bf16\w*|\w*vnni\w*", f))
    isa = os.environ.get("ONEDNN_MAX_CPU_ISA")
    return " ".join(flags) + (f" (ONEDNN_MAX_CPU_ISA={isa})" if isa else "")


def _naive(args, scans):
    import time

    from hregnet_core.registrar import Registrar

    naive = Registrar(from_arguments(RegistrarConfig, args), knn_backend="torch",
                      fps_backend="torch", fuse=False, precision="float32", refinement="none")
    latencies = []
    for k in range(1, min(len(scans), args.naive_frames + 2)):
        start = time.perf_counter()
        naive.register(scans[k], scans[max(0, k - args.frame_gap)])
        latencies.append((time.perf_counter() - start) * 1e3)
    return latencies[1:]  # the first pair warms up


def _kiss_icp(scans):
    from hregnet_core.baselines import kiss_icp_odometry

    latencies, poses = kiss_icp_odometry(scans)
    return latencies[1:], poses


def run(args: argparse.Namespace) -> int:
    import tempfile

    import numpy as np

    from hregnet_core.errors import HRegNetError
    from hregnet_core.metrics import odometry_summary
    from hregnet_core.odometry import FrameGapOdometry, stream
    from hregnet_core.registrar import Registrar

    if args.online and args.refinement != "gicp":
        raise HRegNetError("--online needs --refinement gicp (its front end is GICP)")
    if not args.rate > 0:
        raise HRegNetError(f"--rate must be positive, got {args.rate}")
    with tempfile.TemporaryDirectory() as tmp:
        scans, gt, times = _drive(args, tmp)
    config = from_arguments(RegistrarConfig, args)
    registrar = Registrar(config)

    def streamed():
        if args.online:
            drive, online = _online(args, config, registrar, scans, times)
            return drive, online, [float("nan")]
        drive = stream(FrameGapOdometry(registrar, args.frame_gap), scans, times, "streaming")
        return drive, {}, drive.cpu_ms[args.warmup:]

    drive, online, cpu_ms = streamed()
    latencies = drive.latency_ms[args.warmup:]
    poses, fallbacks = drive.poses, sum(step.fallback for step in drive.steps)
    gt_rel = np.linalg.inv(gt[0]) @ gt
    report = {"device": registrar.device.type, "weights": str(registrar.weights_path),
              "cpu_flags": cpu_flags(), "frames": len(scans), "num_points": args.num_points,
              "fps_backend": args.fps_backend, "matcher_precision": registrar.matcher_precision,
              "refinement": args.refinement, "feature_precision": registrar.feature_precision,
              "threads": registrar.threads.torch_intra_op,
              "schedule": "online" if args.online else "lockstep", **online,
              **_percentiles(latencies), "cpu_ms_per_scan_p50": float(np.median(cpu_ms)),
              "peak_rss_mb": _peak_rss_mb(), "fallbacks": fallbacks,
              "hregnet": odometry_summary(gt_rel, poses, args.frame_gap)}
    if args.neighbour:
        with _busy_neighbour():
            beside, beside_online, _ = streamed()
        near = _percentiles(beside.latency_ms[args.warmup:])
        report["neighbour"] = {"p50_ms": near["p50_ms"], "p95_ms": near["p95_ms"],
                               "p50_ratio": near["p50_ms"] / report["p50_ms"],
                               "frame_gap_coverage": beside_online.get("frame_gap_coverage")}
    if "naive" in args.compare:
        naive = _percentiles(_naive(args, scans))
        report.update({"naive_p50_ms": naive["p50_ms"], "naive_p95_ms": naive["p95_ms"],
                       "speedup_vs_naive": naive["p50_ms"] / report["p50_ms"]})
    if "kiss-icp" in args.compare:
        kiss_lat, kiss_poses = _kiss_icp(scans)
        kiss = _percentiles(kiss_lat)
        report.update({"kiss_icp_p50_ms": kiss["p50_ms"], "kiss_icp_p95_ms": kiss["p95_ms"],
                       "kiss_icp": odometry_summary(gt_rel, kiss_poses, args.frame_gap)})
    if args.json:
        print(json.dumps(report))
    else:
        _print_table(report)
    return 0


def _print_table(r: dict) -> None:
    def fmt(value, unit=""):
        return "-" if value is None else f"{value:.2f}{unit}"

    def accuracy(summary):
        return [summary[k] for k in ("t_err_pct", "ate_m", "rpe_trans_rmse_m", "rpe1_trans_rmse_m",
                                     "rpe1_trans_max_m")]

    rows = [("HRegNet (this)", r["p50_ms"], r["p95_ms"], *accuracy(r["hregnet"]))]
    if "naive_p50_ms" in r:
        rows.append(("naive port", r["naive_p50_ms"], r["naive_p95_ms"], *[None] * 5))
    if "kiss_icp_p50_ms" in r:
        rows.append(("KISS-ICP", r["kiss_icp_p50_ms"], r["kiss_icp_p95_ms"],
                     *accuracy(r["kiss_icp"])))
    if r["schedule"] == "online":
        print(f"online at {r['rate']:g}x: the network reached {r['frame_gap_coverage']:.0%} of "
              f"the scans ({r['network_runs']} runs, p50 {fmt(r['network_p50_ms'])} ms, lag "
              f"p50 {fmt(r['network_lag_p50_scans'])} scans); latency is the front end's")
    print(f"CPU flags: {r['cpu_flags']}; {r['threads']} threads")
    if "neighbour" in r:
        near = r["neighbour"]
        print(f"beside a process that keeps one core busy: p50 {near['p50_ms']:.1f} ms, p95 "
              f"{near['p95_ms']:.1f} ms ({near['p50_ratio']:.2f} x alone's p50)"
              + (f", coverage {near['frame_gap_coverage']:.0%}"
                 if near["frame_gap_coverage"] is not None else ""))
    print(f"device {r['device']}, {r['frames']} scans, {r['num_points']} points, "
          f"peak RSS {r['peak_rss_mb']:.0f} MB, "
          f"{r['cpu_ms_per_scan_p50']:.0f} ms CPU time per scan (p50), "
          f"{r['scans_per_s']:.1f} scans/s")
    heads = ["p50 ms", "p95 ms", "drift %", "ATE m", "RPE@gap m", "RPE@1 m", "worst 1-frame m"]
    print(f"{'method':<16}" + "".join(f"{h:>16}" for h in heads))
    for name, *values in rows:
        print(f"{name:<16}" + "".join(f"{fmt(v):>16}" for v in values))
    if "speedup_vs_naive" in r:
        print(f"speed-up over the naive port: {r['speedup_vs_naive']:.1f}x")
