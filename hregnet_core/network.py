"""HRegNet (Lu et al., ICCV 2021): hierarchical keypoints, descriptors and matching.

Module and parameter names follow the authors' implementation so that their checkpoints
load with ``strict=True``. The 1x1 convolutions are applied as matrix products on
channels-last features ``[..., C]`` (``pointwise``): the same function, laid out so that the
reductions over channels and neighbours run over contiguous memory. Data path, top-down:
``FeatureExtraction`` (three layers of ``KeypointDetector`` + ``DescriptorExtractor``) on each
cloud, then ``CoarseMatcher`` on layer 3 and its pose, ``FineMatcher`` on layer 2 then layer
1, each refining the pose. Each pose is solved from the matcher's correspondences by the
network's ``solve`` (``PaperSolve``: the paper's weighted Kabsch).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from hregnet_core.kabsch import weighted_kabsch
from hregnet_core.runtime import onednn_bf16
from hregnet_core.sampling import (
    farthest_point_sample,
    fps_weights_from_sigmas,
    gather_points,
    group_points,
    knn,
    square_distance,
)

# (keypoints M, neighbours k, input feature channels, detector MLP widths, descriptor dim)
LAYERS = {
    1: (1024, 64, 0, (32, 32, 64), 64),
    2: (512, 32, 64, (64, 64, 128), 128),
    3: (256, 16, 128, (128, 128, 256), 256),
}
MATCH_K = 8


def conv2d_stack(widths: list[int]) -> nn.Sequential:
    """``Conv2d(1x1, no bias) -> BatchNorm2d -> ReLU`` per layer, on ``[B, C, M, k]``."""
    layers: list[nn.Module] = []
    for c_in, c_out in zip(widths[:-1], widths[1:]):
        layers += [nn.Conv2d(c_in, c_out, 1, bias=False), nn.BatchNorm2d(c_out), nn.ReLU()]
    return nn.Sequential(*layers)


def conv1d_block(c_in: int, c_out: int) -> nn.Sequential:
    """``Conv1d(1x1, bias) -> BatchNorm1d -> ReLU`` on ``[B, C, M]``."""
    return nn.Sequential(nn.Conv1d(c_in, c_out, 1), nn.BatchNorm1d(c_out), nn.ReLU())


def _batch_norm_last(bn: nn.modules.batchnorm._BatchNorm, x: torch.Tensor) -> torch.Tensor:
    """BatchNorm over the last dimension of ``[..., C]`` (statistics over all the others)."""
    if not bn.training:
        scale = bn.weight * torch.rsqrt(bn.running_var + bn.eps)
        return x * scale + (bn.bias - bn.running_mean * scale)
    bn.num_batches_tracked += 1
    flat = F.batch_norm(x.reshape(-1, x.shape[-1]), bn.running_mean, bn.running_var, bn.weight,
                        bn.bias, True, bn.momentum, bn.eps)
    return flat.view_as(x)


# oneDNN's linear + ReLU in one pass (CPU inference), or None where PyTorch lacks it
_LINEAR_RELU = (getattr(torch.ops.mkldnn, "_linear_pointwise", None)
                if torch.backends.mkldnn.is_available() else None)
# Whether that call takes bfloat16 on this CPU: without AVX-512 (e.g. many AMD EPYCs) oneDNN
# has no bf16 kernel and the fused call fails, while F.linear still computes in bf16.
_ONEDNN_BF16 = _LINEAR_RELU is not None and onednn_bf16()


def pointwise(stack: nn.Sequential, x: torch.Tensor, dtype: torch.dtype | None = None,
              own_input: bool = False, keep: bool = False) -> torch.Tensor:
    """Apply a stack of 1x1 convolutions, BatchNorms and ReLUs to channels-last ``[..., C]``.

    ``dtype`` (e.g. bfloat16, inference only) runs the convolutions in that precision and
    returns float32 (``keep``: in that precision). ``own_input``: ``x`` is the caller's
    scratch, which a ReLU may overwrite. In CPU inference a convolution followed directly
    by a ReLU (as after
    ``fold_batchnorm``) runs as one oneDNN call: the same products and sums, one pass over
    memory instead of three (bias copy, matrix product, ReLU).
    """
    if dtype is not None:
        x = x.to(dtype)
    fuse = (_LINEAR_RELU is not None and x.device.type == "cpu" and not torch.is_grad_enabled()
            and (x.dtype == torch.float32 or _ONEDNN_BF16))
    first = None if own_input and not torch.is_grad_enabled() else x
    layers = [layer for layer in stack if not isinstance(layer, nn.Identity)]
    skip_relu = False
    for i, layer in enumerate(layers):
        if isinstance(layer, (nn.Conv1d, nn.Conv2d)):
            weight, bias = layer.weight.flatten(1), layer.bias
            if dtype is not None:
                weight, bias = weight.to(dtype), None if bias is None else bias.to(dtype)
            skip_relu = fuse and i + 1 < len(layers) and isinstance(layers[i + 1], nn.ReLU)
            x = (_LINEAR_RELU(x, weight, bias, "relu", [], "") if skip_relu
                 else F.linear(x, weight, bias))
        elif isinstance(layer, nn.modules.batchnorm._BatchNorm):
            x = _batch_norm_last(layer, x)  # float32 parameters: back to dtype after
            x = x if dtype is None else x.to(dtype)
        elif isinstance(layer, nn.ReLU):
            if not skip_relu:
                x = F.relu(x, inplace=x is not first)  # in place on our own intermediates
            skip_relu = False
        else:
            x = layer(x)
    return x if dtype is None or keep else x.float()


def attend_sum(attention: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
    """Attention-weighted sum over neighbours: ``[B, M, k] x [B, M, k, C] -> [B, M, C]``."""
    return torch.matmul(attention.unsqueeze(-2), values).squeeze(-2)


class MixedPrecision:
    """A module whose 1x1-convolution MLPs may run in bfloat16: a faster, approximate
    inference. ``mlp_dtype`` None is exact float32; ``precision_stacks`` are the stacks
    that run in ``mlp_dtype``."""

    mlp_dtype: torch.dtype | None = None

    def precision_stacks(self) -> list[nn.Sequential]:
        """The 1x1-convolution stacks that run in ``mlp_dtype``."""
        raise NotImplementedError

    def set_mlp_dtype(self, dtype: torch.dtype | None, cast_weights: bool) -> None:
        """Run the MLPs in ``dtype``; ``cast_weights`` keeps the weights in it too (folded
        weights only: an unfolded BatchNorm stays float32), instead of a cast per call."""
        self.mlp_dtype = dtype
        if dtype is None or not cast_weights:
            return
        for stack in self.precision_stacks():
            for conv in stack:
                if isinstance(conv, (nn.Conv1d, nn.Conv2d)):
                    conv.to(dtype)


class ScalarHead(nn.Module):
    """The 1-D head C -> C -> C -> 1 used for saliency uncertainty and match confidence."""

    def __init__(self, channels: int):
        super().__init__()
        self.mlp1 = conv1d_block(channels, channels)
        self.mlp2 = conv1d_block(channels, channels)
        self.mlp3 = nn.Sequential(nn.Conv1d(channels, 1, 1))

    def head(self, feature: torch.Tensor) -> torch.Tensor:
        """Channels-last ``[B, M, C] -> [B, M]`` (before the output nonlinearity)."""
        for block in (self.mlp1, self.mlp2, self.mlp3):
            feature = pointwise(block, feature)
        return feature.squeeze(-1)


class KeypointDetector(ScalarHead, MixedPrecision):
    """Samples candidates, refines them by attention over their neighbours, scores them.

    Inputs: ``xyz [B, N, 3]``, ``features [B, C_in, N]`` or None, optional FPS weights
    ``[B, N]``. Outputs a dict with ``xyz [B, M, 3]``, ``sigmas [B, M]``,
    ``attentive_feature [B, C, M]``, and for the descriptor the channels-last grouped
    input ``grouped [B, M, k, C_in + 4]``, MLP output ``mlp_out [B, M, k, C]`` and attention
    ``attention [B, M, k]`` (the attentive map is ``mlp_out * attention``), and ``fps_idx [B, M]``.
    """

    def __init__(self, num_keypoints: int, k: int, in_channels: int, widths: tuple[int, ...],
                 knn_backend: str = "torch", fps_backend: str = "auto"):
        super().__init__(widths[-1])
        self.num_keypoints, self.k = num_keypoints, k
        self.knn_backend, self.fps_backend = knn_backend, fps_backend
        self.convs = conv2d_stack([in_channels + 4, *widths])

    def precision_stacks(self) -> list[nn.Sequential]:
        """The grouping convolutions."""
        return [self.convs]

    def forward(self, xyz, features=None, fps_weights=None, tree=None):
        """``xyz [B, N, 3]`` -> the dict above; ``tree``: a KD-tree of ``xyz`` for the kNN."""
        fps_idx = farthest_point_sample(xyz.detach(), self.num_keypoints, fps_weights,
                                        self.fps_backend)
        candidates = gather_points(xyz, fps_idx)
        neighbour_idx = knn(candidates.detach(), xyz.detach(), self.k, self.knn_backend, tree)
        neighbours = group_points(xyz, neighbour_idx)
        offsets = neighbours - candidates.unsqueeze(2)
        parts = [offsets, torch.linalg.norm(offsets, dim=-1, keepdim=True)]
        if features is not None:
            parts.append(group_points(features.transpose(1, 2), neighbour_idx))
        grouped = torch.cat(parts, dim=-1)
        if self.mlp_dtype is not None:  # cast once; the descriptor reads it too
            grouped = grouped.to(self.mlp_dtype)
        mlp_out = pointwise(self.convs, grouped, self.mlp_dtype, keep=True)
        attention = F.softmax(mlp_out.amax(dim=-1).float(), dim=-1)
        keypoints = attend_sum(attention, neighbours)
        attentive_feature = attend_sum(attention.to(mlp_out.dtype), mlp_out).float()
        sigmas = F.softplus(self.head(attentive_feature)) + 0.001
        return {"xyz": keypoints, "sigmas": sigmas,
                "attentive_feature": attentive_feature.transpose(1, 2), "grouped": grouped,
                "mlp_out": mlp_out, "attention": attention, "fps_idx": fps_idx}


class DescriptorExtractor(nn.Module, MixedPrecision):
    """Descriptor of each keypoint from its grouped neighbourhood and attentive map.

    ``grouped [B, M, k, C_in + 4]``, detector ``mlp_out [B, M, k, C]`` and ``attention
    [B, M, k]`` (attentive map = their product) -> ``[B, D, M]``.
    """

    def __init__(self, in_channels: int, widths: tuple[int, ...], desc_dim: int):
        super().__init__()
        c = widths[-1]
        self.convs = conv2d_stack([in_channels + 4, *widths])
        self.mlp1 = conv2d_stack([3 * c, widths[-2]])
        self.mlp2 = conv2d_stack([widths[-2], desc_dim])

    def precision_stacks(self) -> list[nn.Sequential]:
        """All three stacks."""
        return [self.convs, self.mlp1, self.mlp2]

    def forward(self, grouped, mlp_out, attention):
        """``grouped [B, M, k, C_in + 4]``, ``mlp_out [B, M, k, C]``, ``attention [B, M, k]``
        -> descriptors ``[B, D, M]``."""
        dtype = self.mlp_dtype
        x = pointwise(self.convs, grouped, dtype, keep=True)
        # mlp1 on [max over k (repeated), x, attentive map]: the 1x1 conv is linear, so apply
        # its three weight blocks separately, broadcast the max term and scale the attentive
        # term by the attention, instead of materialising the 3C-channel concatenation.
        conv = self.mlp1[0]
        w_max, w_x, w_att = conv.weight.flatten(1).to(x.dtype).split(x.shape[-1], dim=1)
        bias = None if conv.bias is None else conv.bias.to(x.dtype)
        attention = attention.to(x.dtype)
        if torch.is_grad_enabled():
            y = F.linear(x, w_x, bias) + F.linear(mlp_out, w_att) * attention.unsqueeze(-1)
            y = y + F.linear(x.amax(dim=2, keepdim=True), w_max)
        else:  # the same sums in place: two fewer passes over [B, M, k, C]
            y = F.linear(x, w_x, bias)
            y.addcmul_(F.linear(mlp_out, w_att), attention.unsqueeze(-1))
            y += F.linear(x.amax(dim=2, keepdim=True), w_max)
        y = pointwise(self.mlp1[1:], y, dtype, own_input=True, keep=True)
        return pointwise(self.mlp2, y, dtype, keep=True).amax(dim=2).float().transpose(1, 2)


class FeatureExtraction(nn.Module):
    """The three-layer keypoint/descriptor pyramid of one cloud.

    ``points [B, N, 3]`` -> dict with ``xyz_{1,2,3} [B, M, 3]``, ``sigmas_{1,2,3} [B, M]``,
    ``desc_{1,2,3} [B, D, M]`` (plus the attentive features and FPS indices per layer).
    """

    def __init__(self, knn_backend: str = "torch", fps_backend: str = "auto",
                 layer1_keypoints: int = 0):
        super().__init__()
        for layer, (m, k, c_in, widths, desc_dim) in LAYERS.items():
            if layer == 1:
                m = max(m, layer1_keypoints)
            self.add_module(f"detector_{layer}",
                            KeypointDetector(m, k, c_in, widths, knn_backend, fps_backend))
            self.add_module(f"desc_extractor_{layer}", DescriptorExtractor(c_in, widths, desc_dim))

    def forward(self, points, tree=None):
        """``tree``: optional KD-tree (or future of one) of ``points`` for layer 1's kNN.

        With more layer-1 keypoints than the paper's (``layer1_keypoints``), the next layer
        reads the first ``LAYERS[1][0]`` of them only: farthest point sampling picks its
        points in order, so those are the paper's keypoints, and layers 2 and 3 are the
        paper's (each keypoint's descriptor reads its own neighbourhood of input points, so
        the added ones are described as the paper's are)."""
        out: dict[str, torch.Tensor] = {}
        xyz, features, fps_weights = points, None, None
        for layer, (paper_m, *_) in LAYERS.items():
            det = getattr(self, f"detector_{layer}")(xyz, features, fps_weights,
                                                     tree if layer == 1 else None)
            desc = getattr(self, f"desc_extractor_{layer}")(det["grouped"], det["mlp_out"],
                                                            det["attention"])
            out.update({f"xyz_{layer}": det["xyz"], f"sigmas_{layer}": det["sigmas"],
                        f"desc_{layer}": desc, f"fps_idx_{layer}": det["fps_idx"],
                        f"attentive_feature_{layer}": det["attentive_feature"]})
            xyz, features = det["xyz"][:, :paper_m], det["attentive_feature"][..., :paper_m]
            fps_weights = fps_weights_from_sigmas(det["sigmas"][:, :paper_m]).detach()
        return out


