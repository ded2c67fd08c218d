"""The coarse layer's consensus start at several hypothesis counts and even shares, on the
pairs that turn the most.

    python -m research.consensus_sweep ROOT [--sequences all] [--gaps 15 20] [--min-turn 35]
        [--arms 1000:0 2000:0.5 ...] [--weights W] [--json]

For each pair ``(i, i + gap)`` of each sequence, at each of ``--gaps``, whose true rotation
turns by at least ``--min-turn`` deg, each scan's features are computed once and the network
alone (default settings, exact float32, without the retries on moved sources) matches the
pair once per arm ``HYPOTHESES:SHARE``: ``coarse_hypotheses`` and the share of the fits drawn
with every keypoint as likely (``SolverSettings.consensus_even_share``). Per arm: the pairs that
the coarse layer (layer 3) and the final pose register by the paper's criterion, those
gained and lost against the first arm, and the mean RTE / RRE of the registered ones. The
shipped 2000:0.5 was chosen with it on the validation split and the dense-town sharp-turn
drives (gaps 15 and 20); ``--json``: the report only, on stdout.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import sys
from dataclasses import replace

import numpy as np
import torch

from hregnet_core.kitti import KittiSequence
from hregnet_core.metrics import registered, rte_rre
from hregnet_core.pair_protocol import sequence_names, sequence_pairs
from hregnet_core.registrar import Registrar, to_matrix
from hregnet_core.solvers import SHIPPED
from hregnet_core.training.card import EXACT


def parse_arm(text: str) -> tuple[int, float]:
    """``"2000:0.5"`` -> ``(2000, 0.5)``."""
    count, _, share = text.partition(":")
    arm = int(count), float(share or SHIPPED.consensus_even_share)
    if arm[0] < 0 or not 0.0 <= arm[1] <= 1.0:
        raise argparse.ArgumentTypeError(f"an arm is HYPOTHESES:SHARE with HYPOTHESES >= 0 "
                                         f"and 0 <= SHARE <= 1, got {text!r}")
    return arm


@contextlib.contextmanager
def consensus_set(model, hypotheses: int, even_share: float):
    """The model's hypothesis count and even share (of its ``solve``, a
    ``solvers.CandidateSolve``), within the context only."""
    shipped = model.solve
    model.solve = replace(shipped, coarse_hypotheses=hypotheses, settings=replace(
        shipped.settings, consensus_even_share=even_share))
    try:
        yield
    finally:
        model.solve = shipped


def arm_errors(rows: list[dict], arm: str) -> np.ndarray:
    """One arm's errors of every pair, ``[pairs, 4]``: coarse RTE, RRE, final RTE, RRE."""
    return np.array([r["arms"][arm] for r in rows]).reshape(-1, 4)


def summary(errors: np.ndarray, base_ok: np.ndarray) -> dict:
    """One arm's registered pairs (coarse, final) from its ``arm_errors``, gains and losses
    against the pairs ``base_ok`` that the first arm registers."""
    ok = registered(errors[:, 2], errors[:, 3])
    return {"pairs": len(errors), "coarse_registered": int(registered(errors[:, 0],
                                                                      errors[:, 1]).sum()),
            "registered": int(ok.sum()), "gained": int((ok & ~base_ok).sum()),
            "lost": int((base_ok & ~ok).sum()),
            "rte_mean_m": float(errors[ok, 2].mean()) if ok.any() else None,
            "rre_mean_deg": float(errors[ok, 3].mean()) if ok.any() else None}


def sequence_rows(registrar: Registrar, sequence, name: str, gaps: list[int],
                  min_turn: float, arms: dict) -> list[dict]:
    """One sequence's pairs that turn by at least ``min_turn`` deg, each matched once per
    arm (label -> ``(hypotheses, even share)``): coarse and final RTE / RRE per arm."""
    features = {}  # frame -> its features, computed once

    def features_of(frame: int):
        if frame not in features:
            features[frame] = registrar.extract(sequence.scan(frame))
        return features[frame]

    rows = []
    for i, j, truth, gap, _, turn in sequence_pairs(sequence, gaps, None):
        if turn < min_turn:
            continue
        source, target = features_of(i), features_of(j)
        row = {"sequence": name, "source": i, "gap": gap, "turn_deg": turn, "arms": {}}
        for label, (hypotheses, share) in arms.items():
            with consensus_set(registrar.model, hypotheses, share), torch.inference_mode():
                out = registrar.model.match(source.pyramid, target.pyramid)
            row["arms"][label] = [float(e) for layer in (3, 1) for e in rte_rre(
                to_matrix(out[f"rotation_{layer}"], out[f"translation_{layer}"]), truth)]
        rows.append(row)
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("root", help="KITTI-format root (e.g. runs/recipe/splits/validation)")
    parser.add_argument("--sequences", nargs="+", default=["all"])
    parser.add_argument("--gaps", type=int, nargs="+", default=[15, 20])
    parser.add_argument("--min-turn", type=float, default=35.0, help="deg (default 35)")
    parser.add_argument("--arms", type=parse_arm, nargs="+",
                        default=[(1000, 0.0), (2000, 0.5)], metavar="HYPOTHESES:SHARE")
    parser.add_argument("--weights", default=None, help="default: the shipped weights")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    registrar = Registrar(refinement="none", weights=args.weights, **EXACT)
    arms = {f"{h}:{s:g}": (h, s) for h, s in args.arms}
    rows = []
    for name in sequence_names(args.root, args.sequences):
        rows += sequence_rows(registrar, KittiSequence(args.root, name), name, args.gaps,
                              args.min_turn, arms)
        print(f"{name}: {sum(r['sequence'] == name for r in rows)} pairs turning "
              f">= {args.min_turn:g} deg", file=sys.stderr, flush=True)
    base = arm_errors(rows, next(iter(arms)))
    base_ok = registered(base[:, 2], base[:, 3])
    report = {"root": args.root, "gaps": args.gaps, "min_turn_deg": args.min_turn,
              "arms": ({label: summary(arm_errors(rows, label), base_ok) for label in arms}
                       if rows else {}),
              "pairs": rows}
    if args.json:
        print(json.dumps(report))
        return 0
    print(f"{len(rows)} pairs turning >= {args.min_turn:g} deg at gaps {args.gaps}")
    print("| arm (hypotheses:even share) | coarse registered | registered | gained | lost "
          "| RTE (m) | RRE (deg) |")
    print("|---|---|---|---|---|---|---|")
    for label, s in report["arms"].items():
        print(f"| {label} | {s['coarse_registered']} | {s['registered']} | {s['gained']} | "
              f"{s['lost']} | {s['rte_mean_m'] or float('nan'):.3f} | "
              f"{s['rre_mean_deg'] or float('nan'):.3f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
