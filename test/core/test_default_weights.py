"""The shipped default weights register pairs with a large motion by the paper's success
criterion, for several sampling seeds, in float32 (the same arithmetic on every CPU)."""
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from hregnet_core.checkpoint import DEFAULT_WEIGHTS
from hregnet_core.metrics import rte_rre
from hregnet_core.registrar import Registrar

# The paper's success criterion for a registered pair (HRegNet, Sec. 4: RTE < 2 m and
# RRE < 5 deg). It comes from the task, not from any model's figures: a model that misses it
# fails here and the model card says so; the bound is not moved.
SUCCESS_RTE_M, SUCCESS_RRE_DEG = 2.0, 5.0
SEEDS = (0, 1, 2)  # Registrar(seed=...): the random sample of each scan's voxels
FLOAT32 = {"precision": "float32"}
# The network alone is the paper's method; the default pipeline (the network, then GICP) is
# held to the same criterion.
PIPELINES = {"network alone": {"refinement": "none"}, "default": {}}


def pair_registered(estimate: np.ndarray, reference: np.ndarray) -> bool:
    """The paper's success criterion for one pair of ``[4, 4]`` transforms."""
    rte_m, rre_deg = rte_rre(estimate, reference)
    return bool(rte_m < SUCCESS_RTE_M and rre_deg < SUCCESS_RRE_DEG)


def failed_pairs(registrar, pairs: dict) -> dict[str, tuple[float, float]]:
    """RTE (m) and RRE (deg) of each pair that ``registrar`` fails to register, by name."""
    failed = {}
    for name, (source, target, reference) in pairs.items():
        estimate = registrar.register(source, target).transform
        if not pair_registered(estimate, reference):
            failed[name] = tuple(float(e) for e in rte_rre(estimate, reference))
    return failed


class Unmoved:
    """A registrar that does not register: the source stays where it is."""

    def register(self, source, target):
        return SimpleNamespace(transform=np.eye(4))


@pytest.fixture(scope="module")
def pairs(simulator, real_pair_moved) -> dict:
    """Source, target and ``x_target = T x_source`` of each pair, by name."""
    sim = simulator.Simulator(seed=4242, scene="urban", frames=11)  # unseen in training
    truth = np.linalg.inv(sim.poses_lidar[10]) @ sim.poses_lidar[0]
    return {"simulated, gap 10": (sim.scan(0), sim.scan(10), truth),
            "real, target moved 30 deg, 8 m": real_pair_moved}


@pytest.fixture(scope="module")
def registrar(shipped_weights):
    return Registrar()


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("pipeline", PIPELINES)
def test_shipped_weights_register_pairs_with_a_large_motion(shipped_weights, pairs, pipeline,
                                                              seed):
    registrar = Registrar(seed=seed, **FLOAT32, **PIPELINES[pipeline])
    assert failed_pairs(registrar, pairs) == {}


def test_the_accuracy_check_rejects_a_registrar_that_does_not_register(pairs):
    assert set(failed_pairs(Unmoved(), pairs)) == set(pairs)


def test_the_accuracy_check_accepts_the_truth_and_rejects_its_inverse(pairs):
    for name, (_, _, reference) in pairs.items():
        assert pair_registered(reference, reference), name
        assert not pair_registered(np.linalg.inv(reference), reference), name
        assert not pair_registered(np.eye(4), reference), name


def test_registrar_without_arguments_uses_the_shipped_weights(registrar):
    assert registrar.weights_path == DEFAULT_WEIGHTS
    assert registrar.metadata["format"] == "hregnet_core/1"
    assert registrar.metadata["kind"] == "full"


def test_warm_up_leaves_no_state(registrar, simulator):
    sim = simulator.Simulator(seed=4243, scene="urban", frames=11)
    before = registrar.register(sim.scan(0), sim.scan(10))
    registrar.warm_up()
    after = registrar.register(sim.scan(0), sim.scan(10))
    np.testing.assert_array_equal(after.layers[-1], before.layers[-1])  # the network's answer
    # a refinement's threads may sum in another order: the same result, to rounding
    np.testing.assert_allclose(after.transform, before.transform, rtol=0, atol=1e-9)


def test_the_cuda_code_path_run_on_cpu_registers_like_the_cpu_path(shipped_weights, simulator,
                                                                    monkeypatch):
    # No GPU here: run what a CUDA device runs (tensor-loop FPS, matrix kNN everywhere, no
    # oneDNN fusion, no shared KD-tree) on the CPU and compare with the CPU defaults.
    import hregnet_core.network as network

    # In float32, where the two must agree to rounding (bf16 is checked on the held-out drives).
    sim = simulator.Simulator(seed=4244, scene="urban", frames=11)
    scans = [sim.scan(0), sim.scan(10)]
    expected = Registrar(**FLOAT32).register(*scans).transform
    monkeypatch.setattr(network, "_LINEAR_RELU", None)
    cuda_like = Registrar(knn_backend="torch", fps_backend="torch", **FLOAT32)
    got = cuda_like.register(*scans).transform
    rte, rre = rte_rre(got, expected)
    assert rte < 0.02 and rre < 0.05, (rte, rre)


def test_auto_precision_is_exact_float32_without_native_bf16(shipped_weights, monkeypatch):
    import hregnet_core.registrar as registrar_module

    monkeypatch.setattr(registrar_module, "native_bf16", lambda device: False)
    plain = Registrar()
    assert (plain.matcher_precision, plain.feature_precision) == ("float32", "float32")
    assert plain.model.coarse_corres.mlp_dtype is None
    assert plain.model.feature_extraction.detector_1.mlp_dtype is None
    assert plain.model.coarse_corres.convs_1[0].weight.dtype == torch.float32
    monkeypatch.setattr(registrar_module, "native_bf16", lambda device: True)
    fast = Registrar()
    assert (fast.matcher_precision, fast.feature_precision) == ("bfloat16", "bfloat16")
    mlp2 = fast.model.feature_extraction.desc_extractor_1.mlp2
    assert mlp2[0].weight.dtype == torch.bfloat16
    head = fast.model.feature_extraction.detector_1.mlp1
    assert head[0].weight.dtype == torch.float32
