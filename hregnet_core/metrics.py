"""Metrics of the paper (pair registration) and of the KITTI odometry benchmark.

Registration (HRegNet): RTE = ``|t - t_gt|`` (m), RRE = ``arccos((tr(R^T R_gt) - 1) / 2)``
(deg); a pair succeeds when RTE < 2 m and RRE < 5 deg; mean/std over successful pairs.

Odometry: KITTI drift exactly as its development kit computes it (segments of 100..800 m,
one starting every 10 frames, relative-pose error over the segment divided by its length),
the absolute trajectory error after an SE(3) alignment, and the relative pose error.
"""
from __future__ import annotations

import numpy as np

SUCCESS_RTE_M = 2.0
SUCCESS_RRE_DEG = 5.0
SEGMENT_LENGTHS_M = (100, 200, 300, 400, 500, 600, 700, 800)
SEGMENT_STEP_FRAMES = 10


def rotation_angle_deg(rotations: np.ndarray) -> np.ndarray:
    """Angle (deg) of rotations ``[..., 3, 3]``, with the arccos argument clipped to [-1, 1]."""
    return angle_from_trace_deg(np.trace(rotations, axis1=-2, axis2=-1))


def angle_from_trace_deg(trace: np.ndarray) -> np.ndarray:
    """Angle (deg) of a rotation whose matrix has ``trace``, the arccos argument clipped."""
    return np.degrees(np.arccos(np.clip((trace - 1.0) / 2.0, -1.0, 1.0)))


