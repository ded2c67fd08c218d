"""Weighted Kabsch: the rigid motion that best maps weighted source points onto targets."""
from __future__ import annotations

import torch

from hregnet_core.sweep import deskew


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


def surface_normals(neighbours: torch.Tensor) -> torch.Tensor:
    """Unit normals ``[B, M, 3]`` of point neighbourhoods ``[B, M, k, 3]``: the direction of
    least spread of each (the eigenvector of the smallest eigenvalue of its covariance)."""
    with torch.autocast(neighbours.device.type, enabled=False):
        centred = neighbours.float() - neighbours.float().mean(dim=2, keepdim=True)
        covariance = torch.matmul(centred.transpose(2, 3), centred)
        return torch.linalg.eigh(covariance.double())[1][..., 0].to(torch.float32)


def plane_kabsch(src: torch.Tensor, dst: torch.Tensor, normals: torch.Tensor,
                 weights: torch.Tensor, scale_m: float, point_weight: float = 0.0,
                 iterations: int = 5) -> tuple[torch.Tensor, torch.Tensor]:
    """The rigid motion that moves ``src`` onto the planes through ``dst`` with ``normals``
    (point-to-plane): Gauss-Newton from no motion, ``iterations`` steps, each
    correspondence's weight times the Geman-McClure factor ``(s^2 / (s^2 + r^2))^2`` of its
    distance ``r`` from its plane under the pose before (``s = scale_m``). ``point_weight``
    adds that share of the point-to-point residual, which fixes the motion along directions
    that no plane constrains (a long flat road); at 0 those get a tiny damping only.

    Where correspondences are not the same surface point twice (keypoints that are not
    repeatable, a virtual point that blends neighbours), their offsets lie mostly along the
    surface, where a point-to-plane residual does not count them. ``src, dst, normals``:
    ``[B, N, 3]``, ``weights [B, N]`` (non-negative) -> R ``[B, 3, 3]``, t ``[B, 3]``.
    """
    with torch.autocast(src.device.type, enabled=False):  # Gauss-Newton in double
        p, q, n, w = (x.double() for x in (src, dst, normals, weights))
        batch = p.shape[0]
        eye3 = torch.eye(3, dtype=p.dtype, device=p.device)
        rot, trans = eye3.expand(batch, 3, 3), p.new_zeros(batch, 3)
        for _ in range(iterations):
            moved = torch.matmul(p, rot.transpose(1, 2)) + trans.unsqueeze(1)
            residual, along, used, jacobian = _plane_terms(moved, q, n, w, scale_m)
            hessian, gradient = _normal_equations(jacobian, used, along)
            if point_weight > 0:
                point_h, point_g = _point_terms(moved, residual, used)
                hessian = hessian + point_weight * point_h
                gradient = gradient + point_weight * point_g
            rot, trans = _turned(_gauss_newton_step(hessian, gradient), rot, trans)
        return rot.to(src.dtype), trans.to(src.dtype)


def sweep_plane_kabsch(src: torch.Tensor, src_fraction: torch.Tensor, dst: torch.Tensor,
                       dst_fraction: torch.Tensor, normals: torch.Tensor, weights: torch.Tensor,
                       start: tuple[torch.Tensor, ...], scale_m: float, point_weight: float,
                       iterations: int, prior: tuple[float, ...]) -> tuple[torch.Tensor, ...]:
    """``plane_kabsch`` with each scan's motion during its revolution solved with the pose.

    ``src`` and ``dst [B, N, 3]`` are as recorded, each point at ``src_fraction`` /
    ``dst_fraction [B, N]`` of its scan's revolution (``sweep.revolution_fraction``); the
    residual is that of the source, deskewed by its revolution's motion and moved by the
    pose, from the plane through the deskewed target point (``sweep.deskew``). ``start``:
    ``(R [B, 3, 3], t [B, 3], source twist [B, 6], target twist [B, 6])``, returned
    improved by ``iterations`` Gauss-Newton steps. ``prior`` (6: rad about x, y, z, then m
    along x, y, z) pulls each twist toward no motion: a revolution's motion of ``prior[i]``
    along component ``i`` costs what every correspondence 1 m off its plane costs.

    The motions show where a point is seen at other azimuths from the two scans, which the
    sensor's travel brings; a motion common to both scans shows little (the pose takes up
    most of it), so the prior decides much of it.
    """
    with torch.autocast(src.device.type, enabled=False):
        p0, q0, n, w, fs, fd = (x.double() for x in (src, dst, normals, weights, src_fraction,
                                                     dst_fraction))
        rot, trans, src_twist, dst_twist = (x.double() for x in start)
        precision = p0.new_tensor(prior) ** -2
        for _ in range(iterations):
            p, q = deskew(p0, fs, src_twist), deskew(q0, fd, dst_twist)
            moved = torch.matmul(p, rot.transpose(1, 2)) + trans.unsqueeze(1)
            residual, along, used, jacobian = _plane_terms(moved, q, n, w, scale_m)
            turned_normals = torch.matmul(n, rot)  # R^T n: the source's motion acts before R
            jacobian = torch.cat([
                jacobian, fs.unsqueeze(-1) * torch.cat([_cross(p, turned_normals),
                                                         turned_normals], dim=-1),
                -fd.unsqueeze(-1) * torch.cat([_cross(q, n), n], dim=-1)], dim=-1)
            hessian, gradient = _normal_equations(jacobian, used, along)
            point_h, point_g = _point_terms(moved, residual, used)
            hessian[:, :6, :6] += point_weight * point_h
            gradient[:, :6] += point_weight * point_g
            pull = used.sum(dim=1, keepdim=True) * precision  # [B, 6]
            for block, twist in ((slice(6, 12), src_twist), (slice(12, 18), dst_twist)):
                hessian[:, block, block] += torch.diag_embed(pull)
                gradient[:, block] += pull * twist
            step = _gauss_newton_step(hessian, gradient)
            rot, trans = _turned(step[:, :6], rot, trans)
            src_twist, dst_twist = src_twist + step[:, 6:12], dst_twist + step[:, 12:]
        return tuple(x.to(src.dtype) for x in (rot, trans, src_twist, dst_twist))


