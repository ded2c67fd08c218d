"""``Registrar``: cached features register as the scans do, and the voxel grid is the one asked."""
import math
from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial import cKDTree

from hregnet_core.config import NetworkAlone
from hregnet_core.metrics import SUCCESS_RRE_DEG, rte_rre
from hregnet_core.network import PaperSolve
from hregnet_core.registrar import Registrar
from hregnet_core.transforms import yaw_matrix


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


def test_the_plane_solve_is_a_setting_that_changes_only_layer_one_and_turns_it_nearer(
        shipped_weights, simulator):
    """Layer 1 point-to-plane (the network alone) leaves the coarse layer and layer 2 as they
    were, and on an urban drive's pairs at gap 10 its rotation is nearer the truth than
    point-to-point's."""
    with pytest.raises(ValueError, match="plane_m"):
        Registrar(weights=shipped_weights, network_alone=NetworkAlone(plane_m=-0.1))
    # with GICP the network's pose is GICP's start, and layer 1 stays point-to-point
    assert Registrar(weights=shipped_weights, refinement="gicp",
                     network_alone=NetworkAlone(plane_m=0.3)).model.solve.plane_m == 0
    sim = simulator.Simulator(seed=4245, scene="urban", frames=21)
    scans = {i: sim.scan(i) for i in (0, 5, 10, 15, 20)}
    point, plane = (Registrar(weights=shipped_weights, refinement="none",
                              network_alone=NetworkAlone(plane_m=plane_m, solve_revolution=False,
                                                         layer1_keypoints=1024),
                              retry_below_overlap=0.0)
                    for plane_m in (0.0, 0.3))
    features = {i: plane.extract(scan) for i, scan in scans.items()}
    errors = {"point": [], "plane": []}
    for first in (0, 5, 10):
        truth = np.linalg.inv(sim.poses_lidar[first + 10]) @ sim.poses_lidar[first]
        on_point = point.register(features[first], features[first + 10])
        on_plane = plane.register(features[first], features[first + 10])
        for layer in (0, 1):
            np.testing.assert_array_equal(on_point.layers[layer], on_plane.layers[layer])
        for name, result in (("point", on_point), ("plane", on_plane)):
            errors[name].append(rte_rre(result.transform, truth)[1])
    assert max(errors["plane"] + errors["point"]) < SUCCESS_RRE_DEG
    assert np.mean(errors["plane"]) < np.mean(errors["point"])


def test_solve_revolution_brings_a_moving_spinning_lidars_pairs_nearer_the_truth(
        shipped_weights, simulator):
    """On a drive recorded as KITTI's are (each azimuth from where the sensor was) and
    yawing back and forth, solving each scan's motion during its revolution with layer 1's
    pose leaves layers 3 and 2 alone and brings the network's pose nearer the truth than
    the rigid plane solve, over five pairs at gap 10."""
    from hregnet_core.simulator.scanner import ScannerConfig

    sim = simulator.Simulator(seed=4245, scene="urban", frames=31, shake=(3.0, 2.0),
                              scanner=ScannerConfig(motion_distortion=True))
    rigid, swept = (Registrar(weights=shipped_weights, refinement="none",
                              network_alone=NetworkAlone(solve_revolution=solve),
                              retry_below_overlap=0.0) for solve in (False, True))
    features = {i: rigid.extract(sim.scan(i)) for i in range(0, 31, 5)}
    errors = {"rigid": [], "swept": []}
    for first in (0, 5, 10, 15, 20):
        truth = np.linalg.inv(sim.poses_lidar[first + 10]) @ sim.poses_lidar[first]
        on_rigid = rigid.register(features[first], features[first + 10])
        on_swept = swept.register(features[first], features[first + 10])
        for layer in (0, 1):
            np.testing.assert_array_equal(on_rigid.layers[layer], on_swept.layers[layer])
        errors["rigid"].append(rte_rre(on_rigid.transform, truth))
        errors["swept"].append(rte_rre(on_swept.transform, truth))
    rigid_rte, rigid_rre = np.mean(errors["rigid"], axis=0)
    swept_rte, swept_rre = np.mean(errors["swept"], axis=0)
    assert max(rre for _, rre in errors["rigid"] + errors["swept"]) < SUCCESS_RRE_DEG
    assert swept_rte < rigid_rte and swept_rre < rigid_rre


