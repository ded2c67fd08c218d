"""``hregnet benchmark KITTI_ROOT``: the paper's pair protocol on a KITTI-format root.

Pairs ``(i, i+gap)`` of each sequence, for one gap or several (``--gaps 1 2 ... 12``); source
scan i is registered into target scan i+gap and compared with the ground-truth
``inv(P_{i+gap}) P_i``. Every scan's features are extracted once, whichever pairs use it.
The report breaks the pairs down by drive, by gap, by speed (the pair's travel over its
time span) and by turn (the angle of the pair's true rotation), with the pooled figures over
all of them. Per drive and pooled it also says which layer the failures belong to
(``metrics.layer_attribution``): the coarse layer's own pose is judged by the same success
criterion, so a failed pair is one the coarse layer had already missed or one the fine
layers lost.
"""
from __future__ import annotations

import argparse
import json
import math

from hregnet_core.config import INFERENCE, RegistrarConfig, from_arguments
from hregnet_core.config import add_arguments as add_config_arguments
from hregnet_core.pair_protocol import register_sequence, sequence_names, sequence_pairs

HELP = "RTE / RRE / recall of pair registration (i, i+gap) on KITTI-format sequences"
SPEED_BIN_MS = 5.0  # width of the speed classes, m/s
TURN_BIN_DEG = 10.0  # width of the turn classes, deg


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("root", help="KITTI odometry root (ROOT/sequences/NN, ROOT/poses/NN.txt)")
    parser.add_argument("--sequences", nargs="+", default=["08", "09", "10"],
                        help="sequences to evaluate, or 'all' for every sequence with poses "
                             "(default: the paper's test split 08 09 10)")
    parser.add_argument("--gap", "--gaps", dest="gaps", type=int, nargs="+", default=[10],
                        help="frame gap of a pair, or several (e.g. 1 2 ... 12: recall by gap); "
                             "default 10")
    add_config_arguments(parser, RegistrarConfig, ["weights", "device", "precision",
                                                   *INFERENCE])
    parser.add_argument("--refinement", default="none", choices=["none", "paper", "gicp"],
                        help="none: the network alone, the paper's protocol, with this "
                             "project's solves (default) | paper: the network alone as the "
                             "paper solves it | gicp: refined by GICP from the network's pose")
    parser.add_argument("--limit", type=int, default=None,
                        help="at most N pairs per sequence and gap")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--plot", metavar="OUT.png", help="write the recall curves")
    parser.add_argument("--plot-breakdown", metavar="OUT.png",
                        help="write recall by gap, by speed and by turn")


