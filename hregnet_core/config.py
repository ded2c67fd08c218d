"""``RegistrarConfig``: every setting of a registration, in one typed place.

The Registrar takes it; the ROS node's parameters and every command's options take their
defaults, help and choices from it (``add_arguments`` / ``from_arguments`` below), the way
KISS-ICP's node declares each parameter with its config struct's value. Importing this
module needs no torch.
"""
from __future__ import annotations

import argparse
import functools
import math
import os
from dataclasses import MISSING, dataclass, field, fields, is_dataclass, replace
from pathlib import Path

from hregnet_core.deskew import DESKEW_MODES, SPINS
from hregnet_core.refinement import REFINEMENTS, GicpSettings

REPOSITORY = Path(__file__).resolve().parents[1]


def shared_folder() -> Path:
    """The project's read-only shared material (KITTI trajectories, the real scan pair, the
    authors' feature weights): ``$HREGNET_SHARED``, else ``shared`` beside the repository."""
    return Path(os.environ.get("HREGNET_SHARED", REPOSITORY.parent / "shared")).resolve()

DEVICES = ("auto", "cpu", "cuda")
PRECISIONS = ("auto", "float32", "bfloat16", "bfloat16_matchers")
PAPER_KEYPOINTS = 1024  # the paper's layer-1 keypoints (``network.LAYERS[1][0]``)
# How the network's poses are solved and retried: inference choices beside the paper's
# network, which every command that registers with the network exposes as options
SOLVES = ("coarse_robust_m", "fine_robust_m", "network_alone")
INFERENCE = (*SOLVES, "retry_below_overlap", "retry_along_m", "retry_turns", "retry_shifts_m",
             "retry_budget_ms")
# How a scan is motion-compensated with the odometry's prior (``hregnet_core.deskew``): the
# options of every command that runs the odometry
DESKEW = ("deskew", "deskew_spin", "deskew_start")


def setting(default, help_: str, choices: tuple | None = None, range_: tuple | None = None):
    """A dataclass field with the one-line help, the choices and the range ``(low, high)``
    (``high`` None: no upper bound; a float must be finite) that its options show."""
    metadata = {"help": help_, "choices": choices, "range": range_}
    if isinstance(default, list):
        return field(default_factory=lambda: list(default), metadata=metadata)
    return field(default=default, metadata=metadata)


@dataclass(frozen=True)
class NetworkAlone:
    """How the network alone (``refinement: none``) solves beyond the paper; with GICP and
    with ``refinement: paper`` the paper's single point-to-point solve runs instead."""

    coarse_hypotheses: int = setting(2000, "with coarse_robust_m, the coarse layer's solve "
                                           "starts from the pose that the most coarse "
                                           "keypoints agree with (within 1.5 m of a "
                                           "candidate) among this many fits of three "
                                           "candidate matches each (half drawn by "
                                           "confidence, half with every keypoint as likely), "
                                           "where more agree with it than with the paper's "
                                           "pose, and keeps that start where the solve's pose "
                                           "has fewer agreeing | 0: from the paper's pose",
                                     range_=(0, 1 << 20))
    plane_m: float = setting(0.3, "layer 1's pose solved point-to-plane from its candidates "
                                  "and the target's surface normals, with robust weights at "
                                  "this distance from the plane, m (its matcher run three "
                                  "times, at 4, 2 and 1 times this scale) | 0: point-to-point, "
                                  "as layer 2", range_=(0.0, None))
    solve_revolution: bool = setting(True, "with layer 1 point-to-plane, take each scan as a "
                                           "moving spinning LiDAR records it (KITTI's; a "
                                           "revolution from behind, clockwise, its pose "
                                           "facing forward) and solve each scan's motion "
                                           "during its revolution with the pose, from the "
                                           "two scans alone | false: the scans taken as "
                                           "rigid there")
    layer1_keypoints: int = setting(2048, "with layer 1 point-to-plane, the layer-1 keypoints "
                                          "that it matches: the paper's 1024 (which layers 2 "
                                          "and 3 read) and more, sampled on from them (1024: "
                                          "the paper's only; at most num_points)",
                                    range_=(PAPER_KEYPOINTS, 1 << 20))