def test_the_plane_solve_from_more_layer_one_keypoints_turns_nearer_the_truth(shipped_weights,
                                                                             simulator,
                                                                             monkeypatch):
    """The plane solve's layer-1 keypoints beyond the paper's 1024 (``layer1_keypoints``,
    the network alone only) leave the coarse layer and layer 2 as they were and, on an urban
    drive's pairs at gap 10, bring the rotation nearer the truth than the paper's 1024 (on
    the validation drives, about a quarter less RRE; the margin on three pairs is smaller)."""
    with pytest.raises(ValueError, match="layer1_keypoints"):
        Registrar(weights=shipped_weights, refinement="none",
                  network_alone=NetworkAlone(layer1_keypoints=512))
    assert Registrar(weights=shipped_weights, refinement="gicp").layer1_keypoints == 1024
    assert Registrar(weights=shipped_weights, refinement="none",
                     num_points=1536).layer1_keypoints == 1536  # no more than its input
    sim = simulator.Simulator(seed=4245, scene="urban", frames=21)
    scans = {i: sim.scan(i) for i in (0, 5, 10, 15, 20)}
    paper, more = (Registrar(weights=shipped_weights, refinement="none",
                             network_alone=NetworkAlone(layer1_keypoints=m),
                             retry_below_overlap=0.0) for m in (1024, 2048))
    errors = {1024: [], 2048: []}
    def rre_of(registrar, features):
        out = []
        for first in (0, 5, 10):
            truth = np.linalg.inv(sim.poses_lidar[first + 10]) @ sim.poses_lidar[first]
            result = registrar.register(features[first], features[first + 10])
            out.append((result.layers, rte_rre(result.transform, truth)[1]))
        return out

    for registrar, mine in ((paper, errors[1024]), (more, errors[2048])):
        features = {i: registrar.extract(scan) for i, scan in scans.items()}
        assert features[0].pyramid["xyz_1"].shape[1] == registrar.layer1_keypoints
        mine.extend(rre_of(registrar, features))
    for (paper_layers, _), (more_layers, _) in zip(errors[1024], errors[2048]):
        for layer in (0, 1):
            np.testing.assert_array_equal(paper_layers[layer], more_layers[layer])
    assert max(e for m in errors for _, e in errors[m]) < SUCCESS_RRE_DEG
    rre = {m: np.mean([e for _, e in errors[m]]) for m in errors}
    # nearer is the promise, not by how much: with the points' noise alone twice the points
    # would leave 1/sqrt(2) of the error, the network's own bias stays whatever their number
    assert rre[2048] < rre[1024]
    # the solve's point-to-point share (0.1 %) tilts the pose less than the 1 % before it
    solve = more.model.solve
    monkeypatch.setattr(more.model, "solve", replace(solve, settings=replace(
        solve.settings, plane_point_weight=0.01)))
    before = np.mean([e for _, e in rre_of(more, features)])
    assert rre[2048] < before


def turned(points: np.ndarray, deg: float) -> np.ndarray:
    """``points [N, 3|4]`` turned about z by ``deg``; any further columns kept."""
    out = points.copy()
    out[:, :3] = points[:, :3] @ yaw_matrix(deg)[:3, :3].T
    return out


@pytest.fixture(scope="module")
def truth(simulator):
    sim = simulator.Simulator(seed=4245, scene="urban", frames=11)
    return np.linalg.inv(sim.poses_lidar[10]) @ sim.poses_lidar[0]


