"""Layer 1 point-to-plane: its robust scales per matcher run, on validation pairs and the real pair.

    python -m research.plane_sweep ROOT [--every 10] [--plane-m 0.3] \
        [--schedules 1,1,1 4,2,1 ...] [--sweep-priors 0.05,0.05,1,10,10,10 ...] \
        [--point-weights 0.01 0.001 ...] [--layer1-keypoints 2048] [--real-pair] [--json]

For pairs ``(i, i + 10)`` forward of every sequence under ROOT, every ``--every``-th source
frame (``fine_layer_floor.gap10_pairs``: the training pipeline's network input), it registers
each pair with the network alone and no retries, once with layer 1 point-to-point
(``plane_m = 0``) and once per schedule: layer 1's matcher run once per entry, each solve
point-to-plane at ``--plane-m`` times that entry (``SolverSettings.plane_pass_scales``), the scans
taken as rigid; then once per ``--sweep-priors`` entry with the shipped schedule and each
scan's motion during its revolution solved too (``solve_revolution``), pulled toward none by that
prior (``SolverSettings.sweep_prior``: rad about x, y, z, m along x, y, z); then once per
``--point-weights`` entry with the shipped schedule and prior, that share of the
point-to-point residual in the solve (``SolverSettings.plane_point_weight``). Each scan's pyramid
is computed once and serves every solve. It reports the registered pairs and the RTE (m) / RRE
(deg) means, medians and worst on them, also apart for the drives recorded with and without
motion distortion and by the sensor's beam count where their ``drive.json`` says (the
recipe's splits); and per
solve how many drives have a mean RTE of at most 0.15 m and a mean RRE of at most 0.3 deg
(the issue's per-drive targets). ``--real-pair`` adds the real-pair sweep
(as ``training.card.real_pair_sweep``, 72 tries) per solve. Each solve is a
``solvers.CandidateSolve`` with a variant of the shipped ``solvers.SolverSettings``, given
to the network as its ``solve`` (``solve`` here). Layer 1 has
``--layer1-keypoints`` keypoints (``network.HRegNet``'s ``layer1_keypoints``: the shipped
count; 1024, the paper's) in every solve. Exact float32. Prints a Markdown
table (``--json``: the figures only, on stdout).
"""
from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from hregnet_core.config import NetworkAlone, shared_folder
from hregnet_core.metrics import registered, rte_rre
from hregnet_core.progress import progress
from hregnet_core.registrar import Registrar, to_matrix
from hregnet_core.solvers import SHIPPED, CandidateSolve
from hregnet_core.training.data import network_input
from research.fine_layer_floor import gap10_pairs

POINT = "point"  # the schedule name of layer 1 point-to-point
DESKEW = "deskew "  # the name of a solve with the revolutions' motions: this and its prior
POINT_SHARE = "point share "  # the name of a deskew solve with this point-to-point share
DRIVE_TARGETS = (0.15, 0.3)  # a drive's mean RTE (m) and RRE (deg) the issue asks for
DISTORTIONS = ("distorted", "compensated")  # how a drive's scans were recorded (drive.json)
SHIPPED_KEYPOINTS = NetworkAlone().layer1_keypoints  # layer 1's, for the plane solve


def schedule(text: str) -> tuple[float, ...]:
    """``"4,2,1"`` -> ``(4.0, 2.0, 1.0)``."""
    return tuple(float(x) for x in text.split(","))


def sweep_prior(text: str) -> tuple[float, ...]:
    """``"0.05,0.05,1,10,10,10"`` -> the six prior scales (all above 0)."""
    prior = schedule(text)
    if len(prior) != 6 or min(prior) <= 0:
        raise argparse.ArgumentTypeError(f"a sweep prior is six scales above 0, got '{text}'")
    return prior


def summary(errors: list) -> dict:
    """Registered count and RTE / RRE statistics of the registered pairs ``[n, 2]``."""
    e = np.asarray(errors, float).reshape(-1, 2)
    ok = registered(e[:, 0], e[:, 1])
    if not ok.any():
        return {"pairs": len(e), "registered": 0}
    rte, rre = e[ok, 0], e[ok, 1]
    return {"pairs": len(e), "registered": int(ok.sum()), "rte_mean_m": float(rte.mean()),
            "rre_mean_deg": float(rre.mean()), "rte_median_m": float(np.median(rte)),
            "rre_median_deg": float(np.median(rre)), "rte_max_m": float(rte.max())}