# The group's values that give the paper's solve: no consensus start, layer 1 point-to-point
# from the paper's keypoints
PAPER_SOLVE = NetworkAlone(coarse_hypotheses=0, plane_m=0.0, solve_revolution=False,
                           layer1_keypoints=PAPER_KEYPOINTS)


@dataclass(frozen=True)
class RegistrarConfig:
    """What a Registrar runs with: the network input, the device and precision, the
    samplers and the refinement. Defaults are the paper's KITTI settings, refined by GICP.
    Units follow REP 103: metres, radians, seconds (and ms where named)."""

    weights: str = setting("", "checkpoint: an official HRegNet .pth or a project .safetensors; "
                               "empty = the shipped default weights")
    device: str = setting("auto", "auto (CUDA when available, else CPU) | cpu | cuda", DEVICES)
    num_points: int = setting(16384, "points fed to the network per scan, after voxelisation "
                                     "(the paper: 16384; at least its 1024 layer-1 keypoints)",
                              range_=(PAPER_KEYPOINTS, 1 << 20))
    voxel_size: float = setting(0.3, "voxel grid before sampling, m (the paper: 0.3)",
                                range_=(0.0, 100.0))
    min_range: float = setting(0.0, "points closer to the LiDAR are ignored, m",
                               range_=(0.0, None))
    max_range: float = setting(120.0, "points farther from the LiDAR are ignored, m",
                               range_=(0.0, None))
    seed: int = setting(0, "seed of the network input's random sample (a run is repeatable)")
    knn_backend: str = setting("auto", "auto (KD-tree on CPU, matrix on CUDA) | kdtree | torch",
                               ("auto", "kdtree", "torch"))
    fps_backend: str = setting("auto", "auto (compiled exact FPS on CPU) | torch | bucket",
                               ("auto", "torch", "numba", "bucket"))
    fuse: bool = setting(True, "fold BatchNorm into the convolutions (same function, faster)")
    precision: str = setting("auto", "the network's MLPs: auto (bfloat16 where the hardware "
                                     "runs it natively, else float32) | float32 (exact) | "
                                     "bfloat16 (the feature extractor's and the matchers') | "
                                     "bfloat16_matchers (the matchers' only)", PRECISIONS)
    coarse_robust_m: float = setting(6.0, "the coarse layer's pose solved again from every "
                                          "keypoint's candidates with robust (Geman-McClure) "
                                          "weights at this residual scale, m | 0: one "
                                          "weighted SVD of the virtual points (the paper)",
                                     range_=(0.0, None))
    fine_robust_m: float = setting(16.0, "the same for each fine layer's pose, at this scale, "
                                        "m | 0: the paper's weighted SVD", range_=(0.0, None))
    retry_below_overlap: float = setting(0.6, "while the network's pose lands fewer than "
                                              "this share of the source's points within 1 m "
                                              "of a target point, the network runs again "
                                              "from the source turned, then shifted (the "
                                              "retry turns and shifts), and the pose that "
                                              "lands the most is kept | 0: never retry",
                                         range_=(0.0, 1.0))
    retry_along_m: list[float] = setting([8.0], "first the fine layers alone, from the coarse "
                                             "layer's pose moved by each of these distances "
                                             "along its own horizontal travel, m (no features "
                                             "computed again: cheap)")
    retry_turns: list[float] = setting([math.radians(20.0), math.radians(-20.0)],
                                       "then the turns of the source about z that a retry "
                                       "tries, in order, rad")
    retry_shifts_m: list[float] = setting([-8.0, 8.0], "then the shifts of the source along "
                                                       "x that it tries, m")
    retry_budget_ms: float = setting(0.0, "the time a registration may spend on retries, "
                                          "ms: a retry starts only while the time spent "
                                          "retrying plus the longest retry so far fits in it "
                                          "| 0: one scan period where the scans' stamps give "
                                          "it (the node, hregnet bench), else no limit",
                                     range_=(0.0, None))
    threads: int = setting(0, "threads of every pool (PyTorch's, small_gicp's, numba's) | 0: "
                              "the cores this process may run on", range_=(0, 1024))
    online_detector_neighbours: float = setting(
        0.5, "the share of the paper's neighbours (64, 32, 16 a keypoint) that the keypoint "
             "detectors group in the online schedule's network process, whose pose GICP "
             "refines: 0.5 costs 20-29 % less on a CPU with the same refined accuracy "
             "(docs/experiments) | 1: the paper's", range_=(0.01, 1.0))
    refinement: str = setting("gicp", "gicp: GICP from the network's pose and any prior, the "
                                      "best fit kept | none: the network alone, with the "
                                      "robust solves, the retries and the network_alone "
                                      "settings | paper: the network alone as the paper "
                                      "solves it (one weighted SVD a layer, layer 1 "
                                      "point-to-point from 1024 keypoints, no retries), "
                                      "whatever those settings say: one choice, since a run "
                                      "takes one path and the paper's replaces them all",
                              REFINEMENTS)
    network_alone: NetworkAlone = field(
        default_factory=NetworkAlone,
        metadata={"help": "the network alone's solves beyond the paper, used only with "
                          "refinement none", "choices": None, "range": None})
    deskew: str = setting("auto", "each scan's points moved to where the sensor saw them at "
                                  "its stamp, at the odometry's constant velocity, before "
                                  "preprocessing: auto (from the cloud's per-point time "
                                  "field where it has one, else not) | time (from that "
                                  "field; a scan without one is refused) | azimuth (from "
                                  "each point's azimuth, one revolution a scan period, the "
                                  "stamp mid-revolution) | off", DESKEW_MODES)
    deskew_spin: str = setting("clockwise", "with deskew azimuth, the LiDAR's turn seen from "
                                            "above", SPINS)
    deskew_start: float = setting(math.pi, "with deskew azimuth, the azimuth where a "
                                           "revolution starts, rad (x forward, y left; "
                                           "KITTI's HDL-64E: pi, behind)")
    gicp: GicpSettings = field(default_factory=GicpSettings,
                               metadata={"help": "", "choices": None, "cli": False})

    def validate(self) -> None:
        """Raise ValueError (one line) naming the first impossible setting: a value outside
        its field's choices or range, a float that is not finite, or the ranges crossed."""
        for name, f, _ in _options(type(self)):
            check_setting(name, f, value_of(self, name))
        if not self.min_range < self.max_range:
            raise ValueError(f"need min_range < max_range, got {self.min_range}, "
                             f"{self.max_range}")

    def running(self) -> RegistrarConfig:
        """The configuration with the values that run: with ``paper`` the paper's solves
        and no retries; with GICP the paper's solves beyond the robust ones (GICP starts
        from the point-to-point pose, and the odometry's priors repair a coarse miss);
        with ``none`` the network_alone settings that act (the consensus start only with
        coarse_robust_m, the layer-1 keypoints only with plane_m, at most num_points)."""
        if self.refinement == "paper":
            return replace(self, coarse_robust_m=0.0, fine_robust_m=0.0,
                           retry_below_overlap=0.0, network_alone=PAPER_SOLVE)
        if self.refinement != "none":
            return replace(self, network_alone=PAPER_SOLVE)
        alone = self.network_alone
        plane = alone.plane_m > 0
        return replace(self, network_alone=replace(
            alone, coarse_hypotheses=alone.coarse_hypotheses if self.coarse_robust_m > 0 else 0,
            solve_revolution=alone.solve_revolution and plane,
            layer1_keypoints=min(alone.layer1_keypoints, self.num_points) if plane
            else PAPER_KEYPOINTS))


