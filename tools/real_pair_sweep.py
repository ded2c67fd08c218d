"""The one real scan pair here, moved by a grid of motions and sampled with several seeds.

    python tools/real_pair_sweep.py --weights A.safetensors [B ...] [--seeds 6] [--json]

The shared folder holds one real KITTI pair (``data/real_scans/ply_pair``). A single pair
is a thin check of how weights trained on simulated drives behave on real scans, so this
tool widens it (``hregnet_core.training.card.real_pair_sweep``): the target is moved by every
motion of ``SWEEP_MOTIONS`` (a yaw, then a shift along the source's x), and each moved pair
is registered with ``--seeds`` voxel samples (``Registrar(seed=...)``). Network alone,
float32, the paper's success criterion (RTE < 2 m, RRE < 5 deg). Per weights file it reports
how many registrations succeed and the median and worst errors; ``--json`` prints the
figures only, on stdout.
"""
from __future__ import annotations

import argparse
import json
import sys

from hregnet_core.config import (
    INFERENCE,
    RegistrarConfig,
    add_arguments,
    from_arguments,
    shared_folder,
)
from hregnet_core.training.card import SWEEP_SEEDS, real_pair_sweep


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--weights", nargs="+", required=True, help="checkpoints to compare")
    parser.add_argument("--seeds", type=int, default=SWEEP_SEEDS,
                        help="voxel-sampling seeds per pair")
    add_arguments(parser, RegistrarConfig, list(INFERENCE))
    parser.add_argument("--json", action="store_true", help="print only JSON on stdout")
    args = parser.parse_args(argv)
    given = from_arguments(RegistrarConfig, args)
    report = {path: real_pair_sweep(path, shared_folder(), args.seeds,
                                    **{name: getattr(given, name) for name in INFERENCE})
              for path in args.weights}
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