def solve(scales: tuple[float, ...] | None, plane_m: float,
          prior: tuple[float, ...] | None = None, point_weight: float | None = None,
          base: CandidateSolve = CandidateSolve()) -> CandidateSolve:
    """``base`` with the ``plane_m``, ``solve_revolution`` and settings of one solve:
    ``scales`` as ``plane_pass_scales``, ``prior`` as ``sweep_prior`` and ``point_weight`` as
    ``plane_point_weight`` of the shipped settings (scales None: layer 1 point-to-point,
    ``plane_m`` 0; prior None: rigid scans; point_weight None: the shipped share)."""
    settings = replace(SHIPPED, plane_pass_scales=scales or SHIPPED.plane_pass_scales,
                       sweep_prior=prior or SHIPPED.sweep_prior,
                       plane_point_weight=SHIPPED.plane_point_weight if point_weight is None
                       else point_weight)
    return replace(base, plane_m=0.0 if scales is None else plane_m,
                   solve_revolution=prior is not None, settings=settings)


def randomisation_of(root: str, sequence: str) -> dict:
    """The randomisation the sequence's ``drive.json`` records (the recipe's randomised
    drives), else {}."""
    path = Path(root) / "sequences" / sequence / "drive.json"
    return json.loads(path.read_text()).get("randomisation", {}) if path.is_file() else {}


def distortion(drive: dict) -> str:
    """"distorted" or "compensated" as a drive's randomisation records its scans, else ""."""
    if "motion_distortion" not in drive:
        return ""
    return DISTORTIONS[0] if drive["motion_distortion"] else DISTORTIONS[1]


def distortion_cell(by_distortion: dict) -> str:
    """The table's "distorted / compensated" cell: each kind's RTE and RRE means, in the
    header's order ("-" where no drive says how it was recorded)."""
    return " / ".join(f"{k.get('rte_mean_m', 0):.3f}, {k.get('rre_mean_deg', 0):.3f}"
                      for k in (by_distortion.get(kind) for kind in DISTORTIONS)
                      if k is not None) or "-"


def beams_cell(by_beams: dict) -> str:
    """The table's "by beams" cell: each beam count's RRE mean, fewest beams first ("-" where
    no drive says its beam count)."""
    return " / ".join(f"{count}: {k.get('rre_mean_deg', 0):.3f}"
                      for count, k in by_beams.items()) or "-"


def grouped(errors: list, sequences: list, group_of: dict, groups) -> dict:
    """{str(group): ``summary`` of the errors of the sequences in it} for each of ``groups``
    (``group_of``: sequence -> its group)."""
    return {str(group): summary([x for x, seq in zip(errors, sequences)
                                 if group_of[seq] == group]) for group in groups}


def drives_on_target(errors: list, sequences: list) -> dict:
    """How many drives' registered pairs have a mean RTE and a mean RRE within
    ``DRIVE_TARGETS``, of how many."""
    e = np.asarray(errors, float).reshape(-1, 2)
    ok = registered(e[:, 0], e[:, 1])
    names = np.asarray(sequences)
    rte = rre = 0
    drives = sorted(set(sequences))
    for name in drives:
        mine = ok & (names == name)
        rte += bool(mine.any() and e[mine, 0].mean() <= DRIVE_TARGETS[0])
        rre += bool(mine.any() and e[mine, 1].mean() <= DRIVE_TARGETS[1])
    return {"drives": len(drives), "rte_on_target": rte, "rre_on_target": rre}


@torch.inference_mode()
def measure(root: str, every: int, plane_m: float, solves: dict, show: bool = True,
            layer1_keypoints: int = SHIPPED_KEYPOINTS) -> dict:
    """{solve name: ``summary``, with ``by_distortion``, ``by_beams`` and
    ``drives_on_target``} over the pairs of the module docstring; ``solves``: name ->
    (multiples of ``plane_m`` or None for layer 1 point-to-point, the sweep prior or None
    for rigid scans, the point-to-point share or None for the shipped one)."""
    pairs = gap10_pairs(root, every)
    registrar = Registrar(refinement="none", precision="float32", retry_below_overlap=0.0,
                          network_alone=NetworkAlone(plane_m=plane_m,
                                                     layer1_keypoints=layer1_keypoints))
    model = registrar.model
    shipped = model.solve
    errors: dict[str, list] = {name: [] for name in solves}
    drives = {seq: randomisation_of(root, seq) for seq in {pair.sequence for pair in pairs}}
    kinds = {seq: distortion(drive) for seq, drive in drives.items()}
    beams = {seq: drive.get("beams") for seq, drive in drives.items()}
    for pair in progress(pairs, desc="pairs", unit="pair", enabled=show):
        source, target = (registrar.extract(network_input(root, pair.sequence, frame, 0.0,
                                                          registrar.num_points,
                                                          registrar.voxel_size),
                                            preprocess=False)
                          for frame in (pair.source, pair.target))
        for name, (scales, prior, point_weight) in solves.items():
            # the pyramids already hold the normals
            model.solve = solve(scales, plane_m, prior, point_weight, shipped)
            out = model.match(source.pyramid, target.pyramid)
            pose = to_matrix(out["rotation_1"], out["translation_1"])
            errors[name].append([float(x) for x in rte_rre(pose, pair.transform)])
    sequences = [pair.sequence for pair in pairs]
    report = {}
    for name, e in errors.items():
        report[name] = summary(e)
        report[name]["by_distortion"] = grouped(
            e, sequences, kinds, [kind for kind in DISTORTIONS if kind in kinds.values()])
        report[name]["by_beams"] = grouped(
            e, sequences, beams, sorted({b for b in beams.values() if b is not None}))
        report[name]["drives_on_target"] = drives_on_target(e, sequences)
    return report