def check_setting(name: str, f, value) -> None:
    """Raise ValueError (one line) where ``value`` of the setting ``name`` (field ``f``) is
    not one of its choices, outside its range, or a float that is not finite."""
    choices = f.metadata.get("choices")
    if choices and value not in choices:
        raise ValueError(f"{name} must be one of {', '.join(choices)}, got '{value}'")
    numbers = value if isinstance(value, list) else [value]
    if any(isinstance(v, float) and not math.isfinite(v) for v in numbers):
        raise ValueError(f"{name} must be finite, got {value}")
    low, high = f.metadata.get("range") or (None, None)
    if low is not None and not all(low <= v and (high is None or v <= high) for v in numbers):
        raise ValueError(f"{name} must lie in [{low}, {'inf' if high is None else high}], "
                         f"got {value}")


def add_arguments(parser: argparse.ArgumentParser, cls, names: list[str] | None = None,
                  positional: tuple[str, ...] = (), required: tuple[str, ...] = ()) -> None:
    """Declare options ``--field-name`` for the fields ``names`` (default: all) of the
    dataclass ``cls``, with its defaults, help and choices.

    A bool field that defaults to False becomes a flag; one that defaults to True gets a
    ``--no-field-name`` flag. List fields take several values. A field that is a group
    (a nested dataclass, e.g. ``network_alone``) gives an option ``--group-member`` for each
    member. ``positional`` fields become positional arguments; ``required`` ones required
    options.
    """
    chosen = [(name, f, default) for name, f, default in _options(cls)
              if names is None or name.split(".")[0] in names]
    for name, f, default in chosen:
        meta = f.metadata
        help_ = meta.get("help", "")
        kwargs: dict = {"help": help_}
        if name in positional:
            parser.add_argument(name, help=help_,
                                **({"nargs": "+"} if isinstance(default, list) else {}))
            continue
        flag = meta.get("flag") or "--" + name.replace("_", "-").replace(".", "-")
        if isinstance(default, bool):
            if default:
                parser.add_argument("--no-" + flag[2:], dest=name, action="store_false",
                                    help=f"do not: {help_}")
            else:
                parser.add_argument(flag, dest=name, action="store_true", help=help_)
            continue
        kind = _scalar_type(f, default)
        if isinstance(default, list):
            kwargs.update(nargs="*", type=kind)
        elif kind is not None:
            kwargs["type"] = kind
        if meta.get("choices"):
            kwargs["choices"] = meta["choices"]
        if name in required:
            kwargs["required"] = True
        else:
            kwargs["default"] = default
            if default not in (None, "", []):
                kwargs["help"] = f"{help_} (default {default})" if help_ else f"default {default}"
        parser.add_argument(flag, dest=name, **kwargs)


