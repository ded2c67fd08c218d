"""``hregnet odometry ROOT --sequence NN --out DIR``: the node's odometry over a KITTI folder.

No ROS: the scans are read from disk and streamed through ``FrameGapOdometry`` exactly as
``registration_node`` streams them, the way ``kiss_icp_pipeline`` runs KISS-ICP. Writes
``DIR/trajectory.kitti.txt`` (one line per scan kept: the LiDAR pose relative to the first
kept scan), ``DIR/summary.json`` and, with ground truth, ``DIR/trajectory.png``.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from hregnet_core.config import RegistrarConfig, from_arguments
from hregnet_core.config import add_arguments as add_config_arguments

HELP = "run the odometry over a KITTI-format sequence (no ROS) and evaluate it"

FIGURES = ("t_err_pct", "r_err_deg_per_100m", "ate_m", "rpe1_trans_rmse_m", "rpe1_trans_max_m",
           "rpe_trans_rmse_m", "rpe_trans_max_m", "jumps_over_0p5_m")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("root", help="KITTI root (ROOT/sequences/NN/velodyne, ROOT/poses/NN.txt)")
    parser.add_argument("--sequence", default="00", help="sequence name (default 00)")
    parser.add_argument("--out", required=True, type=Path, help="folder for the results")
    parser.add_argument("--stride", type=int, default=1,
                        help="keep every S-th scan: a slower LiDAR or a faster vehicle (default 1)")
    parser.add_argument("--frame-gap", type=int, default=10,
                        help="scan k is registered against scan k - G of those kept (default 10)")
    parser.add_argument("--frames", type=int, help="stop after this many scans kept")
    add_config_arguments(parser, RegistrarConfig, ["weights", "device", "num_points",
                                                   "matcher_precision", "feature_precision",
                                                   "refinement"])
    parser.add_argument("--compare", action="append", default=[], choices=["kiss-icp"],
                        help="also run KISS-ICP (defaults) on the same scans")
    parser.add_argument("--json", action="store_true", help="print only JSON on stdout")


def run(args: argparse.Namespace) -> int:
    from hregnet_core import kitti
    from hregnet_core.errors import HRegNetError
    from hregnet_core.registrar import Registrar

    if args.stride < 1 or args.frame_gap < 1:
        raise HRegNetError("--stride and --frame-gap must be at least 1")
    seq = kitti.KittiSequence(args.root, args.sequence)
    kept = list(range(0, len(seq), args.stride))[:args.frames]
    times = _times(seq, kept)
    registrar = Registrar(from_arguments(RegistrarConfig, args))
    registrar.warm_up()
    ours = _run_ours(registrar, seq, kept, times, args.frame_gap)
    args.out.mkdir(parents=True, exist_ok=True)
    kitti.save_poses_kitti(args.out / "trajectory.kitti.txt", ours["poses"])
    report = {"root": str(args.root), "sequence": seq.name, "scans": len(kept),
              "stride": args.stride, "frame_gap": args.frame_gap, "refinement": args.refinement,
              "device": registrar.device.type, "hregnet": _summary(ours, seq, kept, args)}
    if "kiss-icp" in args.compare:
        from hregnet_core.baselines import kiss_icp_odometry

        scans = [seq.scan(i) for i in _progress(kept, "KISS-ICP: reading")]
        latencies, poses = kiss_icp_odometry(scans)
        kiss_icp = {"poses": poses, "latency_ms": latencies[1:], "fallbacks": None, "sources": {}}
        report["kiss_icp"] = _summary(kiss_icp, seq, kept, args)
        kitti.save_poses_kitti(args.out / "kiss_icp.kitti.txt", poses)
    (args.out / "summary.json").write_text(json.dumps(report, indent=2))
    _plot(args.out, seq, kept, ours["poses"], report)
    if args.json:
        print(json.dumps(report))
    else:
        _print_table(report)
    return 0


def _times(seq, kept):
    import numpy as np

    try:
        return seq.times[kept]
    except Exception:  # no times.txt: KITTI's 10 Hz
        return np.asarray(kept, float) * 0.1


def _progress(items, desc):
    from hregnet_core.progress import progress

    return progress(items, desc=desc, unit="scan")


def _run_ours(registrar, seq, kept, times, frame_gap) -> dict:
    import time

    import numpy as np

    from hregnet_core.odometry import FrameGapOdometry

    odometry = FrameGapOdometry(registrar, frame_gap)
    poses, latencies, fallbacks, sources = [], [], 0, {}
    bar = _progress(list(zip(kept, times)), "odometry")
    for index, stamp in bar:
        points = seq.scan(index)
        start = time.perf_counter()
        step = odometry.process(points, float(stamp))
        latencies.append((time.perf_counter() - start) * 1e3)
        poses.append(step.pose)
        fallbacks += step.fallback
        sources[step.source] = sources.get(step.source, 0) + 1
        for name in step.gated:
            sources[f"gated_{name}"] = sources.get(f"gated_{name}", 0) + 1
    poses = np.stack(poses)
    return {"poses": np.linalg.inv(poses[0]) @ poses, "latency_ms": latencies[1:],
            "fallbacks": fallbacks, "sources": sources}


def _ground_truth(seq, kept):
    import numpy as np

    try:
        gt = seq.poses_lidar[kept]
    except Exception:  # KITTI 11-21 have no ground truth
        return None
    return np.linalg.inv(gt[0]) @ gt


def _summary(run: dict, seq, kept, args) -> dict:
    import numpy as np

    from hregnet_core.metrics import odometry_summary

    lat = np.asarray(run["latency_ms"]) if run["latency_ms"] else np.zeros(1)
    out = {"latency_p50_ms": float(np.percentile(lat, 50)),
           "latency_p95_ms": float(np.percentile(lat, 95)),
           "fallbacks": run["fallbacks"], "sources": run["sources"]}
    gt = _ground_truth(seq, kept)
    if gt is not None:
        out.update(odometry_summary(gt, run["poses"], args.frame_gap))
    return out


def _plot(out: Path, seq, kept, poses, report) -> None:
    gt = _ground_truth(seq, kept)
    if gt is None:
        return
    from hregnet_core.metrics import ate_errors_m, trajectory_distances_m
    from hregnet_core.plots import plot_trajectories

    plot_trajectories(out / "trajectory.png", gt, poses, ate_errors_m(gt, poses),
                      trajectory_distances_m(gt),
                      title=f"sequence {seq.name}, stride {report['stride']}")


def _print_table(report: dict) -> None:
    def fmt(value):
        if value is None:
            return "-"
        return f"{value:.3f}" if isinstance(value, float) else str(value)

    runs = [("HRegNet", report["hregnet"])]
    if "kiss_icp" in report:
        runs.append(("KISS-ICP", report["kiss_icp"]))
    columns = [*FIGURES, "fallbacks", "latency_p50_ms", "latency_p95_ms"]
    print(f"sequence {report['sequence']}: {report['scans']} scans, stride {report['stride']}, "
          f"frame gap {report['frame_gap']}, refinement {report['refinement']}, "
          f"device {report['device']}", file=sys.stdout)
    width = max(map(len, columns)) + 2
    print(f"{'':<{width}}" + "".join(f"{name:>12}" for name, _ in runs))
    for column in columns:
        print(f"{column:<{width}}" + "".join(f"{fmt(r.get(column)):>12}" for _, r in runs))
    print(f"constraints: {report['hregnet']['sources']}")
