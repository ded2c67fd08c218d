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

from hregnet_core.config import DESKEW, INFERENCE, RegistrarConfig, from_arguments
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
                                                   "precision", "refinement", *INFERENCE, *DESKEW])
    parser.add_argument("--compare", action="append", default=[], choices=["kiss-icp"],
                        help="also run KISS-ICP (defaults) on the same scans")
    parser.add_argument("--json", action="store_true", help="print only JSON on stdout")


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from hregnet_core import kitti
    from hregnet_core.errors import HRegNetError
    from hregnet_core.odometry import FrameGapOdometry, stream
    from hregnet_core.registrar import Registrar

    if args.stride < 1 or args.frame_gap < 1:
        raise HRegNetError("--stride and --frame-gap must be at least 1")
    seq = kitti.KittiSequence(args.root, args.sequence)
    kept = list(range(0, len(seq), args.stride))[:args.frames]
    gt = _ground_truth(seq, kept)
    registrar = Registrar(from_arguments(RegistrarConfig, args))
    registrar.warm_up()
    drive = stream(FrameGapOdometry(registrar, args.frame_gap),
                   (seq.timed_scan(i) for i in kept), seq.times_or_nominal()[kept])
    poses = drive.poses
    poses = np.linalg.inv(poses[0]) @ poses
    args.out.mkdir(parents=True, exist_ok=True)
    kitti.save_poses_kitti(args.out / "trajectory.kitti.txt", poses)
    ours = _summary(poses, drive.latency_ms[1:], gt, args.frame_gap)
    ours.update(fallbacks=sum(step.fallback for step in drive.steps), sources=drive.tallies())
    report = {"root": str(args.root), "sequence": seq.name, "scans": len(kept),
              "stride": args.stride, "frame_gap": args.frame_gap, "refinement": args.refinement,
              "deskew": args.deskew, "point_times": seq.has_point_times,
              "device": registrar.device.type, "hregnet": ours}
    if "kiss-icp" in args.compare:
        from hregnet_core.baselines import kiss_icp_odometry
        from hregnet_core.progress import progress

        scans = [seq.scan(i) for i in progress(kept, desc="KISS-ICP: reading", unit="scan")]
        latencies, kiss_poses = kiss_icp_odometry(scans)
        report["kiss_icp"] = {**_summary(kiss_poses, latencies[1:], gt, args.frame_gap),
                              "fallbacks": None, "sources": {}}
        kitti.save_poses_kitti(args.out / "kiss_icp.kitti.txt", kiss_poses)
    (args.out / "summary.json").write_text(json.dumps(report, indent=2))
    if gt is not None:
        _plot(args.out / "trajectory.png", gt, poses,
              f"sequence {seq.name}, stride {args.stride}")
    if args.json:
        print(json.dumps(report))
    else:
        _print_table(report)
    return 0


def _ground_truth(seq, kept):
    """The kept scans' LiDAR poses relative to the first ``[F, 4, 4]``, or None."""
    import numpy as np

    try:
        gt = seq.poses_lidar[kept]
    except Exception:  # KITTI 11-21 have no ground truth
        return None
    return np.linalg.inv(gt[0]) @ gt


def _summary(poses, latency_ms, gt, frame_gap: int) -> dict:
    """Latency p50/p95 and, with ground truth, every accuracy figure of a run."""
    from hregnet_core.metrics import latency_summary, odometry_summary

    latency = latency_summary(latency_ms)
    out = {"latency_p50_ms": latency["p50"], "latency_p95_ms": latency["p95"]}
    if gt is not None:
        out.update(odometry_summary(gt, poses, frame_gap))
    return out


def _plot(path: Path, gt, poses, title: str) -> None:
    from hregnet_core.metrics import ate_errors_m, trajectory_distances_m
    from hregnet_core.plots import plot_trajectories

    plot_trajectories(path, gt, poses, ate_errors_m(gt, poses), trajectory_distances_m(gt),
                      title=title)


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
