"""How well each layer's descriptors match on their own, per checkpoint: a feature diagnostic.

    python -m research.descriptor_inliers ROOT --weights A.safetensors [B ...] [--every 12] [--json]

For pairs ``(i, i + 10)`` forward (the paper's protocol, no augmentation unless the source
is turned by ``--yaw-deg``) of every sequence under ``ROOT``, every ``--every``-th source
frame, it extracts the feature pyramid of both scans with each checkpoint, takes the mutual
nearest neighbours in descriptor space (cosine) at each layer, and reports the share of them
whose keypoints lie within ``--radius`` m of each other under the ground-truth motion (the
inlier ratio the matching heads start from), their number, and the share of the keypoints
with a counterpart whose nearest neighbour is true (``METRICS``). No heads are used. Prints
Markdown tables (``--json``: the figures only, on stdout).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from hregnet_core.checkpoint import load_weights
from hregnet_core.network import HRegNet, cosine_similarity
from hregnet_core.progress import progress
from hregnet_core.training.data import list_pairs, network_input
from hregnet_core.transforms import yaw_matrix

LAYERS = (1, 2, 3)


METRICS = {
    "ratio": "mutual-nearest-neighbour inlier ratio: share of the mutual nearest neighbours "
             "that are true (< RADIUS m)",
    "inliers": "true mutual nearest neighbours per pair (a count)",
    "recall": "share of the source keypoints with a counterpart (a target keypoint < RADIUS m "
              "away) whose nearest neighbour in descriptor space is within RADIUS m",
}


def match_statistics(src_xyz, src_desc, dst_xyz, dst_desc, transform, radius_m) -> dict:
    """``METRICS`` of one layer of one pair (``[N, 3]``/``[N, C]`` against ``[M, 3]``/
    ``[M, C]``, the source keypoints moved by the true ``transform`` [4, 4]); a ratio or recall
    with nothing to count is 0."""
    sim = cosine_similarity(src_desc[None], dst_desc[None])[0]
    forward, backward = sim.argmax(dim=1), sim.argmax(dim=0)
    mutual = backward[forward] == torch.arange(len(forward))
    rot = torch.as_tensor(transform[:3, :3]).float()
    trans = torch.as_tensor(transform[:3, 3]).float()
    distances = torch.cdist(src_xyz @ rot.T + trans, dst_xyz)
    true_match = distances.gather(1, forward[:, None])[:, 0] < radius_m
    has_counterpart = distances.min(dim=1).values < radius_m
    inliers = int((true_match & mutual).sum())
    return {"ratio": inliers / int(mutual.sum()) if bool(mutual.any()) else 0.0,
            "inliers": float(inliers),
            "recall": (float(true_match[has_counterpart].float().mean())
                       if bool(has_counterpart.any()) else 0.0)}


def _keypoints(pyramid: dict, layer: int) -> tuple[torch.Tensor, torch.Tensor]:
    """A layer's keypoints ``[N, 3]`` and descriptors ``[N, C]`` of a one-scan pyramid (the
    network gives descriptors ``[B, C, N]``)."""
    return pyramid[f"xyz_{layer}"][0], pyramid[f"desc_{layer}"][0].transpose(0, 1)


@torch.inference_mode()
def measure(root: str, weights: list[str], every: int, radius_m: float,
            show: bool = True, yaw_deg: float = 0.0) -> dict:
    """``{metric: {checkpoint name: {layer: mean}}}`` over the pairs (see module doc), each
    source scan turned by ``yaw_deg`` about z first."""
    sequences = sorted(p.name for p in (Path(root) / "sequences").iterdir() if p.is_dir())
    pairs = list_pairs([root], sequences, gap=10, stride=every)
    models = {}
    for path in weights:
        model = HRegNet(knn_backend="kdtree").eval()
        load_weights(model, path, allow_features_only=True)
        models[Path(path).parent.name + "/" + Path(path).name] = model.feature_extraction
    values = {name: {metric: {layer: [] for layer in LAYERS} for metric in METRICS}
              for name in models}
    for pair in progress(pairs, desc="descriptor inliers", unit="pair", enabled=show):
        inputs = [torch.from_numpy(network_input(root, pair.sequence, frame, yaw, 16384, 0.3))
                  for frame, yaw in ((pair.source, yaw_deg), (pair.target, 0.0))]
        transform = pair.transform @ np.linalg.inv(yaw_matrix(yaw_deg))
        for name, features in models.items():
            src, dst = (features(x[None].float()) for x in inputs)
            for layer in LAYERS:
                stats = match_statistics(*_keypoints(src, layer), *_keypoints(dst, layer),
                                         transform, radius_m)
                for metric, value in stats.items():
                    values[name][metric][layer].append(value)
    return {"pairs": len(pairs), "radius_m": radius_m, "yaw_deg": yaw_deg,
            **{metric: {name: {str(layer): float(np.mean(by[metric][layer])) for layer in LAYERS}
                        for name, by in values.items()}
               for metric in METRICS}}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("root", help="KITTI-format root (e.g. runs/recipe/splits/validation)")
    parser.add_argument("--weights", nargs="+", required=True, help="checkpoints to compare")
    parser.add_argument("--every", type=int, default=12, help="every n-th source frame")
    parser.add_argument("--radius", type=float, default=1.0, help="inlier radius, m")
    parser.add_argument("--yaw-deg", type=float, default=0.0,
                        help="turn each source scan by this yaw first (the training augmentation)")
    parser.add_argument("--json", action="store_true", help="only JSON on stdout")
    args = parser.parse_args(argv)
    report = measure(args.root, args.weights, args.every, args.radius,
                     yaw_deg=args.yaw_deg)
    if args.json:
        print(json.dumps(report, indent=1))
        return 0
    print(f"{report['pairs']} pairs, radius {args.radius} m, source yaw {args.yaw_deg} deg")
    for metric, text in METRICS.items():
        print(f"\n{metric}: {text.replace('RADIUS', str(args.radius))}\n")
        print("| checkpoint | layer 1 | layer 2 | layer 3 |\n|---|---|---|---|")
        for name, by in report[metric].items():
            print(f"| {name} | " + " | ".join(f"{by[str(layer)]:.3f}" for layer in LAYERS) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