def test_overlap_is_the_share_of_source_points_landing_on_the_target(shipped_weights, scans,
                                                                     truth):
    registrar = Registrar(weights=shipped_weights, refinement="none")
    source, target = registrar.extract(scans[0]), registrar.extract(scans[1])
    assert registrar.overlap(target, target, np.eye(4)) == 1.0
    far = np.eye(4)
    far[:3, 3] = [500.0, 0.0, 0.0]
    assert registrar.overlap(source, target, far) == 0.0
    at_truth = registrar.overlap(source, target, truth)
    for shift_m in ([3.0, 0.0, 0.0], [0.0, 3.0, 0.0], [0.0, 0.0, 1.0]):  # along, across, up
        off = truth.copy()
        off[:3, 3] += shift_m
        assert at_truth > registrar.overlap(source, target, off) + 0.1


def test_a_missed_pair_is_retried_from_a_moved_source_and_the_pose_that_lands_is_kept(
        shipped_weights, scans, truth):
    """Turned by 90 deg, far outside the training's turns, the source is missed from the
    weighted start (the consensus start finds it: the next test); a retry that turns it back
    by 90 deg finds the true pose of the turned source."""
    from hregnet_core.metrics import rte_rre

    source, target = turned(scans[0], 90.0), scans[1]
    true_turned = truth @ np.linalg.inv(yaw_matrix(90.0))
    weighted_start = NetworkAlone(coarse_hypotheses=0)
    missed = Registrar(weights=shipped_weights, refinement="none", retry_below_overlap=0.0,
                       network_alone=weighted_start)
    retried = Registrar(weights=shipped_weights, refinement="none", retry_along_m=[],
                        retry_turns=[math.radians(-90.0)], retry_shifts_m=[],
                        network_alone=weighted_start)
    features = [missed.extract(source), missed.extract(target)]
    alone, again = missed.register(*features), retried.register(*features)
    assert alone.overlap is None and alone.retries == 0
    rte, rre = rte_rre(alone.transform, true_turned)
    assert rte > 2.0 or rre > 5.0  # the network misses the 90 deg turn
    assert again.retries == 1 and again.source_move == "turn -90 deg"
    rte, rre = rte_rre(again.transform, true_turned)
    assert rte < 0.5 and rre < 1.5
    assert again.overlap > retried.config.retry_below_overlap
    for layer in again.layers:  # every layer's pose is of the source as given
        assert rte_rre(layer, true_turned)[1] < 5.0


def test_the_consensus_start_registers_turns_that_the_weighted_start_misses(
        shipped_weights, scans, truth):
    """With the source turned by 60 to 120 deg, past the training's 30 deg, the coarse
    layer's weighted solve follows the wrong matches and the network misses the pair; the
    consensus start (``coarse_hypotheses``, the network alone's default) finds the turn,
    with no retry."""
    with pytest.raises(ValueError, match="coarse_hypotheses"):
        Registrar(weights=shipped_weights, network_alone=NetworkAlone(coarse_hypotheses=-1))
    # GICP starts from the weighted solve, and the paper's solve has no robust stage to start
    assert Registrar(weights=shipped_weights, refinement="gicp").model.solve.coarse_hypotheses == 0
    assert Registrar(weights=shipped_weights, refinement="none",
                     coarse_robust_m=0.0).model.solve.coarse_hypotheses == 0
    weighted, consensus = (Registrar(weights=shipped_weights, refinement="none",
                                     retry_below_overlap=0.0, **h)
                           for h in ({"network_alone": NetworkAlone(coarse_hypotheses=0)}, {}))
    # 90 and 120 deg since the robust solve keeps the consensus it starts from
    for deg in (60.0, 70.0, 90.0, 120.0):
        features = [weighted.extract(turned(scans[0], deg)), weighted.extract(scans[1])]
        true_turned = truth @ np.linalg.inv(yaw_matrix(deg))
        rte, rre = rte_rre(weighted.register(*features).transform, true_turned)
        assert rte > 2.0 and rre > 5.0
        rte, rre = rte_rre(consensus.register(*features).transform, true_turned)
        assert rte < 0.1 and rre < 1.0  # 0.01 m and 0.5 deg here


