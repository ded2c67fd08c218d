"""The results of one replay: trajectory files, an MCAP for Foxglove, metrics and plots.

Every file is written under a temporary name and renamed when complete; ``summary.json``
comes last and says whether the replay was ``complete`` (and if not, the ``error``).
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer

from hregnet_core import metrics, plots
from hregnet_core.kitti import (
    camera_to_lidar,
    load_poses,
    read_calib,
    save_poses_kitti,
    save_poses_tum,
)
from hregnet_ros.bags import messages as msgs
from hregnet_ros.bags.atomic import atomic_output
from hregnet_ros.bags.topics import GROUND_TRUTH_TOPIC, KEYPOINTS_TOPIC, LIDAR_FRAME, latched_qos
from hregnet_ros.node.config import NodeConfig, pose_matrix

ACCURACY_KEYS = ("length_m", "t_err_pct", "r_err_deg_per_100m", "ate_m", "ate_max_m",
                 "rpe_trans_rmse_m", "rpe_rot_mean_deg", "rpe1_trans_rmse_m", "rpe1_trans_max_m",
                 "jumps_over_0p5_m")


@dataclass
class Replayed:
    """What a replay did: ``sent`` = ``[(stamp ns, wall s)]``, ``received`` = stamp -> Received.

    ``ground_truth`` maps stamp ns (from the bag) or, with ``ground_truth_by_frame``, the
    frame index (from a poses file) to a pose [4, 4].
    """

    bag: str
    topic: str
    rate: float | None
    params: list[str]
    ground_truth: dict
    ground_truth_by_frame: bool
    ground_truth_source: str | None
    sent: list = field(default_factory=list)
    received: dict = field(default_factory=dict)
    keypoints: dict = field(default_factory=dict)  # stamp ns -> the node's serialized keypoints
    node_counts: dict = field(default_factory=dict)  # the node's diagnostics counters
    error: str | None = None
    static_transforms: list = field(default_factory=list)  # the bag's serialized /tf_static
    lidar_frame: str | None = None  # the clouds' frame_id

    def _param(self, wanted: str):
        """The node parameter ``wanted`` as the node parses it (YAML), None if not given."""
        import yaml

        values = [value for name, _, value in (p.partition("=") for p in self.params)
                  if name == wanted]
        try:
            return yaml.safe_load(values[-1]) if values else None
        except yaml.YAMLError:
            return None

    @property
    def frame_gap(self) -> int:
        """The RPE's frame gap: the ``frame_gap`` parameter given, else the node's default."""
        gap = self._param("frame_gap")
        return gap if isinstance(gap, int) and gap > 0 else NodeConfig().frame_gap

    @property
    def base_to_lidar(self) -> np.ndarray:
        """[4, 4] LiDAR pose in the node's base frame: its poses, times this, are LiDAR poses.

        As the node takes it: the ``base_to_lidar`` parameter unless all zero, else the bag's
        ``/tf_static`` from the base frame to the clouds' frame, else the identity.
        """
        xyz_rpy = self._param("base_to_lidar")
        if isinstance(xyz_rpy, list) and len(xyz_rpy) == 6 and any(xyz_rpy):
            return pose_matrix([float(v) for v in xyz_rpy])
        mount = self._bag_mount()
        return np.eye(4) if mount is None else mount

    def _bag_mount(self) -> np.ndarray | None:
        """The bag's /tf_static from the node's base frame to the clouds' (None: not there)."""
        from hregnet_ros.node.static_tf import TransformTree

        if self.lidar_frame is None or not self.static_transforms:
            return None
        base_frame = self._param("base_frame") or NodeConfig().base_frame
        tree, store = TransformTree(), msgs.typestore()
        for raw in self.static_transforms:
            tree.add(store.deserialize_cdr(raw, msgs.TF_TYPE))
        return tree.lookup(str(base_frame), self.lidar_frame)


def ground_truth_from_file(poses: Path, calib: Path | None) -> dict[int, np.ndarray]:
    """``{frame index: pose [4, 4]}`` from a KITTI/TUM poses file (camera-0 if ``calib``)."""
    trajectory, _ = load_poses(poses)
    if calib is not None:
        trajectory = camera_to_lidar(trajectory, read_calib(calib)["Tr"])
    return dict(enumerate(trajectory))


