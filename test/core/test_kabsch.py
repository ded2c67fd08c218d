"""Weighted Kabsch recovers rigid motions and stays finite on degenerate input."""
import math

import torch

from hregnet_core.kabsch import plane_kabsch, robust_kabsch, surface_normals, weighted_kabsch


def random_rotation(gen):
    q = torch.randn(4, generator=gen, dtype=torch.float64)
    w, x, y, z = q / q.norm()
    return torch.tensor([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                         [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                         [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def test_kabsch_recovers_known_motion_from_noiseless_correspondences():
    gen = torch.Generator().manual_seed(3)
    src = torch.randn(1, 200, 3, generator=gen, dtype=torch.float64) * 10
    rot_gt = random_rotation(gen)
    trans_gt = torch.tensor([3.0, -7.0, 0.5], dtype=torch.float64)
    dst = src @ rot_gt.T + trans_gt
    weights = torch.rand(1, 200, generator=gen, dtype=torch.float64) * 1000 + 1000
    rot, trans = weighted_kabsch(src, dst, weights)
    assert torch.allclose(rot[0], rot_gt, atol=1e-9)
    # HRegNet's +1e-4 centroid denominators bias t by about 1e-4 of the centroid distance.
    assert torch.allclose(trans[0], trans_gt, atol=2e-3)
    assert math.isclose(torch.linalg.det(rot[0]).item(), 1.0, abs_tol=1e-9)


def test_kabsch_never_returns_a_reflection():
    gen = torch.Generator().manual_seed(5)
    src = torch.randn(1, 50, 3, generator=gen, dtype=torch.float64)
    dst = src * torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64)  # a mirror image
    rot, _ = weighted_kabsch(src, dst, torch.ones(1, 50, dtype=torch.float64))
    assert math.isclose(torch.linalg.det(rot[0]).item(), 1.0, abs_tol=1e-9)


def test_kabsch_is_finite_on_degenerate_input():
    src = torch.zeros(1, 20, 3)
    src[0, :, 0] = torch.arange(20.0)  # collinear
    for weights in (torch.zeros(1, 20), torch.ones(1, 20)):
        rot, trans = weighted_kabsch(src, src + 1.0, weights)
        assert torch.isfinite(rot).all() and torch.isfinite(trans).all()
        assert math.isclose(torch.linalg.det(rot[0]).item(), 1.0, abs_tol=1e-5)


def _outlier_problem(seed=11, outlier_share=0.3):
    """Correspondences of a known motion, a share of them confident and metres off in one
    direction (a coarse layer's wrong matches along a road)."""
    gen = torch.Generator().manual_seed(seed)
    src = torch.randn(1, 256, 3, generator=gen, dtype=torch.float64) * 15
    rot_gt = random_rotation(gen)
    trans_gt = torch.tensor([9.0, -1.0, 0.2], dtype=torch.float64)
    dst = src @ rot_gt.T + trans_gt
    dst = dst + 0.05 * torch.randn(dst.shape, generator=gen, dtype=torch.float64)
    bad = torch.rand(256, generator=gen) < outlier_share
    dst[0, bad] += torch.tensor([20.0, 8.0, 0.0], dtype=torch.float64)
    weights = torch.rand(1, 256, generator=gen, dtype=torch.float64) + 0.5
    weights[0, bad] *= 2  # the outliers are the more confident ones
    return src, dst, weights, rot_gt, trans_gt


def _errors(rot, trans, rot_gt, trans_gt):
    cos = ((rot[0].T @ rot_gt).trace() - 1) / 2
    return (trans[0] - trans_gt).norm().item(), math.degrees(math.acos(min(1.0, cos.item())))


def test_robust_kabsch_ignores_confident_outliers_that_pull_one_weighted_svd():
    src, dst, weights, rot_gt, trans_gt = _outlier_problem()
    plain_t, _ = _errors(*weighted_kabsch(src, dst, weights), rot_gt, trans_gt)
    robust_t, robust_r = _errors(*robust_kabsch(src, dst, weights, 6.0), rot_gt, trans_gt)
    assert plain_t > 8.0  # one weighted SVD follows the outliers' pull
    assert robust_t < 0.15 and robust_r < 0.1  # from over 8 m


def test_robust_kabsch_starts_where_told_and_is_the_weighted_svd_without_outliers():
    src, dst, weights, rot_gt, trans_gt = _outlier_problem(outlier_share=0.0)
    robust = robust_kabsch(src, dst, weights, 6.0, iterations=0)
    plain = weighted_kabsch(src, dst, weights)
    assert torch.equal(robust[0], plain[0]) and torch.equal(robust[1], plain[1])
    start = (rot_gt[None], trans_gt[None] + 1.0)
    assert robust_kabsch(src, dst, weights, 6.0, iterations=0, start=start) == start
    t_err, r_err = _errors(*robust_kabsch(src, dst, weights, 6.0), rot_gt, trans_gt)
    assert t_err < 0.02 and r_err < 0.05


def test_the_candidates_pose_finds_the_right_candidate_that_the_blend_averages_away():
    from hregnet_core.solvers import candidate_pose

    gen = torch.Generator().manual_seed(2)
    n, k = 256, 8
    src = torch.randn(1, n, 3, generator=gen) * 15
    rot_gt = random_rotation(gen).float()
    trans_gt = torch.tensor([8.0, 0.5, 0.1])
    truth = src @ rot_gt.T + trans_gt
    # each keypoint: its true match among k candidates, the rest anywhere in the scan, and
    # leaning one way along the road (a repeated structure)
    cand = torch.randn(1, n, k, 3, generator=gen) * 20 + torch.tensor([15.0, 0.0, 0.0])
    right = torch.randint(k, (n,), generator=gen)
    cand[0, torch.arange(n), right] = truth[0] + 0.05 * torch.randn(n, 3, generator=gen)
    attention = torch.softmax(torch.randn(1, n, k, generator=gen), dim=-1)
    weights = torch.rand(1, n, generator=gen) * 0.5 + 0.5
    virtual = (attention.unsqueeze(-1) * cand).sum(dim=2)
    paper = weighted_kabsch(src, virtual, weights)
    robust = candidate_pose(src, weights, attention, cand, 6.0, paper, iterations=8)
    paper_t, _ = _errors(*paper, rot_gt, trans_gt)
    robust_t, robust_r = _errors(*robust, rot_gt, trans_gt)
    assert paper_t > 2.0  # the blends are pulled towards the wrong candidates
    assert robust_t < 0.3 and robust_r < 0.5


def _three_planes(gen, count=300):
    """Points on a ground plane and two walls, with their normals ``[1, 3 count, 3]``."""
    u = torch.rand(count, 2, generator=gen, dtype=torch.float64) * 40 - 20
    h = torch.rand(count, generator=gen, dtype=torch.float64) * 5 - 1.7
    ground = torch.stack([u[:, 0], u[:, 1], torch.full_like(h, -1.7)], 1)
    wall_y = torch.stack([u[:, 0], torch.full_like(h, 6.0), h], 1)
    wall_x = torch.stack([torch.full_like(h, -9.0), u[:, 1], h], 1)
    normals = torch.cat([torch.tensor([[0, 0, 1.0]]), torch.tensor([[0, 1.0, 0]]),
                         torch.tensor([[1.0, 0, 0]])]).double().repeat_interleave(count, 0)
    return torch.cat([ground, wall_y, wall_x])[None], normals[None]


def test_point_to_plane_ignores_offsets_along_the_surface_that_point_to_point_follows():
    """Correspondences that are other points of the same surfaces (keypoints that are not
    repeatable): the plane solve recovers the motion, a weighted SVD of them does not."""
    gen = torch.Generator().manual_seed(21)
    surface, normals = _three_planes(gen)
    rot_gt = random_rotation(gen)
    # a small motion, as a fine layer's: about 1 deg and 0.3 m
    rot_gt = torch.linalg.matrix_exp(0.02 * (rot_gt - rot_gt.T) / 2)
    trans_gt = torch.tensor([0.3, -0.2, 0.1], dtype=torch.float64)
    src = torch.matmul(surface - trans_gt, rot_gt)  # rot_gt src + trans_gt = surface
    slide = torch.randn(surface.shape, generator=gen, dtype=torch.float64) * 0.6
    slide = slide - (slide * normals).sum(-1, keepdim=True) * normals
    slide[0, :300, 0] += 0.4  # offsets with a bias along the road, as a blend of neighbours
    dst = surface + slide
    weights = torch.ones(1, dst.shape[1], dtype=torch.float64)
    rot, trans = plane_kabsch(src, dst, normals, weights, scale_m=0.3)
    assert torch.allclose(rot[0], rot_gt, atol=1e-8)
    assert torch.allclose(trans[0], trans_gt, atol=1e-8)
    rot_svd, trans_svd = weighted_kabsch(src, dst, weights)
    assert (trans_svd[0] - trans_gt).norm() > 0.05


def test_point_to_plane_with_a_point_share_stays_put_where_no_plane_constrains():
    """One flat plane leaves x, y and the turn about z free: with ``point_weight`` the
    point-to-point residual fixes them (no wild motion), and the plane's own directions are
    still solved."""
    gen = torch.Generator().manual_seed(22)
    surface, normals = _three_planes(gen, 200)
    ground, up = surface[:, :200], normals[:, :200]
    src = ground - torch.tensor([0.0, 0.0, 0.25], dtype=torch.float64)  # 0.25 m low
    for point_weight in (0.0, 0.01):
        rot, trans = plane_kabsch(src, ground, up, torch.ones(1, 200, dtype=torch.float64),
                                  scale_m=0.3, point_weight=point_weight)
        assert torch.isfinite(rot).all() and torch.isfinite(trans).all()
        assert abs(trans[0, 2].item() - 0.25) < 1e-6
        assert trans[0, :2].norm() < 1e-6
        assert math.isclose(torch.linalg.det(rot[0]).item(), 1.0, abs_tol=1e-9)


def test_point_to_plane_discounts_a_confident_minority_off_their_planes():
    gen = torch.Generator().manual_seed(23)
    surface, normals = _three_planes(gen)
    src = surface.clone()
    dst = surface.clone()
    dst[0, :90] += 2.0 * normals[0, :90]  # a third of the ground 2 m off, very confident
    weights = torch.ones(1, dst.shape[1], dtype=torch.float64)
    weights[0, :90] = 5.0
    _, trans = plane_kabsch(src, dst, normals, weights, scale_m=0.3)
    assert trans[0].norm() < 0.01
    _, plain = plane_kabsch(src, dst, normals, weights, scale_m=1e6)
    assert plain[0].norm() > 0.5


def test_surface_normals_are_the_planes_normals():
    gen = torch.Generator().manual_seed(24)
    flat = torch.randn(1, 6, 40, 3, generator=gen) * torch.tensor([2.0, 3.0, 0.01])
    tilted = flat @ random_rotation(gen).float().T
    for points, expected in ((flat, torch.tensor([0.0, 0.0, 1.0])),
                             (tilted, None)):
        normals = surface_normals(points)
        assert torch.allclose(normals.norm(dim=-1), torch.ones(1, 6), atol=1e-5)
        if expected is not None:
            assert torch.allclose(normals.abs(), expected.expand(1, 6, 3), atol=0.02)
        centred = points - points.mean(dim=2, keepdim=True)
        # the spread along the normal is the least of any direction's
        along = (centred * normals.unsqueeze(2)).sum(-1).abs().mean()
        assert along < 0.02
