"""The measurements of MODEL_CARD.md: held-out drives and the real scan pair.

    python -m hregnet_core.training.card WEIGHTS [--held-out ROOT] [--variants]

- The paper's pair protocol (gap 10) on held-out simulated drives (other seeds and
  trajectories than training), for the default inference path (bf16 MLPs where the
  hardware has native bf16) and, with ``--variants``, for the exact float32 path and the
  approximate ones (bf16 matchers only, bf16 everywhere, bucket FPS).
- The real scan pair of ``$HREGNET_SHARED/data/real_scans/ply_pair`` against its reference
  transform, and the same pair with the target rigidly moved by 30 deg yaw and 8 m.
- ``real_pair_sweep``: that pair moved by 12 motions at 6 sampling seeds (72 tries), for
  tools/real_pair_sweep.py and the recipe's gate on candidates.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from hregnet_core.config import (
    INFERENCE,
    RegistrarConfig,
    add_arguments,
    from_arguments,
    shared_folder,
)

LARGE_MOTION = {"yaw_deg": 30.0, "translation_m": [8.0, 0.0, 0.0]}
EXACT = {"precision": "float32"}
VARIANTS = {"default": {}, "exact float32": EXACT,
            "bf16 matchers only": {"precision": "bfloat16_matchers"},
            "bf16 features and matchers": {"precision": "bfloat16"},
            "bucket FPS (float32)": {**EXACT, "fps_backend": "bucket"}}


def yaw_then_shift(yaw_deg: float, translation_m) -> np.ndarray:
    """The rigid motion [4, 4]: a yaw of ``yaw_deg``, then ``translation_m`` [3]."""
    from hregnet_core.transforms import yaw_matrix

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


# The real-pair sweep (tools/real_pair_sweep.py, and the recipe's gate on candidates): the
# real pair's target moved by every motion of SWEEP_MOTIONS (a yaw, then a shift along x),
# each registered with SWEEP_SEEDS voxel samples; the network alone, float32.
SWEEP_MOTIONS = tuple((yaw, shift) for yaw in (0.0, 10.0, 20.0, 30.0) for shift in (0.0, 4.0, 8.0))
SWEEP_SEEDS = 6


def sweep_motion(yaw_deg: float, shift_m: float) -> np.ndarray:
    """A motion of the sweep [4, 4]: a yaw of ``yaw_deg``, then ``shift_m`` along x."""
    return yaw_then_shift(yaw_deg, [shift_m, 0.0, 0.0])


def moved_by(motion: np.ndarray, points: np.ndarray) -> np.ndarray:
    """The xyz of ``points`` [N, >= 3] moved rigidly by ``motion`` [4, 4]."""
    return points[:, :3] @ motion[:3, :3].T + motion[:3, 3]


def moved_pairs(source, target, truth):
    """``((yaw, shift), source, moved target [M, 3], moved truth)`` for every sweep motion."""
    for yaw, shift in SWEEP_MOTIONS:
        motion = sweep_motion(yaw, shift)
        yield (yaw, shift), source, moved_by(motion, target).astype(np.float32), motion @ truth


def sweep(make_registrar, pairs: list, seeds: int, desc: str = "") -> dict:
    """Register every pair with ``make_registrar(seed)`` for each seed; the counts by the
    paper's criterion, the median and worst errors, and the failed tries."""
    from hregnet_core.metrics import registered, registration_summary, rte_rre
    from hregnet_core.progress import progress

    tries, errors = [], []
    bar = progress(total=seeds * len(pairs), desc=desc, unit="pair")
    for seed in range(seeds):
        registrar = make_registrar(seed)
        for motion, source, target, truth in pairs:
            errors.append([float(e) for e in rte_rre(registrar.register(source, target).transform,
                                                     truth)])
            tries.append((motion, seed))
            bar.update()
    bar.close()
    rte, rre = np.array(errors).T
    failed = [{"yaw_deg": motion[0], "shift_m": motion[1], "seed": seed, "rte_m": float(t),
               "rre_deg": float(r)}
              for (motion, seed), t, r, ok in zip(tries, rte, rre, registered(rte, rre)) if not ok]
    summary = registration_summary(rte, rre)
    return {"registrations": summary["pairs"], "successful": summary["successful"],
            "rte_median_m": summary["rte_median_all_m"],
            "rre_median_deg": summary["rre_median_all_deg"],
            "rte_max_m": float(rte.max()), "rre_max_deg": float(rre.max()), "failed": failed}


def real_pair_sweep(weights, shared: Path, seeds: int = SWEEP_SEEDS, **settings) -> dict:
    """``sweep`` of the checkpoint ``weights`` over the shared real pair's moved copies
    (``settings``: other ``RegistrarConfig`` fields, e.g. ``coarse_robust_m``)."""
    from hregnet_core.registrar import Registrar

    def make(seed):
        return Registrar(**{"refinement": "none", **EXACT, **settings}, weights=weights,
                         seed=seed)

    return sweep(make, list(moved_pairs(*real_pair(shared))), seeds, desc=str(weights))


def real_pair_errors(registrar, shared: Path) -> dict:
    """RTE/RRE on the real pair, as given and with the target moved by ``large_motion()``."""
    from hregnet_core.metrics import rte_rre

    source, target, reference = real_pair(shared)
    motion = large_motion()
    moved = moved_by(motion, target)
    out = {}
    cases = (("as given", target, reference), ("moved 30 deg, 8 m", moved, motion @ reference))
    for name, tgt, expected in cases:
        result = registrar.register(source, tgt)
        rte, rre = rte_rre(result.transform, expected)
        out[name] = {"rte_m": float(rte), "rre_deg": float(rre), "confidence": result.confidence}
    return out


def held_out(registrar, root: str, sequences: list[str], gap: int = 10) -> dict:
    """The pair protocol's summary over ``sequences`` of ``root``."""
    from hregnet_core.kitti import KittiSequence, gap_pairs
    from hregnet_core.metrics import registration_summary
    from hregnet_core.pair_protocol import register_sequence

    rte, rre, times = [], [], []
    for name in sequences:
        seq = KittiSequence(root, name)
        pairs = gap_pairs(seq.poses_lidar, gap)
        errors = register_sequence(registrar, seq, pairs, lambda x, **_: x)
        rte.append(errors.rte)
        rre.append(errors.rre)
        times.append(np.mean(errors.extract_ms) + np.mean(errors.match_ms))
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
    add_arguments(parser, RegistrarConfig, list(INFERENCE))
    args = parser.parse_args(argv)
    given = from_arguments(RegistrarConfig, args)
    solver = {name: getattr(given, name) for name in INFERENCE}
    shared = shared_folder()
    report = {}
    for name, options in VARIANTS.items() if args.variants else list(VARIANTS.items())[:1]:
        registrar = Registrar(weights=args.weights, refinement="none", **options,
                              **solver)  # the network
        report[name] = {"real_pair": real_pair_errors(registrar, shared)}
        if args.held_out:
            report[name]["held_out"] = held_out(registrar, args.held_out, args.sequences)
        print(name, json.dumps(report[name]), flush=True)
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
