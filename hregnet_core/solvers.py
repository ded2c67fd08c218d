"""The pose solves beyond the paper's, and ``CandidateSolve``, the network's solve with them.

The paper solves each layer's pose by one weighted SVD over its virtual points
(``kabsch.weighted_kabsch``, in ``network.PaperSolve``). These solve it again from the
matchers' candidates: robustly (``candidate_pose``), from the consensus of three-point
hypotheses (``consensus_pose``, kept by ``more_agreed``), point-to-plane (``plane_pose``) and
with each scan's motion during its revolution (``sweep_pose``). ``CandidateSolve`` chooses
among them and is given to ``network.HRegNet`` as its ``solve``; their tuned values are one
frozen ``SolverSettings`` that it carries: a study passes a variant, never edits these.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from hregnet_core.kabsch import (
    plane_kabsch,
    robust_kabsch,
    surface_normals,
    sweep_plane_kabsch,
    weighted_kabsch,
)
from hregnet_core.network import Correspondences, HRegNet, PaperSolve, compose
from hregnet_core.sampling import group_points, knn
from hregnet_core.sweep import deskew, revolution_fraction


@dataclass(frozen=True)
class SolverSettings:
    """The tuned values of the solves here, each chosen on the validation drives.

    - ``coarse_robust_iterations``, ``fine_robust_iterations``: the reweighting passes of
      ``candidate_pose`` in the coarse layer and in each fine layer (chosen with their scales).
    - ``consensus_m``: a hypothesis of ``consensus_pose`` agrees with a keypoint when it puts
      the keypoint within this of one of its candidates (set beforehand); ``consensus_seed``
      seeds the hypotheses' draws; ``consensus_even_share``: the share of them drawn with
      every keypoint as likely (0.5 with 2000 hypotheses, chosen on the validation and
      dense-town drives' pairs that turn 35 deg or more at gaps 15 and 20, where 1000 drawn
      by confidence alone missed more).
    - ``normal_k``: the input points whose spread gives a keypoint's normal
      (``keypoint_normals``); ``plane_point_weight``: the point-to-point share of the plane
      solve (0.001, not 0.01: with planes from both scans' normals and 2048 keypoints it
      halves the tilt that the share adds, as layer-1 keypoints are not repeatable and their
      offsets along the surface turn the pose, and still pins what no plane constrains);
      ``plane_iterations``: its Gauss-Newton steps; ``plane_pass_scales``: layer 1's matcher
      runs, each with its robust scale as a multiple of ``plane_m``.
    - ``sweep_prior``: with ``solve_revolution``, the pull of each scan's revolution motion
      toward none (rad about x, y, z, m along x, y, z: ``kabsch.sweep_plane_kabsch``'s
      ``prior``): a car's roll and pitch rates are small, its yaw rate and speed are not.
    """

    coarse_robust_iterations: int = 8
    fine_robust_iterations: int = 5
    consensus_m: float = 1.5
    consensus_seed: int = 0
    consensus_even_share: float = 0.5
    normal_k: int = 32
    plane_point_weight: float = 0.001
    plane_iterations: int = 5
    plane_pass_scales: tuple[float, ...] = (4.0, 2.0, 1.0)
    sweep_prior: tuple[float, ...] = (0.05, 0.05, 1.0, 10.0, 10.0, 10.0)


SHIPPED = SolverSettings()


def candidate_pose(src_xyz, weights, attention, cand_xyz, scale_m: float, start,
                   iterations: int):
    """A layer's pose solved again from every candidate rather than from the virtual points.

    The paper solves one weighted SVD over the virtual points ``[B, N, 3]``, each the
    attention-weighted blend of a keypoint's ``MATCH_K`` candidates ``cand_xyz [B, N, k, 3]``
    (descriptor-space neighbours in the coarse layer, spatial ones in the fine layers); a
    blend of a right and a wrong candidate lies between them, right for neither. Here each
    candidate is a correspondence of its own, weighted by its keypoint's confidence
    ``weights [B, N]`` times its ``attention [B, N, k]`` (the same total weight per
    keypoint), solved by ``kabsch.robust_kabsch`` at ``scale_m`` from ``start`` (the paper's
    pose) for ``iterations`` passes.
    """
    points = src_xyz.unsqueeze(2).expand_as(cand_xyz).flatten(1, 2)
    return robust_kabsch(points, cand_xyz.flatten(1, 2),
                         (weights.unsqueeze(-1) * attention).flatten(1), scale_m, iterations,
                         start)


def more_agreed(src_xyz, cand_xyz, pose, other, inlier_m: float = SHIPPED.consensus_m):
    """``pose`` (``(R [B, 3, 3], t [B, 3])``), or ``other`` where more keypoints agree with it
    (``agreement`` at ``inlier_m``). The coarse robust solve's pose is kept only where no
    fewer keypoints agree with it than with its start (chosen on the dense-town sharp-turn
    validation drives): at 6 m the confident wrong matches can pull a right start away."""
    agreed = [agreement(r.unsqueeze(1), t.unsqueeze(1), src_xyz, cand_xyz, inlier_m)[:, 0]
              for r, t in (pose, other)]
    wins = agreed[1] > agreed[0]
    return (torch.where(wins[:, None, None], other[0], pose[0]),
            torch.where(wins[:, None], other[1], pose[1]))


def agreement(rot: torch.Tensor, trans: torch.Tensor, src_xyz: torch.Tensor,
              cand_xyz: torch.Tensor, inlier_m: float) -> torch.Tensor:
    """How many keypoints each pose puts within ``inlier_m`` of one of their candidates:
    poses ``rot [B, H, 3, 3]``, ``trans [B, H, 3]``, keypoints ``src_xyz [B, N, 3]``,
    candidates ``cand_xyz [B, N, k, 3]`` -> ``[B, H]``."""
    moved = torch.einsum("bhij,bnj->bhni", rot, src_xyz) + trans.unsqueeze(2)
    # |a - b|^2 expanded: no [B, H, N, k, 3] difference tensor (2.4x faster on the CPU)
    squared = ((moved ** 2).sum(dim=-1, keepdim=True) + (cand_xyz ** 2).sum(dim=-1).unsqueeze(1)
               - 2 * torch.einsum("bhni,bnki->bhnk", moved, cand_xyz))
    return (squared < inlier_m ** 2).any(dim=-1).sum(dim=-1)


def consensus_pose(src_xyz, weights, attention, cand_xyz, hypotheses: int,
                   inlier_m: float = SHIPPED.consensus_m,
                   even_share: float = SHIPPED.consensus_even_share,
                   seed: int = SHIPPED.consensus_seed):
    """The pose that most coarse keypoints agree with (``agreement``) among ``hypotheses``
    rigid fits of three candidate correspondences each, with its agreement: ``(R [B, 3, 3],
    t [B, 3], [B])``. ``even_share`` of the fits (rounded down) draw their correspondences
    with every keypoint as likely (by ``attention [B, N, k]`` alone), the others in
    proportion to their weights (keypoint confidence ``weights [B, N]`` times ``attention``,
    as ``candidate_pose`` weighs them). The draws are seeded by ``seed``: a pair registers
    the same every time.

    Hypothesise-and-verify (RANSAC, Fischler and Bolles 1981) over the coarse matcher's
    candidates: the weighted solves follow the confident majority, which at a sharp turn
    can be wrong while a third of the keypoints still have their true match among their
    candidates; those keypoints are often not the confident ones, hence the even draws."""
    even = int(hypotheses * even_share)
    draws = (((weights.unsqueeze(-1) * attention).flatten(1).float(), hypotheses - even, seed),
             (attention.flatten(1).float(), even, seed + 1))
    fits = [_three_point_fits(src_xyz, flat, cand_xyz, count, draw_seed)
            for flat, count, draw_seed in draws if count]
    rot, trans = (torch.cat(parts, dim=1) for parts in zip(*fits))
    agreed = agreement(rot, trans, src_xyz, cand_xyz, inlier_m)
    best = agreed.argmax(dim=1)
    pick = torch.arange(rot.shape[0], device=rot.device)
    return rot[pick, best], trans[pick, best], agreed[pick, best]


def _three_point_fits(src_xyz, flat, cand_xyz, count: int, seed: int):
    """``count`` rigid fits ``(R [B, count, 3, 3], t [B, count, 3])``, each of three of the
    candidate correspondences ``src_xyz [B, N, 3]`` -> ``cand_xyz [B, N, k, 3]`` drawn in
    proportion to ``flat [B, N * k]`` (seeded: a pair registers the same every time)."""
    batch = cand_xyz.shape[0]
    cdf = torch.cumsum(flat, dim=1)
    generator = torch.Generator(device=flat.device).manual_seed(seed)
    draws = torch.rand(batch, count * 3, generator=generator, device=flat.device)
    picks = torch.searchsorted(cdf, draws * cdf[:, -1:]).clamp(max=flat.shape[1] - 1)
    points = src_xyz.unsqueeze(2).expand_as(cand_xyz).flatten(1, 2)
    gather = lambda x: torch.gather(x, 1, picks.unsqueeze(-1).expand(-1, -1, 3))  # noqa: E731
    fit = [gather(x).reshape(batch * count, 3, 3) for x in (points, cand_xyz.flatten(1, 2))]
    rot, trans = weighted_kabsch(*fit, torch.ones_like(fit[0][..., 0]))
    return rot.reshape(batch, count, 3, 3), trans.reshape(batch, count, 3)


def keypoint_normals(keypoints: torch.Tensor, points: torch.Tensor, knn_backend: str = "torch",
                     tree=None, k: int = SHIPPED.normal_k) -> torch.Tensor:
    """The surface normal ``[B, M, 3]`` at each keypoint ``[B, M, 3]``: that of its ``k``
    nearest input ``points [B, N, 3]`` (``tree``: as ``sampling.knn``'s)."""
    return surface_normals(group_points(points, knn(keypoints, points, k, knn_backend, tree)))


def symmetric_normals(cand_normals: torch.Tensor, src_normals: torch.Tensor,
                      rot: torch.Tensor) -> torch.Tensor:
    """The normal of each correspondence's plane from both scans' surfaces: the unit mean of
    the target's normal at each candidate ``cand_normals [B, N, k, 3]`` and the source's at
    its keypoint ``src_normals [B, N, 3]`` turned by the pose ``rot [B, 3, 3]``, the latter
    flipped to the former's side (an eigenvector's sign is arbitrary). A symmetric
    point-to-plane residual (as Rusinkiewicz's symmetric ICP, 2019): neither scan's
    normal alone, each estimated from a few LiDAR rings, decides the plane."""
    turned = torch.matmul(src_normals, rot.transpose(1, 2)).unsqueeze(2)
    side = torch.where((turned * cand_normals).sum(dim=-1, keepdim=True) < 0, -1.0, 1.0)
    return F.normalize(cand_normals + side * turned, dim=-1)


def plane_pose(src_xyz, weights, attention, cand_xyz, cand_normals, scale_m: float,
               settings: SolverSettings = SHIPPED):
    """A fine layer's pose solved point-to-plane from every candidate.

    As ``candidate_pose``, each of a keypoint's ``MATCH_K`` candidates ``cand_xyz [B, N, k,
    3]`` is a correspondence weighted by the keypoint's confidence ``weights [B, N]`` times
    its ``attention [B, N, k]``, but its residual is the distance from the plane through the
    candidate with the target's surface normal there (``cand_normals [B, N, k, 3]``):
    ``kabsch.plane_kabsch`` at ``scale_m``, with ``settings.plane_point_weight`` of the
    point-to-point residual, for ``settings.plane_iterations`` steps. Layer 1's keypoints are
    not repeatable (a moved source keypoint lies about a metre from the nearest target
    keypoint, mostly along the surface), which a point-to-point solve counts as error and a
    point-to-plane one does not.
    """
    points = src_xyz.unsqueeze(2).expand_as(cand_xyz).flatten(1, 2)
    return plane_kabsch(points, cand_xyz.flatten(1, 2), cand_normals.flatten(1, 2),
                        (weights.unsqueeze(-1) * attention).flatten(1), scale_m,
                        settings.plane_point_weight, settings.plane_iterations)


def sweep_pose(src_xyz, src_fraction, weights, attention, cand_xyz, cand_fraction,
               cand_normals, start: tuple, scale_m: float,
               settings: SolverSettings = SHIPPED):
    """``plane_pose`` with each scan's motion during its revolution solved too: the source
    keypoints ``src_xyz [B, N, 3]`` and the candidates ``cand_xyz [B, N, k, 3]`` as recorded,
    at ``src_fraction [B, N]`` and ``cand_fraction [B, N, k]`` of their revolutions
    (``kabsch.sweep_plane_kabsch`` from ``start``, with ``settings.sweep_prior``). Returns the pose
    and the two revolutions' twists."""
    points = src_xyz.unsqueeze(2).expand_as(cand_xyz).flatten(1, 2)
    fractions = src_fraction.unsqueeze(2).expand_as(cand_fraction).flatten(1, 2)
    return sweep_plane_kabsch(points, fractions, cand_xyz.flatten(1, 2),
                              cand_fraction.flatten(1, 2), cand_normals.flatten(1, 2),
                              (weights.unsqueeze(-1) * attention).flatten(1), start, scale_m,
                              settings.plane_point_weight, settings.plane_iterations,
                              settings.sweep_prior)


@dataclass(frozen=True)
class CandidateSolve(PaperSolve):
    """The network's pose solve with the solves here beyond the paper's (an inference
    choice: ``registrar.Registrar`` builds it from its configuration; each at 0 or False
    leaves that part of the paper's ``PaperSolve``).

    - ``coarse_robust_m`` and ``fine_robust_m`` above 0 solve the coarse layer's and each
      fine layer's pose again from the candidates at that scale, from the paper's pose
      (``candidate_pose``).
    - ``coarse_hypotheses`` above 0 (with ``coarse_robust_m``) starts the coarse robust solve
      from the consensus of that many three-correspondence hypotheses where more keypoints
      agree with it than with the weighted SVD's pose (``consensus_pose``), and keeps that
      start where more agree with it than with the solve's pose (``more_agreed``).
    - ``plane_m`` above 0 solves layer 1's pose point-to-plane instead, at that scale, its
      matcher run once per ``settings.plane_pass_scales`` (``plane_pose``); each scan's
      pyramid then holds the layer-1 normals ``normals_1`` that it needs
      (``keypoint_normals``).
    - ``solve_revolution`` (with ``plane_m``) takes the scans as a moving spinning LiDAR
      records them and solves each one's motion during its revolution with layer 1's pose
      (``sweep_pose``; ``hregnet_core.sweep``).
    - ``settings``: the solves' tuned values (``SolverSettings``).
    """

    coarse_robust_m: float = 0.0
    fine_robust_m: float = 0.0
    coarse_hypotheses: int = 0
    plane_m: float = 0.0
    solve_revolution: bool = False
    settings: SolverSettings = SHIPPED

    def pyramid_extras(self, pyramid: dict, points: torch.Tensor, knn_backend: str,
                       tree=None) -> dict:
        """With ``plane_m``, the scan's layer-1 keypoint normals ``normals_1 [B, M, 3]``."""
        if self.plane_m <= 0:
            return {}
        return {"normals_1": keypoint_normals(pyramid["xyz_1"], points, knn_backend, tree,
                                              self.settings.normal_k)}

    def coarse_pose(self, src_xyz: torch.Tensor, coarse: Correspondences):
        """The paper's coarse pose, with ``coarse_robust_m`` solved again from the coarse
        candidates (from the consensus start with ``coarse_hypotheses``)."""
        rot, trans = super().coarse_pose(src_xyz, coarse)
        if self.coarse_robust_m <= 0:
            return rot, trans
        settings = self.settings
        candidates = coarse.weights, coarse.attention, coarse.candidates
        if self.coarse_hypotheses > 0:
            rot, trans = self._consensus_start(src_xyz, *candidates, rot, trans)
        start = rot, trans
        rot, trans = candidate_pose(src_xyz, *candidates, self.coarse_robust_m, start,
                                    settings.coarse_robust_iterations)
        if self.coarse_hypotheses > 0:  # the solve must not lose the start's consensus
            rot, trans = more_agreed(src_xyz, coarse.candidates, (rot, trans), start,
                                     settings.consensus_m)
        return rot, trans

    def _consensus_start(self, src_xyz, weights, attention, cand_xyz, rot, trans):
        """The start of the coarse robust solve: the weighted SVD's pose ``rot [B, 3, 3]``,
        ``trans [B, 3]``, or the consensus pose where more keypoints agree with it."""
        settings = self.settings
        c_rot, c_trans, _ = consensus_pose(src_xyz, weights, attention, cand_xyz,
                                           self.coarse_hypotheses, inlier_m=settings.consensus_m,
                                           even_share=settings.consensus_even_share,
                                           seed=settings.consensus_seed)
        return more_agreed(src_xyz, cand_xyz, (rot, trans), (c_rot, c_trans),
                           settings.consensus_m)

    def fine_pose(self, network: HRegNet, layer: int, src: dict, dst: dict,
                  rot: torch.Tensor, trans: torch.Tensor, out: dict):
        """The paper's fine step, or with ``plane_m`` layer 1 point-to-plane
        (``_plane_layer``)."""
        if layer == 1 and self.plane_m > 0:
            return self._plane_layer(network, src, dst, rot, trans, out)
        return super().fine_pose(network, layer, src, dst, rot, trans, out)

    def fine_increment(self, moved: torch.Tensor, matched: Correspondences):
        """The paper's increment, with ``fine_robust_m`` solved again from the layer's
        candidates."""
        d_rot, d_trans = super().fine_increment(moved, matched)
        if self.fine_robust_m <= 0:
            return d_rot, d_trans
        return candidate_pose(moved, matched.weights, matched.attention, matched.candidates,
                              self.fine_robust_m, (d_rot, d_trans),
                              self.settings.fine_robust_iterations)

    def _plane_layer(self, network: HRegNet, src: dict, dst: dict, rot, trans, out: dict):
        """Layer 1 with ``plane_m``: its matcher from the pose, then the pose solved
        point-to-plane (``plane_pose``, each plane's normal from both scans:
        ``symmetric_normals``) at ``plane_m`` times each of ``settings.plane_pass_scales``;
        ``fine_pose``'s outputs. With ``solve_revolution``, the two revolutions' motions are
        solved too (``sweep_pose``, from none) and written into ``out`` as ``sweeps_1``."""
        if "normals_1" not in dst or "normals_1" not in src:
            raise KeyError("plane_m needs both scans' layer-1 normals (normals_1): make their "
                           "pyramids with HRegNet.extract of a network with this solve")
        settings = self.settings
        if self.solve_revolution:
            fractions = [revolution_fraction(scan["xyz_1"]) for scan in (src, dst)]
            twists = [src["xyz_1"].new_zeros(src["xyz_1"].shape[0], 6) for _ in range(2)]
        for factor in settings.plane_pass_scales:
            seen = src, dst
            if self.solve_revolution:  # the matcher sees the keypoints where the last pass put them
                seen = [{**scan, "xyz_1": deskew(scan["xyz_1"], f, w)}
                        for scan, f, w in zip((src, dst), fractions, twists)]
            moved, matched = network.fine_match(1, *seen, rot, trans)
            cand_idx = matched.candidate_idx
            normals = symmetric_normals(group_points(dst["normals_1"], cand_idx),
                                        src["normals_1"], rot)
            if self.solve_revolution:
                rot, trans, *twists = sweep_pose(
                    src["xyz_1"], fractions[0], matched.weights, matched.attention,
                    group_points(dst["xyz_1"], cand_idx),
                    group_points(fractions[1].unsqueeze(-1), cand_idx).squeeze(-1), normals,
                    (rot, trans, *twists), self.plane_m * factor, settings)
                out["sweeps_1"] = twists  # the source's and the target's, [B, 6] each
            else:
                d_rot, d_trans = plane_pose(moved, matched.weights, matched.attention,
                                            matched.candidates, normals, self.plane_m * factor,
                                            settings)
                rot, trans = compose(d_rot, d_trans, rot, trans)
        return rot, trans, matched
