"""``hregnet kitti2bag``: a KITTI odometry sequence as a ROS 2 bag, written with rosbags.

Topics (stamps = a fixed start epoch + ``times.txt``, so the same input gives the same bag):
- ``/kitti/velodyne_points`` sensor_msgs/PointCloud2, x y z intensity float32, frame ``velodyne``
  (and ``time``, float32 s from the stamp, where the sequence holds point times:
  ``hregnet simulate --point-times``);
- ``/kitti/ground_truth`` nav_msgs/Odometry, the LiDAR's ground-truth pose (``inv(Tr) P Tr``)
  of ``velodyne`` in ``world``;
- ``/tf_static`` ``base_link -> velodyne`` (identity: KITTI odometry has no vehicle frame).
Each topic records the QoS that ``ros2 bag play`` offers it with: the clouds best effort
(as drivers offer them), the ground truth reliable, ``/tf_static`` reliable and transient-local.
The bag is written under a temporary name and renamed when complete.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from hregnet_core.errors import DataError
from hregnet_ros.bags.topics import (
    BASE_FRAME,
    CLOUD_TOPIC,
    GROUND_TRUTH_TOPIC,
    LIDAR_FRAME,
    START_EPOCH_NS,
    TF_STATIC_TOPIC,
    WORLD_FRAME,
    latched_qos,
    qos_profile,
    sensor_data_qos,
)

HELP = "convert a KITTI odometry sequence to a ROS 2 bag (PointCloud2, ground truth, tf_static)"



def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("kitti_root", type=Path,
                        help="KITTI odometry root (holding sequences/NN/ and poses/NN.txt)")
    parser.add_argument("--sequence", required=True, help="sequence number, e.g. 07")
    parser.add_argument("out", type=Path, help="bag folder to create (must not exist)")
    parser.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap",
                        help="rosbag2 storage plugin (default: mcap)")
    parser.add_argument("--start", type=int, default=0, help="first frame (default 0)")
    parser.add_argument("--end", type=int, default=None,
                        help="frame to stop before (default: the end of the sequence)")
    parser.add_argument("--stride", type=int, default=1,
                        help="take every n-th frame: a LiDAR at 1/n of the rate (default 1)")


def run(args: argparse.Namespace) -> int:
    out = convert(args.kitti_root, args.sequence, args.out, storage=args.storage,
                  start=args.start, end=args.end, stride=args.stride)
    print(f"wrote {out}")
    return 0


def convert(kitti_root: Path, sequence: str, out: Path, *, storage: str = "mcap",
            start: int = 0, end: int | None = None, stride: int = 1,
            progress: bool = True) -> Path:
    """Write every ``stride``-th of frames ``[start, end)`` of KITTI ``sequence`` as the bag
    folder ``out``.

    Raises DataError when ``out`` exists, a KITTI file is missing or malformed, or the frame
    range is empty or outside the sequence. Without ``poses/NN.txt`` (KITTI's test sequences
    11-21) the bag has no ground truth topic.
    """
    from rosbags.rosbag2 import StoragePlugin, Writer

    from hregnet_core.kitti import KittiSequence
    from hregnet_core.progress import progress as stage
    from hregnet_ros.bags import messages as msgs
    from hregnet_ros.bags.atomic import atomic_output

    out = Path(out)
    if out.exists():
        raise DataError(f"{out} exists already; not overwriting it (remove it or choose "
                        "another name)")
    kitti = KittiSequence(kitti_root, sequence)
    times_s, poses_lidar = kitti.times, _ground_truth(kitti)
    end = len(times_s) if end is None else end
    if not 0 <= start < end <= len(times_s):
        raise DataError(f"frames [{start}, {end}) are outside sequence {sequence}, "
                        f"which has frames [0, {len(times_s)})")
    if stride < 1:
        raise DataError(f"stride must be at least 1, got {stride}")
    stamps = START_EPOCH_NS + np.round(np.asarray(times_s) * 1e9).astype(np.int64)

    store = msgs.typestore()
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    with atomic_output(out) as partial, \
            Writer(partial, version=Writer.VERSION_LATEST, storage_plugin=plugin) as writer:
        clouds = writer.add_connection(CLOUD_TOPIC, msgs.CLOUD_TYPE, typestore=store,
                                       offered_qos_profiles=[sensor_data_qos()])
        truth = None if poses_lidar is None else writer.add_connection(
            GROUND_TRUTH_TOPIC, msgs.ODOMETRY_TYPE, typestore=store,
            offered_qos_profiles=[qos_profile(depth=10, reliable=True)])
        tf_static = writer.add_connection(TF_STATIC_TOPIC, msgs.TF_TYPE, typestore=store,
                                          offered_qos_profiles=[latched_qos()])
        first = int(stamps[start])
        tf = msgs.static_transform(np.eye(4), first, BASE_FRAME, LIDAR_FRAME)
        writer.write(tf_static, first, store.serialize_cdr(tf, msgs.TF_TYPE))
        for i in stage(range(start, end, stride), desc=f"kitti2bag {sequence}", unit="scan",
                       enabled=progress):
            stamp = int(stamps[i])
            points, times_s = kitti.timed_scan(i)
            cloud = msgs.point_cloud(points, stamp, LIDAR_FRAME, times_s)
            writer.write(clouds, stamp, store.serialize_cdr(cloud, msgs.CLOUD_TYPE))
            if truth is not None:
                odom = msgs.odometry(poses_lidar[i], stamp, WORLD_FRAME, LIDAR_FRAME)
                writer.write(truth, stamp, store.serialize_cdr(odom, msgs.ODOMETRY_TYPE))
    return out


def _ground_truth(kitti) -> np.ndarray | None:
    """LiDAR-frame poses [F, 4, 4], or None for a sequence without a poses file (11-21)."""
    poses_file = kitti.root / "poses" / f"{kitti.name}.txt"
    if not poses_file.exists():
        print(f"kitti2bag: note: no {poses_file}; the bag has no {GROUND_TRUTH_TOPIC}",
              file=sys.stderr)
        return None
    return kitti.poses_lidar