def from_arguments(cls, args: argparse.Namespace, prefix: str = ""):
    """The ``cls`` that the parsed options describe: every field present on ``args`` is
    taken from it (a group's members as ``group.member``), the others keep their defaults."""
    values = {}
    for f in fields(cls):
        default = _default(f)
        if is_dataclass(default) and f.metadata.get("cli", True):
            group = f"{prefix}{f.name}."
            if any(key.startswith(group) for key in vars(args)):
                values[f.name] = from_arguments(type(default), args, group)
        elif hasattr(args, prefix + f.name):
            values[f.name] = getattr(args, prefix + f.name)
    return cls(**values)


def value_of(config, name: str):
    """The setting ``name`` of a config dataclass, a group's member as ``group.member``."""
    return functools.reduce(getattr, name.split("."), config)


def _options(cls, prefix: str = ""):
    """``(name, field, default)`` of every field of the dataclass ``cls`` that has options:
    a group's members as ``group.member``."""
    for f in fields(cls):
        default = _default(f)
        if not f.metadata.get("cli", True):
            continue
        if is_dataclass(default):
            yield from _options(type(default), f"{prefix}{f.name}.")
        else:
            yield prefix + f.name, f, default


def _default(f):
    if f.default is not MISSING:
        return f.default
    if f.default_factory is not MISSING:
        return f.default_factory()
    return None


def _scalar_type(f, default):
    """The argparse type of a field: from its default, else from its annotation."""
    sample = default[0] if isinstance(default, list) and default else default
    if isinstance(sample, bool):
        return None
    if isinstance(sample, (int, float, str)):
        return type(sample)
    annotation = str(f.type)
    for name, kind in (("int", int), ("float", float), ("str", str)):
        if annotation.startswith(name) or f"[{name}]" in annotation:
            return kind
    return str