def _plane_terms(moved, dst, normals, weights, scale_m: float):
    """Point-to-plane residuals ``[B, N, 3]`` and their lengths along the normals ``[B, N]``,
    the robust (Geman-McClure) weights ``[B, N]`` and the Jacobian ``[B, N, 6]`` of the
    lengths for a small turn omega and shift t applied after the pose."""
    residual = moved - dst
    along = (residual * normals).sum(dim=-1)
    used = weights * (scale_m ** 2 / (scale_m ** 2 + along ** 2)) ** 2
    return residual, along, used, torch.cat([_cross(moved, normals), normals], dim=-1)


def _normal_equations(jacobian, weights, residual):
    """The weighted Gauss-Newton Hessian ``[B, D, D]`` and gradient ``[B, D]``."""
    weighted = jacobian * weights.unsqueeze(-1)
    return (torch.matmul(weighted.transpose(1, 2), jacobian),
            (weighted * residual.unsqueeze(-1)).sum(dim=1))


def _gauss_newton_step(hessian, gradient):
    """The step ``[B, D]`` that solves the damped normal equations."""
    size = hessian.shape[-1]
    damping = 1e-9 * hessian.diagonal(dim1=1, dim2=2).sum(-1).clamp_min(1e-12)
    return -torch.linalg.solve(
        hessian + damping[:, None, None] * torch.eye(size, dtype=hessian.dtype,
                                                     device=hessian.device), gradient)


def _turned(step, rot, trans):
    """The pose ``rot [B, 3, 3]``, ``trans [B, 3]`` after the step ``(omega, t) [B, 6]``."""
    turn = torch.linalg.matrix_exp(_skew(step[:, :3]))
    return (torch.matmul(turn, rot),
            torch.matmul(turn, trans.unsqueeze(-1)).squeeze(-1) + step[:, 3:6])


def _point_terms(moved: torch.Tensor, residual: torch.Tensor, weights: torch.Tensor):
    """The Gauss-Newton terms ``[B, 6, 6]``, ``[B, 6]`` of the weighted point-to-point
    residuals ``r = moved - dst`` for a small turn omega and shift t, from weighted moments:
    per point, d r / d(omega, t) = ``[-[m]x, I]``, so the Hessian's blocks are
    ``|m|^2 I - m m^T``, ``[m]x`` and ``I``, and the gradient is ``(m x r, r)``."""
    w = weights.unsqueeze(-1)
    total = weights.sum(dim=1)
    first = (w * moved).sum(dim=1)
    second = torch.matmul((w * moved).transpose(1, 2), moved)
    eye3 = torch.eye(3, dtype=moved.dtype, device=moved.device)
    turn_block = second.diagonal(dim1=1, dim2=2).sum(-1)[:, None, None] * eye3 - second
    cross_block = _skew(first)
    hessian = torch.cat([torch.cat([turn_block, cross_block], 2),
                         torch.cat([cross_block.transpose(1, 2),
                                    total[:, None, None] * eye3], 2)], 1)
    moments = torch.matmul((w * moved).transpose(1, 2), residual)  # sum of w m r^T
    turn = torch.stack([moments[:, 1, 2] - moments[:, 2, 1], moments[:, 2, 0] - moments[:, 0, 2],
                        moments[:, 0, 1] - moments[:, 1, 0]], dim=-1)  # sum of w m x r
    return hessian, torch.cat([turn, (w * residual).sum(dim=1)], dim=-1)


def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a x b`` over the last dimension (3), elementwise: faster than ``torch.cross`` on
    many short vectors."""
    a0, a1, a2 = a.unbind(-1)
    b0, b1, b2 = b.unbind(-1)
    return torch.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], dim=-1)


def _skew(v: torch.Tensor) -> torch.Tensor:
    """``[B, 3]`` -> the cross-product matrices ``[B, 3, 3]``."""
    zero = torch.zeros_like(v[:, 0])
    return torch.stack([torch.stack([zero, -v[:, 2], v[:, 1]], -1),
                        torch.stack([v[:, 2], zero, -v[:, 0]], -1),
                        torch.stack([-v[:, 1], v[:, 0], zero], -1)], 1)
