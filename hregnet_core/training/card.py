"""The measurements of MODEL_CARD.md: held-out drives and the real scan pair.

    python -m hregnet_core.training.card WEIGHTS [--held-out ROOT] [--variants]

- The paper's pair protocol (gap 10) on held-out simulated drives (other seeds and
  trajectories than training), for the default inference path (bf16 MLPs where the
  hardware has native bf16) and, with ``--variants``, for the exact float32 path and the
  approximate ones (bf16 matchers only, bf16 everywhere, bucket FPS).
- The real scan pair of ``$HREGNET_SHARED/data/real_scans/ply_pair`` against its reference
  transform, and the same pair with the target rigidly moved by 30 deg yaw and 8 m.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from hregnet_core.config import shared_folder

LARGE_MOTION = {"yaw_deg": 30.0, "translation_m": [8.0, 0.0, 0.0]}
EXACT = {"feature_precision": "float32", "matcher_precision": "float32"}
VARIANTS = {"default": {}, "exact float32": EXACT,
            "bf16 matchers only": {**EXACT, "matcher_precision": "bfloat16"},
            "bf16 features and matchers": {"feature_precision": "bfloat16",
                                           "matcher_precision": "bfloat16"},
            "bucket FPS (float32)": {**EXACT, "fps_backend": "bucket"}}


def yaw_then_shift(yaw_deg: float, translation_m) -> np.ndarray:
    """The rigid motion [4, 4]: a yaw of ``yaw_deg``, then ``translation_m`` [3]."""
    from hregnet_core.training.data import yaw_matrix

    motion = yaw_matrix(yaw_deg)
    motion[:3, 3] = translation_m
    return motion


def large_motion() -> np.ndarray:
    """``LARGE_MOTION`` as a transform [4, 4]: the yaw rotation, then the translation."""
    return yaw_then_shift(LARGE_MOTION["yaw_deg"], LARGE_MOTION["translation_m"])


def real_pair(shared: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The shared real pair: ``(source [N, 4], target [M, 4], reference [4, 4])``, where
    ``x_target = reference x_source``."""
    from hregnet_core.pointio import read_points

    folder = shared / "data" / "real_scans" / "ply_pair"
    return (read_points(folder / "source.ply"), read_points(folder / "target.ply"),
            np.loadtxt(folder / "T_target_source.txt"))


def real_pair_errors(registrar, shared: Path) -> dict:
    """RTE/RRE on the real pair, as given and with the target moved by ``large_motion()``."""
    from hregnet_core.metrics import rte_rre

    source, target, reference = real_pair(shared)
    motion = large_motion()
    moved = target[:, :3] @ motion[:3, :3].T + motion[:3, 3]
    out = {}
    cases = (("as given", target, reference), ("moved 30 deg, 8 m", moved, motion @ reference))
    for name, tgt, expected in cases:
        result = registrar.register(source, tgt)
        rte, rre = rte_rre(result.transform, expected)
        out[name] = {"rte_m": float(rte), "rre_deg": float(rre), "confidence": result.confidence}
    return out


def held_out(registrar, root: str, sequences: list[str], gap: int = 10) -> dict:
    """The pair protocol's summary over ``sequences`` of ``root``."""
    from hregnet_core.commands.benchmark import register_sequence
    from hregnet_core.kitti import KittiSequence, gap_pairs
    from hregnet_core.metrics import registration_summary

    rte, rre, times = [], [], []
    for name in sequences:
        seq = KittiSequence(root, name)
        pairs = gap_pairs(seq.poses_lidar, gap)
        r, e, extract_ms, match_ms = register_sequence(registrar, seq, pairs, lambda x, **_: x)
        rte.append(r)
        rre.append(e)
        times.append(np.mean(extract_ms) + np.mean(match_ms))
    return {**registration_summary(np.concatenate(rte), np.concatenate(rre)),
            "ms_per_scan_streaming": float(np.mean(times))}


def main(argv: list[str] | None = None) -> int:
    """Measure ``WEIGHTS`` as the module docstring says; prints one JSON line per variant."""
    from hregnet_core.registrar import Registrar

    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("weights")
    parser.add_argument("--held-out", help="KITTI-format root of held-out drives (without it: "
                                           "the real pair only)")
    parser.add_argument("--sequences", nargs="+", default=["08", "09"])
    parser.add_argument("--variants", action="store_true", help="also the approximate fast paths")
    args = parser.parse_args(argv)
    shared = shared_folder()
    report = {}
    for name, options in VARIANTS.items() if args.variants else list(VARIANTS.items())[:1]:
        registrar = Registrar(weights=args.weights, refinement="none", **options)  # the network
        report[name] = {"real_pair": real_pair_errors(registrar, shared)}
        if args.held_out:
            report[name]["held_out"] = held_out(registrar, args.held_out, args.sequences)
        print(name, json.dumps(report[name]), flush=True)
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