def write_results(out: Path, played: Replayed) -> dict:
    """Write every output of ``played`` into ``out``; -> the summary (also summary.json)."""
    store = msgs.typestore()
    done = [(i, stamp, sent, played.received[stamp])
            for i, (stamp, sent) in enumerate(played.sent) if stamp in played.received]
    odometry = [store.deserialize_cdr(r.raw, msgs.ODOMETRY_TYPE) for *_, r in done]
    estimate = np.array([msgs.odometry_pose(o) for o in odometry]).reshape(-1, 4, 4)
    stamps = np.array([stamp for _, stamp, _, _ in done], dtype=np.int64)
    latency_ms = np.array([(r.wall_s - sent) * 1e3 for _, _, sent, r in done])

    with atomic_output(out / "trajectory.kitti.txt") as path:
        save_poses_kitti(path, estimate)
    with atomic_output(out / "trajectory.tum.txt") as path:
        save_poses_tum(path, estimate, stamps * 1e-9)
    lidar = estimate @ played.base_to_lidar  # the ground truth is of the LiDAR
    truth = _matched_ground_truth(played, done, lidar)
    _write_mcap(out / "odometry.mcap", done, truth, odometry, played)

    summary = {
        "bag": played.bag, "topic": played.topic,
        "mode": "lockstep" if played.rate is None else "rate", "rate": played.rate,
        "params": played.params,
        "frames": len(played.sent), "published": len(done),
        "dropped": len(played.sent) - len(done),
        "latency_ms": {k: v for k, v in metrics.latency_summary(latency_ms).items()
                       if k != "mean"},
        "node": played.node_counts or None,
        "ground_truth": played.ground_truth_source,
        "evaluated_frames": 0,
        **dict.fromkeys(ACCURACY_KEYS),  # null without ground truth
        "rpe_gap_frames": played.frame_gap,
    }
    evaluated = [k for k, pose in enumerate(truth) if pose is not None]
    if len(evaluated) >= 2:
        gt = np.stack([truth[k] for k in evaluated])
        accuracy = metrics.odometry_summary(gt, lidar[evaluated], played.frame_gap)
        accuracy.pop("frames")
        summary.update(accuracy, evaluated_frames=len(evaluated))
        _write_plots(out, gt, lidar[evaluated])
    summary.update(complete=played.error is None, error=played.error)
    with atomic_output(out / "summary.json") as path:
        path.write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def format_summary(summary: dict, out: Path, **extra_rows: str) -> str:
    """A replay's summary as an aligned table: scans, drift, ATE, RPE, latency, files."""
    def fmt(value, unit: str, digits: int = 2) -> str:
        return "n/a" if value is None else f"{value:.{digits}f}{unit}"

    latency = summary["latency_ms"]
    mode = "lockstep" if summary["rate"] is None else f"{summary['rate']:g}x real time"
    rows = {
        "scans": f"{summary['frames']} replayed ({mode}), {summary['published']} with "
                 f"odometry, {summary['dropped']} dropped",
        "drive length": fmt(summary.get("length_m"), " m", 1),
        "KITTI drift": (f"{fmt(summary.get('t_err_pct'), ' %')}, "
                        f"{fmt(summary.get('r_err_deg_per_100m'), ' deg/100 m', 3)}"
                        if summary.get("t_err_pct") is not None else "n/a (drive < 100 m)"),
        "ATE (RMSE)": fmt(summary.get("ate_m"), " m"),
        f"RPE @{summary.get('rpe_gap_frames')} frames":
            f"{fmt(summary.get('rpe_trans_rmse_m'), ' m', 3)}, "
            f"{fmt(summary.get('rpe_rot_mean_deg'), ' deg', 3)}",
        "RPE @1 frame": (f"{fmt(summary.get('rpe1_trans_rmse_m'), ' m', 3)} RMSE, worst "
                         f"{fmt(summary.get('rpe1_trans_max_m'), ' m', 3)}, "
                         f"{summary.get('jumps_over_0p5_m', 'n/a')} jumps over 0.5 m"),
        "latency": f"p50 {fmt(latency['p50'], ' ms', 0)}, p95 {fmt(latency['p95'], ' ms', 0)}, "
                   f"max {fmt(latency['max'], ' ms', 0)}",
        "node": ("no diagnostics" if not summary.get("node") else
                 "{fallbacks} fallbacks, {bad_clouds} bad clouds, {dropped} dropped, "
                 "{errors} errors (node counters)".format(**summary["node"])),
        **extra_rows,
        "plots": (f"{out / 'trajectory.png'}, {out / 'errors.png'}"
                  if summary["evaluated_frames"] else "none (no ground truth to compare with)"),
        "Foxglove": str(out / "odometry.mcap"),
        "summary": str(out / "summary.json"),
    }
    if summary.get("ground_truth") is None:
        rows["KITTI drift"] = "n/a (no ground truth)"
    width = max(len(name) for name in rows)
    return "\n".join(f"  {name:<{width}}  {value}" for name, value in rows.items())


