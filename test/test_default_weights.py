"""The shipped default weights register held-out data within the figures MODEL_CARD.md reports."""
import numpy as np
import pytest
import torch

from hregnet_core.checkpoint import DEFAULT_WEIGHTS
from hregnet_core.metrics import rte_rre
from hregnet_core.registrar import Registrar
from hregnet_core.simulator import Simulator
from hregnet_core.training.card import real_pair_errors

pytestmark = pytest.mark.skipif(not DEFAULT_WEIGHTS.is_file(), reason="no default weights installed")

# Thresholds: a margin over the figures MODEL_CARD.md reports (held-out pair here: 0.09 m,
# 0.39 deg; real pair 0.31 m, 3.37 deg as given and 0.19 m, 1.50 deg moved by 30 deg, 8 m;
# exact float32: 0.52 m, 4.95 deg and 0.18 m, 1.44 deg).
SIM_RTE_M, SIM_RRE_DEG = 0.5, 1.0
REAL_LIMITS = {"as given": (1.0, 6.0), "moved 30 deg, 8 m": (0.5, 3.0)}  # RTE m, RRE deg


@pytest.fixture(scope="module")
def registrar():
    return Registrar()


def test_registrar_without_arguments_uses_the_shipped_weights(registrar):
    assert registrar.weights_path == DEFAULT_WEIGHTS
    assert registrar.metadata["format"] == "hregnet_ros/1" and registrar.metadata["kind"] == "full"


def test_default_registers_a_held_out_simulated_pair(registrar):
    sim = Simulator(seed=4242, scene="urban", frames=11)  # a seed and drive unseen in training
    scans = [sim.scan(0), sim.scan(10)]
    truth = np.linalg.inv(sim.poses_lidar[10]) @ sim.poses_lidar[0]
    result = registrar.register(scans[0], scans[1])
    rte, rre = rte_rre(result.transform, truth)
    assert rte < SIM_RTE_M and rre < SIM_RRE_DEG, (rte, rre)


def test_default_registers_the_real_pair_moved_by_a_large_motion(registrar, shared_dir):
    errors = real_pair_errors(registrar, shared_dir)
    for case, (rte_m, rre_deg) in REAL_LIMITS.items():
        assert errors[case]["rte_m"] < rte_m and errors[case]["rre_deg"] < rre_deg, errors


def test_warm_up_runs_the_network_and_leaves_no_state(registrar):
    sim = Simulator(seed=4243, scene="urban", frames=11)
    before = registrar.register(sim.scan(0), sim.scan(10)).transform
    assert registrar.warm_up() > 0.0
    np.testing.assert_array_equal(registrar.register(sim.scan(0), sim.scan(10)).transform, before)


def test_the_cuda_code_path_run_on_cpu_registers_like_the_cpu_path(registrar, monkeypatch):
    # No GPU here: run what a CUDA device runs (tensor-loop FPS, matrix kNN everywhere, no
    # oneDNN fusion, no shared KD-tree) on the CPU and compare with the CPU defaults.
    import hregnet_core.network as network

    # In float32, where the two must agree to rounding (bf16 is checked on the held-out drives).
    sim = Simulator(seed=4244, scene="urban", frames=11)
    scans = [sim.scan(0), sim.scan(10)]
    exact = dict(matcher_precision="float32", feature_precision="float32")
    expected = Registrar(**exact).register(*scans).transform
    monkeypatch.setattr(network, "_LINEAR_RELU", None)
    cuda_like = Registrar(knn_backend="torch", fps_backend="torch", **exact)
    got = cuda_like.register(*scans).transform
    rte, rre = rte_rre(got, expected)
    assert rte < 0.02 and rre < 0.05, (rte, rre)


def test_auto_precision_is_exact_float32_without_native_bf16(monkeypatch):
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
    assert fast.model.feature_extraction.desc_extractor_1.mlp2[0].weight.dtype == torch.bfloat16
    assert fast.model.feature_extraction.detector_1.mlp1[0].weight.dtype == torch.float32  # head
