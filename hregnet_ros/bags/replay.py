"""``hregnet replay``: drive a bag's clouds through ``registration_node`` and evaluate it.

1. Open the bag and check the cloud topic (before anything starts).
2. Start the node (sim time, reliable QoS) or attach to a running one.
3. Latch the bag's ``/tf_static`` (the LiDAR's mount), then publish ``/clock`` and each
   cloud with its original stamp: in lockstep (wait for each scan's odometry) or at R times
   real time (the node drops what it cannot keep up with).
4. Record the node's odometry; write the trajectory, metrics and plots (``replay_report``).
A bag that breaks part-way still gets its outputs for the scans played, then one error.
"""
from __future__ import annotations

import argparse
import signal
import sys
import time
from pathlib import Path

from hregnet_core.errors import DataError, HRegNetError
from hregnet_ros.bags.topics import KEYPOINTS_TOPIC

HELP = "replay a bag's clouds through registration_node and evaluate its odometry"

NODE_START_TIMEOUT_S = 120.0
DIAGNOSTICS_WAIT_S = 3.0  # the node reports its counters about once a second


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bag", type=Path, help="rosbag2 folder (mcap or sqlite3)")
    parser.add_argument("--out", type=Path, required=True,
                        help="folder for the results (created; must be new or empty)")
    parser.add_argument("--topic", help="PointCloud2 topic of the bag to play (default: its "
                                        "only one, or /kitti/velodyne_points)")
    parser.add_argument("--odom-topic", default="/odom", help="odometry topic of the node")
    parser.add_argument("--keypoints-topic", default=KEYPOINTS_TOPIC,
                        help="the node's keypoints, written into the MCAP (default: "
                             f"{KEYPOINTS_TOPIC})")
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--lockstep", action="store_true",
                      help="wait for each scan's odometry before the next (the default)")
    mode.add_argument("--rate", type=float, help="play at RATE times real time instead")
    parser.add_argument("--timeout", type=float, default=60.0,
                        help="seconds to wait for one scan's odometry (default 60)")
    parser.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                        help="registration_node parameter, e.g. weights=model.pth (repeatable; "
                             "frame_gap also sets the RPE's gap)")
    parser.add_argument("--attach", action="store_true",
                        help="use a registration_node already running (on sim time, reliable "
                             "QoS, subscribed to the bag's topic) instead of starting one")
    parser.add_argument("--poses", type=Path,
                        help="ground truth file (KITTI or TUM, one pose per cloud) instead of "
                             "the bag's /kitti/ground_truth")
    parser.add_argument("--calib", type=Path,
                        help="KITTI calib.txt: --poses are camera-0 poses, compare in the "
                             "LiDAR frame")


def run(args: argparse.Namespace) -> int:
    from hregnet_ros.bags.report import format_summary

    signal.signal(signal.SIGTERM, _interrupt)  # stop the node and keep the results, as Ctrl-C
    if args.rate is not None and args.rate <= 0:
        raise HRegNetError(f"--rate must be positive, got {args.rate}")
    if args.attach and any(not p.startswith("frame_gap=") for p in args.param):
        raise HRegNetError("with --attach the running node keeps its own parameters: only "
                           "--param frame_gap=N (for the RPE) is used")
    summary = replay(args.bag, args.out, topic=args.topic, odom_topic=args.odom_topic,
                     keypoints_topic=args.keypoints_topic,
                     rate=args.rate, timeout_s=args.timeout, params=args.param,
                     attach=args.attach, poses=args.poses, calib=args.calib)
    print(format_summary(summary, args.out))
    return 0


