"""How large a turn the coarse layer takes: the source turned so that R deg of its turn is left.

    python -m research.coarse_turn_probe ROOT --sequences tek06 te005 [--min-turn 30] [--every 3]
        [--left 0 10 20 30 40] [--weights W] [--json]

For the gap-10 pairs ``(i, i + 10)`` of each sequence whose true rotation turns by at least
``--min-turn`` deg (every ``--every``-th of them), the source scan is turned about z by the
true yaw less R deg (``--left``; the whole yaw where it is smaller than R) before its
features are computed, so that the network sees a turn of R deg (or the pair as it is). It
prints, per pair and R, the RRE (deg) of the coarse layer (layer 3) and of the network's
final pose (layer 1) and the final RTE (m), all against the truth of the turned pair; the
network alone, default inference. ``--json``: the rows only, on stdout.
"""
from __future__ import annotations

import argparse
import json
import sys

import numpy as np
import torch

from hregnet_core.kitti import KittiSequence
from hregnet_core.metrics import rte_rre
from hregnet_core.pair_protocol import sequence_pairs
from hregnet_core.registrar import Registrar, to_matrix
from hregnet_core.training.card import moved_by
from hregnet_core.transforms import yaw_matrix


def yaw_deg(transform: np.ndarray) -> float:
    """The rotation's yaw about z, deg."""
    return float(np.degrees(np.arctan2(transform[1, 0], transform[0, 0])))


def turn_removed_deg(truth: np.ndarray, left_deg: float) -> float:
    """The yaw (deg) to turn the source by so that ``left_deg`` of the true yaw is left; 0
    (the pair as it is) where the true yaw is smaller."""
    yaw = yaw_deg(truth)
    return yaw - np.sign(yaw) * left_deg if abs(yaw) >= left_deg else 0.0


def probe_pair(registrar: Registrar, source: np.ndarray, target, truth: np.ndarray,
               removed_deg: float) -> dict:
    """One pair with its source turned by ``removed_deg``: coarse and final errors."""
    turned = yaw_matrix(removed_deg)
    points = source.copy()
    points[:, :3] = moved_by(turned, source)
    features = registrar.extract(points)
    with torch.inference_mode():
        out = registrar.model.match(features.pyramid, target.pyramid)
    goal = truth @ np.linalg.inv(turned)
    _, coarse = rte_rre(to_matrix(out["rotation_3"], out["translation_3"]), goal)
    rte, rre = rte_rre(to_matrix(out["rotation_1"], out["translation_1"]), goal)
    return {"coarse_rre_deg": float(coarse), "rre_deg": float(rre), "rte_m": float(rte)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("root", help="KITTI-format root (e.g. runs/recipe/splits/test)")
    parser.add_argument("--sequences", nargs="+", required=True)
    parser.add_argument("--min-turn", type=float, default=30.0, help="deg (default 30)")
    parser.add_argument("--every", type=int, default=3, help="every N-th such pair (default 3)")
    parser.add_argument("--left", type=float, nargs="+", default=[0, 10, 20, 30, 40],
                        help="the turns left to the network, deg")
    parser.add_argument("--weights", default=None, help="default: the shipped weights")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    registrar = Registrar(refinement="none", weights=args.weights)
    rows = []
    for name in args.sequences:
        sequence = KittiSequence(args.root, name)
        pairs = [p for p in sequence_pairs(sequence, [10], None) if p[5] >= args.min_turn]
        for i, j, truth, _, _, turn in pairs[::args.every]:
            target = registrar.extract(sequence.scan(j))
            source = sequence.scan(i)
            probed = {}  # removed yaw -> errors: every R at or above the turn is the pair as is
            for left in args.left:
                removed = turn_removed_deg(truth, left)
                if removed not in probed:
                    probed[removed] = probe_pair(registrar, source, target, truth, removed)
                rows.append({"sequence": name, "source": i, "turn_deg": turn, "left_deg": left,
                             **probed[removed]})
                print(f"{name} {i}: turn {turn:.1f} deg, {left:g} left: coarse RRE "
                      f"{rows[-1]['coarse_rre_deg']:.1f} deg, final {rows[-1]['rre_deg']:.1f} "
                      f"deg / {rows[-1]['rte_m']:.2f} m", file=sys.stderr, flush=True)
    if args.json:
        print(json.dumps(rows))
    else:
        print("| sequence | source | turn (deg) | left (deg) | coarse RRE (deg) | RRE (deg) "
              "| RTE (m) |")
        print("|---|---|---|---|---|---|---|")
        for r in rows:
            print(f"| {r['sequence']} | {r['source']} | {r['turn_deg']:.1f} | {r['left_deg']:g} | "
                  f"{r['coarse_rre_deg']:.1f} | {r['rre_deg']:.1f} | {r['rte_m']:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
