"""``Registrar``: cached features register as the scans do, and the voxel grid is the one asked."""
import numpy as np
import pytest
from scipy.spatial import cKDTree

from hregnet_core.registrar import Registrar


def voxel_centroids(xyz: np.ndarray, voxel_size_m: float) -> np.ndarray:
    """The centroid of the points in each occupied cell of a ``voxel_size_m`` grid: [V, 3]."""
    keys = np.floor(xyz / voxel_size_m).astype(np.int64)
    _, cell, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    sums = np.zeros((len(counts), 3))
    np.add.at(sums, cell.reshape(-1), xyz)
    return sums / counts[:, None]


@pytest.fixture(scope="module")
def scans(simulator):
    sim = simulator.Simulator(seed=4245, scene="urban", frames=11)
    return sim.scan(0), sim.scan(10)


@pytest.fixture(scope="module")
def registrar(shipped_weights):
    return Registrar(weights=shipped_weights)


def test_registering_extracted_features_equals_registering_the_scans(registrar, scans):
    source, target = scans
    direct = registrar.register(source, target)
    cached = registrar.register(registrar.extract(source), registrar.extract(target))
    mixed = registrar.register(registrar.extract(source), target)
    for result in (cached, mixed):
        for got, expected in zip(result.layers, direct.layers):  # the network: exactly
            np.testing.assert_array_equal(got, expected)
        assert result.confidence == direct.confidence
        # GICP's threads may sum in another order: the same result, to rounding
        np.testing.assert_allclose(result.transform, direct.transform, rtol=0, atol=1e-9)


@pytest.mark.parametrize("voxel_size_m", [0.3, 1.0])
def test_voxel_size_sets_the_grid_of_the_network_input(shipped_weights, scans, voxel_size_m):
    raw = scans[0][:, :3].astype(np.float64)
    raw = raw[np.isfinite(raw).all(axis=1) & (np.linalg.norm(raw, axis=1) < 100.0)]  # no crop
    registrar = Registrar(weights=shipped_weights, voxel_size=voxel_size_m, num_points=4096)
    network_input = registrar.preprocess(raw.astype(np.float32))
    # every point fed to the network is the centroid of one cell of that grid (a point on a
    # cell's border may round into its neighbour: count points, allow a few)
    distance_m, _ = cKDTree(voxel_centroids(raw, voxel_size_m)).query(network_input)
    assert network_input.shape == (4096, 3)
    assert np.mean(distance_m < 1e-4) > 0.99


def test_the_coarse_layers_solver_is_a_setting_that_changes_only_the_coarse_solve(
        shipped_weights, scans):
    source, target = scans
    with pytest.raises(ValueError, match="coarse_robust_m"):
        Registrar(weights=shipped_weights, coarse_robust_m=-1.0)
    paper = Registrar(weights=shipped_weights, refinement="none", coarse_robust_m=0.0)
    robust = Registrar(weights=shipped_weights, refinement="none", coarse_robust_m=6.0)
    features = [paper.extract(source), paper.extract(target)]
    on_paper, on_robust = paper.register(*features), robust.register(*features)
    # one scan's features serve both (the solver is not part of the pyramid), and the
    # coarse poses differ
    assert not np.array_equal(on_paper.layers[0], on_robust.layers[0])
