"""GICP refinement in the Registrar: the paper path untouched, known motions recovered,
corrupted network answers overruled by a prior, and an honest information matrix."""
from __future__ import annotations

import math

import numpy as np
import pytest

from hregnet_core.config import NetworkAlone
from hregnet_core.refinement import covariance
from hregnet_core.registrar import Registrar
from hregnet_core.simulator import Simulator
from hregnet_core.transforms import yaw_matrix

# Bounds from the task (issue targets for refined registration), fixed, not tuned to a model
REFINED_REAL_M, REFINED_REAL_DEG = 0.05, 0.2
REFINED_SIM_M, REFINED_SIM_DEG = 0.02, 0.1
START_OFFSET_M, START_OFFSET_DEG = 1.0, 5.0  # the start GICP must come back from


def pose_error(estimate, truth):
    delta = np.linalg.inv(truth) @ estimate
    angle = math.degrees(math.acos(np.clip((np.trace(delta[:3, :3]) - 1) / 2, -1.0, 1.0)))
    return float(np.linalg.norm(delta[:3, 3])), angle


@pytest.fixture(scope="module")
def gicp_registrar(shipped_weights):
    return Registrar(device="cpu", precision="float32")


@pytest.fixture(scope="module")
def sim_pair():
    sim = Simulator(seed=4717, scene="urban", frames=11)
    truth = np.linalg.inv(sim.poses_lidar[0]) @ sim.poses_lidar[10]
    return sim.scan(10), sim.scan(0), truth


def test_gicp_starts_from_the_network_alone_without_its_own_solves(gicp_registrar, sim_pair):
    source, target, _ = sim_pair
    # GICP starts from the network with layer 1 point-to-point and the coarse layer from
    # the weighted SVD (the network_alone settings apply to the network alone): bit for bit
    # the network alone with both off
    paper = Registrar(device="cpu", precision="float32", refinement="none",
                      network_alone=NetworkAlone(plane_m=0.0, coarse_hypotheses=0))
    plain, refined = paper.register(source, target), gicp_registrar.register(source, target)
    assert np.array_equal(plain.transform, refined.network_transform)  # bit for bit
    alone = Registrar(device="cpu", precision="float32", refinement="none",
                      network_alone=NetworkAlone(coarse_hypotheses=0)).register(source, target)
    assert np.array_equal(alone.layers[1], refined.layers[1])
    assert not np.array_equal(alone.transform, refined.network_transform)
    assert plain.fitness is None and plain.information is None and plain.candidate == "network"
    assert paper.extract(source).refine_input is None
    assert not np.array_equal(refined.transform, refined.network_transform)


def test_refinement_recovers_a_known_motion_from_a_1_m_5_deg_start(gicp_registrar, sim_pair):
    source, target, truth = sim_pair
    offset = yaw_matrix(START_OFFSET_DEG)
    offset[:3, 3] = [START_OFFSET_M * 0.8, START_OFFSET_M * 0.6, 0.0]
    start = truth @ offset
    assert pose_error(start, truth)[0] >= START_OFFSET_M * 0.99  # the start is really off
    refined = gicp_registrar.refine(gicp_registrar.extract(source), gicp_registrar.extract(target),
                                    start)
    metres, degrees = pose_error(refined.transform, truth)
    assert metres < REFINED_SIM_M and degrees < REFINED_SIM_DEG
    assert refined.fitness > 0.5 and refined.converged


def test_a_prior_overrules_a_corrupted_network_answer(gicp_registrar, sim_pair, monkeypatch):
    source, target, truth = sim_pair
    match = gicp_registrar.model.match

    def corrupted(*args):  # the network's answer 30 deg and 12 m off: beyond GICP's reach
        out = dict(match(*args))
        turn = out["rotation_1"].new_tensor(yaw_matrix(30.0)[:3, :3])
        out["rotation_1"] = turn @ out["rotation_1"]
        out["translation_1"] = out["translation_1"] + out["translation_1"].new_tensor([0, 12.0, 0])
        return out

    monkeypatch.setattr(gicp_registrar.model, "match", corrupted)
    result = gicp_registrar.register(source, target, guesses={"prior": truth})
    assert result.candidate == "prior"
    metres, degrees = pose_error(result.transform, truth)
    assert metres < REFINED_SIM_M and degrees < REFINED_SIM_DEG
    assert pose_error(result.network_transform, truth)[0] > 4.0  # the network was wrong


def test_real_pair_refined_within_5_cm_and_0_2_deg(gicp_registrar, shared_dir, real_pair_moved):
    from hregnet_core.pointio import read_points

    folder = shared_dir / "data" / "real_scans" / "ply_pair"
    given = (read_points(folder / "source.ply"), read_points(folder / "target.ply"),
             np.loadtxt(folder / "T_target_source.txt"))
    for source, target, reference in (given, real_pair_moved):
        result = gicp_registrar.register(source, target)
        metres, degrees = pose_error(result.transform, reference)
        assert metres < REFINED_REAL_M and degrees < REFINED_REAL_DEG, (metres, degrees)


def test_the_covariance_grows_along_a_tunnel(gicp_registrar):
    def motion_covariance(scene, seed):
        sim = Simulator(seed=seed, scene=scene, frames=2)
        a, b = gicp_registrar.extract(sim.scan(1)), gicp_registrar.extract(sim.scan(0))
        truth = np.linalg.inv(sim.poses_lidar[0]) @ sim.poses_lidar[1]
        return covariance(gicp_registrar.refine(a, b, truth).information)

    tunnel, town = motion_covariance("tunnel", 5), motion_covariance("urban", 5)
    # the tunnel runs along x: there x is far less certain than y, the side walls' normal;
    # in the town's streets both are seen
    assert tunnel[0, 0] > 30 * tunnel[1, 1]
    assert town[0, 0] < 10 * town[1, 1]
