"""Training pairs from KITTI-format roots, and an on-disk cache of frozen feature pyramids.

A pair is (source frame i, target frame j) of one sequence with the ground-truth transform
mapping source points into the target frame. Rotation augmentation turns the source scan
about the LiDAR's z axis by a random yaw before its features are computed; the ground
truth is adjusted to match.
"""
from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from hregnet_core.preprocess import preprocess_scan
from hregnet_core.transforms import yaw_matrix

FEATURE_KEYS = [f"{name}_{layer}" for layer in (1, 2, 3) for name in ("xyz", "sigmas", "desc")]


@dataclass(frozen=True)
class PairSpec:
    """One training pair; ``transform`` maps the (yawed) source into the target frame."""

    root: str
    sequence: str
    source: int
    target: int
    transform: np.ndarray
    source_yaw_deg: float = 0.0


def list_pairs(roots: list[str], sequences: list[str], gap: int = 10, gap_jitter: int = 0,
               rotation_aug_deg: float = 0.0, stride: int = 1, seed: int = 0,
               reverse_fraction: float = 0.0, extra_gaps: Sequence[int] = (),
               turn_deg: float = 0.0, turn_repeat: int = 1) -> list[PairSpec]:
    """All ``(i, i + gap')`` pairs (``gap'`` drawn within ``gap +- gap_jitter``), seeded.

    ``reverse_fraction`` of them are registered backwards (source ``i + gap'`` into target
    ``i``), as odometry does: the paper's protocol has only the forward direction.
    ``extra_gaps``: each source frame also gets a second pair at a gap drawn from these
    (``range(1, 13)``: the small gaps at which odometry's warm-up registers).
    ``turn_deg``: a source frame whose motion to the frame ``gap`` later turns by more than
    ``turn_deg`` is taken whatever the stride, ``turn_repeat`` times (each time with its own
    gaps and yaw), so that sharp turns, rare in a drive, are not rarer still among the pairs.
    """
    from hregnet_core.kitti import KittiSequence
    from hregnet_core.metrics import rotation_angle_deg

    rng = np.random.default_rng(seed)
    pairs = []
    for root in roots:
        for seq in sequences:
            if not (Path(root) / "sequences" / seq).is_dir():
                continue
            poses = KittiSequence(root, seq).poses_lidar
            for i in range(len(poses)):
                turning = bool(turn_deg) and i + gap < len(poses) and float(rotation_angle_deg(
                    (np.linalg.inv(poses[i]) @ poses[i + gap])[:3, :3])) > turn_deg
                if i % stride and not turning:
                    continue
                for _ in range(turn_repeat if turning else 1):
                    pairs.extend(_frame_pairs(root, seq, poses, i, gap, gap_jitter, extra_gaps,
                                              rotation_aug_deg, reverse_fraction, rng))
    return pairs


def _frame_pairs(root, seq, poses, i, gap, gap_jitter, extra_gaps, rotation_aug_deg,
                 reverse_fraction, rng) -> list[PairSpec]:
    """The pairs of source frame ``i`` (see ``list_pairs``), drawn from ``rng``."""
    pairs = []
    gaps = [gap + (int(rng.integers(-gap_jitter, gap_jitter + 1)) if gap_jitter else 0)]
    if extra_gaps:
        gaps.append(int(rng.choice(extra_gaps)))
    for j in (i + g for g in gaps):
        if j >= len(poses) or j <= i:
            continue
        reverse = reverse_fraction and rng.random() < reverse_fraction
        source, target = (j, i) if reverse else (i, j)
        yaw = 0.0
        if rotation_aug_deg:
            yaw = float(rng.uniform(-rotation_aug_deg, rotation_aug_deg))
        rel = np.linalg.inv(poses[target]) @ poses[source]
        rel = rel @ np.linalg.inv(yaw_matrix(yaw))
        pairs.append(PairSpec(str(root), seq, source, target, rel, yaw))
    return pairs


