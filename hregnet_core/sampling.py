"""Farthest point sampling, k nearest neighbours and gathering, on batched tensors.

The exact samplers reproduce the reference computation bit for bit (indices start at 0,
ties go to the lowest index). Neighbour search has two backends with the same result up
to ties: ``"torch"`` (distance matrix + top-k, any device, what the reference does) and
``"kdtree"`` (scipy's cKDTree, CPU only, much faster for large clouds).
"""
from __future__ import annotations

import torch


def farthest_point_sample(points: torch.Tensor, num_samples: int,
                          weights: torch.Tensor | None = None) -> torch.Tensor:
    """Exact (weighted) farthest point sampling.

    Args:
        points: ``[B, N, 3]``.
        num_samples: M.
        weights: optional ``[B, N]``; the squared distance of each point is multiplied by
            its weight before the running minimum (weighted FPS of HRegNet's layers 2, 3).
    Returns:
        ``[B, M]`` int64 indices into ``points``, the first one 0.
    """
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


def knn(query: torch.Tensor, points: torch.Tensor, k: int, backend: str = "torch") -> torch.Tensor:
    """Indices of the k nearest ``points`` of each query, nearest first.

    Args:
        query: ``[B, M, C]``; points: ``[B, N, C]``.
        backend: ``"torch"`` or ``"kdtree"`` (CPU, C = 3 typical; no gradient needed).
    Returns:
        ``[B, M, k]`` int64.
    """
    if backend == "kdtree" and query.device.type == "cpu":
        return _knn_kdtree(query, points, k)
    return torch.topk(square_distance(query, points), k, dim=-1, largest=False, sorted=True).indices


def _knn_kdtree(query: torch.Tensor, points: torch.Tensor, k: int) -> torch.Tensor:
    from scipy.spatial import cKDTree

    out = []
    for q, p in zip(query.detach().numpy(), points.detach().numpy()):
        _, idx = cKDTree(p).query(q, k=k, workers=-1)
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
