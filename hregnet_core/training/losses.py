"""Training losses: the paper's transformation, probabilistic chamfer and descriptor matching
losses, and a contrastive descriptor loss of this project's (``--descriptor-loss contrastive``)."""
from __future__ import annotations

import torch

from hregnet_core.network import transform_points
from hregnet_core.sampling import square_distance

FINE_INLIER_M = 0.5  # a fine virtual point this close to the truth counts as an inlier


def transformation_loss(out: dict, rot_gt: torch.Tensor, trans_gt: torch.Tensor,
                        alpha: float = 1.8, layers=(3, 2, 1)) -> torch.Tensor:
    """Mean over ``layers`` (the paper: all three) of ``|t - t_gt| + alpha |R^T R_gt - I|_F``,
    batch-averaged. ``rot_gt [B, 3, 3]``, ``trans_gt [B, 3]``.
    """
    eye = torch.eye(3, dtype=rot_gt.dtype, device=rot_gt.device)
    losses = []
    for layer in layers:
        rot, trans = out[f"rotation_{layer}"], out[f"translation_{layer}"]
        t_err = torch.linalg.norm(trans - trans_gt, dim=-1)
        r_err = torch.linalg.norm(torch.matmul(rot.transpose(1, 2), rot_gt) - eye, dim=(1, 2))
        losses.append((t_err + alpha * r_err).mean())
    return torch.stack(losses).mean()


def fine_matcher_loss(out: dict, src: dict, rot_gt: torch.Tensor, trans_gt: torch.Tensor,
                      inlier_m: float = FINE_INLIER_M, cap_m: float = 2.0) -> torch.Tensor:
    """A supervised loss on the fine matchers' outputs (this project's, not the paper's):
    mean over layers 2 and 1 of each virtual point's distance to where the ground truth puts
    its source keypoint (capped at ``cap_m``: a keypoint with no counterpart cannot do
    better), plus the binary cross-entropy of its confidence against whether that distance is
    below ``inlier_m``. The paper supervises the matchers only through the pose, which leaves
    their confidences free to trust keypoints that were not repeated."""
    losses = []
    for layer in (2, 1):
        truth = transform_points(src[f"xyz_{layer}"], rot_gt, trans_gt)
        error = torch.linalg.norm(out[f"corres_{layer}"].float() - truth, dim=-1)
        confidence = out[f"weights_{layer}"].float().clamp(1e-6, 1 - 1e-6)
        inlier = (error < inlier_m).float().detach()
        losses.append(error.clamp_max(cap_m).mean()
                      + torch.nn.functional.binary_cross_entropy(confidence, inlier))
    return torch.stack(losses).mean()


