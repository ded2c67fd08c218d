"""``hregnet simulate OUT``: write a simulated drive in KITTI's odometry layout."""
from __future__ import annotations

import argparse

from hregnet_core.simulator.scanner import ScannerConfig
from hregnet_core.simulator.scenes import SCENES

HELP = "simulate a HDL-64E drive and write it as a KITTI odometry sequence"


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("out", help="KITTI root to write (OUT/sequences/NN, OUT/poses/NN.txt)")
    parser.add_argument("--sequence", default="00", help="sequence name, two digits (default 00)")
    parser.add_argument("--frames", type=_positive_int, default=None,
                        help="number of scans (default: 200, or every pose of --trajectory)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the world and the noise")
    parser.add_argument("--trajectory", help="KITTI poses file (camera-0 frame) to drive along; "
                                             "default: procedural urban driving at 10 Hz")
    parser.add_argument("--start", type=int, default=0,
                        help="first pose of --trajectory to drive from (default 0)")
    parser.add_argument("--calib", help="KITTI calib.txt whose Tr (and P0..P3) to use "
                                        "(default: a KITTI-typical calibration)")
    parser.add_argument("--scene", default="urban", choices=SCENES,
                        help="urban town (default), or a degenerate tunnel / flat field")
    default_steps = ScannerConfig.azimuth_steps
    parser.add_argument("--azimuth-steps", type=_positive_int, default=default_steps,
                        help=f"laser firings per revolution (default {default_steps}, "
                             "the HDL-64E at 10 Hz)")
    parser.add_argument("--motion-distortion", action="store_true",
                        help="record each azimuth from where the moving sensor was, as KITTI's "
                             "uncompensated scans (default: every scan taken at one instant)")
    parser.add_argument("--point-times", action="store_true",
                        help="also write each point's time from its scan's stamp (s, float32) "
                             "under point_times/, as a driver's per-point time field (kitti2bag "
                             "carries it into the clouds)")
    parser.add_argument("--shake-deg", type=float, default=0.0,
                        help="amplitude of a yaw oscillation added to the trajectory, degrees "
                             "(a hand-held or legged platform; default 0: none)")
    parser.add_argument("--shake-hz", type=float, default=1.7,
                        help="frequency of that oscillation, Hz (default 1.7)")


def run(args: argparse.Namespace) -> int:
    import resource
    import time

    from hregnet_core.simulator import simulate_drive

    frames = args.frames if args.frames is not None or args.trajectory else 200
    scanner = ScannerConfig(azimuth_steps=args.azimuth_steps,
                            motion_distortion=args.motion_distortion)
    wall, cpu = time.perf_counter(), time.process_time()
    folder = simulate_drive(args.out, args.sequence, frames, args.seed, args.trajectory,
                            args.scene, progress=True, calib=args.calib, scanner=scanner,
                            start=args.start, shake=(args.shake_deg, args.shake_hz),
                            point_times=args.point_times)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    scans = len(list((folder / "velodyne").glob("*.bin")))
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"wrote {scans} scans to {folder}")
    print(f"{scans / wall:.2f} scans/s wall, {scans / cpu:.2f} scans per CPU-second "
          f"(world building included), peak RSS {peak_mb:.0f} MB")
    return 0
