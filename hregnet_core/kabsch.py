"""Weighted Kabsch: the rigid motion that best maps weighted source points onto targets."""
from __future__ import annotations

import torch


def weighted_kabsch(src: torch.Tensor, dst: torch.Tensor,
                    weights: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Solve ``dst ~ R src + t`` in the weighted least-squares sense.

    Confidences are normalised to sum 1 with a ``+1e-4`` denominator, and the weighted
    centroids are divided once more by ``sum(w) + 1e-4`` (HRegNet's convention, which the
    parity fixture reproduces to 1e-5). Degenerate input (all-zero weights, collinear
    points) gives a finite proper rotation, never NaN.

    Args:
        src, dst: ``[B, N, 3]``; weights: ``[B, N]`` (non-negative).
    Returns:
        R ``[B, 3, 3]`` with det +1, t ``[B, 3]``.
    """
    with torch.autocast(src.device.type, enabled=False):  # SVD needs full precision
        return _kabsch(*(x if x.dtype in (torch.float32, torch.float64) else x.float()
                         for x in (src, dst, weights)))


def _kabsch(src, dst, weights):
    w = weights / (weights.sum(dim=1, keepdim=True) + 1e-4)
    centroid_denominator = w.sum(dim=1, keepdim=True).unsqueeze(-1) + 1e-4
    src_mean = (w.unsqueeze(-1) * src).sum(dim=1, keepdim=True) / centroid_denominator
    dst_mean = (w.unsqueeze(-1) * dst).sum(dim=1, keepdim=True) / centroid_denominator
    src_c = src - src_mean
    dst_c = dst - dst_mean
    h = torch.matmul((w.unsqueeze(-1) * src_c).transpose(1, 2), dst_c)
    u, _, vh = torch.linalg.svd(h)
    v = vh.transpose(1, 2)
    det = torch.linalg.det(torch.matmul(v, u.transpose(1, 2)))
    diag = torch.ones_like(h[:, 0])
    diag = torch.cat([diag[:, :2], torch.where(det < 0, -1.0, 1.0).to(h.dtype).unsqueeze(-1)], 1)
    rot = torch.matmul(v * diag.unsqueeze(1), u.transpose(1, 2))
    trans = dst_mean.squeeze(1) - torch.matmul(rot, src_mean.transpose(1, 2)).squeeze(-1)
    return rot, trans


def robust_kabsch(src: torch.Tensor, dst: torch.Tensor, weights: torch.Tensor, scale_m: float,
                  iterations: int = 5, start: tuple[torch.Tensor, torch.Tensor] | None = None
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    """From ``start`` (default: ``weighted_kabsch`` of the same input), the weighted Kabsch
    solved again ``iterations`` times with each correspondence's weight times the
    Geman-McClure factor ``(s^2 / (s^2 + r^2))^2`` of its residual ``r`` under the pose
    before (iteratively reweighted least squares; ``s = scale_m``).

    A correspondence ``s`` off keeps a quarter of its weight, one ``3 s`` off a hundredth:
    a minority of confident outliers no longer pulls the pose, which a single weighted SVD
    follows. Same shapes as ``weighted_kabsch``; ``start``: ``(R [B, 3, 3], t [B, 3])``.
    """
    rot, trans = weighted_kabsch(src, dst, weights) if start is None else start
    for _ in range(iterations):
        moved = torch.matmul(src, rot.transpose(1, 2)) + trans.unsqueeze(1)
        squared = ((moved - dst) ** 2).sum(dim=-1)
        factor = (scale_m ** 2 / (scale_m ** 2 + squared)) ** 2
        rot, trans = weighted_kabsch(src, dst, weights * factor)
    return rot, trans
