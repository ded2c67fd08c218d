"""The fast samplers and neighbour search compute what the reference ones do."""
import numpy as np
import torch

from hregnet_core.sampling import farthest_point_sample, knn


def test_kdtree_and_matrix_knn_find_the_same_neighbours():
    gen = torch.Generator().manual_seed(0)
    points = torch.rand(2, 3000, 3, generator=gen) * 50
    query = points[:, :200]
    a = knn(query, points, 16, backend="torch")
    b = knn(query, points, 16, backend="kdtree")
    assert a.shape == b.shape == (2, 200, 16)
    assert (a[..., 0] == torch.arange(200)).all()  # each query's nearest is itself
    same = np.mean([len(set(x.tolist()) & set(y.tolist())) / 16
                    for x, y in zip(a.reshape(-1, 16), b.reshape(-1, 16))])
    assert same > 0.999


def test_compiled_and_tensor_fps_agree_on_batches_with_weights(numba_installed):
    gen = torch.Generator().manual_seed(1)
    points = torch.randn(2, 2000, 3, generator=gen) * 20
    weights = torch.rand(2, 2000, generator=gen) + 0.5
    for w in (None, weights):
        a = farthest_point_sample(points, 256, w, backend="torch")
        b = farthest_point_sample(points, 256, w, backend="numba")
        assert torch.equal(a, b)
        assert a[0, 0] == 0 and len(set(a[0].tolist())) == 256


def test_compiled_fps_prunes_exactly_on_duplicates_and_clusters(numba_installed):
    # The compiled kernel skips blocks of points far from each new sample; on a cloud with
    # exact duplicates (ties) and tight clusters next to a sparse field, its indices must
    # still be the tensor loop's, including the lowest-index choice among equal distances.
    gen = torch.Generator().manual_seed(2)
    field = torch.rand(3000, 3, generator=gen) * torch.tensor([80.0, 80.0, 5.0])
    cluster = torch.randn(1000, 3, generator=gen) * 0.2 + 10.0
    cloud = torch.cat([field, cluster, field[:1500]])[torch.randperm(5500, generator=gen)]
    points = cloud.unsqueeze(0)
    a = farthest_point_sample(points, 1024, None, backend="torch")
    b = farthest_point_sample(points, 1024, None, backend="numba")
    assert torch.equal(a, b)
