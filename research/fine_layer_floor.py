"""Where the network's pose error comes from: the fine layers, started from the truth.

    python -m research.fine_layer_floor ROOT --weights A.safetensors [B ...] [--every 10] [--json]

For pairs ``(i, i + 10)`` forward (the paper's protocol) of every sequence under ROOT, every
``--every``-th source frame, it measures RTE (m) and RRE (deg) of five poses (``POSES``):
the network's own, its fine layers started from the ground truth instead of the coarse
estimate, the same from the truth moved as a coarse layer might miss it (``MOVED_START``),
and the pose that layer 1's keypoints would give with ideal matching (each
source keypoint's virtual point from its nearest target keypoints, weighted by their true
distances). The gap between the last two is what the fine matchers' weighting costs; the
last is the floor the keypoints themselves set. It also reports each layer's keypoint
repeatability (the median distance from a source keypoint, moved by the truth, to the
nearest target keypoint of its layer), and where the network's own pose misses on its
successful pairs (``metrics.error_components``: along the travel, across it, vertically, in
yaw and in tilt). Prints a Markdown table (``--json``: the figures
only, on stdout).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from hregnet_core.checkpoint import load_weights
from hregnet_core.kabsch import weighted_kabsch
from hregnet_core.metrics import ERROR_COMPONENTS, error_components, registered, rte_rre
from hregnet_core.network import MATCH_K, HRegNet
from hregnet_core.progress import progress
from hregnet_core.registrar import to_matrix
from hregnet_core.training.data import list_pairs, network_input
from hregnet_core.training.losses import perturbed_poses

POSES = {
    "network": "the network's pose (layer 1 after layers 3 and 2)",
    "fine_from_truth": "layers 2 then 1 started from the ground truth",
    "fine_from_moved_truth": "layers 2 then 1 started from the truth moved by up to 1 m and "
                             "2 deg (MOVED_START)",
    "layer1_from_truth": "layer 1 alone started from the ground truth",
    "ideal_layer1": "layer 1's keypoints, matched with weights from their true distances",
}
IDEAL_SIGMA_M = 0.25  # the distance scale of the ideal weights
MOVED_START = (1.0, 2.0)  # m, deg: training.losses.perturbed_poses, seeded alike per checkpoint


def fine_from(model: HRegNet, src: dict, dst: dict, transform: np.ndarray,
              layers=(2, 1)) -> np.ndarray:
    """The fine ``layers`` of ``model`` applied in turn from ``transform`` [4, 4]."""
    pose = torch.as_tensor(transform, dtype=torch.float32)
    return to_matrix(*model.fine_layers(src, dst, pose[None, :3, :3], pose[None, :3, 3], layers))


def moved_truth(transform: np.ndarray, generator: torch.Generator) -> np.ndarray:
    """``transform`` [4, 4] moved by ``MOVED_START``'s random motion (``perturbed_poses``)."""
    pose = torch.as_tensor(transform, dtype=torch.float32)
    return to_matrix(*perturbed_poses(pose[None, :3, :3], pose[None, :3, 3], *MOVED_START,
                                      generator=generator))


def ideal_pose(src_xyz: torch.Tensor, dst_xyz: torch.Tensor, transform: np.ndarray,
               sigma_m: float = IDEAL_SIGMA_M) -> tuple[np.ndarray, float]:
    """The pose from keypoints ``[N, 3]`` into ``[M, 3]`` with matching that knows the truth
    ``transform``: each virtual point is the softmax(-d^2 / sigma^2) blend of the source
    keypoint's ``MATCH_K`` nearest target keypoints (d: their distance from where the truth
    puts it), weighted by exp(-d_min^2 / sigma^2). Also the keypoints' median d_min (m)."""
    pose = torch.as_tensor(transform, dtype=torch.float32)
    truth = src_xyz @ pose[:3, :3].T + pose[:3, 3]
    dist, idx = torch.cdist(truth, dst_xyz).topk(min(MATCH_K, len(dst_xyz)), largest=False)
    blend = torch.softmax(-dist ** 2 / sigma_m ** 2, dim=1)
    virtual = (blend.unsqueeze(-1) * dst_xyz[idx]).sum(dim=1)
    weights = torch.exp(-dist[:, 0] ** 2 / sigma_m ** 2)
    rot, trans = weighted_kabsch(src_xyz[None], virtual[None], weights[None])
    return to_matrix(rot, trans), float(dist[:, 0].median())


def gap10_pairs(root: str, every: int) -> list:
    """The pairs ``(i, i + 10)`` forward of every sequence under ``root``, every ``every``-th
    source frame (``training.data.list_pairs``, no augmentation)."""
    sequences = sorted(p.name for p in (Path(root) / "sequences").iterdir() if p.is_dir())
    pairs = list_pairs([root], sequences, gap=10, stride=every)
    if not pairs:
        raise SystemExit(f"{root}: no pairs at gap 10")
    return pairs


def pair_pyramids(model: HRegNet, root: str, pair) -> tuple[dict, dict]:
    """The source's and the target's feature pyramids (``HRegNet.extract``) of ``pair``, from
    the network input the training pipeline makes (16384 points, 0.3 m voxels)."""
    return tuple(model.extract(torch.from_numpy(
        network_input(root, pair.sequence, index, 0.0, 16384, 0.3))[None].float())
        for index in (pair.source, pair.target))


