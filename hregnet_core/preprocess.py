"""Scan preprocessing as in the paper: range crop, 0.3 m voxel grid, sample to N points."""
from __future__ import annotations

import numpy as np

from hregnet_core.compiled import numba_kernel


def clean_points(points) -> np.ndarray:
    """Validate an ``[N, 3]`` or ``[N, 4]`` array (intensity ignored) -> finite ``[N', 3]``
    float32."""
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


def clean_and_crop(points, min_range_m: float, max_range_m: float) -> np.ndarray:
    """``crop_range(clean_points(points), ...)`` in one compiled pass where numba is installed."""
    kernel = _crop_kernel()
    arr = np.asarray(points)
    if kernel is None or arr.dtype != np.float32 or arr.ndim != 2 or arr.shape[1] not in (3, 4):
        return crop_range(clean_points(points), min_range_m, max_range_m)
    return kernel(arr, np.float32(min_range_m) ** 2, np.float32(max_range_m) ** 2)


@numba_kernel
def _crop_kernel(numba):
    """Finite points inside the range limits, float32 ``[N', 3]``."""
    @numba.njit(cache=True, nogil=True, boundscheck=False)
    def kernel(arr, min2, max2):
        out = np.empty((arr.shape[0], 3), dtype=np.float32)
        count = 0
        for j in range(arr.shape[0]):
            x, y, z = arr[j, 0], arr[j, 1], arr[j, 2]
            if not (np.isfinite(x) and np.isfinite(y) and np.isfinite(z)):
                continue
            r2 = x * x + y * y + z * z
            if r2 >= min2 and r2 <= max2:
                out[count, 0], out[count, 1], out[count, 2] = x, y, z
                count += 1
        return out[:count].copy()

    return kernel


def voxel_downsample(xyz: np.ndarray, voxel_size_m: float) -> np.ndarray:
    """One point per occupied voxel: the centroid of the points inside it.

    Voxels come out in the order of their cell key. A compiled hash-table pass (numba)
    computes the same float32 result as the sort-based numpy one (``_voxel_numpy``),
    bit for bit, in about a third of the time.
    """
    if voxel_size_m <= 0 or len(xyz) == 0:
        return xyz
    kernel = _voxel_kernel()
    if kernel is None:
        return _voxel_numpy(xyz, _voxel_keys(xyz, voxel_size_m))
    return kernel(np.ascontiguousarray(xyz, dtype=np.float32), np.float32(voxel_size_m))


def _voxel_keys(xyz: np.ndarray, voxel_size_m: float) -> np.ndarray:
    cells = np.floor(xyz / np.float32(voxel_size_m)).astype(np.int64)
    cells -= cells.min(axis=0)
    span = cells.max(axis=0) + 1
    return (cells[:, 0] * span[1] + cells[:, 1]) * span[2] + cells[:, 2]


def _voxel_numpy(xyz: np.ndarray, keys: np.ndarray) -> np.ndarray:
    _, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
    sums = np.stack([np.bincount(inverse, weights=xyz[:, i], minlength=len(counts))
                     for i in range(3)], axis=1)
    return (sums / counts[:, None]).astype(np.float32)


@numba_kernel
def _voxel_kernel(numba):
    """The compiled voxel-centroid pass."""
    @numba.njit(cache=True, nogil=True, boundscheck=False)
    def kernel(xyz, voxel):
        n = xyz.shape[0]
        cells = np.empty((n, 3), dtype=np.int64)
        for j in range(n):
            for axis in range(3):
                cells[j, axis] = np.int64(np.floor(xyz[j, axis] / voxel))  # float32, as numpy
        lo = np.empty(3, dtype=np.int64)
        span = np.empty(3, dtype=np.int64)
        for axis in range(3):
            lo[axis] = cells[:, axis].min()
            span[axis] = cells[:, axis].max() - lo[axis] + 1
        keys = (((cells[:, 0] - lo[0]) * span[1] + (cells[:, 1] - lo[1])) * span[2]
                + (cells[:, 2] - lo[2]))
        size = 1
        while size < 2 * n:
            size *= 2
        slot_key = np.full(size, -1, dtype=np.int64)
        slot_voxel = np.empty(size, dtype=np.int64)
        voxel_key = np.empty(n, dtype=np.int64)
        sums = np.zeros((n, 3))
        counts = np.zeros(n, dtype=np.int64)
        num = 0
        for j in range(n):
            key = keys[j]
            slot = (key * 0x9E3779B97F4A7C15) & (size - 1)  # multiplicative hash
            while slot_key[slot] != -1 and slot_key[slot] != key:
                slot = (slot + 1) & (size - 1)
            if slot_key[slot] == -1:
                slot_key[slot], slot_voxel[slot], voxel_key[num] = key, num, key
                num += 1
            v = slot_voxel[slot]
            # float64 sums in input order: the additions np.bincount makes
            sums[v, 0] += xyz[j, 0]
            sums[v, 1] += xyz[j, 1]
            sums[v, 2] += xyz[j, 2]
            counts[v] += 1
        out = np.empty((num, 3), dtype=np.float32)
        for rank, v in enumerate(np.argsort(voxel_key[:num])):
            for axis in range(3):
                out[rank, axis] = np.float32(sums[v, axis] / counts[v])
        return out

    return kernel


def sample_points(xyz: np.ndarray, num_points: int, rng: np.random.Generator) -> np.ndarray:
    """Random sample of ``num_points`` (with replacement only when there are fewer)."""
    idx = rng.choice(len(xyz), num_points, replace=len(xyz) < num_points)
    return xyz[idx]


def preprocess_scan(points, num_points: int, voxel_size_m: float, min_range_m: float,
                    max_range_m: float, min_points: int, seed: int) -> np.ndarray:
    """The network's input ``[num_points, 3]`` float32 from a raw scan.

    Raises ValueError when fewer than ``min_points`` distinct voxels remain.
    """
    return sample_voxels(voxel_downsample(clean_and_crop(points, min_range_m, max_range_m),
                                          voxel_size_m), num_points, voxel_size_m, min_range_m,
                         max_range_m, min_points, seed)


def sample_voxels(xyz: np.ndarray, num_points: int, voxel_size_m: float, min_range_m: float,
                  max_range_m: float, min_points: int, seed: int) -> np.ndarray:
    """The last step of ``preprocess_scan``: the voxel centroids ``xyz`` [V, 3] sampled to
    ``[num_points, 3]`` (the other settings only name the cause of a ValueError)."""
    if len(xyz) < min_points:
        raise ValueError(f"too few points after preprocessing: {len(xyz)} (need at least "
                         f"{min_points}; range {min_range_m}-{max_range_m} m, "
                         f"voxel {voxel_size_m} m)")
    return sample_points(xyz, num_points, np.random.default_rng(seed))
