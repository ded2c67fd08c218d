"""``RegistrarConfig``: every setting of a registration, in one typed place.

The Registrar takes it; the ROS node's parameters and every command's options take their
defaults, help and choices from it (``add_arguments`` / ``from_arguments`` below), the way
KISS-ICP's node declares each parameter with its config struct's value. Importing this
module needs no torch.
"""
from __future__ import annotations

import argparse
import math
import os
from dataclasses import MISSING, dataclass, field, fields
from pathlib import Path

from hregnet_core.deskew import DESKEW_MODES, SPINS
from hregnet_core.refinement import REFINEMENTS, GicpSettings

REPOSITORY = Path(__file__).resolve().parents[1]


def shared_folder() -> Path:
    """The project's read-only shared material (KITTI trajectories, the real scan pair, the
    authors' feature weights): ``$HREGNET_SHARED``, else ``shared`` beside the repository."""
    return Path(os.environ.get("HREGNET_SHARED", REPOSITORY.parent / "shared")).resolve()

DEVICES = ("auto", "cpu", "cuda")
# How the network's poses are solved and retried: inference choices beside the paper's
# network, which every command that registers with the network exposes as options
SOLVES = ("coarse_robust_m", "fine_robust_m", "coarse_hypotheses", "plane_m",
          "solve_revolution", "layer1_keypoints")
INFERENCE = (*SOLVES, "retry_below_overlap", "retry_along_m", "retry_turns_deg",
             "retry_shifts_m", "retry_budget_ms")
PRECISIONS = ("auto", "float32", "bfloat16")
# How a scan is motion-compensated with the odometry's prior (``hregnet_core.deskew``): the
# options of every command that runs the odometry
DESKEW = ("deskew", "deskew_spin", "deskew_start_deg")


def setting(default, help_: str, choices: tuple | None = None):
    """A dataclass field with the one-line help and the choices its options show."""
    metadata = {"help": help_, "choices": choices}
    if isinstance(default, list):
        return field(default_factory=lambda: list(default), metadata=metadata)
    return field(default=default, metadata=metadata)