@torch.inference_mode()
def measure(root: str, weights: list[str], every: int, show: bool = True) -> dict:
    """{checkpoint path as given: {pose: {rte/rre mean and median}, "repeatability_m":
    {layer: median}, "pairs": count}} over the pairs described in the module docstring."""
    pairs = gap10_pairs(root, every)
    report = {}
    for path in weights:
        model = HRegNet(knn_backend="kdtree")
        load_weights(model, path)
        model.eval()
        errors: dict[str, list] = {name: [] for name in POSES}
        network_poses, truths = [], []
        repeatability: dict[int, list] = {layer: [] for layer in (1, 2, 3)}
        generator = torch.Generator().manual_seed(0)
        for pair in progress(pairs, desc=path, unit="pair", enabled=show):
            src, dst = pair_pyramids(model, root, pair)
            out = model.match(src, dst)
            poses = {"network": to_matrix(out["rotation_1"], out["translation_1"]),
                     "fine_from_truth": fine_from(model, src, dst, pair.transform),
                     "fine_from_moved_truth": fine_from(model, src, dst,
                                                        moved_truth(pair.transform, generator)),
                     "layer1_from_truth": fine_from(model, src, dst, pair.transform, (1,))}
            poses["ideal_layer1"], spread = ideal_pose(src["xyz_1"][0], dst["xyz_1"][0],
                                                       pair.transform)
            repeatability[1].append(spread)
            for layer in (2, 3):
                repeatability[layer].append(ideal_pose(src[f"xyz_{layer}"][0],
                                                       dst[f"xyz_{layer}"][0], pair.transform)[1])
            for name, pose in poses.items():
                errors[name].append([float(e) for e in rte_rre(pose, pair.transform)])
            network_poses.append(poses["network"])
            truths.append(pair.transform)
        figures = {}
        for name, values in errors.items():
            values = np.array(values)
            figures[name] = {"rte_mean_m": float(values[:, 0].mean()),
                             "rte_median_m": float(np.median(values[:, 0])),
                             "rre_mean_deg": float(values[:, 1].mean()),
                             "rre_median_deg": float(np.median(values[:, 1]))}
        report[path] = {"poses": figures, "pairs": len(pairs),
                        "network_error_components": component_figures(
                            np.array(network_poses), np.array(truths)),
                        "repeatability_m": {layer: float(np.median(values))
                                            for layer, values in repeatability.items()}}
    return report


def component_figures(estimated: np.ndarray, truths: np.ndarray) -> dict:
    """{component of ``error_components``: its mean and mean absolute value} over the pairs
    ``[N, 4, 4]`` that the estimates register (the paper's success), and their count."""
    success = registered(*rte_rre(estimated, truths))
    parts = error_components(estimated[success], truths[success])
    figures = {name: {"mean": float(parts[name].mean()) if success.any() else float("nan"),
                      "mean_abs": float(np.abs(parts[name]).mean()) if success.any()
                      else float("nan")} for name in ERROR_COMPONENTS}
    return {"successful": int(success.sum()), **figures}


def table(report: dict) -> str:
    lines = ["| checkpoint | pose | RTE mean / median (m) | RRE mean / median (deg) |",
             "|---|---|---|---|"]
    for name, entry in report.items():
        for pose, f in entry["poses"].items():
            lines.append(f"| {name} | {pose} | {f['rte_mean_m']:.3f} / {f['rte_median_m']:.3f} "
                         f"| {f['rre_mean_deg']:.3f} / {f['rre_median_deg']:.3f} |")
    lines.append("")
    lines += [f"{name}: {entry['pairs']} pairs; keypoint repeatability (median distance to the "
              "nearest target keypoint under the truth), layers 1 / 2 / 3: "
              + " / ".join(f"{entry['repeatability_m'][layer]:.2f}" for layer in (1, 2, 3)) + " m"
              for name, entry in report.items()]
    lines += ["", "The network's pose on its successful pairs, mean |error| (mean signed):",
              "| checkpoint | along m | across m | vertical m | yaw deg | tilt deg |",
              "|---|---|---|---|---|---|"]
    for name, entry in report.items():
        parts = entry["network_error_components"]
        cells = [f"{parts[c]['mean_abs']:.3f}"
                 + ("" if c == "tilt_deg" else f" ({parts[c]['mean']:+.3f})")
                 for c in ERROR_COMPONENTS]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += [f"- {pose}: {text}" for pose, text in POSES.items()]
    lines.append("- along: the translation error along the true horizontal travel (negative: "
                 "too short); across: beside it; tilt: roll and pitch together (unsigned)")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("root", help="a KITTI-format root (e.g. the validation split)")
    parser.add_argument("--weights", nargs="+", required=True, help="checkpoints to compare")
    parser.add_argument("--every", type=int, default=10, help="every n-th source frame")
    parser.add_argument("--json", action="store_true", help="print only JSON on stdout")
    args = parser.parse_args(argv)
    report = measure(args.root, args.weights, args.every, show=True)
    print(json.dumps(report, indent=2) if args.json else table(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
