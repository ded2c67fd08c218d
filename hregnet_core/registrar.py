"""``Registrar``: preprocess a scan, compute its feature pyramid once, register pairs.

    reg = Registrar()                          # the shipped default weights, GICP-refined
    target = reg.extract(scan_k_minus_10)      # ScanFeatures, reusable as a later target
    result = reg.register(scan_k, target)      # result.transform maps scan_k into target

The data path of ``register``: deskew (each point moved to the scan's stamp by the motion
prior, where the odometry gives one: ``hregnet_core.deskew``) -> preprocess -> features
(cached per scan) -> coarse match -> fine match x2 (the network, HRegNet) -> GICP from the
network's pose and from any motion prior given (``refinement="gicp"``) -> the candidate with
the most inliers.
``refinement="none"`` is the network alone, with this project's solves beyond the paper;
``refinement="paper"`` the network alone as the paper solves it.

Where the network's pose puts fewer than ``retry_below_overlap`` of the source's points
within ``OVERLAP_M`` of a target point (``Registration.overlap``; a pose that misses lands
few), the fine layers run again from the coarse pose moved further along its travel
(``retry_along_m``: a coarse layer that falls short on a featureless road), then the network
from the source turned and shifted (``retry_turns``, then ``retry_shifts_m``), until one
lands enough or ``retry_budget_ms`` is spent; the pose that lands the most is kept. A moved
source is a different input to the network, whose misses depend on it.
"""
from __future__ import annotations

import contextlib
import itertools
import math
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree

from hregnet_core.checkpoint import default_weights_path, load_weights
from hregnet_core.config import RegistrarConfig
from hregnet_core.degeneracy import Observability, observability
from hregnet_core.deskew import Deskew, RevolutionMotion
from hregnet_core.metrics import rte_rre
from hregnet_core.network import LAYERS, HRegNet, PaperSolve, fold_batchnorm
from hregnet_core.preprocess import clean_and_crop, preprocess_scan, sample_voxels, voxel_downsample
from hregnet_core.refinement import Refined, RefineInput, best_start, prepare, refine, voxel_for
from hregnet_core.runtime import keep_freed_memory, native_bf16, resolve_device
from hregnet_core.solvers import CandidateSolve
from hregnet_core.threads import configure_threads
from hregnet_core.transforms import z_rotation

PRECISIONS = {"float32": None, "bfloat16": torch.bfloat16}  # name -> the MLPs' dtype
GICP_FROM_NETWORK_GRID = 1.5  # GICP's voxel / the network's from which GICP starts from its grid
OVERLAP_M = 1.0  # a source point lands on the target when a target point lies this close, m
OVERLAP_STRIDE = 4  # the overlap is measured on every 4th source point (a 2 ms KD-tree query)


@dataclass
class ScanFeatures:
    """One scan's feature pyramid (tensors ``[1, ...]`` on the registrar's device)."""

    pyramid: dict[str, torch.Tensor] | None  # None: not computed yet (``extract_front``)
    num_points: int
    extract_ms: float
    observability: Observability | None = None  # of the network input; None: not measured
    refine_input: RefineInput | None = None  # GICP's input; None without refinement
    points: np.ndarray | None = None  # the network input [num_points, 3] float32
    tree: cKDTree | None = None  # a KD-tree of ``points``, built where first needed


@dataclass
class Registration:
    """Result of registering a source scan into a target scan's frame."""

    transform: np.ndarray  # [4, 4] float64, x_target = T x_source (refined when refining)
    layers: list[np.ndarray]  # the network's coarse (layer 3), fine layer 2, fine layer 1
    confidence: float  # the network's mean final-layer matching confidence in [0, 1]
    timings_ms: dict[str, float] = field(default_factory=dict)
    fitness: float | None = None  # GICP inlier share of the winner; None without refinement
    information: np.ndarray | None = None  # [6, 6] GICP information (hregnet_core.refinement)
    candidate: str = "network"  # which initial guess won: "network" or a key of ``guesses``
    overlap: float | None = None  # share of the source's points that the network's pose
    # lands within OVERLAP_M of a target point; None where not measured (retries off)
    source_move: str = ""  # the move of the source whose network pose was kept, e.g.
    # "turn 20 deg" or "shift -8 m"; "": the source as given
    retries: int = 0  # how many moved sources the network ran on (retry_below_overlap)

    @property
    def network_transform(self) -> np.ndarray:
        """The network's own answer [4, 4], before any refinement."""
        return self.layers[-1]