def cosine_similarity(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``[B, N, C] x [B, M, C] -> [B, N, M]`` with HRegNet's ``+1e-6`` on the norm product."""
    norms = torch.linalg.norm(a, dim=-1).unsqueeze(2) * torch.linalg.norm(b, dim=-1).unsqueeze(1)
    return torch.matmul(a, b.transpose(1, 2)) / (norms + 1e-6)


def normalised_similarities(sim: torch.Tensor, cand_idx: torch.Tensor) -> list[torch.Tensor]:
    """Forward ``s_ij / max_m s_im`` and backward ``s_ij / max_m s_mj`` at the candidates.

    ``sim [B, N, M]``, ``cand_idx [B, N, k]`` -> two ``[B, N, k, 1]``.
    """
    forward = sim / (sim.max(dim=2, keepdim=True).values + 1e-6)
    backward = sim / (sim.max(dim=1, keepdim=True).values + 1e-6)
    return [torch.gather(s, 2, cand_idx).unsqueeze(-1) for s in (forward, backward)]


class _Matcher(ScalarHead, MixedPrecision):
    """Shared part of the coarse and fine matchers: candidate features -> point + confidence.

    The first 1x1 convolution sees, per source point and candidate, the concatenation
    ``[rel (3), |rel| (1), src xyz (3), cand xyz (3), src desc (D), cand desc (D), src sigma,
    cand sigma, (coarse: 4 similarities)]``. Being linear, it is applied part by part: the
    source-descriptor term once per source point (not k times), the candidate-descriptor
    term once per target point and then gathered, and one small product over the rest.
    The same function as the reference's concatenation, without its ``[B, N, k, 2D + 12]``
    tensor and with far fewer multiplications in the coarse matcher.
    """

    def __init__(self, in_channels: int, width: int):
        super().__init__(width)
        self.convs_1 = conv2d_stack([in_channels, width, width, width])

    def precision_stacks(self) -> list[nn.Sequential]:
        return [self.convs_1]

    @staticmethod
    def candidate_geometry(src_xyz, dst_xyz, src_sigmas, dst_sigmas, cand_idx):
        """The non-descriptor channels ``[B, N, k, 10]`` and ``[B, N, k, 2]`` (sigmas), and the
        candidates ``[B, N, k, 3]``."""
        k = cand_idx.shape[-1]
        cand_xyz = group_points(dst_xyz, cand_idx)
        src_xyz_k = src_xyz.unsqueeze(2).expand_as(cand_xyz)
        rel = cand_xyz - src_xyz_k
        geometry = torch.cat([rel, torch.linalg.norm(rel, dim=-1, keepdim=True), src_xyz_k,
                              cand_xyz], dim=-1)
        sigmas = torch.cat([src_sigmas[..., None, None].expand(-1, -1, k, 1),
                            group_points(dst_sigmas.unsqueeze(-1), cand_idx)], dim=-1)
        return geometry, sigmas, cand_xyz

    def first_layer(self, geometry, sigmas, extra, src_desc, dst_desc, cand_idx):
        """The first convolution (before its BatchNorm/ReLU) on the implicit concatenation.

        ``src_desc [B, D, N]``, ``dst_desc [B, D, M]``, ``extra [B, N, k, E]`` or None (the
        coarse matcher's similarities) -> ``[B, N, k, C]``.
        """
        conv, d = self.convs_1[0], src_desc.shape[1]
        weight, bias = conv.weight.flatten(1), conv.bias
        w_geo, w_src, w_cand, w_rest = weight.split([10, d, d, weight.shape[1] - 10 - 2 * d], dim=1)
        small = torch.cat([geometry, sigmas] + ([] if extra is None else [extra]), dim=-1)
        w_small = torch.cat([w_geo, w_rest], dim=1)
        src_d, dst_d = src_desc.transpose(1, 2), dst_desc.transpose(1, 2)
        if self.mlp_dtype is not None:
            cast = [t.to(self.mlp_dtype) for t in (small, w_small, src_d, w_src, dst_d, w_cand)]
            small, w_small, src_d, w_src, dst_d, w_cand = cast
            bias = None if bias is None else bias.to(self.mlp_dtype)
        y = F.linear(small, w_small, bias)
        y = y + F.linear(src_d, w_src).unsqueeze(2)
        return y + group_points(F.linear(dst_d, w_cand), cand_idx)

    def attend(self, first: torch.Tensor, cand_xyz: torch.Tensor):
        """First-layer output ``[B, N, k, C]``, candidates ``[B, N, k, 3]`` -> points
        ``[B, N, 3]``, weights ``[B, N]`` and the attention ``[B, N, k]`` over the
        candidates."""
        x = pointwise(self.convs_1[1:], first, self.mlp_dtype, own_input=True)
        attention = F.softmax(x.amax(dim=-1), dim=-1)
        points = attend_sum(attention, cand_xyz)
        weights = torch.sigmoid(self.head(attend_sum(attention, x)))
        return points, weights, attention


class Correspondences(NamedTuple):
    """A matcher's output for each source keypoint: its virtual point ``points [B, N, 3]``
    (the attention-weighted sum of its candidates) and confidence ``weights [B, N]``, the
    ``attention [B, N, k]`` over its ``MATCH_K`` candidates, the candidates ``candidates
    [B, N, k, 3]`` and their indices ``candidate_idx [B, N, k]`` in the target."""

    points: torch.Tensor
    weights: torch.Tensor
    attention: torch.Tensor
    candidates: torch.Tensor
    candidate_idx: torch.Tensor


class CoarseMatcher(_Matcher):
    """Layer-3 correspondences from descriptor-space candidates with similarity features.

    ``src_xyz [B, N, 3]``, ``src_desc [B, D, N]``, ``dst_xyz [B, M, 3]``, ``dst_desc [B, D, M]``,
    sigmas ``[B, N]``/``[B, M]`` -> ``corres_xyz [B, N, 3]``, ``weights [B, N]``.
    """

    def __init__(self, desc_dim: int = 256, width: int = 512):
        super().__init__(2 * desc_dim + 12 + 4, width)
        self.convs_2 = conv2d_stack([desc_dim + 4, desc_dim, desc_dim, desc_dim])

    def precision_stacks(self) -> list[nn.Sequential]:
        """The matching and the neighbour-aware stacks."""
        return [self.convs_1, self.convs_2]

    def neighbour_aware(self, xyz: torch.Tensor, desc: torch.Tensor) -> torch.Tensor:
        """Descriptor attended over the ``MATCH_K`` nearest keypoints:
        ``[B, M, 3], [B, D, M] -> [B, M, D]``."""
        idx = knn(xyz.detach(), xyz.detach(), MATCH_K)
        nb_desc = group_points(desc.transpose(1, 2), idx)
        rel = group_points(xyz, idx) - xyz.unsqueeze(2)
        x = torch.cat([nb_desc, rel, torch.linalg.norm(rel, dim=-1, keepdim=True)], dim=-1)
        attention = F.softmax(pointwise(self.convs_2, x, self.mlp_dtype).amax(dim=-1), dim=-1)
        return attend_sum(attention, nb_desc)

    def forward(self, src_xyz, src_desc, dst_xyz, dst_desc, src_sigmas, dst_sigmas,
                src_nb_desc=None, dst_nb_desc=None) -> Correspondences:
        """The layer's ``Correspondences``; ``*_nb_desc``: ``neighbour_aware`` precomputed."""
        src_d, dst_d = src_desc.transpose(1, 2), dst_desc.transpose(1, 2)
        cand_idx = torch.topk(square_distance(src_d, dst_d), MATCH_K, dim=-1,
                              largest=False, sorted=True).indices
        geometry, sigmas, cand_xyz = self.candidate_geometry(src_xyz, dst_xyz, src_sigmas,
                                                             dst_sigmas, cand_idx)
        if src_nb_desc is None:
            src_nb_desc = self.neighbour_aware(src_xyz, src_desc)
        if dst_nb_desc is None:
            dst_nb_desc = self.neighbour_aware(dst_xyz, dst_desc)
        plain = normalised_similarities(cosine_similarity(src_d, dst_d), cand_idx)
        aware = normalised_similarities(cosine_similarity(src_nb_desc, dst_nb_desc), cand_idx)
        similarities = torch.cat(plain + aware, dim=-1)
        first = self.first_layer(geometry, sigmas, similarities, src_desc, dst_desc, cand_idx)
        return Correspondences(*self.attend(first, cand_xyz), cand_xyz, cand_idx)


class FineMatcher(_Matcher):
    """Layer-2/1 correspondences among the spatially nearest target keypoints.

    Same signature as ``CoarseMatcher`` (``src_xyz`` already moved by the current estimate).
    """

    def __init__(self, desc_dim: int, knn_backend: str = "torch"):
        super().__init__(2 * desc_dim + 12, 2 * desc_dim)
        self.knn_backend = knn_backend

    def forward(self, src_xyz, src_desc, dst_xyz, dst_desc, src_sigmas,
                dst_sigmas) -> Correspondences:
        """The layer's ``Correspondences`` among the ``MATCH_K`` nearest targets."""
        cand_idx = knn(src_xyz.detach(), dst_xyz.detach(), MATCH_K, self.knn_backend)
        geometry, sigmas, cand_xyz = self.candidate_geometry(src_xyz, dst_xyz, src_sigmas,
                                                             dst_sigmas, cand_idx)
        first = self.first_layer(geometry, sigmas, None, src_desc, dst_desc, cand_idx)
        return Correspondences(*self.attend(first, cand_xyz), cand_xyz, cand_idx)


def transform_points(xyz: torch.Tensor, rot: torch.Tensor, trans: torch.Tensor) -> torch.Tensor:
    """``R x + t`` for ``xyz [B, N, 3]``, ``rot [B, 3, 3]``, ``trans [B, 3]``."""
    return torch.matmul(xyz, rot.transpose(1, 2)) + trans.unsqueeze(1)


def compose(d_rot: torch.Tensor, d_trans: torch.Tensor, rot: torch.Tensor,
            trans: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The pose increment ``d_rot [B, 3, 3]``, ``d_trans [B, 3]`` after the pose ``rot``,
    ``trans``: ``(R [B, 3, 3], t [B, 3])``."""
    return (torch.matmul(d_rot, rot),
            torch.matmul(d_rot, trans.unsqueeze(-1)).squeeze(-1) + d_trans)


@dataclass(frozen=True)
class PaperSolve:
    """How ``HRegNet`` solves each layer's pose from its matcher's ``Correspondences``, as
    the paper does: one weighted SVD (``weighted_kabsch``) of the virtual points, for the
    coarse layer's pose and for each fine layer's increment; nothing read of a scan beyond
    its pyramid. Training uses it.

    The network's one seam: an inference may pass another solve that overrides these
    methods (``solvers.CandidateSolve`` solves again from the matchers' candidates).
    """

    def pyramid_extras(self, pyramid: dict, points: torch.Tensor, knn_backend: str,
                       tree=None) -> dict:
        """What the solve reads of a scan beyond ``FeatureExtraction``'s ``pyramid`` of its
        ``points [B, N, 3]`` (``HRegNet.extract`` adds it): nothing."""
        return {}

    def coarse_pose(self, src_xyz: torch.Tensor, coarse: Correspondences):
        """The coarse layer's pose ``(R [B, 3, 3], t [B, 3])`` of the keypoints ``src_xyz
        [B, N, 3]`` from the coarse matcher's ``coarse`` correspondences."""
        return weighted_kabsch(src_xyz, coarse.points, coarse.weights)

    def fine_pose(self, network: HRegNet, layer: int, src: dict, dst: dict,
                  rot: torch.Tensor, trans: torch.Tensor, out: dict):
        """Fine ``layer``'s pose from the pose so far ``rot [B, 3, 3]``, ``trans [B, 3]``:
        the layer's matcher from that pose (``HRegNet.fine_match``), then the pose
        increment of the moved keypoints (``fine_increment``). Returns the pose and the
        ``Correspondences`` that gave it; ``out``: where a solve writes outputs of its own."""
        moved, matched = network.fine_match(layer, src, dst, rot, trans)
        return (*compose(*self.fine_increment(moved, matched), rot, trans), matched)

    def fine_increment(self, moved: torch.Tensor, matched: Correspondences):
        """A fine layer's pose increment ``(R [B, 3, 3], t [B, 3])`` of its keypoints
        ``moved [B, N, 3]`` by the pose so far, from the layer's ``matched``
        correspondences."""
        return weighted_kabsch(moved, matched.points, matched.weights)


class HRegNet(nn.Module):
    """The full network; ``HRegNet()`` is the paper's KITTI configuration with exact FPS.

    ``knn_backend`` (``torch``/``kdtree``) and ``fps_backend`` (``auto``/``torch``/``numba``
    exact, ``bucket`` approximate for layer 1) choose implementations, not the architecture.
    ``layer1_keypoints`` above the paper's 1024 samples that many layer-1 keypoints for layer
    1's matching, and the paper's first 1024 for layers 2 and 3 (``FeatureExtraction``; an
    inference choice for the point-to-plane solve, which more correspondences steady).
    ``solve`` solves each layer's pose from its matcher's correspondences: the paper's
    (``PaperSolve``) or another (``solvers.CandidateSolve``).

    ``forward(src [B, N, 3], dst [B, N, 3])`` returns ``rotation_{1,2,3} [B, 3, 3]`` and
    ``translation_{1,2,3} [B, 3]`` (layer 3 = coarse, layer 1 = final), mapping src into dst.
    """

    def __init__(self, knn_backend: str = "torch", fps_backend: str = "auto",
                 layer1_keypoints: int = 0, solve: PaperSolve = PaperSolve()):
        super().__init__()
        self.solve, self.knn_backend = solve, knn_backend
        self.feature_extraction = FeatureExtraction(knn_backend, fps_backend, layer1_keypoints)
        self.coarse_corres = CoarseMatcher(LAYERS[3][4])
        self.fine_corres_2 = FineMatcher(LAYERS[2][4], knn_backend)
        self.fine_corres_1 = FineMatcher(LAYERS[1][4], knn_backend)

    def extract(self, points: torch.Tensor, tree=None) -> dict:
        """One scan's feature pyramid ``[1, N, 3]`` -> ``FeatureExtraction``'s dict plus the
        coarse layer's neighbour-aware descriptors ``nb_desc_3`` and what the solve reads
        (``PaperSolve.pyramid_extras``): all that ``match`` reads of a scan, so that a
        scan's pyramid is computed once and serves every pair. ``tree``: a KD-tree of
        ``points`` for layer 1's kNN (the kdtree backend)."""
        pyramid = self.feature_extraction(points, tree)
        pyramid["nb_desc_3"] = self.coarse_corres.neighbour_aware(pyramid["xyz_3"],
                                                                 pyramid["desc_3"])
        pyramid.update(self.solve.pyramid_extras(pyramid, points, self.knn_backend, tree))
        return pyramid

    def set_precision(self, features: torch.dtype | None, matchers: torch.dtype | None,
                      cast_weights: bool = True) -> None:
        """The dtype of the feature extractor's and of the matchers' MLPs (None: exact
        float32; bfloat16 where the hardware runs it natively is faster and approximate)."""
        for matcher in (self.coarse_corres, self.fine_corres_2, self.fine_corres_1):
            matcher.set_mlp_dtype(matchers, cast_weights)
        for layer in LAYERS:
            for part in ("detector", "desc_extractor"):
                getattr(self.feature_extraction, f"{part}_{layer}").set_mlp_dtype(features,
                                                                                   cast_weights)

    def match(self, src: dict, dst: dict) -> dict:
        """Coarse-to-fine registration of two feature pyramids (see ``extract``)."""
        coarse = self.coarse_corres(
            src["xyz_3"], src["desc_3"], dst["xyz_3"], dst["desc_3"], src["sigmas_3"],
            dst["sigmas_3"], src.get("nb_desc_3"), dst.get("nb_desc_3"))
        rot, trans = self.solve.coarse_pose(src["xyz_3"], coarse)
        out = {"rotation_3": rot, "translation_3": trans, "weights_3": coarse.weights}
        self.fine_layers(src, dst, rot, trans, (2, 1), out)
        return out

    def fine_layers(self, src: dict, dst: dict, rot: torch.Tensor, trans: torch.Tensor,
                    layers=(2, 1), out: dict | None = None):
        """The fine layers ``layers`` in turn, from the pose ``rot [B, 3, 3]``, ``trans
        [B, 3]`` (``match`` starts them from the coarse layer's): the final pose, with each
        layer's pose, weights and virtual points ``corres`` written into ``out``."""
        out = {} if out is None else out
        for layer in layers:
            rot, trans, matched = self.solve.fine_pose(self, layer, src, dst, rot, trans, out)
            out.update({f"rotation_{layer}": rot, f"translation_{layer}": trans,
                        f"weights_{layer}": matched.weights, f"corres_{layer}": matched.points})
        return rot, trans

    def fine_match(self, layer: int, src: dict, dst: dict, rot: torch.Tensor,
                   trans: torch.Tensor) -> tuple[torch.Tensor, Correspondences]:
        """Fine ``layer``'s matcher on the source keypoints moved by the pose ``rot
        [B, 3, 3]``, ``trans [B, 3]``: the moved keypoints ``[B, N, 3]`` and their
        ``Correspondences`` among the target's."""
        moved = transform_points(src[f"xyz_{layer}"], rot, trans)
        matcher = getattr(self, f"fine_corres_{layer}")
        return moved, matcher(moved, src[f"desc_{layer}"], dst[f"xyz_{layer}"],
                              dst[f"desc_{layer}"], src[f"sigmas_{layer}"],
                              dst[f"sigmas_{layer}"])

    def forward(self, src, dst):
        """``src, dst [B, N, 3]`` -> the poses of every layer (see the class)."""
        return self.match(self.extract(src), self.extract(dst))


@torch.no_grad()
def fold_batchnorm(model: nn.Module) -> nn.Module:
    """Fold every eval-mode BatchNorm into the 1x1 convolution before it, in place.

    For inference only: the result computes the same function (up to rounding) with one
    fewer pass over each feature map, and no longer loads official checkpoints.
    """
    for seq in [m for m in model.modules() if isinstance(m, nn.Sequential)]:
        for i in range(len(seq) - 1):
            conv, bn = seq[i], seq[i + 1]
            if (isinstance(conv, (nn.Conv1d, nn.Conv2d))
                    and isinstance(bn, (nn.BatchNorm1d, nn.BatchNorm2d))):
                scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
                shape = (-1,) + (1,) * (conv.weight.dim() - 1)
                bias = conv.bias if conv.bias is not None else torch.zeros_like(bn.running_mean)
                fused = type(conv)(conv.in_channels, conv.out_channels, 1, bias=True,
                                   device=conv.weight.device, dtype=conv.weight.dtype)
                fused.weight.copy_(conv.weight * scale.view(shape))
                fused.bias.copy_((bias - bn.running_mean) * scale + bn.bias)
                seq[i], seq[i + 1] = fused, nn.Identity()
    return model
