"""``hregnet blend START TUNED --out OUT``: weights part of the way from one checkpoint to
another fine-tuned from it (``checkpoint.blend_checkpoints``)."""
from __future__ import annotations

import argparse

HELP = ("blend two checkpoints of the network: the weights part of the way from START to "
        "TUNED (e.g. the default and your fine-tuned heads)")


def _fraction(text: str) -> float:
    value = float(text)
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"must lie in [0, 1], got {value}")
    return value


def _part(text: str) -> tuple[str, float]:
    prefix, sep, value = text.rpartition("=")
    if not sep or not prefix:
        raise argparse.ArgumentTypeError(f"expected PREFIX=FRACTION, got {text!r}")
    return prefix, _fraction(value)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("start", help="checkpoint to start from (e.g. the default weights)")
    parser.add_argument("tuned", help="checkpoint fine-tuned from START (same architecture)")
    parser.add_argument("--out", required=True, help="checkpoint to write (.safetensors)")
    parser.add_argument("--fraction", type=_fraction, default=0.5,
                        help="how far from START towards TUNED, 0-1 (default 0.5, as the "
                             "shipped default was made)")
    parser.add_argument("--part", type=_part, action="append", default=[],
                        metavar="PREFIX=FRACTION",
                        help="another fraction for the tensors whose names start with PREFIX "
                             "(e.g. feature_extraction.detector_=1); repeatable, the longest "
                             "matching prefix wins")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def run(args: argparse.Namespace) -> int:
    import json

    from hregnet_core.checkpoint import blend_checkpoints

    parts = dict(args.part)
    out = blend_checkpoints(args.start, args.tuned, args.fraction, args.out, parts=parts)
    report = {"out": str(out), "start": args.start, "tuned": args.tuned,
              "fraction": args.fraction, "parts": parts}
    if args.json:
        print(json.dumps(report))
    else:
        shares = "".join(f", {p} at {f:g}" for p, f in parts.items())
        print(f"wrote {out}: {args.fraction:g} of the way from {args.start} to "
              f"{args.tuned}{shares}")
    return 0
