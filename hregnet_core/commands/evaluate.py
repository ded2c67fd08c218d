"""``hregnet evaluate GT EST``: odometry metrics of an estimated trajectory against ground truth."""
from __future__ import annotations

import argparse
import json

HELP = "odometry metrics (KITTI drift, ATE, RPE) of an estimated trajectory against ground truth"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("gt", help="ground-truth poses (KITTI 12 numbers a line, or TUM)")
    parser.add_argument("est", help="estimated poses, in the same frame as GT (KITTI or TUM)")
    parser.add_argument("--gap", type=int, default=10, help="frame gap of the RPE (default 10)")
    parser.add_argument("--max-dt", type=float, default=0.02,
                        help="TUM files of different lengths are matched by timestamp within "
                             "this many seconds (default 0.02)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--plot", metavar="OUT.png",
                        help="write trajectories and error vs distance")


def associate(gt, est, max_dt: float):
    """Pose pairs of the two files: index by index, or by timestamp when both are TUM."""
    import numpy as np

    from hregnet_core.errors import DataError

    (gt_poses, gt_times), (est_poses, est_times) = gt, est
    if gt_times is None or est_times is None:
        if len(gt_poses) != len(est_poses):
            raise DataError(f"ground truth has {len(gt_poses)} poses and the estimate "
                            f"{len(est_poses)}: give the same number, or both as TUM files "
                            "with timestamps")
        return gt_poses, est_poses
    nearest = np.clip(np.searchsorted(gt_times, est_times), 1, len(gt_times) - 1)
    earlier = np.abs(gt_times[nearest - 1] - est_times) < np.abs(gt_times[nearest] - est_times)
    nearest = nearest - earlier
    matched = np.abs(gt_times[nearest] - est_times) <= max_dt
    if matched.sum() < 2:
        raise DataError(f"fewer than 2 estimated poses lie within {max_dt} s of a ground-truth "
                        "timestamp: are both files on the same clock?")
    return gt_poses[nearest[matched]], est_poses[matched]


def run(args: argparse.Namespace) -> int:
    from hregnet_core.kitti import load_poses
    from hregnet_core.metrics import ate_errors_m, odometry_summary, trajectory_distances_m

    gt, est = associate(load_poses(args.gt), load_poses(args.est), args.max_dt)
    summary = {"gt": args.gt, "est": args.est, **odometry_summary(gt, est, args.gap)}
    if args.plot:
        from hregnet_core.plots import plot_trajectories

        plot_trajectories(args.plot, gt, est, ate_errors_m(gt, est), trajectory_distances_m(gt),
                          title=f"{args.est} vs {args.gt}")
        summary["plot"] = args.plot
    if args.json:
        print(json.dumps(summary))
        return 0

    def show(value, fmt):
        return "n/a (drive shorter than 100 m)" if value is None else format(value, fmt)

    print(f"frames {summary['frames']}, length {summary['length_m']:.1f} m")
    print(f"KITTI drift: translation {show(summary['t_err_pct'], '.3f')} %, "
          f"rotation {show(summary['r_err_deg_per_100m'], '.4f')} deg/100 m")
    print(f"ATE (SE(3)-aligned) RMSE {summary['ate_m']:.3f} m, max {summary['ate_max_m']:.3f} m")
    if summary["rpe_trans_rmse_m"] is not None:
        print(f"RPE at {args.gap} frames: translation RMSE {summary['rpe_trans_rmse_m']:.4f} m, "
              f"rotation mean {summary['rpe_rot_mean_deg']:.4f} deg")
    if args.plot:
        print(f"plot written to {args.plot}")
    return 0