def _matched_ground_truth(played: Replayed, done: list, estimate: np.ndarray) -> list:
    """The ground-truth pose [4, 4] of each scan with odometry (None where there is none).

    ``estimate`` [F, 4, 4] are the LiDAR poses. The ground truth is re-anchored so that the
    first scan with both starts where the estimate starts: drift,
    ATE and RPE do not change, and plots and the MCAP show both in the odometry frame.
    """
    truth = [played.ground_truth.get(i if played.ground_truth_by_frame else stamp)
             for i, stamp, _, _ in done]
    first = next((k for k, pose in enumerate(truth) if pose is not None), None)
    if first is None:
        return truth
    anchor = estimate[first] @ np.linalg.inv(truth[first])
    return [None if pose is None else anchor @ pose for pose in truth]




def _write_mcap(path: Path, done: list, truth: list, odometry: list, played: Replayed) -> None:
    """One MCAP file for Foxglove: the node's odometry (as received) and keypoints, /tf of
    each pose (odom -> base) and of the mount (base -> LiDAR), and the ground truth."""
    store = msgs.typestore()
    with atomic_output(path) as staged:
        bag = staged.with_suffix("")
        with Writer(bag, version=Writer.VERSION_LATEST,
                    storage_plugin=StoragePlugin.MCAP) as writer:
            estimate = writer.add_connection("/odom", msgs.ODOMETRY_TYPE, typestore=store)
            reference = writer.add_connection(GROUND_TRUTH_TOPIC, msgs.ODOMETRY_TYPE,
                                              typestore=store)
            tf = writer.add_connection("/tf", msgs.TF_TYPE, typestore=store)
            keypoints = (writer.add_connection(KEYPOINTS_TOPIC, msgs.CLOUD_TYPE, typestore=store)
                         if played.keypoints else None)
            if done and played.keypoints:
                _write_mount(writer, store, done[0][1], odometry[0].child_frame_id,
                             store.deserialize_cdr(next(iter(played.keypoints.values())),
                                                   msgs.CLOUD_TYPE).header.frame_id,
                             played.base_to_lidar)
            for (_, stamp, _, received), pose, odom in zip(done, truth, odometry):
                writer.write(estimate, stamp, received.raw)
                base = msgs.static_transform(msgs.odometry_pose(odom), stamp,
                                             odom.header.frame_id, odom.child_frame_id)
                writer.write(tf, stamp, store.serialize_cdr(base, msgs.TF_TYPE))
                if stamp in played.keypoints:
                    writer.write(keypoints, stamp, played.keypoints[stamp])
                if pose is not None:
                    gt = msgs.odometry(pose, stamp, odom.header.frame_id, LIDAR_FRAME)
                    writer.write(reference, stamp, store.serialize_cdr(gt, msgs.ODOMETRY_TYPE))
        (bag / f"{bag.name}.mcap").rename(staged)


def _write_mount(writer, store, stamp: int, base_frame: str, lidar_frame: str,
                 base_to_lidar: np.ndarray) -> None:
    """/tf_static base -> LiDAR (from base_to_lidar), so the keypoints have a place."""
    if lidar_frame == base_frame:
        return
    static = writer.add_connection("/tf_static", msgs.TF_TYPE, typestore=store,
                                   offered_qos_profiles=[latched_qos()])
    mount = msgs.static_transform(base_to_lidar, stamp, base_frame, lidar_frame)
    writer.write(static, stamp, store.serialize_cdr(mount, msgs.TF_TYPE))


def _write_plots(out: Path, gt: np.ndarray, estimate: np.ndarray) -> None:
    """``trajectory.png`` (from above) and ``errors.png`` (error against distance travelled)."""
    with atomic_output(out / "trajectory.png") as path:
        plots.plot_trajectories(path, gt, estimate, metrics.ate_errors_m(gt, estimate),
                                metrics.trajectory_distances_m(gt), title="hregnet replay")
    with atomic_output(out / "errors.png") as path:
        plots.plot_drift_by_segment(path, gt, estimate)
