"""Scan preprocessing as in the paper: range crop, 0.3 m voxel grid, sample to N points."""
from __future__ import annotations

import numpy as np


def clean_points(points) -> np.ndarray:
    """Validate an ``[N, 3]`` or ``[N, 4]`` array (intensity ignored) -> finite ``[N', 3]`` float32."""
    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] not in (3, 4):
        raise ValueError(f"points must be an N x 3 or N x 4 array, got shape {arr.shape}")
    if not np.issubdtype(arr.dtype, np.number):
        raise ValueError(f"points must be numeric, got dtype {arr.dtype}")
    xyz = arr[:, :3].astype(np.float32, copy=False)
    return np.ascontiguousarray(xyz[np.isfinite(xyz).all(axis=1)])


def crop_range(xyz: np.ndarray, min_range_m: float, max_range_m: float) -> np.ndarray:
    """Keep points whose distance from the sensor lies in ``[min_range_m, max_range_m]``."""
    r2 = np.einsum("ij,ij->i", xyz, xyz)
    return xyz[(r2 >= min_range_m ** 2) & (r2 <= max_range_m ** 2)]


def voxel_downsample(xyz: np.ndarray, voxel_size_m: float) -> np.ndarray:
    """One point per occupied voxel: the centroid of the points inside it."""
    if voxel_size_m <= 0 or len(xyz) == 0:
        return xyz
    cells = np.floor(xyz / voxel_size_m).astype(np.int64)
    cells -= cells.min(axis=0)
    span = cells.max(axis=0) + 1
    keys = (cells[:, 0] * span[1] + cells[:, 1]) * span[2] + cells[:, 2]
    _, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
    sums = np.stack([np.bincount(inverse, weights=xyz[:, i], minlength=len(counts))
                     for i in range(3)], axis=1)
    return (sums / counts[:, None]).astype(np.float32)


def sample_points(xyz: np.ndarray, num_points: int, rng: np.random.Generator) -> np.ndarray:
    """Random sample of ``num_points`` (with replacement only when there are fewer)."""
    idx = rng.choice(len(xyz), num_points, replace=len(xyz) < num_points)
    return xyz[idx]


def preprocess_scan(points, num_points: int, voxel_size_m: float, min_range_m: float,
                    max_range_m: float, min_points: int, seed: int) -> np.ndarray:
    """The network's input ``[num_points, 3]`` float32 from a raw scan.

    Raises ValueError when fewer than ``min_points`` distinct voxels remain.
    """
    xyz = voxel_downsample(crop_range(clean_points(points), min_range_m, max_range_m), voxel_size_m)
    if len(xyz) < min_points:
        raise ValueError(f"too few points after preprocessing: {len(xyz)} (need at least "
                         f"{min_points}; range {min_range_m}-{max_range_m} m, voxel {voxel_size_m} m)")
    return sample_points(xyz, num_points, np.random.default_rng(seed))
