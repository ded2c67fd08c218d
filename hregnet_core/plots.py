"""Figures for ``hregnet evaluate``, ``benchmark``, ``odometry`` and ``replay`` (matplotlib,
Agg backend)."""
from __future__ import annotations

from pathlib import Path

import numpy as np


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(plt, fig, path, title: str) -> None:
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def ground_plane_axes(positions: np.ndarray) -> tuple[int, int]:
    """The two axes of ``[F, 3]`` positions with the widest spread: the view from above.

    x-y for LiDAR-frame trajectories, x-z for KITTI's camera frame (y points down).
    """
    spread = np.ptp(positions, axis=0)
    first, second = sorted(np.argsort(spread)[1:])
    return int(first), int(second)


def plot_trajectories(path: str | Path, gt: np.ndarray, est: np.ndarray,
                      position_error_m: np.ndarray, distance_m: np.ndarray,
                      title: str = "") -> None:
    """Ground truth and estimate ``[F, 4, 4]`` from above, and position error vs distance."""
    plt = _pyplot()
    a, b = ground_plane_axes(gt[:, :3, 3])
    names = "xyz"
    fig, (top, err) = plt.subplots(1, 2, figsize=(12, 5.5))
    top.plot(gt[:, a, 3], gt[:, b, 3], "k-", label="ground truth")
    top.plot(est[:, a, 3], est[:, b, 3], "r-", label="estimate")
    top.plot(gt[0, a, 3], gt[0, b, 3], "ko", label="start")
    top.set_xlabel(f"{names[a]} (m)")
    top.set_ylabel(f"{names[b]} (m)")
    top.set_aspect("equal", adjustable="datalim")
    top.legend()
    top.set_title("trajectories from above")
    err.plot(distance_m, position_error_m, "r-")
    err.set_xlabel("distance travelled (m)")
    err.set_ylabel("position error after SE(3) alignment (m)")
    err.set_title("error vs distance")
    err.grid(True, alpha=0.3)
    _save(plt, fig, path, title)


def plot_recall_curves(path: str | Path, rte_thresholds_m, rte_recall, rre_thresholds_deg,
                       rre_recall, title: str = "") -> None:
    """Registration recall against RTE and RRE thresholds (each ``[T]``, recall in [0, 1])."""
    plt = _pyplot()
    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4.5))
    panels = ((left, rte_thresholds_m, rte_recall, "RTE threshold (m)"),
              (right, rre_thresholds_deg, rre_recall, "RRE threshold (deg)"))
    for axis, thresholds, recall, label in panels:
        axis.plot(thresholds, 100 * np.asarray(recall), "b-")
        axis.set_xlabel(label)
        axis.set_ylabel("pairs below threshold (%)")
        axis.set_ylim(0, 101)
        axis.grid(True, alpha=0.3)
    _save(plt, fig, path, title)


def plot_recall_breakdown(path: str | Path, breakdowns: dict[str, dict],
                          title: str = "") -> None:
    """Recall (%) by class, one panel per ``{axis label: {class: registration_summary}}``
    (e.g. frame gap, speed, turn), with the number of pairs over each point."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(breakdowns), figsize=(5.5 * len(breakdowns), 4.5),
                             squeeze=False)
    for axis, (label, summaries) in zip(axes[0], breakdowns.items()):
        names = list(summaries)
        recall = [100 * (summaries[k]["recall"] or 0.0) for k in names]
        axis.plot(range(len(names)), recall, "bo-")
        for x, (k, r) in enumerate(zip(names, recall)):
            axis.annotate(str(summaries[k]["pairs"]), (x, r), textcoords="offset points",
                          xytext=(0, 6), ha="center", fontsize=7)
        axis.set_xticks(range(len(names)), names)
        axis.set_xlabel(label)
        axis.set_ylabel("recall (%), pairs above each point")
        axis.set_ylim(min(recall + [90.0]) - 2, 101.5)
        axis.grid(True, alpha=0.3)
    _save(plt, fig, path, title)


def plot_drift_by_segment(path: str | Path, gt: np.ndarray, estimate: np.ndarray) -> None:
    """The KITTI devkit's figure: drift (%, deg/100 m) against segment length (m).

    A drive shorter than the first segment (100 m) shows the aligned position error against
    distance travelled instead.
    """
    from hregnet_core import metrics

    plt = _pyplot()
    segments = np.array(metrics.kitti_segment_errors(gt, estimate)).reshape(-1, 4)
    fig, axes = plt.subplots(1, 2 if len(segments) else 1, figsize=(11, 4.5), squeeze=False)
    if len(segments):
        lengths = np.unique(segments[:, 1])
        t_err = [100 * segments[segments[:, 1] == n, 2].mean() for n in lengths]
        r_err = [100 * np.degrees(segments[segments[:, 1] == n, 3].mean()) for n in lengths]
        for axis, values, label in ((axes[0, 0], t_err, "translation error (%)"),
                                    (axes[0, 1], r_err, "rotation error (deg/100 m)")):
            axis.plot(lengths, values, "ro-")
            axis.set_xlabel("path length (m)")
            axis.set_ylabel(label)
            axis.grid(True, alpha=0.3)
    else:
        axis = axes[0, 0]
        axis.plot(metrics.trajectory_distances_m(gt), metrics.ate_errors_m(gt, estimate), "r-")
        axis.set_xlabel("distance travelled (m)")
        axis.set_ylabel("position error after SE(3) alignment (m)")
        axis.set_title("drive shorter than 100 m: no KITTI segments")
        axis.grid(True, alpha=0.3)
    _save(plt, fig, path, "")
