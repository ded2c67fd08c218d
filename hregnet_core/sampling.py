"""Farthest point sampling, k nearest neighbours and gathering, on batched tensors.

The exact samplers reproduce the reference computation bit for bit (indices start at 0,
ties go to the lowest index). Neighbour search has two backends with the same result up
to ties: ``"torch"`` (distance matrix + top-k, any device, what the reference does) and
``"kdtree"`` (scipy's cKDTree, CPU only, much faster for large clouds).
"""
from __future__ import annotations

import numpy as np
import torch

from hregnet_core.compiled import numba_kernel


def farthest_point_sample(points: torch.Tensor, num_samples: int,
                          weights: torch.Tensor | None = None,
                          backend: str = "auto") -> torch.Tensor:
    """Exact (weighted) farthest point sampling.

    Args:
        points: ``[B, N, 3]``.
        num_samples: M.
        weights: optional ``[B, N]``; the squared distance of each point is multiplied by
            its weight before the running minimum (weighted FPS of HRegNet's layers 2, 3).
        backend: ``"torch"`` (a loop of tensor ops, any device), ``"numba"`` (a compiled
            loop, CPU) or ``"auto"`` (numba on CPU when installed): all give the same indices.
            ``"bucket"``: an approximate, faster FPS (fpsample's bucket k-d line sampler) for
            unweighted sampling on CPU; weighted sampling stays exact.
    Returns:
        ``[B, M]`` int64 indices into ``points``, the first one 0.
    """
    if backend == "bucket" and weights is None and points.device.type == "cpu":
        return _fps_bucket(points, num_samples)
    if backend != "torch" and points.device.type == "cpu" and _numba_fps() is not None:
        return _fps_numba(points, num_samples, weights)
    return _fps_torch(points, num_samples, weights)


def _fps_torch(points: torch.Tensor, num_samples: int,
               weights: torch.Tensor | None) -> torch.Tensor:
    batch, n, _ = points.shape
    x, y, z = points.unbind(-1)
    min_dist = torch.full((batch, n), 1e10, dtype=points.dtype, device=points.device)
    chosen = torch.zeros(batch, num_samples, dtype=torch.long, device=points.device)
    rows = torch.arange(batch, device=points.device)
    last = torch.zeros(batch, dtype=torch.long, device=points.device)
    for i in range(1, num_samples):
        px, py, pz = x[rows, last, None], y[rows, last, None], z[rows, last, None]
        dx, dy, dz = x - px, y - py, z - pz
        dist = dx * dx + dy * dy + dz * dz
        if weights is not None:
            dist = dist * weights
        torch.minimum(min_dist, dist, out=min_dist)
        last = torch.argmax(min_dist, dim=1)
        chosen[:, i] = last
    return chosen


FPS_BLOCK = 32  # points per spatial block of the compiled FPS (fastest measured of 32/64/128)


