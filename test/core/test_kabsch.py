"""Weighted Kabsch recovers rigid motions and stays finite on degenerate input."""
import math

import torch

from hregnet_core.kabsch import robust_kabsch, weighted_kabsch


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
    from hregnet_core.network import candidate_pose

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
