"""``make demo``: a simulated drive, as a ROS 2 bag, replayed through ``registration_node``.

    python -m hregnet_ros.bags.demo --out demo_out [--frames 300] [--seed 7] [--num-points N]

1. Simulate a KITTI-format drive (fixed seed) -> ``OUT/kitti``.
2. Convert it to a bag -> ``OUT/drive_bag``.
3. Replay it in lockstep through the node (shipped default weights) -> ``OUT/replay``.
4. Print drift, ATE, RPE, latency and drops, and where the plots are.
Each run first removes what an earlier run left in ``OUT`` (those three folders only).
"""
from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

from hregnet_core.config import RegistrarConfig
from hregnet_core.config import add_arguments as add_config_arguments
from hregnet_core.errors import HRegNetError
from hregnet_ros.bags.report import format_summary

SEQUENCE = "00"
OUTPUTS = ("kitti", "drive_bag", "replay")
DEFAULTS = {"frames": 300, "seed": 7}


def main(argv: list[str] | None = None) -> int:
    """Run the demo from the command line; -> exit status (2 on an error, 130 on Ctrl-C)."""
    parser = argparse.ArgumentParser(prog="python -m hregnet_ros.bags.demo", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("demo_out"))
    parser.add_argument("--frames", type=int, default=DEFAULTS["frames"])
    parser.add_argument("--seed", type=int, default=DEFAULTS["seed"])
    add_config_arguments(parser, RegistrarConfig, ["weights", "num_points"])
    args = parser.parse_args(argv)
    try:
        summary, timings_s = run_demo(args.out, args.frames, args.seed, args.num_points,
                                      args.weights)
    except HRegNetError as exc:
        print(f"demo: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("demo: interrupted", file=sys.stderr)
        return 130
    print("\nHRegNet odometry demo")
    steps = ", ".join(f"{step} {seconds:.0f} s" for step, seconds in timings_s.items())
    print(format_summary(summary, args.out / "replay", **{
        "network input": f"{args.num_points} points per scan", "time": steps}))
    return 0


def run_demo(out: Path, frames: int, seed: int, num_points: int,
             weights: str | None = None) -> tuple[dict, dict]:
    """Simulate, convert and replay; -> (replay summary, seconds per step)."""
    from hregnet_core.simulator import simulate_drive
    from hregnet_ros.bags.kitti2bag import convert
    from hregnet_ros.bags.replay import replay

    for own in OUTPUTS:  # only what an earlier demo left: --out may hold other files
        shutil.rmtree(out / own, ignore_errors=True)
    timings_s = {}
    start = time.monotonic()
    simulate_drive(out / "kitti", SEQUENCE, frames=frames, seed=seed)
    timings_s["simulate"] = time.monotonic() - start
    start = time.monotonic()
    bag = convert(out / "kitti", SEQUENCE, out / "drive_bag")
    timings_s["kitti2bag"] = time.monotonic() - start
    params = [f"num_points={num_points}", "device=auto"]
    params += [f"weights={weights}"] if weights else []
    start = time.monotonic()
    summary = replay(bag, out / "replay", params=params)
    timings_s["replay"] = time.monotonic() - start
    shutil.rmtree(out / "kitti")  # the bag holds the same data
    return summary, timings_s


if __name__ == "__main__":
    sys.exit(main())