@numba_kernel
def _numba_fps(numba):
    """The compiled FPS kernel (``None`` when numba is not installed).

    The kernel is the reference algorithm with exact pruning. Points are sorted along a
    Morton curve and cut into blocks of ``FPS_BLOCK``; each block keeps its bounding box,
    its smallest weight and the largest running distance among its points. When a new
    sample is farther from a block's box (squared, times that smallest weight, with a
    1e-5 safety margin that covers float32 rounding) than the block's largest running
    distance, no point of the block can change, so the block is skipped. Distances are
    computed with the same float32 operations as the tensor loop and ties go to the lowest
    original index, so the indices are identical to the reference, with far fewer operations.
    """

    @numba.njit(cache=True, nogil=True, boundscheck=False)
    def morton_order(x, y, z):
        lo = np.array([x.min(), y.min(), z.min()], dtype=np.float64)
        span = np.array([x.max(), y.max(), z.max()], dtype=np.float64) - lo
        scale = 1023.0 / np.maximum(span, 1e-9)
        codes = np.zeros(x.shape[0], dtype=np.int64)
        for j in range(x.shape[0]):
            cell = (int((x[j] - lo[0]) * scale[0]), int((y[j] - lo[1]) * scale[1]),
                    int((z[j] - lo[2]) * scale[2]))
            code = 0
            for bit in range(10):
                for axis in range(3):
                    code |= ((cell[axis] >> bit) & 1) << (3 * bit + axis)
            codes[j] = code
        return np.argsort(codes, kind="mergesort")

    # nnan/ninf/nsz only: no reassociation or contraction, so every float32 result is
    # the one the tensor loop computes; they let the block max vectorise.
    @numba.njit(cache=True, nogil=True, boundscheck=False, fastmath={"nnan", "ninf", "nsz"})
    def kernel(x0, y0, z0, w0, order, num_samples, block):
        n = x0.shape[0]
        x, y, z, w = x0[order], y0[order], z0[order], w0[order]
        num_blocks = (n + block - 1) // block
        box_lo, box_hi = np.empty((num_blocks, 3)), np.empty((num_blocks, 3))
        block_w = np.empty(num_blocks)
        block_max = np.full(num_blocks, np.float32(1e10), dtype=np.float32)
        block_arg = np.empty(num_blocks, dtype=np.int64)  # original index; lowest on ties
        for b in range(num_blocks):
            s, e = b * block, min(n, (b + 1) * block)
            box_lo[b, 0], box_lo[b, 1], box_lo[b, 2] = x[s:e].min(), y[s:e].min(), z[s:e].min()
            box_hi[b, 0], box_hi[b, 1], box_hi[b, 2] = x[s:e].max(), y[s:e].max(), z[s:e].max()
            block_w[b] = w[s:e].min()
            block_arg[b] = order[s:e].min()
        min_dist = np.full(n, np.float32(1e10), dtype=np.float32)
        chosen = np.zeros(num_samples, dtype=np.int64)
        last = 0
        for i in range(1, num_samples):
            px, py, pz = x0[last], y0[last], z0[last]
            for b in range(num_blocks):
                gx = max(box_lo[b, 0] - px, 0.0, px - box_hi[b, 0])
                gy = max(box_lo[b, 1] - py, 0.0, py - box_hi[b, 1])
                gz = max(box_lo[b, 2] - pz, 0.0, pz - box_hi[b, 2])
                if (gx * gx + gy * gy + gz * gz) * block_w[b] * (1.0 - 1e-5) > block_max[b]:
                    continue
                s, e = b * block, min(n, (b + 1) * block)
                for j in range(s, e):
                    dx, dy, dz = x[j] - px, y[j] - py, z[j] - pz
                    min_dist[j] = min(min_dist[j], (dx * dx + dy * dy + dz * dz) * w[j])
                best = min_dist[s:e].max()
                arg = n
                for j in range(s, e):
                    if min_dist[j] == best and order[j] < arg:
                        arg = order[j]
                block_max[b], block_arg[b] = best, arg
            best, last = block_max[0], block_arg[0]
            for b in range(1, num_blocks):
                if block_max[b] > best or (block_max[b] == best and block_arg[b] < last):
                    best, last = block_max[b], block_arg[b]
            chosen[i] = last
        return chosen

    # the order is computed here, not inside ``kernel``: a kernel that calls another kernel
    # of this closure misses numba's on-disk cache (its key holds the callee, which differs
    # in every process), and would be compiled again, seconds, at every start
    def fps(x, y, z, w, num_samples, block):
        return kernel(x, y, z, w, morton_order(x, y, z), num_samples, block)

    return fps


def _fps_numba(points: torch.Tensor, num_samples: int,
               weights: torch.Tensor | None) -> torch.Tensor:
    kernel = _numba_fps()
    pts = points.detach().float().numpy()
    out = []
    for b in range(pts.shape[0]):
        xyz = np.ascontiguousarray(pts[b].T)
        w = (np.ones(pts.shape[1], np.float32) if weights is None
             else np.ascontiguousarray(weights[b].detach().float().numpy()))
        out.append(torch.from_numpy(kernel(xyz[0], xyz[1], xyz[2], w, num_samples, FPS_BLOCK)))
    return torch.stack(out)


