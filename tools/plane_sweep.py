"""Layer 1 point-to-plane: its robust scales per matcher run, on validation pairs and the real pair.

    python tools/plane_sweep.py ROOT [--every 10] [--plane-m 0.3] \
        [--schedules 1,1,1 4,2,1 ...] [--real-pair] [--json]

For pairs ``(i, i + 10)`` forward of every sequence under ROOT, every ``--every``-th source
frame (``fine_layer_floor.gap10_pairs``: the training pipeline's network input), it registers
each pair with the network alone and no retries, once with layer 1 point-to-point
(``plane_m = 0``) and once per schedule: layer 1's matcher run once per entry, each solve
point-to-plane at ``--plane-m`` times that entry (``network.PLANE_PASS_SCALES``). Each
scan's pyramid is computed once and serves every schedule. It reports the registered pairs
and the RTE (m) / RRE (deg) means, medians and worst on them; ``--real-pair`` adds the
real-pair sweep (``training.card.real_pair_sweep``, 72 tries) per schedule. Exact float32.
Prints a Markdown table (``--json``: the figures only, on stdout).
"""
from __future__ import annotations

import argparse
import json
import sys
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from fine_layer_floor import gap10_pairs  # noqa: E402

from hregnet_core import network  # noqa: E402
from hregnet_core.config import shared_folder  # noqa: E402
from hregnet_core.metrics import registered, rte_rre  # noqa: E402
from hregnet_core.progress import progress  # noqa: E402
from hregnet_core.registrar import Registrar, to_matrix  # noqa: E402
from hregnet_core.training.data import network_input  # noqa: E402

POINT = "point"  # the schedule name of layer 1 point-to-point


def schedule(text: str) -> tuple[float, ...]:
    """``"4,2,1"`` -> ``(4.0, 2.0, 1.0)``."""
    return tuple(float(x) for x in text.split(","))


def summary(errors: list) -> dict:
    """Registered count and RTE / RRE statistics of the registered pairs."""
    e = np.asarray(errors, float).reshape(-1, 2)
    ok = registered(e[:, 0], e[:, 1])
    if not ok.any():
        return {"pairs": len(e), "registered": 0}
    rte, rre = e[ok, 0], e[ok, 1]
    return {"pairs": len(e), "registered": int(ok.sum()), "rte_mean_m": float(rte.mean()),
            "rre_mean_deg": float(rre.mean()), "rte_median_m": float(np.median(rte)),
            "rre_median_deg": float(np.median(rre)), "rte_max_m": float(rte.max())}


@contextmanager
def scales_set(scales: tuple[float, ...] | None, plane_m: float):
    """``network.PLANE_PASS_SCALES`` set to ``scales`` within the block, which gets the
    ``plane_m`` to register with (None: layer 1 point-to-point, ``plane_m`` 0)."""
    saved = network.PLANE_PASS_SCALES
    network.PLANE_PASS_SCALES = scales or saved
    try:
        yield 0.0 if scales is None else plane_m
    finally:
        network.PLANE_PASS_SCALES = saved


@torch.inference_mode()
def measure(root: str, every: int, plane_m: float, schedules: dict, show: bool = True) -> dict:
    """{schedule name: ``summary``} over the pairs of the module docstring; ``schedules``:
    name -> multiples of ``plane_m`` (None: layer 1 point-to-point)."""
    pairs = gap10_pairs(root, every)
    registrar = Registrar(refinement="none", feature_precision="float32",
                          matcher_precision="float32", plane_m=plane_m,
                          retry_below_overlap=0.0)
    model = registrar.model
    errors: dict[str, list] = {name: [] for name in schedules}
    for pair in progress(pairs, desc="pairs", unit="pair", enabled=show):
        source, target = (registrar.extract(network_input(root, pair.sequence, frame, 0.0,
                                                          registrar.num_points,
                                                          registrar.voxel_size),
                                            preprocess=False)
                          for frame in (pair.source, pair.target))
        for name, scales in schedules.items():
            with scales_set(scales, plane_m) as scale_m:
                model.plane_m = scale_m  # the pyramids already hold the normals
                out = model.match(source.pyramid, target.pyramid)
            model.plane_m = plane_m
            pose = to_matrix(out["rotation_1"], out["translation_1"])
            errors[name].append([float(x) for x in rte_rre(pose, pair.transform)])
    return {name: summary(e) for name, e in errors.items()}


def real_pair(plane_m: float, schedules: dict) -> dict:
    """{schedule name: the real-pair sweep's count and medians}."""
    from hregnet_core.checkpoint import default_weights_path
    from hregnet_core.training.card import real_pair_sweep

    out = {}
    for name, scales in schedules.items():
        with scales_set(scales, plane_m) as scale_m:
            r = real_pair_sweep(default_weights_path(), shared_folder(), plane_m=scale_m)
        out[name] = {key: r[key] for key in ("successful", "registrations", "rte_median_m",
                                             "rre_median_deg")}
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("root", help="a KITTI-layout folder (sequences/NN, poses/NN.txt)")
    parser.add_argument("--every", type=int, default=10, help="every n-th source frame")
    parser.add_argument("--plane-m", type=float, default=0.3, help="the base robust scale, m")
    parser.add_argument("--schedules", nargs="+", type=schedule,
                        default=[(1.0, 1.0, 1.0), (4.0, 2.0, 1.0)],
                        help="multiples of --plane-m, one per layer-1 matcher run")
    parser.add_argument("--real-pair", action="store_true", help="add the real-pair sweep")
    parser.add_argument("--json", action="store_true", help="print only JSON on stdout")
    args = parser.parse_args(argv)
    if args.plane_m <= 0 or any(min(s) <= 0 for s in args.schedules):
        parser.error("--plane-m and every schedule's multiples must be above 0")
    schedules = {POINT: None, **{",".join(f"{x:g}" for x in s): s for s in args.schedules}}
    report = {"pairs": measure(args.root, args.every, args.plane_m, schedules)}
    if args.real_pair:
        report["real_pair"] = real_pair(args.plane_m, schedules)
    if args.json:
        print(json.dumps(report, indent=1))
        return 0
    print("| layer 1 | registered | RTE mean / median m | RRE mean / median deg | worst RTE m |"
          + (" real pair (of 72), median m / deg |" if args.real_pair else "")
          + "\n|---|---|---|---|---|" + ("---|" if args.real_pair else ""))
    for name, s in report["pairs"].items():
        label = name if name == POINT else f"plane x {name}"
        row = (f"| {label} | {s['registered']}/{s['pairs']} | {s.get('rte_mean_m', 0):.3f} / "
               f"{s.get('rte_median_m', 0):.3f} | {s.get('rre_mean_deg', 0):.3f} / "
               f"{s.get('rre_median_deg', 0):.3f} | {s.get('rte_max_m', 0):.2f} |")
        if args.real_pair:
            r = report["real_pair"][name]
            row += (f" {r['successful']}, {r['rte_median_m']:.2f} / "
                    f"{r['rre_median_deg']:.2f} |")
        print(row)
    return 0


if __name__ == "__main__":
    sys.exit(main())
