"""``hregnet benchmark KITTI_ROOT``: the paper's pair protocol on a KITTI-format root.

Pairs ``(i, i+gap)`` of each sequence; source scan i is registered into target scan i+gap
and compared with the ground-truth ``inv(P_{i+gap}) P_i``. Every scan's features are
extracted once (as target of one pair, then source of the next).
"""
from __future__ import annotations

import argparse
import json

from hregnet_core.config import RegistrarConfig, from_arguments
from hregnet_core.config import add_arguments as add_config_arguments

HELP = "RTE / RRE / recall of pair registration (i, i+gap) on KITTI-format sequences"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("root", help="KITTI odometry root (ROOT/sequences/NN, ROOT/poses/NN.txt)")
    parser.add_argument("--sequences", nargs="+", default=["08", "09", "10"],
                        help="sequences to evaluate (default: the paper's test split 08 09 10)")
    parser.add_argument("--gap", type=int, default=10, help="frame gap of a pair (default 10)")
    add_config_arguments(parser, RegistrarConfig, ["weights", "device", "matcher_precision",
                                                   "feature_precision"])
    parser.add_argument("--refinement", default="none", choices=["none", "gicp"],
                        help="none: the network alone, the paper's protocol (default) | gicp: "
                             "refined by GICP from the network's pose")
    parser.add_argument("--limit", type=int, default=None, help="at most N pairs per sequence")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--plot", metavar="OUT.png", help="write the recall curves")


def register_sequence(registrar, sequence, pairs, progress):
    """RTE ``[P]``, RRE ``[P]`` and the extraction / matching times (ms) of one sequence's pairs."""
    import numpy as np

    from hregnet_core.errors import DataError
    from hregnet_core.metrics import rte_rre

    features, rte, rre, extract_ms, match_ms = {}, [], [], [], []

    def extract(index):
        try:
            feats = registrar.extract(sequence.scan(index))
        except ValueError as exc:
            raise DataError(f"{sequence.scan_paths[index]}: {exc}") from None
        extract_ms.append(feats.extract_ms)
        return feats

    for i, j, t_gt in progress(pairs, desc=f"sequence {sequence.name}", unit="pair"):
        source = features.pop(i) if i in features else extract(i)
        features[j] = target = features[j] if j in features else extract(j)
        result = registrar.register(source, target)
        match_ms.append(result.timings_ms["match_ms"])
        errors = rte_rre(result.transform, t_gt)
        rte.append(float(errors[0]))
        rre.append(float(errors[1]))
    return np.array(rte), np.array(rre), extract_ms, match_ms


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from hregnet_core.kitti import KittiSequence, gap_pairs
    from hregnet_core.metrics import (
        SUCCESS_RRE_DEG,
        SUCCESS_RTE_M,
        recall_curve,
        registration_summary,
    )
    from hregnet_core.progress import progress
    from hregnet_core.registrar import Registrar

    if args.gap < 1 or (args.limit is not None and args.limit < 1):
        raise ValueError("--gap and --limit must be at least 1")
    sequences = [KittiSequence(args.root, name) for name in args.sequences]
    pairs = {seq.name: gap_pairs(seq.poses_lidar, args.gap)[:args.limit] for seq in sequences}
    registrar = Registrar(from_arguments(RegistrarConfig, args))
    report = {"root": args.root, "gap": args.gap, "weights": registrar.weights_description,
              "refinement": registrar.refinement,
              "device": registrar.device.type, "sequences": {}}
    all_rte, all_rre, all_extract, all_match = [], [], [], []
    for sequence in sequences:
        rte, rre, extract_ms, match_ms = register_sequence(registrar, sequence,
                                                           pairs[sequence.name], progress)
        report["sequences"][sequence.name] = registration_summary(rte, rre)
        all_rte.append(rte)
        all_rre.append(rre)
        all_extract += extract_ms
        all_match += match_ms
    rte, rre = np.concatenate(all_rte), np.concatenate(all_rre)
    report["overall"] = registration_summary(rte, rre)
    report["timing_ms"] = {
        "extract_per_scan": float(np.mean(all_extract)) if all_extract else None,
        "match_per_pair": float(np.mean(all_match)) if all_match else None,
        "per_pair_amortised": float((np.sum(all_extract) + np.sum(all_match)) / max(len(rte), 1)),
        "per_pair_two_extractions": (float(2 * np.mean(all_extract) + np.mean(all_match))
                                     if all_match else None),
    }
    rte_thresholds = np.linspace(0, SUCCESS_RTE_M, 41)
    rre_thresholds = np.linspace(0, SUCCESS_RRE_DEG, 51)
    if args.plot:
        from hregnet_core.plots import plot_recall_curves

        plot_recall_curves(args.plot, rte_thresholds, recall_curve(rte, rte_thresholds),
                           rre_thresholds, recall_curve(rre, rre_thresholds),
                           title=f"{args.root} {' '.join(args.sequences)}, gap {args.gap}")
        report["plot"] = args.plot
    if args.json:
        print(json.dumps(report))
        return 0
    print(f"weights {report['weights']} on {report['device']}, gap {args.gap}")
    for name, summary in {**report["sequences"], "all": report["overall"]}.items():
        print(_summary_line(name, summary))
    timing = report["timing_ms"]
    if timing["match_per_pair"] is not None:
        print(f"time: extract {timing['extract_per_scan']:.1f} ms/scan, "
              f"match {timing['match_per_pair']:.1f} ms/pair, "
              f"{timing['per_pair_amortised']:.1f} ms/pair amortised (each scan extracted once), "
              f"{timing['per_pair_two_extractions']:.1f} ms/pair with both scans extracted")
    return 0


def _summary_line(name: str, s: dict) -> str:
    if not s["pairs"]:
        return f"{name}: no pairs"
    line = (f"{name}: {s['pairs']} pairs, recall {100 * s['recall']:.2f} %, median RTE "
            f"{s['rte_median_all_m']:.3f} m, RRE {s['rre_median_all_deg']:.3f} deg (all pairs)")
    if s["successful"]:
        line += (f", RTE {s['rte_mean_m']:.3f} +- {s['rte_std_m']:.3f} m, "
                 f"RRE {s['rre_mean_deg']:.3f} +- {s['rre_std_deg']:.3f} deg (successful pairs)")
    return line