def _fps_bucket(points: torch.Tensor, num_samples: int) -> torch.Tensor:
    try:
        import fpsample
    except ImportError:
        raise ImportError("fps_backend 'bucket' needs the fpsample package "
                          "(pip install fpsample)") from None
    pts = points.detach().float().numpy()
    indices = [fpsample.bucket_fps_kdline_sampling(p, num_samples, h=7, start_idx=0) for p in pts]
    return torch.stack([torch.from_numpy(np.asarray(i, dtype=np.int64)) for i in indices])


def fps_weights_from_sigmas(sigmas: torch.Tensor) -> torch.Tensor:
    """Weighted-FPS weights from the previous layer's uncertainty: ``[B, N] -> [B, N]``."""
    w = 1.0 / (sigmas + 1e-5)
    return w / w.mean(dim=1, keepdim=True)


def square_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Pairwise squared distances ``[B, N, C] x [B, M, C] -> [B, N, M]`` (quadratic expansion)."""
    dist = -2.0 * torch.matmul(a, b.transpose(1, 2))
    dist += (a * a).sum(-1, keepdim=True)
    dist += (b * b).sum(-1).unsqueeze(1)
    return dist


def knn(query: torch.Tensor, points: torch.Tensor, k: int, backend: str = "torch",
        tree=None) -> torch.Tensor:
    """Indices of the k nearest ``points`` of each query, nearest first.

    Args:
        query: ``[B, M, C]``; points: ``[B, N, C]``.
        backend: ``"torch"`` or ``"kdtree"`` (CPU, C = 3 typical; no gradient needed).
        tree: with ``"kdtree"`` and B = 1, a scipy ``cKDTree`` already built on ``points``
            (or a future of one), so that the build can overlap other work.
    Returns:
        ``[B, M, k]`` int64.
    """
    if backend == "kdtree" and query.device.type == "cpu":
        return _knn_kdtree(query, points, k, tree)
    return torch.topk(square_distance(query, points), k, dim=-1, largest=False, sorted=True).indices


_QUERY_POOL: list = []
PARALLEL_QUERY_MIN = 16384  # queries x k from which a KD-tree query is split over two threads


def _split_query(tree, query: np.ndarray, k: int) -> np.ndarray:
    """``tree.query(query, k)`` indices; large queries are split between this thread and one
    persistent helper (scipy's ``workers=-1`` starts fresh threads on every call)."""
    if len(query) * k < PARALLEL_QUERY_MIN:
        return tree.query(query, k=k)[1]
    if not _QUERY_POOL:
        from concurrent.futures import ThreadPoolExecutor
        _QUERY_POOL.append(ThreadPoolExecutor(max_workers=1, thread_name_prefix="hregnet-knn"))
    half = len(query) // 2
    other = _QUERY_POOL[0].submit(lambda: tree.query(query[half:], k=k)[1])
    first = tree.query(query[:half], k=k)[1]
    return np.concatenate([first, other.result()])


def _knn_kdtree(query: torch.Tensor, points: torch.Tensor, k: int, tree=None) -> torch.Tensor:
    from scipy.spatial import cKDTree

    if tree is not None and hasattr(tree, "result"):
        tree = tree.result()
    if tree is not None and (query.shape[0] != 1 or tree.n != points.shape[1]):
        raise ValueError(f"a prebuilt tree serves one cloud of {tree.n} points, got "
                         f"{points.shape[0]} clouds of {points.shape[1]}")
    out = []
    for q, p in zip(query.detach().numpy(), points.detach().numpy()):
        idx = _split_query(cKDTree(p) if tree is None else tree, q, k)
        out.append(torch.from_numpy(idx.reshape(len(q), k)))
    return torch.stack(out).to(torch.long)


def gather_points(values: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``values [B, N, C]`` at ``idx [B, M]`` -> ``[B, M, C]``."""
    return torch.gather(values, 1, idx.unsqueeze(-1).expand(-1, -1, values.shape[-1]))


def group_points(values: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``values [B, N, C]`` at neighbour indices ``idx [B, M, k]`` -> ``[B, M, k, C]``."""
    batch, m, k = idx.shape
    flat = gather_points(values, idx.reshape(batch, m * k))
    return flat.reshape(batch, m, k, values.shape[-1])