def test_a_pair_that_lands_is_not_retried_and_the_setting_is_checked(shipped_weights, scans):
    with pytest.raises(ValueError, match="retry_below_overlap"):
        Registrar(weights=shipped_weights, retry_below_overlap=1.5)
    plain = Registrar(weights=shipped_weights, refinement="none", retry_below_overlap=0.0)
    retrying = Registrar(weights=shipped_weights, refinement="none")
    features = [plain.extract(scans[0]), plain.extract(scans[1])]
    alone, checked = plain.register(*features), retrying.register(*features)
    assert checked.overlap >= retrying.config.retry_below_overlap
    assert checked.retries == 0 and checked.source_move == ""
    np.testing.assert_array_equal(checked.transform, alone.transform)


def test_the_retry_policy_draws_only_while_under_the_threshold_and_keeps_the_highest():
    from hregnet_core.registrar import best_landing

    drawn = []

    def tries(overlaps):
        for value in overlaps:
            drawn.append(value)
            yield value

    # lands at once: nothing drawn, nothing run
    assert best_landing(0.7, tries([0.9]), 0.6, float) == (0.7, 0)
    assert drawn == []
    # the second try lands: the third is never drawn
    assert best_landing(0.2, tries([0.4, 0.65, 0.99]), 0.6, float) == (0.65, 2)
    assert drawn == [0.4, 0.65]
    # none lands: every try drawn, the highest kept, the earlier one on a tie
    drawn.clear()
    firsts = [(0.3, "a"), (0.5, "b"), (0.5, "c"), (0.1, "d")]
    assert best_landing((0.2, "given"), tries(firsts), 0.6, lambda r: r[0]) == ((0.5, "b"), 4)
    # a worse try never replaces the pose it was drawn for
    assert best_landing(0.4, iter([0.1, 0.3]), 0.6, float) == (0.4, 2)


def test_the_retries_stop_before_one_that_would_overrun_their_budget(shipped_weights,
                                                                      monkeypatch):
    """A fake network that takes 100 ms of a fake clock and never lands: under a 250 ms
    budget two retries fit (the third would end at 300 ms); without one, every move runs."""
    from hregnet_core.registrar import Registration, ScanFeatures

    def retries_under(budget_ms):
        registrar = Registrar(weights=shipped_weights, refinement="none",
                              retry_along_m=[], retry_turns=[0.1, 0.2, 0.3],
                              retry_shifts_m=[5.0],
                              retry_budget_ms=budget_ms)
        clock = [0.0]

        def network(pyramid, target, move=None, name=""):
            clock[0] += 0.1
            pose = np.eye(4) if move is None else move.copy()
            return Registration(pose, [pose] * 3, 0.5, source_move=name)

        registrar._clock = lambda: clock[0]
        monkeypatch.setattr(registrar, "_network", network)
        monkeypatch.setattr(registrar, "_pyramid", lambda xyz, **_: ({}, None, None))
        monkeypatch.setattr(registrar, "overlap", lambda source, target, transform: 0.1)
        scan = ScanFeatures({}, 8, 0.0, points=np.zeros((8, 3), np.float32))
        return registrar.register(scan, scan).retries

    assert retries_under(250.0) == 2
    assert retries_under(50.0) == 1  # the first retry always fits: none ran before it
    assert retries_under(0.0) == 4
    with pytest.raises(ValueError, match="retry_budget_ms"):
        Registrar(weights=shipped_weights, retry_budget_ms=-1.0)


def test_along_track_moves_a_pose_further_along_its_own_horizontal_travel():
    from hregnet_core.registrar import along_track

    pose = yaw_matrix(30.0)
    pose[:3, 3] = [3.0, 4.0, 0.5]
    moved = along_track(pose, 10.0)
    np.testing.assert_allclose(moved[:3, 3], [9.0, 12.0, 0.5])  # 5 m of travel -> 15 m
    np.testing.assert_array_equal(moved[:3, :3], pose[:3, :3])
    np.testing.assert_allclose(along_track(np.eye(4), -4.0)[:3, 3], [-4.0, 0.0, 0.0])


