"""``hregnet register SRC DST``: register two scans and print the 4x4 transform."""
from __future__ import annotations

import argparse
import json

from hregnet_core.config import INFERENCE, RegistrarConfig, from_arguments
from hregnet_core.config import add_arguments as add_config_arguments

HELP = "register a source scan into a target scan's frame and print the 4x4 transform"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("source", help="source scan (.bin KITTI, .npy, .pcd, .ply)")
    parser.add_argument("target", help="target scan (same formats)")
    add_config_arguments(parser, RegistrarConfig, ["weights", "device", "num_points",
                                                   "voxel_size", "refinement", *INFERENCE])
    parser.add_argument("--no-preprocess", action="store_true",
                        help="feed the points as given (exactly --num-points of them)")
    parser.add_argument("--json", action="store_true", help="print a JSON object")


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from hregnet_core.errors import DataError
    from hregnet_core.pointio import read_points
    from hregnet_core.registrar import Registrar

    source, target = read_points(args.source), read_points(args.target)
    registrar = Registrar(from_arguments(RegistrarConfig, args))
    try:
        feats = [registrar.extract(p, preprocess=not args.no_preprocess) for p in (source, target)]
    except ValueError as exc:
        raise DataError(str(exc)) from None
    result = registrar.register(*feats)
    if args.json:
        print(json.dumps({
            "transform": result.transform.tolist(),
            "confidence": result.confidence,
            "overlap": result.overlap,
            "source_move": result.source_move,
            "retries": result.retries,
            "layers": {"coarse_3": result.layers[0].tolist(), "fine_2": result.layers[1].tolist()},
            "timings_ms": {"extract_source": feats[0].extract_ms,
                           "extract_target": feats[1].extract_ms, **result.timings_ms},
            "device": registrar.device.type,
            "weights": str(registrar.weights_path),
        }))
    else:
        np.set_printoptions(precision=6, suppress=True)
        total_ms = feats[0].extract_ms + feats[1].extract_ms + sum(
            ms for name, ms in result.timings_ms.items() if not name.startswith("extract"))
        landed = "" if result.overlap is None else f", overlap {result.overlap:.2f}"
        moved = f", from the source moved ({result.source_move})" if result.source_move else ""
        print(f"# source -> target, confidence {result.confidence:.3f}{landed}{moved}, "
              f"{total_ms:.0f} ms")
        print(result.transform)
    return 0