def refine_ground_truth(pairs: list[PairSpec], cache_path: Path, write: bool = True,
                        min_fitness: float = 0.3, max_change_m: float = 1.0,
                        max_change_deg: float = 3.0) -> list[PairSpec]:
    """The pairs with their ground truth refined by point-to-plane ICP (``training.icp``).

    ICP starts from the given relative pose of the two unturned scans; its result replaces
    the ground truth unless ICP did not converge, found too little overlap (fitness below
    ``min_fitness``) or moved the pose by more than ``max_change_m`` / ``max_change_deg``
    (then the given pose stays). Results are kept in ``cache_path`` (JSON), so a resumed or
    repeated run reuses them; a summary is printed.
    """
    from hregnet_core.metrics import rte_rre
    from hregnet_core.progress import progress
    from hregnet_core.training.icp import icp_refine

    cache = json.loads(cache_path.read_text()) if cache_path.is_file() else {}
    refined, kept, changes = [], 0, []
    for pair in progress(pairs, desc="ICP-refining ground truth", unit="pair", enabled=write):
        given = pair.transform @ yaw_matrix(pair.source_yaw_deg)  # the unturned scans' pose
        key = f"{Path(pair.root).resolve()}|{pair.sequence}|{pair.source}|{pair.target}"
        if key not in cache:
            source_scan = load_scan(pair.root, pair.sequence, pair.source)
            target_scan = load_scan(pair.root, pair.sequence, pair.target)
            motion, fitness, converged = icp_refine(source_scan, target_scan, given)
            cache[key] = {"transform": motion.tolist(), "fitness": fitness, "converged": converged}
        entry = cache[key]
        motion = np.array(entry["transform"])
        change_m, change_deg = (float(v[0]) for v in rte_rre(motion[None], given[None]))
        if (not entry["converged"] or entry["fitness"] < min_fitness or change_m > max_change_m
                or change_deg > max_change_deg):
            kept += 1
            refined.append(pair)
            continue
        changes.append((change_m, change_deg))
        transform = motion @ np.linalg.inv(yaw_matrix(pair.source_yaw_deg))
        refined.append(replace(pair, transform=transform))
    if write:
        cache_path.parent.mkdir(parents=True, exist_ok=True)
        cache_path.write_text(json.dumps(cache))
        if changes:
            moved = np.array(changes)
            print(f"ICP-refined ground truth of {len(changes)} pairs: median change "
                  f"{np.median(moved[:, 0]):.3f} m / {np.median(moved[:, 1]):.3f} deg, largest "
                  f"{moved[:, 0].max():.3f} m / {moved[:, 1].max():.3f} deg; {kept} kept as given "
                  f"(no convergence, too little overlap or too large a change)", flush=True)
    return refined


def load_scan(root: str, sequence: str, frame: int, yaw_deg: float = 0.0) -> np.ndarray:
    """A scan's xyz, turned by ``yaw_deg`` about z when augmenting."""
    from hregnet_core.kitti import KittiSequence

    xyz = KittiSequence(root, sequence).scan(frame)[:, :3]
    if yaw_deg:
        xyz = xyz @ yaw_matrix(yaw_deg)[:3, :3].T.astype(np.float32)
    return xyz


def network_input(root: str, sequence: str, frame: int, yaw_deg: float, num_points: int,
                  voxel_size_m: float) -> np.ndarray:
    """A scan preprocessed as the network sees it ``[num_points, 3]``, sampled with a seed of
    its own (frame, yaw), so every run and every process draws the same points."""
    seed = (frame * 7919 + int(round(yaw_deg * 1000))) % (2 ** 31)
    return preprocess_scan(load_scan(root, sequence, frame, yaw_deg), num_points, voxel_size_m,
                           0.0, 120.0, 1024, seed)


class FeatureCache:
    """Frozen feature pyramids, computed once per (scan, yaw) and kept on disk.

    The file name carries a fingerprint of the feature weights and preprocessing, so a cache
    made with other features is never reused by mistake.
    """

    def __init__(self, directory: str | Path, feature_extraction: torch.nn.Module,
                 num_points: int, voxel_size_m: float, device: torch.device):
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.features, self.device = feature_extraction, device
        self.num_points, self.voxel_size_m = num_points, voxel_size_m
        digest = hashlib.sha1(f"{num_points}/{voxel_size_m}".encode())
        for key, value in sorted(feature_extraction.state_dict().items()):
            digest.update(key.encode())
            digest.update(value.detach().cpu().numpy().tobytes())
        self.fingerprint = digest.hexdigest()[:12]

    def path(self, root: str, sequence: str, frame: int, yaw_deg: float) -> Path:
        """Cache file of one scan's pyramid: named by root, frame, yaw and network fingerprint."""
        tag = hashlib.sha1(str(Path(root).resolve()).encode()).hexdigest()[:8]
        name = f"{tag}_{sequence}_{frame:06d}_{yaw_deg:+08.3f}_{self.fingerprint}.pt"
        return self.directory / name

    @torch.inference_mode()
    def get(self, root: str, sequence: str, frame: int,
            yaw_deg: float = 0.0) -> dict[str, torch.Tensor]:
        """The pyramid ``{xyz_l [M, 3], sigmas_l [M], desc_l [D, M]}`` of one scan (CPU)."""
        path = self.path(root, sequence, frame, yaw_deg)
        if path.is_file():
            return torch.load(path, map_location="cpu", weights_only=True)
        xyz = network_input(root, sequence, frame, yaw_deg, self.num_points, self.voxel_size_m)
        pyramid = self.features(torch.from_numpy(xyz).unsqueeze(0).to(self.device))
        out = {k: pyramid[k][0].cpu().contiguous() for k in FEATURE_KEYS}
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        torch.save(out, tmp)
        tmp.replace(path)
        return out


def collate(pyramids: list[dict[str, torch.Tensor]],
            device: torch.device) -> dict[str, torch.Tensor]:
    """Stack per-scan pyramids into a batch ``[B, ...]`` on ``device``."""
    return {k: torch.stack([p[k] for p in pyramids]).to(device) for k in pyramids[0]}