def test_the_fine_layers_from_a_start_off_along_the_road_come_back_to_the_truth(
        shipped_weights, scans, truth):
    from hregnet_core.metrics import rte_rre
    from hregnet_core.registrar import along_track

    registrar = Registrar(weights=shipped_weights, refinement="none")
    source, target = registrar.extract(scans[0]), registrar.extract(scans[1])
    start = along_track(truth, -3.0)  # fallen 3 m short, as a coarse miss on a road does
    result = registrar.fine_from(source, target, start, "along 3 m")
    np.testing.assert_array_equal(result.layers[0], start)
    assert rte_rre(start, truth)[0] > 2.9
    rte, rre = rte_rre(result.transform, truth)
    assert rte < 1.0 and rre < 2.0
    assert result.overlap > registrar.overlap(source, target, start) + 0.1
    assert result.source_move == "along 3 m"


def test_a_retry_tries_the_fine_layers_along_the_coarse_travel_first(shipped_weights,
                                                                     monkeypatch):
    """Fakes: the coarse layer answers 6 m along x and never lands; the fine layers land
    0.9 from 8 m further on. The along-track starts come before any moved source."""
    from hregnet_core.registrar import Registration, ScanFeatures

    registrar = Registrar(weights=shipped_weights, refinement="none",
                          retry_along_m=[4.0, 8.0], retry_turns=[0.3], retry_shifts_m=[])
    coarse = np.eye(4)
    coarse[0, 3] = 6.0
    starts, networks = [], []

    def network(pyramid, target, move=None, name=""):
        networks.append(name)
        return Registration(coarse, [coarse] * 3, 0.5, source_move=name)

    def fine_from(source, target, start, name=""):
        starts.append(start[:3, 3].copy())
        result = Registration(start, [start] * 3, 0.5, source_move=name)
        result.overlap = 0.9 if start[0, 3] == 14.0 else 0.2
        return result

    monkeypatch.setattr(registrar, "_network", network)
    monkeypatch.setattr(registrar, "_pyramid", lambda xyz, **_: ({}, None, None))
    monkeypatch.setattr(registrar, "fine_from", fine_from)
    monkeypatch.setattr(registrar, "overlap", lambda source, target, transform: 0.1)
    scan = ScanFeatures({}, 8, 0.0, points=np.zeros((8, 3), np.float32))
    result = registrar.register(scan, scan)
    np.testing.assert_allclose(starts, [[10.0, 0.0, 0.0], [14.0, 0.0, 0.0]])
    assert networks == [""]  # the pair itself; the turn never ran
    assert result.source_move == "along 8 m" and result.retries == 2
    assert result.transform[0, 3] == 14.0


def test_refinement_paper_runs_the_paper_s_solves_and_the_seven_settings_give_it_too(
        shipped_weights, scans):
    """``paper``: one weighted SVD a layer, layer 1 point-to-point from 1024 keypoints, no
    consensus start, no retries; bit for bit the network alone with those spelled out, and
    another pose than ``none``'s solves."""
    paper = Registrar(weights=shipped_weights, refinement="paper", coarse_robust_m=6.0)
    assert paper.model.solve == PaperSolve()
    assert paper.layer1_keypoints == 1024 and paper.retry_below_overlap == 0.0
    spelled_out = Registrar(weights=shipped_weights, refinement="none", coarse_robust_m=0.0,
                            fine_robust_m=0.0, retry_below_overlap=0.0,
                            network_alone=NetworkAlone(coarse_hypotheses=0, plane_m=0.0,
                                                       layer1_keypoints=1024))
    alone = Registrar(weights=shipped_weights, refinement="none")
    on_paper = paper.register(*scans)
    np.testing.assert_array_equal(on_paper.transform, spelled_out.register(*scans).transform)
    assert not np.array_equal(on_paper.transform, alone.register(*scans).transform)
    assert on_paper.fitness is None and on_paper.retries == 0


def test_a_retry_turn_is_in_radians(shipped_weights):
    registrar = Registrar(weights=shipped_weights, retry_turns=[math.pi / 2])
    (name, move), *_ = registrar.retry_moves
    assert name == "turn 90 deg"
    np.testing.assert_allclose(move, yaw_matrix(90.0), atol=1e-15)