def perturbed_poses(rot: torch.Tensor, trans: torch.Tensor, max_m: float, max_deg: float,
                    generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Each pose ``rot [B, 3, 3]``, ``trans [B, 3]`` moved by its own random rigid motion, as a
    coarse layer might miss it: a rotation by up to ``max_deg`` about an axis near the vertical,
    then a translation of up to ``max_m`` in a direction near the horizontal (both magnitudes
    uniform; axis and direction with a third of the spread out of their plane)."""
    batch, kw = rot.shape[0], {"generator": generator, "dtype": rot.dtype}
    planar = torch.tensor([1.0, 1.0, 1 / 3], dtype=rot.dtype)
    vertical = torch.tensor([1 / 3, 1 / 3, 1.0], dtype=rot.dtype)

    def directions(scale):
        d = torch.randn(batch, 3, **kw) * scale
        return (d / torch.linalg.norm(d, dim=-1, keepdim=True)).to(rot.device)

    axis = directions(vertical)
    angle = torch.deg2rad((torch.rand(batch, **kw) * 2 - 1) * max_deg).to(rot.device)
    skew = torch.zeros(batch, 3, 3, dtype=rot.dtype, device=rot.device)
    skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
    delta = torch.linalg.matrix_exp((skew - skew.transpose(1, 2)) * angle[:, None, None])
    shift = directions(planar) * (torch.rand(batch, 1, **kw) * max_m).to(rot.device)
    return delta @ rot, (delta @ trans.unsqueeze(-1)).squeeze(-1) + shift


def probabilistic_chamfer_loss(src: dict, dst: dict, rot_gt, trans_gt, layer: int) -> torch.Tensor:
    """Keypoint repeatability: chamfer distance between the clouds' keypoints after the
    ground-truth motion, each term weighted by the pair's mean uncertainty (``log s + d / s``)."""
    src_xyz = transform_points(src[f"xyz_{layer}"], rot_gt, trans_gt)
    # The quadratic expansion can round a near-zero distance below zero; clamping it at 0
    # would give sqrt an infinite slope there and the step a NaN gradient.
    dist = square_distance(src_xyz, dst[f"xyz_{layer}"]).clamp_min(1e-12).sqrt()
    loss = 0.0
    for d, sig_a, sig_b, dim in ((dist, src[f"sigmas_{layer}"], dst[f"sigmas_{layer}"], 2),
                                 (dist, dst[f"sigmas_{layer}"], src[f"sigmas_{layer}"], 1)):
        nearest, idx = d.min(dim=dim)
        sigma = 0.5 * (sig_a + torch.gather(sig_b, 1, idx))
        loss = loss + (torch.log(sigma) + nearest / sigma).mean()
    return loss


def descriptor_matching_loss(src: dict, dst: dict, rot_gt, trans_gt, layer: int,
                             temperature: float = 0.1) -> torch.Tensor:
    """Soft correspondences from descriptor distances (softmax at ``temperature``) should
    land where the ground truth moves each source keypoint."""
    src_desc = torch.nn.functional.normalize(src[f"desc_{layer}"], dim=1).transpose(1, 2)
    dst_desc = torch.nn.functional.normalize(dst[f"desc_{layer}"], dim=1).transpose(1, 2)
    prob = torch.softmax(-square_distance(src_desc, dst_desc) / temperature, dim=-1)
    predicted = torch.matmul(prob, dst[f"xyz_{layer}"])
    target = transform_points(src[f"xyz_{layer}"], rot_gt, trans_gt)
    return torch.linalg.norm(predicted - target, dim=-1).mean()


def descriptor_contrastive_loss(src: dict, dst: dict, rot_gt, trans_gt, layer: int,
                                radius: float = 1.0, temperature: float = 0.1) -> torch.Tensor:
    """Each keypoint that has a counterpart in the other scan (its nearest keypoint there,
    after the ground-truth motion, lies within ``radius`` m) should pick that counterpart
    among all of them: cross-entropy over the cosine similarities at ``temperature``, both
    ways. Keypoints with no counterpart (out of overlap, not repeated) are left out, which the
    matching loss cannot do: it pulls every one of them towards a place it cannot match.
    """
    src_desc = torch.nn.functional.normalize(src[f"desc_{layer}"], dim=1).transpose(1, 2)
    dst_desc = torch.nn.functional.normalize(dst[f"desc_{layer}"], dim=1).transpose(1, 2)
    logits = torch.matmul(src_desc, dst_desc.transpose(1, 2)) / temperature
    with torch.no_grad():
        moved = transform_points(src[f"xyz_{layer}"], rot_gt, trans_gt)
        dist = square_distance(moved, dst[f"xyz_{layer}"]).clamp_min(0).sqrt()
    terms = []
    for scores, d in ((logits, dist), (logits.transpose(1, 2), dist.transpose(1, 2))):
        nearest, idx = d.min(dim=-1)
        keep = nearest < radius
        if keep.any():
            terms.append(torch.nn.functional.cross_entropy(scores[keep], idx[keep]))
    if not terms:
        return logits.sum() * 0.0
    return torch.stack(terms).mean()