def value_class(value: float, width: float) -> str:
    """The ``width``-wide class of a value, e.g. ``'10-15'`` for 12.3 with width 5."""
    low = int(value // width) * int(width)
    return f"{low}-{low + int(width)}"


def breakdown(keys, rte, rre) -> dict:
    """``{key: registration_summary}`` over the pairs of each key, in the keys' order."""
    import numpy as np

    from hregnet_core.metrics import registration_summary

    keys = np.asarray(keys)
    order = sorted(set(keys.tolist()), key=lambda k: (float(str(k).split("-")[0]), str(k)))
    return {str(k): registration_summary(rte[keys == k], rre[keys == k]) for k in order}


def plot_breakdown(path: str, report: dict, title: str) -> None:
    """The report's recall by gap, by speed and by turn as one figure at ``path``
    (``--plot-breakdown``), named in the report as ``plot_breakdown``."""
    from hregnet_core.plots import plot_recall_breakdown

    plot_recall_breakdown(path, {"frame gap": report["by_gap"],
                                 "speed (m/s)": report["by_speed_m_s"],
                                 "turn (deg)": report["by_turn_deg"]}, title=title)
    report["plot_breakdown"] = path


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from hregnet_core.kitti import KittiSequence
    from hregnet_core.metrics import (
        SUCCESS_RRE_DEG,
        SUCCESS_RTE_M,
        layer_attribution,
        recall_curve,
        registration_summary,
    )
    from hregnet_core.progress import progress
    from hregnet_core.registrar import Registrar

    if min(args.gaps) < 1 or (args.limit is not None and args.limit < 1):
        raise ValueError("--gap and --limit must be at least 1")
    gaps = sorted(set(args.gaps))
    sequences = [KittiSequence(args.root, name)
                 for name in sequence_names(args.root, args.sequences)]
    pairs = {seq.name: sequence_pairs(seq, gaps, args.limit) for seq in sequences}
    registrar = Registrar(from_arguments(RegistrarConfig, args))
    report = {"root": args.root, "gaps": gaps, "weights": registrar.weights_description,
              "refinement": registrar.refinement,
              "coarse_robust_m": registrar.config.coarse_robust_m,
              "coarse_hypotheses": registrar.config.network_alone.coarse_hypotheses,
              "fine_robust_m": registrar.config.fine_robust_m,
              "plane_m": registrar.config.network_alone.plane_m,
              "deskew": registrar.config.network_alone.solve_revolution,
              "layer1_keypoints": registrar.config.network_alone.layer1_keypoints,
              "retry": {"below_overlap": registrar.config.retry_below_overlap,
                        "along_m": list(registrar.config.retry_along_m),
                        "turns_rad": list(registrar.config.retry_turns),
                        "shifts_m": list(registrar.config.retry_shifts_m),
                        "budget_ms": registrar.config.retry_budget_ms},
              "precision": {"features": registrar.feature_precision,
                            "matchers": registrar.matcher_precision},
              "device": registrar.device.type, "sequences": {}}
    measured = []
    for sequence in sequences:
        errors = register_sequence(registrar, sequence, pairs[sequence.name], progress)
        report["sequences"][sequence.name] = {
            **registration_summary(errors.rte, errors.rre),
            "layers": layer_attribution(errors.rte, errors.rre, errors.coarse_rte,
                                        errors.coarse_rre),
            "retried": errors.retried, "kept_moved": errors.kept_moved}
        measured.append(errors)
    rte, rre, coarse_rte, coarse_rre = (np.concatenate([getattr(e, name) for e in measured])
                                        for name in ("rte", "rre", "coarse_rte", "coarse_rre"))
    all_extract = [ms for e in measured for ms in e.extract_ms]
    all_match = [ms for e in measured for ms in e.match_ms]
    every_pair = [p for seq in sequences for p in pairs[seq.name]]
    report["overall"] = {**registration_summary(rte, rre),
                         "layers": layer_attribution(rte, rre, coarse_rte, coarse_rre),
                         "retried": sum(e.retried for e in measured),
                         "kept_moved": sum(e.kept_moved for e in measured)}
    report["by_gap"] = breakdown([p[3] for p in every_pair], rte, rre)
    report["by_speed_m_s"] = breakdown([value_class(p[4], SPEED_BIN_MS) for p in every_pair],
                                       rte, rre)
    report["by_turn_deg"] = breakdown([value_class(p[5], TURN_BIN_DEG) for p in every_pair],
                                      rte, rre)
    report["timing_ms"] = {
        "extract_per_scan": float(np.mean(all_extract)) if all_extract else None,
        "match_per_pair": float(np.mean(all_match)) if all_match else None,
        "per_pair_amortised": float((np.sum(all_extract) + np.sum(all_match)) / max(len(rte), 1)),
        "per_pair_two_extractions": (float(2 * np.mean(all_extract) + np.mean(all_match))
                                     if all_match else None),
    }
    title = f"{args.root}, {len(sequences)} sequences, gaps {', '.join(map(str, gaps))}"
    if args.plot:
        from hregnet_core.plots import plot_recall_curves

        rte_thresholds = np.linspace(0, SUCCESS_RTE_M, 41)
        rre_thresholds = np.linspace(0, SUCCESS_RRE_DEG, 51)
        plot_recall_curves(args.plot, rte_thresholds, recall_curve(rte, rte_thresholds),
                           rre_thresholds, recall_curve(rre, rre_thresholds), title=title)
        report["plot"] = args.plot
    if args.plot_breakdown:
        plot_breakdown(args.plot_breakdown, report, title)
    if args.json:
        print(json.dumps(report))
        return 0
    print(f"weights {report['weights']} on {report['device']}, "
          f"gaps {', '.join(map(str, gaps))}, refinement {report['refinement']}, "
          f"coarse solve {layer_solve(report['coarse_robust_m'], report['coarse_hypotheses'])}, "
          f"fine solve {layer_solve(report['fine_robust_m'])}"
          f"{plane_solve(report['plane_m'], report['deskew'], report['layer1_keypoints'])}, "
          f"precision {report['precision']['features']} / {report['precision']['matchers']}")
    print(format_table("drive", {**report["sequences"], "all": report["overall"]}))
    print(attribution_line(report["overall"]["layers"]))
    print(retry_line(report["retry"], report["overall"]))
    if len(gaps) > 1:
        print(format_table("gap", report["by_gap"]))
    print(format_table("speed m/s", report["by_speed_m_s"]))
    print(format_table("turn deg", report["by_turn_deg"]))
    timing = report["timing_ms"]
    if timing["match_per_pair"] is not None:
        print(f"time: extract {timing['extract_per_scan']:.1f} ms/scan, "
              f"match {timing['match_per_pair']:.1f} ms/pair, "
              f"{timing['per_pair_amortised']:.1f} ms/pair amortised (each scan extracted once), "
              f"{timing['per_pair_two_extractions']:.1f} ms/pair with both scans extracted")
    return 0


def layer_solve(robust_m: float, hypotheses: int = 0) -> str:
    """How a layer's pose was solved, in words."""
    if robust_m <= 0:
        return "one weighted SVD (the paper)"
    start = f" from the consensus of {hypotheses} hypotheses" if hypotheses > 0 else ""
    return f"from the candidates, robust at {robust_m:g} m{start}"


def plane_solve(plane_m: float, deskew: bool, keypoints: int) -> str:
    """How layer 1's pose was solved where it differs from layer 2's, in words."""
    if plane_m <= 0:
        return ""
    swept = ", with each scan's motion during its revolution" if deskew else ""
    return f" (layer 1 point-to-plane from {keypoints} keypoints, robust at {plane_m:g} m{swept})"


def retry_line(retry: dict, overall: dict) -> str:
    """What the retries did, in a sentence."""
    if retry["below_overlap"] <= 0:
        return "retries: off (retry_below_overlap 0)"
    moves = [f"fine layers {a:g} m along" for a in retry.get("along_m", [])] + \
        [f"turn {math.degrees(t):g} deg" for t in retry["turns_rad"]] + \
        [f"shift {s:g} m" for s in retry["shifts_m"]]
    budget = f", at most {retry['budget_ms']:g} ms" if retry.get("budget_ms") else ""
    return (f"retries below {retry['below_overlap']:g} overlap ({', '.join(moves) or 'no moves'}"
            f"{budget}): {overall['retried']} of {overall['pairs']} pairs ran the network again, "
            f"{overall['kept_moved']} kept a retry's pose")


def attribution_line(layers: dict) -> str:
    """The pooled ``metrics.layer_attribution`` in a sentence."""
    return (f"failed pairs: {layers['failed']}; the coarse layer had already missed "
            f"{layers['coarse_missed']} of them and registered {layers['lost_by_fine']} that the "
            f"fine layers lost; the fine layers recovered {layers['recovered_by_fine']} that the "
            f"coarse layer missed (it registers {layers['coarse_registered']} alone)")


def format_table(key: str, summaries: dict) -> str:
    """A Markdown table, one row per summary: pairs, recall, then RTE and RRE as mean +- std
    over the successful pairs and the median over all pairs."""
    def cell(value, fmt):
        return "-" if value is None else format(value, fmt)

    layers = all("layers" in s for s in summaries.values())
    rows = [f"| {key} | pairs | recall % | RTE m | RRE deg | median RTE m (all) "
            "| median RRE deg (all) |" + (" failed: coarse missed / fine lost |" if layers else ""),
            "|---|---|---|---|---|---|---|" + ("---|" if layers else "")]
    for name, s in summaries.items():
        recall = cell(None if s["recall"] is None else 100 * s["recall"], ".2f")
        rte = f"{cell(s['rte_mean_m'], '.3f')} +- {cell(s['rte_std_m'], '.3f')}"
        rre = f"{cell(s['rre_mean_deg'], '.3f')} +- {cell(s['rre_std_deg'], '.3f')}"
        rows.append(f"| {name} | {s['pairs']} | {recall} | {rte} | {rre} "
                    f"| {cell(s['rte_median_all_m'], '.3f')} "
                    f"| {cell(s['rre_median_all_deg'], '.3f')} |"
                    + (f" {s['layers']['coarse_missed']} / {s['layers']['lost_by_fine']} |"
                       if layers else ""))
    return "\n".join(rows)