def to_matrix(rot: torch.Tensor, trans: torch.Tensor) -> np.ndarray:
    """The first pose of a batch, ``rot [B, 3, 3]``, ``trans [B, 3]`` -> ``[4, 4]`` float64."""
    mat = np.eye(4)
    mat[:3, :3] = rot[0].double().cpu().numpy()
    mat[:3, 3] = trans[0].double().cpu().numpy()
    return mat


class Registrar:
    """HRegNet registration of LiDAR scans, with per-scan feature caching.

    ``Registrar(config, **overrides)``: a :class:`RegistrarConfig` (default: the paper's
    settings, refined by GICP) with any of its fields replaced, e.g.
    ``Registrar(device="cpu", refinement="none")``. Raises ValueError for an impossible
    setting and HRegNetError for unusable weights or device.
    """

    def __init__(self, config: RegistrarConfig | None = None, **overrides):
        if overrides.get("weights") is None:
            overrides.pop("weights", None)
        given = replace(config or RegistrarConfig(), **{
            k: str(v) if k == "weights" else v for k, v in overrides.items()})
        given.validate()
        # the values that run (``RegistrarConfig.running``): what it reports
        self.config = config = given.running()
        self.device = resolve_device(config.device)
        if self.device.type == "cpu":
            keep_freed_memory()
        self.num_points, self.seed = config.num_points, config.seed
        self.voxel_size = config.voxel_size
        self.min_range, self.max_range = config.min_range, config.max_range
        self.threads = configure_threads(config.threads)
        self.deskew = Deskew(config.deskew, config.deskew_spin, config.deskew_start)
        self.refinement = config.refinement
        self.gicp = replace(config.gicp, threads=self.threads.gicp)
        self.retry_below_overlap = config.retry_below_overlap
        self.retry_budget_ms = config.retry_budget_ms  # the node sets it from the scan period
        # (name, [4, 4]) in the order a retry tries them
        self.retry_moves = source_moves(config.retry_turns, config.retry_shifts_m)
        self._clock = time.perf_counter  # the retries' budget's clock (s)
        self.min_points = LAYERS[1][0]
        self.feature_precision, self.matcher_precision = mlp_precisions(config.precision,
                                                                        self.device)
        knn = config.knn_backend
        if knn == "auto":
            knn = "kdtree" if self.device.type == "cpu" else "torch"
        self.weights_path = Path(config.weights) if config.weights else default_weights_path()
        self.layer1_keypoints = config.network_alone.layer1_keypoints
        self.model = HRegNet(knn_backend=knn, fps_backend=config.fps_backend,
                             layer1_keypoints=self.layer1_keypoints, solve=network_solve(config))
        self.metadata = load_weights(self.model, self.weights_path)
        self.model.eval().to(self.device)
        if config.fuse:
            fold_batchnorm(self.model)
        self.model.set_precision(PRECISIONS[self.feature_precision],
                                 PRECISIONS[self.matcher_precision], cast_weights=config.fuse)
        self._side = ThreadPoolExecutor(max_workers=1, thread_name_prefix="hregnet-side")
        self._share_tree = knn == "kdtree" and self.device.type == "cpu"

    @property
    def weights_description(self) -> str:
        """The weights file and what it was trained on, for logs and diagnostics."""
        trained_on = self.metadata.get("trained_on", self.metadata.get("kind", "unknown"))
        return f"{self.weights_path.name} ({trained_on})"

    def preprocess(self, points) -> np.ndarray:
        """Raw scan ``[N, 3|4]`` -> network input ``[num_points, 3]`` (ValueError if too sparse)."""
        return preprocess_scan(points, self.num_points, self.voxel_size, self.min_range,
                               self.max_range, self.min_points, self.seed)

    @torch.inference_mode()
    def extract(self, points, preprocess: bool = True, *, times_s: np.ndarray | None = None,
                motion: RevolutionMotion | None = None) -> ScanFeatures:
        """Compute a scan's feature pyramid once; ``preprocess=False`` takes exactly num_points.
        ``times_s [N]``: each point's time from the scan's stamp, s; ``motion``: the sensor's
        during one scan period (the odometry's prior); with both (or ``deskew`` azimuth and
        ``motion``) the points are deskewed first (``hregnet_core.deskew``)."""
        start = time.perf_counter()
        cropped, voxels, xyz = self._inputs(self.deskew.apply(points, times_s, motion),
                                            preprocess)
        pyramid, tree, pending = self._pyramid(xyz, check_observability=True)
        # after the network, not beside it: small_gicp holds the GIL, which the network's
        # Python needs between its operations, and it runs faster on both cores
        gicp_input = self._gicp_input(cropped, voxels) if self.refinement == "gicp" else None
        return ScanFeatures(pyramid, len(xyz), (time.perf_counter() - start) * 1e3,
                            pending.result(), gicp_input, xyz, tree and tree.result())

    def _inputs(self, points, preprocess: bool = True):
        """Raw scan -> (range-cropped points, their voxels, the network input
        ``[num_points, 3]``); ValueError where too sparse."""
        if preprocess:  # the network's input: the range-cropped scan's voxels, sampled
            cropped = clean_and_crop(points, self.min_range, self.max_range)
            voxels = voxel_downsample(cropped, self.voxel_size)
            xyz = sample_voxels(voxels, self.num_points, self.voxel_size, self.min_range,
                                self.max_range, self.min_points, self.seed)
            return cropped, voxels, xyz
        xyz = np.asarray(points, dtype=np.float32)[:, :3]
        if xyz.shape[0] != self.num_points or not np.isfinite(xyz).all():
            raise ValueError(f"without preprocessing the scan must hold exactly "
                             f"{self.num_points} finite points, got {xyz.shape[0]}")
        return xyz, xyz, xyz

    def extract_front(self, points, *, times_s: np.ndarray | None = None,
                      motion: RevolutionMotion | None = None,
                      exclusive=contextlib.nullcontext) -> ScanFeatures:
        """What the online front end needs of a scan, without the network: its network
        input and its GICP input (``pyramid`` stays None until ``extract_pyramid``; the
        degeneracy check is GICP's own, ``degeneracy.information_observability``).
        ValueError where too sparse, as ``extract``; deskewed as there. ``exclusive()``
        is entered around the GICP input's preparation, which runs on every thread."""
        if self.refinement != "gicp":
            raise ValueError("the online front end needs refinement 'gicp'")
        start = time.perf_counter()
        cropped, voxels, xyz = self._inputs(self.deskew.apply(points, times_s, motion))
        with exclusive():
            refine_input = self._gicp_input(cropped, voxels)
        return ScanFeatures(None, len(xyz), (time.perf_counter() - start) * 1e3, None,
                            refine_input, xyz)

    def use_detector_neighbours(self, share: float) -> None:
        """Let the keypoint detectors group ``share`` of the paper's neighbours (64, 32, 16
        a keypoint, at least one); 1 restores the paper's."""
        for layer, (_, k, *_) in LAYERS.items():
            getattr(self.model.feature_extraction, f"detector_{layer}").k = max(1, round(k * share))

    @torch.inference_mode()
    def extract_pyramid(self, features: ScanFeatures) -> ScanFeatures:
        """Fill in the network's feature pyramid of a scan from ``extract_front`` (once)."""
        if features.pyramid is None:
            start = time.perf_counter()
            features.pyramid, tree, _ = self._pyramid(features.points)
            features.tree = tree and tree.result()
            features.extract_ms += (time.perf_counter() - start) * 1e3
        return features

    def _pyramid(self, xyz: np.ndarray, check_observability: bool = False):
        """The network's feature pyramid of the input ``xyz [num_points, 3]``, with the
        futures of its KD-tree (None where layer 1's kNN needs none) and of its degeneracy
        check (None unless ``check_observability``)."""
        # Beside the network (numpy/scipy release the GIL): the KD-tree of the points, which
        # layer 1's kNN and the degeneracy check share, then the degeneracy check. They fill
        # the second core while the network's sequential FPS holds one.
        tree = self._side.submit(cKDTree, xyz) if self._share_tree else None
        pending = self._side.submit(lambda: observability(xyz, tree=tree and tree.result())) \
            if check_observability else None
        tensor = torch.from_numpy(np.ascontiguousarray(xyz)).to(self.device).unsqueeze(0)
        pyramid = self.model.extract(tensor, tree)
        self._sync()
        return pyramid, tree, pending

    def _gicp_input(self, cropped: np.ndarray, voxels: np.ndarray) -> RefineInput:
        """GICP's input from the whole cropped scan [N, 3], or from the network's voxel grid
        [V, 3] (the same points, fewer: cheaper) where GICP's own grid is much coarser."""
        voxel_m = voxel_for(cropped, self.gicp)
        coarse = voxel_m >= GICP_FROM_NETWORK_GRID * self.voxel_size > 0
        return prepare(voxels if coarse else cropped, self.gicp, voxel_m)

    @torch.inference_mode()
    def register(self, source, target,
                 guesses: dict[str, np.ndarray] | None = None) -> Registration:
        """Register ``source`` into ``target``'s frame; each is an array or ``ScanFeatures``.

        With refinement, GICP runs from the network's pose and from each of ``guesses``
        (name -> [4, 4], e.g. a motion prior); the candidate with the highest fitness wins.
        """
        timings: dict[str, float] = {}
        feats = []
        for name, scan in (("source", source), ("target", target)):
            if not isinstance(scan, ScanFeatures):
                scan = self.extract(scan)
                timings[f"extract_{name}_ms"] = scan.extract_ms
            feats.append(scan)
        result = self.network_registration(feats[0], feats[1], timings)
        if self.refinement != "gicp":
            return result
        start = time.perf_counter()
        best, name = self.best_refined(feats[0], feats[1],
                                       {"network": result.layers[-1], **(guesses or {})})
        timings["refine_ms"] = (time.perf_counter() - start) * 1e3
        result.transform, result.fitness = best.transform, best.fitness
        result.information = best.information
        result.candidate = name
        return result

    @torch.inference_mode()
    def network_registration(self, source: ScanFeatures, target: ScanFeatures,
                             timings: dict[str, float] | None = None) -> Registration:
        """The network's registration of two extracted scans, with its retries; no GICP."""
        timings = {} if timings is None else timings
        start = time.perf_counter()
        result = self._network(source.pyramid, target)
        timings["match_ms"] = (time.perf_counter() - start) * 1e3
        result.timings_ms = timings
        if self.retry_below_overlap > 0:
            start = time.perf_counter()
            result = self._retried(source, target, result)
            timings["retry_ms"] = (time.perf_counter() - start) * 1e3
        return result

    def _network(self, source_pyramid: dict, target: ScanFeatures,
                 move: np.ndarray | None = None, move_name: str = "") -> Registration:
        """The network's registration of a pyramid into ``target``; ``move`` [4, 4]: the
        pyramid is of the source moved by it, which the layers' poses then include."""
        out = self.model.match(source_pyramid, target.pyramid)
        self._sync()
        layers = [to_matrix(out[f"rotation_{i}"], out[f"translation_{i}"]) for i in (3, 2, 1)]
        if move is not None:
            layers = [layer @ move for layer in layers]
        return Registration(layers[-1], layers, float(out["weights_1"].float().mean()),
                            source_move=move_name)

    def overlap(self, source: ScanFeatures, target: ScanFeatures, transform: np.ndarray
                ) -> float:
        """The share of ``source``'s network input (every ``OVERLAP_STRIDE``-th point) that
        ``transform`` [4, 4] puts within ``OVERLAP_M`` of a point of ``target``'s."""
        if target.tree is None:
            target.tree = cKDTree(target.points)
        moved = source.points[::OVERLAP_STRIDE] @ transform[:3, :3].T + transform[:3, 3]
        distances, _ = target.tree.query(moved, distance_upper_bound=OVERLAP_M)
        return float(np.mean(distances < OVERLAP_M))

    @torch.inference_mode()
    def fine_from(self, source: ScanFeatures, target: ScanFeatures, start: np.ndarray,
                  name: str = "") -> Registration:
        """The fine layers alone from the pose ``start`` [4, 4] (no features computed again),
        with the overlap of their pose; ``layers`` are start, layer 2's, layer 1's."""
        rot, trans = (torch.as_tensor(x, dtype=torch.float32, device=self.device).unsqueeze(0)
                      for x in (start[:3, :3], start[:3, 3]))
        out = {}
        self.model.fine_layers(source.pyramid, target.pyramid, rot, trans, (2, 1), out)
        self._sync()
        layers = [start] + [to_matrix(out[f"rotation_{i}"], out[f"translation_{i}"])
                            for i in (2, 1)]
        result = Registration(layers[-1], layers, float(out["weights_1"].float().mean()),
                              source_move=name)
        result.overlap = self.overlap(source, target, layers[-1])
        return result

    def _retried(self, source: ScanFeatures, target: ScanFeatures,
                 result: Registration) -> Registration:
        """``result`` with its overlap; while that is under ``retry_below_overlap``, the fine
        layers again from the coarse pose moved along its travel (``retry_along_m``), then
        the network again from each of ``retry_moves`` (as long as the next fits in
        ``retry_budget_ms``); the result that lands the most."""
        start = self._clock()
        result.overlap = self.overlap(source, target, result.layers[-1])
        longest = [0.0]

        def timed(run):
            began = self._clock()
            other = run()
            other.timings_ms = result.timings_ms
            longest[0] = max(longest[0], self._clock() - began)
            return other

        def again(name: str, move: np.ndarray) -> Registration:
            moved = (source.points @ move[:3, :3].T + move[:3, 3]).astype(np.float32)
            other = self._network(self._pyramid(moved)[0], target, move, name)
            other.overlap = self.overlap(source, target, other.layers[-1])
            return other

        coarse = result.layers[0]
        tries = itertools.chain(
            (timed(lambda d=d: self.fine_from(source, target, along_track(coarse, d),
                                              f"along {d:g} m"))
             for d in self.config.retry_along_m),
            (timed(lambda m=m: again(*m)) for m in self.retry_moves))
        budget_s = self.retry_budget_ms / 1e3
        fits = (lambda: self._clock() - start + longest[0] <= budget_s) if budget_s > 0 \
            else None
        best, retries = best_landing(result, tries, self.retry_below_overlap,
                                     lambda r: r.overlap, fits)
        best.retries = retries
        return best

    def refine(self, source: ScanFeatures, target: ScanFeatures, initial: np.ndarray) -> Refined:
        """GICP of one extracted scan into another from ``initial`` [4, 4] (no network)."""
        if source.refine_input is None or target.refine_input is None:
            raise ValueError("refine needs scans extracted with refinement 'gicp'")
        return refine(source.refine_input, target.refine_input, initial, self.gicp)

    def sweep(self, source: ScanFeatures, target: ScanFeatures, guess: np.ndarray,
              moves: dict[str, np.ndarray]) -> str:
        """The name of the move of ``moves`` (after ``guess`` [4, 4]) that lands the most of
        the source's points on the target (``refinement.best_start``)."""
        return best_start(source.refine_input, target.refine_input, guess, moves)

    def best_refined(self, source: ScanFeatures, target: ScanFeatures,
                      guesses: dict[str, np.ndarray]) -> tuple[Refined, str]:
        """Refine every distinct guess; the one with the highest fitness, and its name."""
        best, best_name, started = None, "", []
        for name, guess in guesses.items():
            if any(same_motion(guess, other) for other in started):
                continue  # GICP would converge to the same optimum
            started.append(guess)
            refined = self.refine(source, target, guess)
            if best is None or refined.fitness > best.fitness:
                best, best_name = refined, name
        return best, best_name

    def warm_up(self, network: bool = True) -> float:
        """Register a synthetic scene with itself so that the first real scan does not pay for
        compiling the FPS and voxel kernels (seconds on a fresh install) or for the first
        oneDNN calls; ``network=False``: only the front end's preprocessing and GICP.
        Returns the seconds it took."""
        start = time.perf_counter()
        rng = np.random.default_rng(0)
        box = rng.uniform([-40.0, -40.0, -2.0], [40.0, 40.0, 3.0], (4 * self.num_points, 3))
        if network:
            features = self.extract(box.astype(np.float32))
            self.register(features, features)
        else:
            features = self.extract_front(box.astype(np.float32))
            self.refine(features, features, np.eye(4))
        return time.perf_counter() - start

    def _sync(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)