def real_pair(plane_m: float, solves: dict,
              layer1_keypoints: int = SHIPPED_KEYPOINTS) -> dict:
    """{solve name: the real-pair sweep's count and medians}."""
    from hregnet_core.checkpoint import default_weights_path
    from hregnet_core.training import card

    pairs = list(card.moved_pairs(*card.real_pair(shared_folder())))
    out = {}
    for name, (scales, prior, point_weight) in solves.items():
        variant = solve(scales, plane_m, prior, point_weight)

        def make(seed, variant=variant):
            registrar = Registrar(weights=default_weights_path(), seed=seed, refinement="none",
                                  **card.EXACT, network_alone=NetworkAlone(
                                      plane_m=variant.plane_m,
                                      solve_revolution=variant.solve_revolution,
                                      layer1_keypoints=layer1_keypoints))
            registrar.model.solve = replace(registrar.model.solve, settings=variant.settings)
            return registrar

        r = card.sweep(make, pairs, card.SWEEP_SEEDS, desc=name)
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
    parser.add_argument("--sweep-priors", nargs="*", type=sweep_prior, default=[],
                        help="each: the shipped schedule with the revolutions' motions solved, "
                             "pulled toward none at these six scales (rad x y z, m x y z)")
    parser.add_argument("--point-weights", nargs="*", type=float, default=[],
                        help="each: the shipped schedule and prior with this share of the "
                             f"point-to-point residual (shipped: {SHIPPED.plane_point_weight:g})")
    parser.add_argument("--layer1-keypoints", type=int, default=SHIPPED_KEYPOINTS,
                        help="layer 1's keypoints (default %(default)s; 1024: the paper's)")
    parser.add_argument("--real-pair", action="store_true", help="add the real-pair sweep")
    parser.add_argument("--json", action="store_true", help="print only JSON on stdout")
    args = parser.parse_args(argv)
    if args.plane_m <= 0 or any(min(s) <= 0 for s in args.schedules):
        parser.error("--plane-m and every schedule's multiples must be above 0")
    if any(w < 0 for w in args.point_weights):
        parser.error("every --point-weights entry must be at least 0")
    shipped = SHIPPED.plane_pass_scales, SHIPPED.sweep_prior
    solves = {POINT: (None, None, None),
              **{",".join(f"{x:g}" for x in s): (s, None, None) for s in args.schedules},
              **{DESKEW + ",".join(f"{x:g}" for x in p): (shipped[0], p, None)
                 for p in args.sweep_priors},
              **{f"{POINT_SHARE}{w:g}": (*shipped, w) for w in args.point_weights}}
    report = {"layer1_keypoints": args.layer1_keypoints,
              "pairs": measure(args.root, args.every, args.plane_m, solves,
                               layer1_keypoints=args.layer1_keypoints)}
    if args.real_pair:
        report["real_pair"] = real_pair(args.plane_m, solves, args.layer1_keypoints)
    if args.json:
        print(json.dumps(report, indent=1))
        return 0
    print("| layer 1 | registered | RTE mean / median m | RRE mean / median deg | worst RTE m |"
          " distorted / compensated drives, RTE / RRE mean | RRE mean by beams |"
          " drives on target RTE / RRE |"
          + (" real pair (of 72), median m / deg |" if args.real_pair else "")
          + "\n|---|---|---|---|---|---|---|---|" + ("---|" if args.real_pair else ""))
    for name, s in report["pairs"].items():
        label = name if name == POINT or name.startswith((DESKEW, POINT_SHARE)) \
            else f"plane x {name}"
        target = s["drives_on_target"]
        row = (f"| {label} | {s['registered']}/{s['pairs']} | {s.get('rte_mean_m', 0):.3f} / "
               f"{s.get('rte_median_m', 0):.3f} | {s.get('rre_mean_deg', 0):.3f} / "
               f"{s.get('rre_median_deg', 0):.3f} | {s.get('rte_max_m', 0):.2f} | "
               f"{distortion_cell(s['by_distortion'])} | {beams_cell(s['by_beams'])} | "
               f"{target['rte_on_target']} / {target['rre_on_target']} of "
               f"{target['drives']} |")
        if args.real_pair:
            r = report["real_pair"][name]
            row += (f" {r['successful']}, {r['rte_median_m']:.2f} / "
                    f"{r['rre_median_deg']:.2f} |")
        print(row)
    return 0


if __name__ == "__main__":
    sys.exit(main())
