"""The odometry's validation and test drives, run against KISS-ICP: the README's table.

    python tools/odometry_benchmark.py OUT [--split validation|test|all] [--markdown]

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
    args = parser.parse_args()
    shared = shared_folder()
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
