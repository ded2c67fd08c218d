"""Which retries mend which pairs: every doubtful pair registered again from a set of moves.

    python -m research.retry_sweep ROOT [--gaps 10 11 12] [--turns-deg 20 -20 40 -40]
        [--shifts-m -8 8 -16 16] [--doubt-below 0.7] --out sweep.json
    python -m research.retry_sweep --replay sweep.json --policies "t20,t-20,s-8,s8@0.6" ...

The Registrar retries a pair whose pose lands less than ``retry_below_overlap`` of the
source (``Registration.overlap``) from the source turned and shifted, in a fixed order, and
keeps the pose that lands the most. Which moves, in which order and below which overlap is a
choice to make on validation drives. This tool registers every pair of ROOT (the benchmark's
pairs ``(i, i+gap)``, the network alone as ``hregnet benchmark`` runs it, no retries), and
every pair that lands under ``--doubt-below`` again from each move on its own; it writes
each pair's errors and overlaps to ``--out``. ``--replay`` then plays retry policies on
those records with the Registrar's own policy (``registrar.best_landing``: moves in order,
stop at the first pose that lands the threshold, keep the highest overlap) and prints, per
policy and gap, the pairs registered (the paper's criterion) and the pairs retried. A policy
is ``move,move,...@threshold``, a move ``aN`` (the fine layers alone from the coarse pose
moved N m along its travel, ``retry_along_m``), ``tN`` (the source turned N deg) or ``sN``
(shifted N m along x); every move and threshold must lie within the sweep's. ``--extend``
adds moves to an earlier sweep's doubtful pairs without registering the rest again.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from hregnet_core.config import SOLVES, RegistrarConfig, add_arguments, from_arguments


def move_matrix(name: str) -> np.ndarray:
    """``tN``: turn by N deg about z; ``sN``: shift by N m along x; as [4, 4]
    (``registrar.source_moves``, the Registrar's own)."""
    from hregnet_core.registrar import source_moves

    kind, value = name[0], float(name[1:])
    if kind not in "ts":
        raise ValueError(f"a move of the source is tN (turn, deg) or sN (shift, m), "
                         f"got {name!r}")
    return source_moves([math.radians(value)] if kind == "t" else [],
                        [value] if kind == "s" else [])[0][1]


def sweep(args: argparse.Namespace, extend: dict | None = None) -> dict:
    """The records of every pair of ``args.root`` (see the module); with ``extend`` (an
    earlier sweep's records), only its doubtful pairs, with the moves it lacks added."""
    from hregnet_core.kitti import KittiSequence
    from hregnet_core.metrics import rte_rre
    from hregnet_core.pair_protocol import sequence_names, sequence_pairs
    from hregnet_core.progress import progress
    from hregnet_core.registrar import Registrar, along_track

    registrar = Registrar(from_arguments(RegistrarConfig, args), refinement="none",
                          retry_below_overlap=0.0)
    moves = [f"a{d:g}" for d in args.along_m] + [f"t{d:g}" for d in args.turns_deg] + [
        f"s{m:g}" for m in args.shifts_m]
    earlier = {}
    if extend is not None:
        moves = [m for m in moves if m not in extend["moves"]]
        earlier = {(p["drive"], p["i"], p["gap"]): p for p in extend["pairs"] if p["moves"]}
    records = []
    for name in sequence_names(args.root, args.sequences):
        sequence = KittiSequence(args.root, name)
        pairs = [p for p in sequence_pairs(sequence, args.gaps, None)
                 if extend is None or (name, p[0], p[3]) in earlier]
        features, moved = {}, {}
        for i, j, t_gt, gap, speed, turn in progress(pairs, desc=f"sequence {name}",
                                                     unit="pair"):
            for frame in (i, j):
                if frame not in features:
                    features[frame] = registrar.extract(sequence.scan(frame))
            source, target = features[i], features[j]
            result = registrar.register(source, target)
            overlap = registrar.overlap(source, target, result.transform)
            rte, rre = rte_rre(result.transform, t_gt)
            record = earlier.get((name, i, gap)) or {
                "drive": name, "i": i, "gap": gap, "turn_deg": turn, "speed_m_s": speed,
                "rte": float(rte), "rre": float(rre), "overlap": overlap, "moves": {}}
            if overlap < args.doubt_below or extend is not None:
                for move in moves:
                    if move[0] == "a":
                        fine = registrar.fine_from(source, target,
                                                   along_track(result.layers[0],
                                                               float(move[1:])))
                        pose, landed = fine.transform, fine.overlap
                    else:
                        matrix = move_matrix(move)
                        if (i, move) not in moved:
                            points = (source.points @ matrix[:3, :3].T + matrix[:3, 3])
                            moved[(i, move)] = registrar.extract(points.astype(np.float32),
                                                                 preprocess=False)
                        pose = registrar.register(moved[(i, move)], target).transform @ matrix
                        landed = registrar.overlap(source, target, pose)
                    m_rte, m_rre = rte_rre(pose, t_gt)
                    record["moves"][move] = [float(m_rte), float(m_rre), landed]
            records.append(record)
    if extend is not None:
        extend["moves"] = extend["moves"] + moves
        return extend
    return {"root": args.root, "gaps": args.gaps, "moves": moves,
            "doubt_below": args.doubt_below, "weights": registrar.weights_description,
            "pairs": records}


def play(record: dict, moves: list[str], threshold: float) -> tuple[bool, int]:
    """(registered, retries) of one pair under a policy (``registrar.best_landing``, as the
    Registrar plays it)."""
    from hregnet_core.metrics import SUCCESS_RRE_DEG, SUCCESS_RTE_M
    from hregnet_core.registrar import best_landing

    best, retries = best_landing((record["rte"], record["rre"], record["overlap"]),
                                 (record["moves"][m] for m in moves), threshold,
                                 lambda r: r[2])
    return best[0] < SUCCESS_RTE_M and best[1] < SUCCESS_RRE_DEG, retries


def replay(data: dict, policies: list[str]) -> list[dict]:
    """Per policy: registered and retried pairs, pooled and by gap, and the retries' cost:
    how many times the fine layers ran alone (``fine_layer_runs``, the ``aN`` moves, about
    41 ms each here) and how many times the whole network ran on a moved source
    (``moved_source_runs``, about 209 ms each)."""
    rows = []
    for policy in policies:
        spec, _, threshold = policy.partition("@")
        moves = [m for m in spec.split(",") if m]
        threshold = float(threshold or 0.0)
        unknown = [m for m in moves if m not in data["moves"]]
        if unknown or threshold > data["doubt_below"]:
            raise ValueError(f"{policy}: the sweep tried {data['moves']} below "
                             f"{data['doubt_below']}")
        row = {"policy": policy, "by_gap": {}, "fine_layer_runs": 0, "moved_source_runs": 0}
        for pair in data["pairs"]:
            ok, retried = play(pair, moves, threshold)
            cell = row["by_gap"].setdefault(str(pair["gap"]), [0, 0, 0])
            cell[0] += 1
            cell[1] += ok
            cell[2] += retried > 0
            along = sum(m.startswith("a") for m in moves[:retried])
            row["fine_layer_runs"] += along
            row["moved_source_runs"] += retried - along
        row["pairs"], row["registered"], row["retried"] = (
            sum(c[i] for c in row["by_gap"].values()) for i in range(3))
        rows.append(row)
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("root", nargs="?", help="KITTI-layout root (sequences/, poses/)")
    parser.add_argument("--sequences", nargs="+", default=["all"])
    parser.add_argument("--gaps", type=int, nargs="+", default=[10])
    parser.add_argument("--along-m", type=float, nargs="*", default=[],
                        help="the fine layers alone from the coarse pose moved this far along "
                             "its travel (move aN)")
    parser.add_argument("--turns-deg", type=float, nargs="*", default=[20, -20, 40, -40])
    parser.add_argument("--shifts-m", type=float, nargs="*", default=[-8, 8, -16, 16])
    parser.add_argument("--doubt-below", type=float, default=0.7,
                        help="pairs that land under this overlap are registered from every move")
    parser.add_argument("--out", type=Path, help="where the sweep's records go (JSON)")
    parser.add_argument("--extend", type=Path,
                        help="an earlier sweep of ROOT: add the moves it lacks to its doubtful "
                             "pairs (written to --out)")
    parser.add_argument("--replay", type=Path, help="a sweep's records: play --policies on them")
    parser.add_argument("--policies", nargs="+", default=[])
    parser.add_argument("--json", action="store_true", help="print only JSON on stdout")
    add_arguments(parser, RegistrarConfig, ["weights", "device", "precision", *SOLVES])
    args = parser.parse_args(argv)
    if args.replay is None:
        if args.root is None or args.out is None:
            parser.error("a sweep needs ROOT and --out (or give --replay)")
        data = sweep(args, json.loads(args.extend.read_text()) if args.extend else None)
        args.out.write_text(json.dumps(data))
    else:
        data = json.loads(args.replay.read_text())
    rows = replay(data, args.policies or ["@0"])
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    gaps = sorted(rows[0]["by_gap"], key=int)
    print("| policy | " + " | ".join(f"gap {g}" for g in gaps)
          + " | all | retried | fine-layer runs / moved-source runs |")
    print("|---" * (len(gaps) + 4) + "|")
    for row in rows:
        cells = [f"{row['by_gap'][g][1]}/{row['by_gap'][g][0]}" for g in gaps]
        print(f"| {row['policy']} | " + " | ".join(cells)
              + f" | {row['registered']}/{row['pairs']} | {row['retried']} | "
              f"{row['fine_layer_runs']} / {row['moved_source_runs']} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