@dataclass(frozen=True)
class RegistrarConfig:
    """What a Registrar runs with: the network input, the device and precision, the
    samplers and the refinement. Defaults are the paper's KITTI settings, refined by GICP."""

    weights: str = setting("", "checkpoint: an official HRegNet .pth or a project .safetensors; "
                               "empty = the shipped default weights")
    device: str = setting("auto", "auto (CUDA when available, else CPU) | cpu | cuda", DEVICES)
    num_points: int = setting(16384, "points fed to the network per scan, after voxelisation "
                                     "(the paper: 16384)")
    voxel_size: float = setting(0.3, "voxel grid before sampling, m (the paper: 0.3)")
    min_range: float = setting(0.0, "points closer to the LiDAR are ignored, m")
    max_range: float = setting(120.0, "points farther from the LiDAR are ignored, m")
    seed: int = setting(0, "seed of the network input's random sample (a run is repeatable)")
    knn_backend: str = setting("auto", "auto (KD-tree on CPU, matrix on CUDA) | kdtree | torch",
                               ("auto", "kdtree", "torch"))
    fps_backend: str = setting("auto", "auto (compiled exact FPS on CPU) | torch | bucket",
                               ("auto", "torch", "numba", "bucket"))
    fuse: bool = setting(True, "fold BatchNorm into the convolutions (same function, faster)")
    matcher_precision: str = setting("auto", "the matchers' MLPs: auto (bfloat16 where the "
                                             "hardware runs it natively) | float32 (exact) | "
                                             "bfloat16", PRECISIONS)
    feature_precision: str = setting("auto", "the feature extractor's MLPs, the same choices",
                                     PRECISIONS)
    coarse_robust_m: float = setting(6.0, "the coarse layer's pose solved again from every "
                                          "keypoint's candidates with robust (Geman-McClure) "
                                          "weights at this residual scale, m | 0: one "
                                          "weighted SVD of the virtual points (the paper)")
    fine_robust_m: float = setting(16.0, "the same for each fine layer's pose, at this scale, "
                                        "m | 0: the paper's weighted SVD")
    coarse_hypotheses: int = setting(2000, "with refinement none and coarse_robust_m, the "
                                           "coarse layer's solve starts from the pose that "
                                           "the most coarse keypoints agree with (within "
                                           "1.5 m of a candidate) among this many fits of "
                                           "three candidate matches each (half drawn by "
                                           "confidence, half with every keypoint as likely), "
                                           "where more agree with it than with the paper's "
                                           "pose, and keeps that start where the solve's pose "
                                           "has fewer agreeing; with GICP, and at 0, from the "
                                           "paper's pose")
    plane_m: float = setting(0.3, "with refinement none, layer 1's pose solved "
                                  "point-to-plane from its candidates and the target's "
                                  "surface normals, with robust weights at this distance "
                                  "from the plane, m (its matcher run three times, at 4, 2 "
                                  "and 1 times this scale); with GICP, and at 0, "
                                  "point-to-point, as layer 2")
    solve_revolution: bool = setting(True, "with refinement none and layer 1 point-to-plane, "
                                           "take each scan as a moving spinning LiDAR "
                                           "records it (KITTI's; a revolution from behind, "
                                           "clockwise, its pose facing forward) and solve "
                                           "each scan's motion during its revolution with "
                                           "the pose, from the two scans alone | false: the "
                                           "scans taken as rigid there")
    layer1_keypoints: int = setting(2048, "with layer 1 point-to-plane, the layer-1 keypoints "
                                          "that it matches: the paper's 1024 (which layers 2 "
                                          "and 3 read) and more, sampled on from them "
                                          "(1024: the paper's only; at most num_points)")
    retry_below_overlap: float = setting(0.6, "while the network's pose lands fewer than "
                                              "this share of the source's points within 1 m "
                                              "of a target point, the network runs again "
                                              "from the source turned, then shifted (the "
                                              "retry turns and shifts), and the pose that "
                                              "lands the most is kept | 0: never retry")
    retry_along_m: list[float] = setting([8.0], "first the fine layers alone, from the coarse "
                                             "layer's pose moved by each of these distances "
                                             "along its own horizontal travel, m (no features "
                                             "computed again: cheap)")
    retry_turns_deg: list[float] = setting([20.0, -20.0], "then the turns of the source "
                                                          "about z that a retry tries, in "
                                                          "order, deg")
    retry_shifts_m: list[float] = setting([-8.0, 8.0], "then the shifts of the source along "
                                                       "x that it tries, m")
    retry_budget_ms: float = setting(0.0, "the time a registration may spend on retries, "
                                          "ms: a retry starts only while the time spent "
                                          "retrying plus the longest retry so far fits in it "
                                          "| 0: no limit")
    threads: int = setting(0, "threads of every pool (PyTorch's, small_gicp's, numba's) | 0: "
                              "the cores this process may run on")
    online_detector_neighbours: float = setting(
        0.5, "the share of the paper's neighbours (64, 32, 16 a keypoint) that the keypoint "
             "detectors group in the online schedule's network process, whose pose GICP "
             "refines: 0.5 costs 20-29 % less on a CPU with the same refined accuracy "
             "(docs/experiments) | 1: the paper's")
    refinement: str = setting("gicp", "gicp: GICP from the network's pose and any prior, the "
                                      "best fit kept | none: the network alone (the paper)",
                              REFINEMENTS)
    deskew: str = setting("auto", "each scan's points moved to where the sensor saw them at "
                                  "its stamp, at the odometry's constant velocity, before "
                                  "preprocessing: auto (from the cloud's per-point time "
                                  "field where it has one, else not) | time (from that "
                                  "field; a scan without one is refused) | azimuth (from "
                                  "each point's azimuth, one revolution a scan period, the "
                                  "stamp mid-revolution) | off", DESKEW_MODES)
    deskew_spin: str = setting("clockwise", "with deskew azimuth, the LiDAR's turn seen from "
                                            "above", SPINS)
    deskew_start_deg: float = setting(180.0, "with deskew azimuth, the azimuth where a "
                                             "revolution starts, deg (x forward, y left; "
                                             "KITTI's HDL-64E: 180, behind)")
    gicp: GicpSettings = field(default_factory=GicpSettings,
                               metadata={"help": "", "choices": None, "cli": False})

    def validate(self) -> None:
        """Raise ValueError (one line) naming the first impossible setting."""
        for f in fields(self):
            choices = f.metadata.get("choices")
            if choices and getattr(self, f.name) not in choices:
                raise ValueError(f"{f.name} must be one of {', '.join(choices)}, "
                                 f"got '{getattr(self, f.name)}'")
        if not 0 <= self.min_range < self.max_range:
            raise ValueError(f"need 0 <= min_range < max_range, got {self.min_range}, "
                             f"{self.max_range}")
        for name in ("coarse_robust_m", "fine_robust_m", "plane_m"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must not be negative, got {getattr(self, name)}")
        if self.coarse_hypotheses < 0:
            raise ValueError(f"coarse_hypotheses must not be negative, got "
                             f"{self.coarse_hypotheses}")
        if not (math.isfinite(self.retry_budget_ms) and self.retry_budget_ms >= 0):
            raise ValueError(f"retry_budget_ms must be finite and not negative, got "
                             f"{self.retry_budget_ms}")
        if not 0 <= self.retry_below_overlap <= 1:
            raise ValueError(f"retry_below_overlap must lie in [0, 1], got "
                             f"{self.retry_below_overlap}")
        if self.threads < 0:
            raise ValueError(f"threads must not be negative, got {self.threads}")
        if not 0 < self.online_detector_neighbours <= 1:
            raise ValueError(f"online_detector_neighbours must lie in (0, 1], got "
                             f"{self.online_detector_neighbours}")
        if self.voxel_size < 0:
            raise ValueError(f"voxel_size must not be negative, got {self.voxel_size}")
        if not math.isfinite(self.deskew_start_deg):
            raise ValueError(f"deskew_start_deg must be finite, got {self.deskew_start_deg}")


def add_arguments(parser: argparse.ArgumentParser, cls, names: list[str] | None = None,
                  positional: tuple[str, ...] = (), required: tuple[str, ...] = ()) -> None:
    """Declare options ``--field-name`` for the fields ``names`` (default: all) of the
    dataclass ``cls``, with its defaults, help and choices.

    A bool field that defaults to False becomes a flag; one that defaults to True gets a
    ``--no-field-name`` flag. List fields take several values. ``positional`` fields become
    positional arguments; ``required`` ones required options.
    """
    chosen = [f for f in fields(cls) if f.metadata.get("cli", True)
              and (names is None or f.name in names)]
    for f in chosen:
        default = _default(f)
        meta = f.metadata
        help_ = meta.get("help", "")
        kwargs: dict = {"help": help_}
        if f.name in positional:
            parser.add_argument(f.name, help=help_,
                                **({"nargs": "+"} if isinstance(default, list) else {}))
            continue
        flag = meta.get("flag") or "--" + f.name.replace("_", "-")
        if isinstance(default, bool):
            if default:
                parser.add_argument("--no-" + flag[2:], dest=f.name, action="store_false",
                                    help=f"do not: {help_}")
            else:
                parser.add_argument(flag, dest=f.name, action="store_true", help=help_)
            continue
        kind = _scalar_type(f, default)
        if isinstance(default, list):
            kwargs.update(nargs="*", type=kind)
        elif kind is not None:
            kwargs["type"] = kind
        if meta.get("choices"):
            kwargs["choices"] = meta["choices"]
        if f.name in required:
            kwargs["required"] = True
        else:
            kwargs["default"] = default
            if default not in (None, "", []):
                kwargs["help"] = f"{help_} (default {default})" if help_ else f"default {default}"
        parser.add_argument(flag, dest=f.name, **kwargs)


def from_arguments(cls, args: argparse.Namespace):
    """The ``cls`` that the parsed options describe: every field present on ``args`` is
    taken from it, the others keep their defaults."""
    return cls(**{f.name: getattr(args, f.name) for f in fields(cls) if hasattr(args, f.name)})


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
