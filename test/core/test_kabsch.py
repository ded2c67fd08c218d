"""Weighted Kabsch recovers rigid motions and stays finite on degenerate input."""
import math

import torch

from hregnet_core.kabsch import weighted_kabsch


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