def replay(bag: Path, out: Path, *, topic: str | None = None, odom_topic: str = "/odom",
           keypoints_topic: str = KEYPOINTS_TOPIC,
           rate: float | None = None, timeout_s: float = 60.0, params: list[str] = (),
           attach: bool = False, poses: Path | None = None, calib: Path | None = None,
           progress: bool = True) -> dict:
    """Replay ``bag`` through the node and write the results into ``out``; -> the summary.

    ``rate`` None plays in lockstep. Raises the bag's DataError after writing the results
    of the scans played, and HRegNetError when the node fails to start or dies.
    """
    from hregnet_ros.bags.player import Player, node_arguments
    from hregnet_ros.bags.report import Replayed, ground_truth_from_file, write_results
    from hregnet_ros.bags.source import BagSource
    from hregnet_ros.bags.topics import GROUND_TRUTH_TOPIC
    from hregnet_ros.harness.process import NodeProcess

    out = Path(out)
    if out.exists() and any(out.iterdir()):
        raise HRegNetError(f"{out} is not empty; choose a new --out folder")
    with BagSource(bag, topic) as source:
        if rate is None and not any(p.startswith("schedule=") for p in params):
            params = [*params, "schedule=lockstep"]  # every scan waits for its registration
        arguments = node_arguments(source.topic, odom_topic, list(params))
        truth = ground_truth_from_file(poses, calib) if poses else source.ground_truth()
        if poses and source.num_clouds not in (None, len(truth)):
            raise DataError(f"poses file {poses} has {len(truth)} poses but bag {bag} has "
                            f"{source.num_clouds} clouds on {source.topic}: give one pose per "
                            f"cloud, in order")
        played = Replayed(bag=str(bag), topic=source.topic, rate=rate, params=list(params),
                          ground_truth=truth, ground_truth_by_frame=poses is not None,
                          ground_truth_source=str(poses) if poses else
                          (f"bag {GROUND_TRUTH_TOPIC}" if truth else None),
                          static_transforms=source.static_transforms())
        out.mkdir(parents=True, exist_ok=True)
        node = None if attach else NodeProcess(arguments, out / "node.log")
        player = summary = None
        try:
            player = Player(source.topic, odom_topic, keypoints_topic, played.static_transforms)
            if progress:
                print(f"replay: waiting for registration_node on {source.topic} "
                      f"({'attached' if attach else 'starting, log in ' + str(node.log_path)})",
                      file=sys.stderr)
            player.wait_for_node(NODE_START_TIMEOUT_S, node)
            _play(source, player, node, played, rate, timeout_s, progress)
        except (HRegNetError, KeyboardInterrupt) as exc:
            played.error = str(exc) or type(exc).__name__
            raise
        finally:
            if player is not None:
                if played.sent:
                    played.node_counts = player.wait_for_node_counts(len(player.received),
                                                                     DIAGNOSTICS_WAIT_S)
                played.received = dict(player.received)
                played.keypoints = dict(player.keypoints)
                player.close()
            if node is not None:
                node.stop()
            if played.sent:
                summary = write_results(out, played)
    if summary is None:
        raise DataError(f"bag {bag} holds no clouds on {played.topic}")
    return summary


def _play(source, player, node, played, rate: float | None, timeout_s: float,
          progress: bool) -> None:
    """Publish every cloud (lockstep or at ``rate``) and wait for the last odometry."""
    from hregnet_core.progress import progress as stage

    bar = stage(total=source.num_clouds, desc="replay", unit="scan", enabled=progress)
    first_stamp = first_wall = None
    try:
        for stamp, raw in source.clouds():
            if rate is not None:
                first_stamp = first_stamp if first_stamp is not None else stamp
                first_wall = first_wall if first_wall is not None else time.monotonic()
                time.sleep(max(0.0, first_wall + (stamp - first_stamp) * 1e-9 / rate
                               - time.monotonic()))
            if played.lidar_frame is None:  # the mount the node looks up ends here
                played.lidar_frame = _frame_id(raw)
            played.sent.append((stamp, player.publish(stamp, raw)))
            if rate is None and player.wait_for(stamp, timeout_s) is None:
                _check_alive(node)
            bar.update()
            bar.set_postfix(odometry=len(player.received), refresh=False)
        if played.sent:
            player.wait_for(played.sent[-1][0], timeout_s)
            _check_alive(node)
    finally:
        bar.close()


def _frame_id(raw: bytes) -> str:
    """The frame_id of a serialized PointCloud2."""
    from hregnet_ros.bags import messages as msgs

    return msgs.typestore().deserialize_cdr(raw, msgs.CLOUD_TYPE).header.frame_id


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


def _check_alive(node) -> None:
    if node is not None and not node.alive():
        raise HRegNetError(node.exit_message())

