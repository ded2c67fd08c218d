"""The one real scan pair here, moved by a grid of motions and sampled with several seeds.

    python tools/real_pair_sweep.py --weights A.safetensors [B ...] [--seeds 6] [--json]

The shared folder holds one real KITTI pair (``data/real_scans/ply_pair``). A single pair
is a thin check of how weights trained on simulated drives behave on real scans, so this
tool widens it: the target is moved by every motion of ``MOTIONS`` (a yaw, then a shift
along the source's x), and each moved pair is registered with ``--seeds`` voxel samples
(``Registrar(seed=...)``). Network alone, float32, the paper's success criterion
(RTE < 2 m, RRE < 5 deg). Per weights file it reports how many registrations succeed and the
median and worst errors; ``--json`` prints the figures only, on stdout.
"""
from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from hregnet_core.config import shared_folder
from hregnet_core.metrics import SUCCESS_RRE_DEG, SUCCESS_RTE_M, registration_summary, rte_rre
from hregnet_core.progress import progress
from hregnet_core.training.card import real_pair, yaw_then_shift

YAWS_DEG = (0.0, 10.0, 20.0, 30.0)
SHIFTS_M = (0.0, 4.0, 8.0)
MOTIONS = tuple((yaw, shift) for yaw in YAWS_DEG for shift in SHIFTS_M)


def motion_matrix(yaw_deg: float, shift_m: float) -> np.ndarray:
    """The rigid motion [4, 4]: a yaw of ``yaw_deg``, then ``shift_m`` along x."""
    return yaw_then_shift(yaw_deg, [shift_m, 0.0, 0.0])


def moved_pairs(source, target, truth):
    """``((yaw, shift), source, moved target [M, 3], moved truth)`` for every motion."""
    for yaw, shift in MOTIONS:
        motion = motion_matrix(yaw, shift)
        moved = (target[:, :3] @ motion[:3, :3].T + motion[:3, 3]).astype(np.float32)
        yield (yaw, shift), source, moved, motion @ truth


def sweep(make_registrar, pairs: list, seeds: int, desc: str = "") -> dict:
    """Register every pair with ``make_registrar(seed)`` for each seed; the figures."""
    errors, failed = [], []
    bar = progress(total=seeds * len(pairs), desc=desc, unit="pair")
    for seed in range(seeds):
        registrar = make_registrar(seed)
        for motion, source, target, truth in pairs:
            rte, rre = (float(e) for e in rte_rre(registrar.register(source, target).transform,
                                                  truth))
            errors.append((rte, rre))
            if not (rte < SUCCESS_RTE_M and rre < SUCCESS_RRE_DEG):
                failed.append({"yaw_deg": motion[0], "shift_m": motion[1], "seed": seed,
                               "rte_m": rte, "rre_deg": rre})
            bar.update()
    bar.close()
    rte, rre = np.array(errors).T
    summary = registration_summary(rte, rre)
    return {"registrations": summary["pairs"], "successful": summary["successful"],
            "rte_median_m": summary["rte_median_all_m"],
            "rre_median_deg": summary["rre_median_all_deg"],
            "rte_max_m": float(rte.max()), "rre_max_deg": float(rre.max()), "failed": failed}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--weights", nargs="+", required=True, help="checkpoints to compare")
    parser.add_argument("--seeds", type=int, default=6, help="voxel-sampling seeds per pair")
    parser.add_argument("--json", action="store_true", help="print only JSON on stdout")
    args = parser.parse_args(argv)
    from hregnet_core.registrar import Registrar

    pairs = list(moved_pairs(*real_pair(shared_folder())))
    report = {}
    for path in args.weights:
        def make(seed, path=path):
            return Registrar(weights=path, seed=seed, refinement="none",
                             matcher_precision="float32", feature_precision="float32")
        report[path] = sweep(make, pairs, args.seeds, desc=path)
    if args.json:
        print(json.dumps(report, indent=1))
        return 0
    print("| weights | registered | median RTE (m) | median RRE (deg) | worst RTE (m) | "
          "worst RRE (deg) |\n|---|---|---|---|---|---|")
    for path, r in report.items():
        print(f"| {path} | {r['successful']}/{r['registrations']} | {r['rte_median_m']:.2f} | "
              f"{r['rre_median_deg']:.2f} | {r['rte_max_m']:.2f} | {r['rre_max_deg']:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
