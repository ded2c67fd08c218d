"""Preprocessing: range crop, voxel centroids (compiled and numpy agree bit for bit), sampling."""
import numpy as np
import pytest

from hregnet_core import preprocess as P


def test_voxel_centroids_of_a_hand_made_cloud():
    pts = np.array([[0.05, 0.05, 0.05], [0.25, 0.15, 0.05],   # one 0.3 m voxel
                    [1.0, 1.0, 1.0],                           # a voxel of its own
                    [-0.1, 0.0, 0.0]], np.float32)              # a negative cell
    out = P.voxel_downsample(pts, 0.3)
    assert out.dtype == np.float32 and out.shape == (3, 3)
    expected = np.array([[-0.1, 0.0, 0.0], [0.15, 0.1, 0.05], [1.0, 1.0, 1.0]])
    assert np.allclose(out[np.argsort(out[:, 0])], expected, atol=1e-6)


@pytest.mark.parametrize("voxel", [0.3, 0.1, 1.0])
def test_compiled_voxel_grid_matches_numpy_exactly(voxel, numba_installed):
    rng = np.random.default_rng(int(voxel * 10))
    pts = (rng.standard_normal((40000, 3)) * [30, 30, 2]).astype(np.float32)
    pts[:5000] = pts[5000:10000]  # duplicates share voxels and sums
    reference = P._voxel_numpy(pts, P._voxel_keys(pts, voxel))
    assert np.array_equal(P.voxel_downsample(pts, voxel), reference)


def test_preprocess_crops_and_samples_repeatably():
    rng = np.random.default_rng(0)
    pts = (rng.standard_normal((30000, 3)) * 40).astype(np.float32)
    pts[0] = np.nan
    a = P.preprocess_scan(pts, 4096, 0.3, 2.0, 50.0, 1024, seed=3)
    b = P.preprocess_scan(pts, 4096, 0.3, 2.0, 50.0, 1024, seed=3)
    assert a.shape == (4096, 3) and np.array_equal(a, b)
    r = np.linalg.norm(a, axis=1)
    assert r.min() >= 2.0 - 0.3 and r.max() <= 50.0 + 0.3  # centroids of cropped points
    with pytest.raises(ValueError, match="too few points"):
        P.preprocess_scan(pts[:500], 4096, 0.3, 0.0, 120.0, 1024, seed=0)


def test_compiled_clean_and_crop_matches_the_numpy_steps(numba_installed):
    rng = np.random.default_rng(5)
    scan = (rng.standard_normal((20000, 4)) * 40).astype(np.float32)
    scan[::97, 1] = np.inf
    scan[::89, 2] = np.nan
    reference = P.crop_range(P.clean_points(scan), 3.0, 60.0)
    got = P.clean_and_crop(scan, 3.0, 60.0)
    assert got.dtype == np.float32 and np.array_equal(got, reference)
    assert np.array_equal(P.clean_and_crop(scan[:, :3].astype(np.float64), 3.0, 60.0), reference)