SAME_START_M, SAME_START_RAD = 0.05, 0.005


def network_solve(config: RegistrarConfig) -> PaperSolve:
    """The network's pose solve (``HRegNet``'s ``solve``) of the running ``config``: the
    paper's where it runs none of the solves beyond it (``refinement: paper``), else
    ``solvers.CandidateSolve`` with those that it runs."""
    alone = config.network_alone
    solve = CandidateSolve(coarse_robust_m=config.coarse_robust_m,
                           fine_robust_m=config.fine_robust_m,
                           coarse_hypotheses=alone.coarse_hypotheses, plane_m=alone.plane_m,
                           solve_revolution=alone.solve_revolution)
    return PaperSolve() if solve == CandidateSolve() else solve


def mlp_precisions(precision: str, device) -> tuple[str, str]:
    """The feature extractor's and the matchers' MLP dtypes (keys of PRECISIONS) of
    ``RegistrarConfig.precision`` on ``device``."""
    if precision == "auto":
        precision = "bfloat16" if native_bf16(device) else "float32"
    if precision == "bfloat16_matchers":
        return "float32", "bfloat16"
    return precision, precision


def source_moves(turns, shifts_m) -> list[tuple[str, np.ndarray]]:
    """The moves of the source that a retry tries, in order: ``(name, [4, 4])``, the turns
    about z (rad; named in degrees), then the shifts along x (m)."""
    turns = [(f"turn {math.degrees(turn):g} deg", z_rotation(turn)) for turn in turns]
    shifts = []
    for shift in shifts_m:
        move = np.eye(4)
        move[0, 3] = shift
        shifts.append((f"shift {shift:g} m", move))
    return turns + shifts


