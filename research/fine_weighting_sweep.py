"""Whether the fine layers' weighting is where the network's precision is lost: inference
knobs on the network's own correspondences.

    python -m research.fine_weighting_sweep ROOT --weights W [--sharpness 1 1.5 2 3]
        [--weight-power 1 0.75 0.5 0] [--every 10] [--json]

For pairs ``(i, i + 10)`` forward of every sequence under ROOT, every ``--every``-th source
frame (as ``research/fine_layer_floor.py``), the coarse layer runs once, and layers 2 then 1
run from its pose (``HRegNet.fine_layers``) once per combination of two knobs that this
script gives the fine matchers (``reweighted``): ``sharpness``, which multiplies their
attention logits (above 1 each virtual point leans on its best candidate), and
``weight_power``, which raises the confidences before each weighted SVD (above 1 fewer
correspondences count, 0 counts all alike). ``1, 1`` is the network itself. Per
combination: recall (RTE < 2 m, RRE < 5 deg), mean RTE and RRE on the successful pairs, and
the medians over all pairs. ``--json`` prints the figures only, on stdout.
"""
from __future__ import annotations

import argparse
import itertools
import json
import sys
from contextlib import contextmanager
from functools import partial

import numpy as np
import torch
import torch.nn.functional as F

from hregnet_core.checkpoint import load_weights
from hregnet_core.metrics import registration_summary, rte_rre
from hregnet_core.network import HRegNet, attend_sum, pointwise
from hregnet_core.progress import progress
from hregnet_core.registrar import to_matrix
from research import fine_layer_floor as floor


def _attend(matcher, first, cand_xyz, *, sharpness: float,
            weight_power: float):
    """``_Matcher.attend`` with its logits times ``sharpness`` before their softmax and its
    confidences raised to ``weight_power`` (both 1: the matcher's own)."""
    x = pointwise(matcher.convs_1[1:], first, matcher.mlp_dtype, own_input=True)
    logits = x.amax(dim=-1)
    attention = F.softmax(logits if sharpness == 1.0 else logits * sharpness, dim=-1)
    points = attend_sum(attention, cand_xyz)
    weights = torch.sigmoid(matcher.head(attend_sum(attention, x)))
    if weight_power != 1.0:
        weights = weights ** weight_power
    return points, weights, attention


@contextmanager
def reweighted(model: HRegNet, sharpness: float, weight_power: float):
    """Within the context, ``model``'s fine matchers attend and weigh as ``_attend`` does:
    the SVDs of ``fine_layers`` take the raised confidences (so do its ``weights_*``)."""
    matchers = (model.fine_corres_2, model.fine_corres_1)
    for matcher in matchers:
        matcher.attend = partial(_attend, matcher, sharpness=sharpness,
                                 weight_power=weight_power)
    try:
        yield model
    finally:
        for matcher in matchers:
            del matcher.attend


@torch.inference_mode()
def measure(root: str, weights: str, sharpness, weight_power, every: int,
            show: bool = True) -> dict:
    """{"pairs": count, "variants": [{"sharpness", "weight_power",
    **metrics.registration_summary}]} over the pairs of the module docstring; the first
    variant is the first of each list."""
    pairs = floor.gap10_pairs(root, every)
    model = HRegNet(knn_backend="kdtree")
    load_weights(model, weights)
    model.eval()
    variants = list(itertools.product(sharpness, weight_power))
    poses: dict[tuple, list] = {variant: [] for variant in variants}
    for pair in progress(pairs, desc=weights, unit="pair", enabled=show):
        src, dst = floor.pair_pyramids(model, root, pair)
        coarse = model.match(src, dst)
        for s, p in variants:
            with reweighted(model, s, p):
                poses[(s, p)].append(to_matrix(*model.fine_layers(
                    src, dst, coarse["rotation_3"], coarse["translation_3"], (2, 1))))
    truths = np.array([pair.transform for pair in pairs])
    return {"pairs": len(pairs), "weights": weights,
            "variants": [{"sharpness": s, "weight_power": p,
                          **registration_summary(*rte_rre(np.array(poses[(s, p)]), truths))}
                         for s, p in variants]}


def table(report: dict) -> str:
    lines = [f"{report['weights']}, {report['pairs']} pairs:", "",
             "| sharpness | weight power | recall | RTE mean (m) | RRE mean (deg) | "
             "RTE / RRE median, all pairs |", "|---|---|---|---|---|---|"]
    def cell(value):  # None: no pair registered
        return "-" if value is None else f"{value:.3f}"

    for v in report["variants"]:
        lines.append(f"| {v['sharpness']:g} | {v['weight_power']:g} | {100 * v['recall']:.1f} % "
                     f"({v['successful']}) | {cell(v['rte_mean_m'])} | {cell(v['rre_mean_deg'])} "
                     f"| {v['rte_median_all_m']:.3f} m / {v['rre_median_all_deg']:.3f} deg |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("root", help="a KITTI-format root (e.g. the validation split)")
    parser.add_argument("--weights", required=True, help="the checkpoint")
    parser.add_argument("--sharpness", type=float, nargs="+", default=[1.0, 1.5, 2.0, 3.0],
                        help="factors on the fine matchers' attention logits")
    parser.add_argument("--weight-power", type=float, nargs="+",
                        default=[1.0, 0.75, 0.5, 0.0], help="powers of the confidences")
    parser.add_argument("--every", type=int, default=10, help="every n-th source frame")
    parser.add_argument("--json", action="store_true", help="print only JSON on stdout")
    args = parser.parse_args(argv)
    if min(args.weight_power) < 0 or min(args.sharpness) <= 0:
        parser.error("--weight-power must be >= 0 and --sharpness > 0")
    report = measure(args.root, args.weights, args.sharpness, args.weight_power, args.every)
    print(json.dumps(report, indent=1) if args.json else table(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