def rte_rre(estimated: np.ndarray, ground_truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """RTE (m) and RRE (deg) of ``[..., 4, 4]`` estimates against ground truth."""
    rte_m = np.linalg.norm(estimated[..., :3, 3] - ground_truth[..., :3, 3], axis=-1)
    relative = np.swapaxes(estimated[..., :3, :3], -1, -2) @ ground_truth[..., :3, :3]
    return rte_m, rotation_angle_deg(relative)


ERROR_COMPONENTS = ("along_m", "cross_m", "vertical_m", "yaw_deg", "tilt_deg")


def error_components(estimated: np.ndarray, ground_truth: np.ndarray) -> dict:
    """Where a ``[..., 4, 4]`` estimate misses the truth: its translation error split along the
    true translation's horizontal direction (``along_m``, signed: negative is too short),
    across it in the horizontal plane (``cross_m``) and vertically (``vertical_m``, signed);
    its rotation error split into yaw about the vertical (``yaw_deg``, signed) and what is left,
    the roll and pitch together (``tilt_deg``). Frames as ``rte_rre``'s: the translation error
    lies in the target frame."""
    error = estimated[..., :3, 3] - ground_truth[..., :3, 3]
    heading = ground_truth[..., :2, 3]
    length = np.linalg.norm(heading, axis=-1, keepdims=True)
    # a pair that barely moves has no direction of travel: its x axis stands in for one
    heading = np.where(length > 1e-6, heading / np.maximum(length, 1e-12), [1.0, 0.0])
    along = np.sum(error[..., :2] * heading, axis=-1)
    cross = error[..., 1] * heading[..., 0] - error[..., 0] * heading[..., 1]
    rotation = estimated[..., :3, :3] @ np.swapaxes(ground_truth[..., :3, :3], -1, -2)
    yaw = np.arctan2(rotation[..., 1, 0], rotation[..., 0, 0])
    # the angle of Rz(-yaw) @ rotation, from its trace
    c, s = np.cos(yaw), np.sin(yaw)
    trace = (c * (rotation[..., 0, 0] + rotation[..., 1, 1])
             + s * (rotation[..., 1, 0] - rotation[..., 0, 1]) + rotation[..., 2, 2])
    return {"along_m": along, "cross_m": cross, "vertical_m": error[..., 2],
            "yaw_deg": np.degrees(yaw), "tilt_deg": angle_from_trace_deg(trace)}


def registered(rte_m, rre_deg) -> np.ndarray:
    """The paper's success criterion, elementwise: RTE < 2 m and RRE < 5 deg."""
    return ((np.asarray(rte_m, float) < SUCCESS_RTE_M)
            & (np.asarray(rre_deg, float) < SUCCESS_RRE_DEG))


def registration_summary(rte_m: np.ndarray, rre_deg: np.ndarray) -> dict:
    """Recall and mean/std of RTE and RRE over successful pairs (the paper's table), and the
    medians over all pairs."""
    rte_m, rre_deg = np.asarray(rte_m, float), np.asarray(rre_deg, float)
    ok = registered(rte_m, rre_deg)

    def stat(values, fn):
        return float(fn(values[ok])) if ok.any() else None

    return {"pairs": int(len(ok)), "successful": int(ok.sum()),
            "recall": float(ok.mean()) if len(ok) else None,
            "rte_median_all_m": float(np.median(rte_m)) if len(ok) else None,
            "rre_median_all_deg": float(np.median(rre_deg)) if len(ok) else None,
            "rte_mean_m": stat(rte_m, np.mean), "rte_std_m": stat(rte_m, np.std),
            "rre_mean_deg": stat(rre_deg, np.mean), "rre_std_deg": stat(rre_deg, np.std)}


def layer_attribution(rte_m, rre_deg, coarse_rte_m, coarse_rre_deg) -> dict:
    """Which layer a pair's failure belongs to, by the paper's success criterion applied to
    the final pose and to the coarse layer's (layer 3) pose of the same pairs: how many the
    coarse layer registers, how many fail in the end, of those how many the coarse layer had
    already missed (``coarse_missed``) and how many it had registered and the fine layers
    lost (``lost_by_fine``), and how many the fine layers recovered from a coarse miss. How
    far the coarse layer was off on the coarse misses the fine layers recovered and on those
    they did not: the median and the 90th percentile of its RTE (m) and RRE (deg), None
    where there is no such pair."""
    coarse_rte_m, coarse_rre_deg = (np.asarray(a, float) for a in (coarse_rte_m, coarse_rre_deg))
    final = registered(rte_m, rre_deg)
    coarse = registered(coarse_rte_m, coarse_rre_deg)

    def spread(chosen):
        return {f"coarse_{name}_{label}": (float(np.quantile(values[chosen], q))
                                            if chosen.any() else None)
                for name, values in (("rte_m", coarse_rte_m), ("rre_deg", coarse_rre_deg))
                for label, q in (("median", 0.5), ("p90", 0.9))}

    return {"coarse_registered": int(coarse.sum()), "failed": int((~final).sum()),
            "coarse_missed": int((~final & ~coarse).sum()),
            "lost_by_fine": int((~final & coarse).sum()),
            "recovered_by_fine": int((final & ~coarse).sum()),
            "recovered": spread(final & ~coarse), "not_recovered": spread(~final & ~coarse)}


def recall_curve(errors: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    """Share of pairs whose error is below each threshold: ``[T]`` in [0, 1]."""
    errors = np.asarray(errors, float)
    if not len(errors):
        return np.zeros(len(thresholds))
    return (errors[None, :] < np.asarray(thresholds, float)[:, None]).mean(axis=1)


def trajectory_distances_m(poses: np.ndarray) -> np.ndarray:
    """Distance travelled (m) up to each frame of ``[F, 4, 4]`` poses: ``[F]``."""
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def kitti_segment_errors(gt: np.ndarray, est: np.ndarray) -> list[tuple[int, float, float, float]]:
    """The devkit's segment errors: ``(first_frame, length_m, t_err per m, r_err rad per m)``."""
    dist = trajectory_distances_m(gt)
    errors = []
    for first in range(0, len(gt), SEGMENT_STEP_FRAMES):
        for length in SEGMENT_LENGTHS_M:
            beyond = np.nonzero(dist[first:] > dist[first] + length)[0]
            if not len(beyond):
                continue
            last = first + beyond[0]
            delta_gt = np.linalg.inv(gt[first]) @ gt[last]
            delta_est = np.linalg.inv(est[first]) @ est[last]
            error = np.linalg.inv(delta_est) @ delta_gt
            r_err = np.radians(rotation_angle_deg(error[:3, :3]))
            errors.append((first, float(length), float(np.linalg.norm(error[:3, 3])) / length,
                           float(r_err) / length))
    return errors


def kitti_drift(gt: np.ndarray, est: np.ndarray) -> tuple[float | None, float | None]:
    """KITTI drift: translation (%) and rotation (deg/100 m); ``(None, None)`` under 100 m."""
    errors = kitti_segment_errors(gt, est)
    if not errors:
        return None, None
    table = np.array(errors)
    return float(100.0 * table[:, 2].mean()), float(100.0 * np.degrees(table[:, 3].mean()))


def align_se3(source_xyz: np.ndarray, target_xyz: np.ndarray) -> np.ndarray:
    """Umeyama alignment without scale: the ``[4, 4]`` rigid transform moving source onto target."""
    mu_s, mu_t = source_xyz.mean(0), target_xyz.mean(0)
    cov = (target_xyz - mu_t).T @ (source_xyz - mu_s)
    u, _, vt = np.linalg.svd(cov)
    fix = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    transform = np.eye(4)
    transform[:3, :3] = u @ fix @ vt
    transform[:3, 3] = mu_t - transform[:3, :3] @ mu_s
    return transform


def ate_errors_m(gt: np.ndarray, est: np.ndarray) -> np.ndarray:
    """Per-frame position error (m) of ``est`` after its SE(3) alignment onto ``gt``: ``[F]``."""
    align = align_se3(est[:, :3, 3], gt[:, :3, 3])
    aligned = est[:, :3, 3] @ align[:3, :3].T + align[:3, 3]
    return np.linalg.norm(aligned - gt[:, :3, 3], axis=1)


def rpe(gt: np.ndarray, est: np.ndarray, gap: int = 10) -> dict:
    """Relative pose error at a frame gap (error ``inv(dEst) dGt`` of each gap-frame motion):
    translation RMSE (m) and mean rotation angle (deg)."""
    if len(gt) <= gap:
        return {"rpe_gap_frames": gap, "rpe_trans_rmse_m": None, "rpe_rot_mean_deg": None}
    delta_gt = np.linalg.inv(gt[:-gap]) @ gt[gap:]
    delta_est = np.linalg.inv(est[:-gap]) @ est[gap:]
    error = np.linalg.inv(delta_est) @ delta_gt
    trans_m = np.linalg.norm(error[:, :3, 3], axis=1)
    return {"rpe_gap_frames": gap, "rpe_trans_rmse_m": float(np.sqrt(np.mean(trans_m ** 2))),
            "rpe_trans_max_m": float(trans_m.max()),
            "rpe_rot_mean_deg": float(rotation_angle_deg(error[:, :3, :3]).mean())}


JUMP_M = 0.5  # a one-frame error this large is a visible jump of the odometry


def one_frame_errors(gt: np.ndarray, est: np.ndarray) -> dict:
    """The error of each scan-to-scan motion: RMSE and max (m), and how many exceed
    ``JUMP_M``: what a controller that differentiates the odometry sees."""
    if len(gt) < 2:
        return {"rpe1_trans_rmse_m": None, "rpe1_trans_max_m": None, "jumps_over_0p5_m": 0}
    error = np.linalg.inv(np.linalg.inv(est[:-1]) @ est[1:]) @ (np.linalg.inv(gt[:-1]) @ gt[1:])
    trans_m = np.linalg.norm(error[:, :3, 3], axis=1)
    return {"rpe1_trans_rmse_m": float(np.sqrt(np.mean(trans_m ** 2))),
            "rpe1_trans_max_m": float(trans_m.max()),
            "rpe1_rot_max_deg": float(rotation_angle_deg(error[:, :3, :3]).max()),
            "jumps_over_0p5_m": int((trans_m > JUMP_M).sum())}


def odometry_summary(gt: np.ndarray, est: np.ndarray, gap: int = 10) -> dict:
    """Everything ``hregnet evaluate`` reports for two ``[F, 4, 4]`` trajectories."""
    if gt.shape != est.shape:
        raise ValueError(f"trajectories differ in length: {len(gt)} and {len(est)} poses")
    t_err_pct, r_err = kitti_drift(gt, est)
    ate = ate_errors_m(gt, est)
    return {"frames": int(len(gt)), "length_m": float(trajectory_distances_m(gt)[-1]),
            "t_err_pct": t_err_pct, "r_err_deg_per_100m": r_err,
            "ate_m": float(np.sqrt(np.mean(ate ** 2))), "ate_max_m": float(ate.max()),
            **rpe(gt, est, gap), **one_frame_errors(gt, est)}


def latency_summary(values_ms) -> dict:
    """p50, p95, max and mean (ms) of per-scan times; None for each without any."""
    arr = np.asarray(values_ms, dtype=float)
    if not len(arr):
        return {"p50": None, "p95": None, "max": None, "mean": None}
    return {"p50": float(np.percentile(arr, 50)), "p95": float(np.percentile(arr, 95)),
            "max": float(arr.max()), "mean": float(arr.mean())}
