"""The odometry's validation and test drives, run against KISS-ICP: the README's tables.

    python tools/odometry_benchmark.py OUT [--split validation|test|all] [--markdown]
    python tools/odometry_benchmark.py OUT --online [--param NAME=VALUE ...]

``--online`` runs the online drives (seeds of their own) the way a robot would: each drive
converted to a bag (``kitti2bag --stride``) and played through ``registration_node`` at
real time (``hregnet replay --rate 1.0``), the player on the same cores; KISS-ICP runs on
the same scans in lockstep. For an AVX2-only CPU on one with AVX-512, set
``ONEDNN_MAX_CPU_ISA=AVX2`` and pass ``--param precision=float32``.

Simulates each drive once into ``OUT/drives`` (kept for reruns), runs ``hregnet odometry
--compare kiss-icp --json`` on it into ``OUT/runs/NAME`` and prints one row per drive. The
designs and thresholds of the odometry were chosen on the validation drives only; the test
drives use trajectory windows (KITTI 02, 04, 06 and a procedural town) and seeds that no
training run and no choice used, and are only reported. Not part of ``make test``: about
20 minutes on a 2-core CPU. Needs ``HREGNET_SHARED`` (KITTI ground-truth trajectories).
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

from hregnet_core.config import shared_folder


@dataclass(frozen=True)
class Drive:
    """One simulated drive and how it is run."""

    name: str
    split: str                 # "validation" (choices made on it) or "test" (reported only)
    sequence: str
    seed: int
    frames: int
    trajectory: str | None = None  # KITTI poses file in HREGNET_SHARED/data/kitti_poses
    start: int = 0
    shake: tuple[float, float] | None = None  # yaw oscillation (deg, Hz)
    stride: int = 1
    frame_gap: int = 10


# Each simulated sequence (same sequence name = the same scans) may be run at several strides
DRIVES = [
    Drive("KITTI 08 window", "validation", "08", 201, 200, "08.txt", 400),
    Drive("KITTI 08 window, jerky 8 deg 1.7 Hz", "validation", "81", 202, 200, "08.txt", 400,
          (8.0, 1.7)),
    Drive("KITTI 08 window, every 3rd scan", "validation", "08", 201, 200, "08.txt", 400,
          stride=3, frame_gap=3),
    Drive("KITTI 08 window, every 5th scan", "validation", "08", 201, 200, "08.txt", 400,
          stride=5, frame_gap=2),
    Drive("KITTI 01 window, highway", "validation", "01", 203, 200, "01.txt", 600),
    Drive("KITTI 02 window", "test", "02", 301, 300, "02.txt", 1000),
    Drive("KITTI 06 window", "test", "06", 302, 300, "06.txt", 200),
    Drive("KITTI 04, highway", "test", "04", 303, 270, "04.txt", 0),
    Drive("procedural town", "test", "50", 304, 300),
    Drive("KITTI 06 window, jerky 8 deg 1.7 Hz", "test", "61", 305, 300, "06.txt", 200,
          (8.0, 1.7)),
    Drive("KITTI 06 window, jerky 6 deg 1.2 Hz", "test", "62", 306, 300, "06.txt", 200,
          (6.0, 1.2)),
    Drive("KITTI 06 window, every 3rd scan", "test", "06", 302, 300, "06.txt", 200,
          stride=3, frame_gap=3),
    Drive("KITTI 06 window, every 5th scan", "test", "06", 302, 300, "06.txt", 200,
          stride=5, frame_gap=2),
]
# The online drives: seeds that no choice of the offline odometry used. The online front
# end's thresholds were chosen on the validation ones only.
ONLINE_DRIVES = [
    Drive("procedural town", "validation", "70", 4700, 300),
    Drive("KITTI 08 window, jerky 8 deg 1.7 Hz", "validation", "71", 4701, 300, "08.txt", 400,
          (8.0, 1.7)),
    Drive("KITTI 08 window, every 3rd scan", "validation", "72", 4702, 300, "08.txt", 1200,
          stride=3, frame_gap=3),
    Drive("KITTI 02 window", "test", "73", 4711, 300, "02.txt", 1000),
    Drive("KITTI 06 window", "test", "74", 4712, 300, "06.txt", 200),
    Drive("procedural town", "test", "75", 4713, 300),
    Drive("KITTI 06 window, jerky 8 deg 1.7 Hz", "test", "76", 4714, 300, "06.txt", 200,
          (8.0, 1.7)),
    Drive("KITTI 02 window, every 3rd scan", "test", "77", 4715, 300, "02.txt", 1000,
          stride=3, frame_gap=3),
]
ONLINE_COLUMNS = ["scans", "without pose", "latency p50 / p95 ms", "frame-gap coverage",
                  "drift % (ours / KISS-ICP)", "ATE m (ours / KISS-ICP)",
                  "worst 1-frame m (ours / KISS-ICP)", "KISS-ICP p50 ms"]
COLUMNS = [("t_err_pct", "drift %", 3), ("ate_m", "ATE m", 3),
           ("rpe1_trans_max_m", "worst 1-frame m", 3), ("jumps_over_0p5_m", "jumps > 0.5 m", 0),
           ("fallbacks", "fallbacks", 0), ("latency_p50_ms", "p50 ms", 0)]


def hregnet(*args: str, stdout=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hregnet_core.cli", *args], check=True,
                          stdout=stdout, text=True)


def simulate(drive: Drive, root: Path, shared: Path) -> None:
    marker = root / "sequences" / drive.sequence / "drive.json"
    wanted = json.dumps([drive.seed, drive.frames, drive.trajectory, drive.start, drive.shake])
    if marker.is_file() and marker.read_text() == wanted:
        return
    args = ["simulate", str(root), "--sequence", drive.sequence, "--frames", str(drive.frames),
            "--seed", str(drive.seed)]
    if drive.trajectory:
        args += ["--trajectory", str(shared / "data" / "kitti_poses" / drive.trajectory),
                 "--start", str(drive.start)]
    if drive.shake:
        args += ["--shake-deg", str(drive.shake[0]), "--shake-hz", str(drive.shake[1])]
    hregnet(*args, stdout=sys.stderr)
    marker.write_text(wanted)


def run(drive: Drive, root: Path, out: Path) -> dict:
    folder = out / "runs" / f"{drive.split}_{drive.sequence}_s{drive.stride}"
    result = hregnet("odometry", str(root), "--sequence", drive.sequence, "--out", str(folder),
                     "--stride", str(drive.stride), "--frame-gap", str(drive.frame_gap),
                     "--compare", "kiss-icp", "--json", stdout=subprocess.PIPE)
    return json.loads(result.stdout)


def run_online(drive: Drive, root: Path, out: Path, params: list[str]) -> dict:
    """The drive through the node at 1x -> replay's summary, with KISS-ICP's on its scans."""
    import shutil

    import numpy as np

    from hregnet_core.baselines import kiss_icp_odometry
    from hregnet_core.kitti import KittiSequence
    from hregnet_core.metrics import latency_summary, odometry_summary

    name = f"{drive.split}_{drive.sequence}_s{drive.stride}"
    bag, folder = out / "bags" / name, out / "online" / name
    if not bag.exists():
        hregnet("kitti2bag", str(root), "--sequence", drive.sequence, "--stride",
                str(drive.stride), str(bag), stdout=sys.stderr)
    shutil.rmtree(folder, ignore_errors=True)
    args = ["replay", str(bag), "--out", str(folder), "--rate", "1.0"]
    for param in [f"frame_gap={drive.frame_gap}", *params]:
        args += ["--param", param]
    hregnet(*args, stdout=sys.stderr)
    summary = json.loads((folder / "summary.json").read_text())
    seq = KittiSequence(root, drive.sequence)
    kept = list(range(0, len(seq), drive.stride))
    gt = seq.poses_lidar[kept]
    latencies, poses = kiss_icp_odometry([seq.scan(i) for i in kept])
    summary["kiss_icp"] = {**odometry_summary(np.linalg.inv(gt[0]) @ gt, poses,
                                              drive.frame_gap),
                           "latency_p50_ms": latency_summary(latencies[1:])["p50"]}
    return summary


def online_row(drive: Drive, summary: dict) -> str:
    """A markdown row of ``ONLINE_COLUMNS``."""
    kiss = summary["kiss_icp"]

    def pair(key, digits):
        ours = summary.get(key)
        ours = "-" if ours is None else f"{ours:.{digits}f}"
        return f"{ours} / {kiss[key]:.{digits}f}"

    node = summary.get("node", {})
    coverage = node.get("frame_gap_coverage")
    cells = [f"{drive.name} ({drive.split})", str(summary["frames"]),
             str(summary["frames"] - summary["published"]),
             f"{summary['latency_ms']['p50']:.0f} / {summary['latency_ms']['p95']:.0f}",
             "-" if coverage is None else f"{float(coverage):.2f}",
             pair("t_err_pct", 2), pair("ate_m", 2), pair("rpe1_trans_max_m", 3),
             f"{kiss['latency_p50_ms']:.0f}"]
    return "| " + " | ".join(cells) + " |"


def row(drive: Drive, report: dict, markdown: bool) -> str:
    def cell(summary, key, digits):
        value = summary.get(key)
        return "-" if value is None else f"{value:.{digits}f}"

    cells = [drive.name, drive.split]
    for key, _, digits in COLUMNS:
        cells.append(f"{cell(report['hregnet'], key, digits)} / "
                     f"{cell(report['kiss_icp'], key, digits)}")
    return "| " + " | ".join(cells) + " |" if markdown else "  ".join(cells)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("--split", default="all", choices=["validation", "test", "all"])
    parser.add_argument("--markdown", action="store_true", help="rows of a markdown table")
    parser.add_argument("--online", action="store_true",
                        help="the online drives through the node at real time")
    parser.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                        help="with --online: a registration_node parameter (repeatable)")
    args = parser.parse_args()
    shared = shared_folder()
    if args.online:
        print("| drive | " + " | ".join(ONLINE_COLUMNS) + " |\n|" + "---|" * (
            len(ONLINE_COLUMNS) + 1))
        for drive in ONLINE_DRIVES:
            if args.split not in ("all", drive.split):
                continue
            root = args.out / "drives" / f"online_{drive.split}"
            simulate(drive, root, shared)
            summary = run_online(drive, root, args.out, args.param)
            (args.out / "online" / f"{drive.split}_{drive.sequence}_s{drive.stride}.json"
             ).write_text(json.dumps(summary, indent=2))
            print(online_row(drive, summary), flush=True)
        return 0
    header = ["drive", "split", *[f"{title} (ours / KISS-ICP)" for _, title, _ in COLUMNS]]
    print("| " + " | ".join(header) + " |\n|" + "---|" * len(header) if args.markdown
          else "  ".join(header))
    for drive in DRIVES:
        if args.split not in ("all", drive.split):
            continue
        root = args.out / "drives" / drive.split
        simulate(drive, root, shared)
        print(row(drive, run(drive, root, args.out), args.markdown), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