def along_track(pose: np.ndarray, distance_m: float) -> np.ndarray:
    """``pose`` [4, 4] with its translation moved ``distance_m`` further along its own
    horizontal direction (along x where it barely moves): where a coarse pose that falls
    short on a featureless road may have stopped."""
    moved = pose.copy()
    horizontal = pose[:2, 3]
    length = float(np.linalg.norm(horizontal))
    moved[:2, 3] += distance_m * (horizontal / length if length > 1e-3 else np.array([1.0, 0.0]))
    return moved


def best_landing(first, tries, below: float, overlap_of, may_draw=None):
    """The retry policy: from ``first``, take each of ``tries`` (an iterator, drawn lazily:
    each draw runs the network once) while the best so far lands under ``below`` (and
    ``may_draw()``, where given, allows another draw); keep the one with the highest overlap
    (``overlap_of``), the earlier on a tie. Returns (best, how many were drawn)."""
    best, drawn, tries = first, 0, iter(tries)
    while overlap_of(best) < below and (may_draw is None or may_draw()):
        candidate = next(tries, None)
        if candidate is None:
            break
        drawn += 1
        if overlap_of(candidate) > overlap_of(best):
            best = candidate
    return best, drawn


def same_motion(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether two initial guesses [4, 4] are so close that GICP would end in one optimum."""
    apart_m, apart_deg = rte_rre(a, b)
    return bool(apart_m < SAME_START_M and np.radians(apart_deg) < SAME_START_RAD)
