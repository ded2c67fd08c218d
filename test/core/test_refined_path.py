"""The refined default path, specified: fusion, disagreement and its settlement, the gates,
the motion prior over a dropped scan, the choice among GICP's starts, GICP's covariance.

``FrameGapOdometry`` runs against ``CorridorGicp``, a stand-in for the Registrar that knows
the true sensor poses and answers as GICP does in a corridor: from a start inside its basin
it converges across the corridor but keeps most of a start's error along it (x), its answer
is noisy (seeded) with a spread drawn from its own information and growing with the start's
error, and its inlier share falls off with the answer's error. Each expectation is computed
here, from the constraints the odometry was given; none is read back from the odometry.
"""
from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hregnet_core.odometry import FrameGapOdometry, PlausibilityLimits, VerificationLimits
from hregnet_core.refinement import GicpSettings, Refined, prepare, refine
from hregnet_core.registrar import Registrar, Registration

DT_S = 0.1
BASIN_M, BASIN_RAD = 1.5, math.radians(8)  # GICP's convergence region in the stand-in
KEPT_SHARE = np.array([0.9, 0, 0, 0, 0, 0])  # of a start's error GICP keeps: along the corridor
FIT_AT_TRUTH, FIT_FALLOFF_M = 0.85, 1.5  # inlier share = 0.85 exp(-answer's error / 1.5 m)
CORRIDOR = np.diag([2500.0, 1e5, 1e5, 1e6, 1e6, 1e6])  # weak along x: 2 cm there, 3 mm across
LIMITS, VERIFICATION = PlausibilityLimits(), VerificationLimits()


def pose(x, y=0.0, yaw=0.0):
    m = np.eye(4)
    m[:3, :3] = Rotation.from_rotvec([0.0, 0.0, yaw]).as_matrix()
    m[:2, 3] = x, y
    return m


def tangent(motion):
    """A rigid motion [4, 4] -> (translation [3], rotation vector [3])."""
    return np.concatenate([motion[:3, 3], Rotation.from_matrix(motion[:3, :3]).as_rotvec()])


def motion_of(vector):
    """The inverse of ``tangent``."""
    m = np.eye(4)
    m[:3, :3] = Rotation.from_rotvec(vector[3:]).as_matrix()
    m[:3, 3] = vector[:3]
    return m


def error(a, b):
    """(metres, radians) between two poses [4, 4]."""
    apart = tangent(np.linalg.inv(a) @ b)
    return float(np.linalg.norm(apart[:3])), float(np.linalg.norm(apart[3:]))


def corridor_information(source, target):
    """The consecutive pair sees the corridor; a longer gap overlaps less: half the information."""
    return CORRIDOR if source - target == 1 else CORRIDOR / 2


class CorridorGicp:
    """Registrar stand-in. Scan i is ``scan(i)``, ``sensor_poses[i]`` its true pose.

    ``information(source, target)`` [6, 6] is what GICP reports for a pair (and the spread
    its answers are drawn with); ``lands_at[(source, target)] = (offset [4, 4], fitness)``:
    GICP on that pair ends at the truth moved by ``offset`` from any start (periodic or
    symmetric structure); ``network_error[i]`` [4, 4] moves the network's answer for source
    scan i; ``confidence[i]`` is the network's confidence for it (0.5 if not given).
    ``refined[(source, target)]`` lists each GICP's (initial, Refined).
    """

    refinement = "gicp"

    def __init__(self, sensor_poses, information=corridor_information, seed=0):
        self.sensor_poses, self.information = sensor_poses, information
        self.rng = np.random.default_rng(seed)
        self.lands_at: dict[tuple[int, int], tuple[np.ndarray, float]] = {}
        self.network_error: dict[int, np.ndarray] = {}
        self.confidence: dict[int, float] = {}
        self.refined: dict[tuple[int, int], list[tuple[np.ndarray, Refined]]] = {}

    def extract(self, points):
        return int(points[0, 0])

    def truth(self, source, target):
        return np.linalg.inv(self.sensor_poses[target]) @ self.sensor_poses[source]

    def refine(self, source, target, initial):
        truth, information = self.truth(source, target), self.information(source, target)
        if (source, target) in self.lands_at:
            offset, fitness = self.lands_at[source, target]
            answer = truth @ offset
        else:
            start = tangent(np.linalg.inv(truth) @ initial)
            metres, rad = np.linalg.norm(start[:3]), np.linalg.norm(start[3:])
            if metres < BASIN_M and rad < BASIN_RAD:
                spread = 1.0 + metres / BASIN_M
                noise = self.rng.multivariate_normal(np.zeros(6), np.linalg.inv(information))
                answer = truth @ motion_of(KEPT_SHARE * start + spread * noise)
            else:  # a wrong optimum where it started
                answer = np.array(initial, float)
            fitness = FIT_AT_TRUTH * math.exp(-error(answer, truth)[0] / FIT_FALLOFF_M)
        refined = Refined(answer, fitness, information, True)
        self.refined.setdefault((source, target), []).append((np.array(initial, float), refined))
        return refined

    def register(self, source, target, guesses=None):
        network = self.truth(source, target) @ self.network_error.get(source, np.eye(4))
        best, name = self.refine(source, target, network), "network"
        for guess_name, guess in (guesses or {}).items():
            candidate = self.refine(source, target, guess)
            if candidate.fitness > best.fitness:
                best, name = candidate, guess_name
        return Registration(best.transform, [network] * 3, self.confidence.get(source, 0.5),
                            fitness=best.fitness, information=best.information, candidate=name)

    def only_answer(self, source, target):
        """The one GICP answer [4, 4] for a pair (fails if GICP ran on it more than once)."""
        runs = self.refined[source, target]
        assert len(runs) == 1, f"GICP ran {len(runs)} times on {source} -> {target}"
        return runs[0][1].transform


def scan(i):
    return np.full((10, 3), float(i))


def drive(steps_m, yaw_rate=0.1):
    """True sensor poses from the first, one per DT_S, each step ``steps_m[i]`` metres."""
    poses = [np.eye(4)]
    for step_m in steps_m:
        poses.append(poses[-1] @ pose(step_m, yaw=yaw_rate * DT_S))
    return poses


def run(registrar, scans, frame_gap=4, limits=LIMITS):
    odometry = FrameGapOdometry(registrar, frame_gap, limits=limits)
    return {i: odometry.process(scan(i), i * DT_S) for i in scans}


# --- fusion ---------------------------------------------------------------------------
def test_agreeing_constraints_are_fused_by_their_information():
    # the consecutive pair sees the corridor (weak along x); the frame-gap pair also sees a
    # cross street (firm along x, weaker across): unequal, direction-dependent information
    consecutive_info = CORRIDOR
    gap_info = np.diag([1.6e4, 4e3, 1e4, 4e5, 4e5, 4e5])
    truth = drive([1.0] * 11)
    gicp = CorridorGicp(truth, lambda s, t: consecutive_info if s - t == 1 else gap_info)
    steps = run(gicp, range(12), frame_gap=4)
    tolerance_m, tolerance_rad = 5e-4, 5e-5  # tangent spaces differ at second order (mm x mrad)
    corrections, misweighted = [], []
    for k in range(5, 12):
        assert steps[k].source == "fused", (k, steps[k].reason)
        a = steps[k - 1].pose @ gicp.only_answer(k, k - 1)
        b = steps[k - 4].pose @ gicp.only_answer(k, k - 4)
        delta = tangent(np.linalg.inv(a) @ b)
        total = consecutive_info + gap_info
        expected = a @ motion_of(np.linalg.solve(total, gap_info @ delta))
        metres, rad = error(steps[k].pose, expected)
        assert metres < tolerance_m and rad < tolerance_rad, (k, metres, rad)
        floor = np.repeat([VERIFICATION.position_variance_m2,
                           VERIFICATION.orientation_variance_rad2], 3)
        assert np.allclose(steps[k].covariance, np.linalg.inv(total) + np.diag(floor),
                           rtol=1e-5, atol=0)  # inversion's ridge: 1e-9 of the trace
        # the twist's: the motion from scan k - 1, measured by the consecutive pair alone
        assert np.allclose(steps[k].motion_covariance, np.linalg.inv(consecutive_info),
                           rtol=1e-5, atol=0)
        corrections.append(error(a, expected)[0])
        wrong = a @ motion_of(np.linalg.solve(total, consecutive_info @ delta))
        misweighted.append(error(wrong, expected)[0])
    # the checks above could tell the consecutive pose alone, or the wrong weighting, apart
    assert max(corrections) > 10 * tolerance_m and max(misweighted) > 10 * tolerance_m


# --- disagreement, settled on the consecutive pair ---------------------------------------
def speed_up_at(k, before_m=1.0, after_m=1.8, n=12):
    """A car that speeds up from scan k on: the constant-velocity prior falls 0.8 m short."""
    return drive([before_m if i < k else after_m for i in range(1, n)])


def test_a_disagreeing_frame_gap_pose_that_fits_better_replaces_the_consecutive_one():
    # GICP from the short prior slides along the corridor and stops 0.7 m short with a fair
    # fit; the network's frame-gap answer is right, and GICP from it fits the consecutive pair
    truth = speed_up_at(7)
    gicp = CorridorGicp(truth)
    steps = run(gicp, range(12), frame_gap=4)
    _, from_prior = gicp.refined[7, 6][0]
    short_m = error(steps[6].pose @ from_prior.transform, truth[7])[0]
    assert short_m > VERIFICATION.max_disagreement_m
    assert from_prior.fitness > VERIFICATION.min_fitness  # not gated: only the check can tell
    assert steps[7].candidates["consecutive"] == "frame_gap"
    assert steps[7].source == "fused"
    assert error(steps[7].pose, truth[7])[0] < VERIFICATION.max_disagreement_m


def test_a_disagreeing_frame_gap_pose_that_fits_worse_does_not():
    # pillars along the corridor: every GICP on the frame-gap pair ends one period (0.8 m) off
    # with a fair fit; GICP from there on the consecutive pair fits worse than from the prior
    truth = drive([1.0] * 11)
    gicp = CorridorGicp(truth)
    gicp.lands_at[7, 3] = (pose(0.8), 0.5)
    steps = run(gicp, range(12), frame_gap=4)
    assert len(gicp.refined[7, 6]) == 2  # the disagreement was settled on the consecutive pair
    (_, from_prior), (_, from_gap) = gicp.refined[7, 6]
    assert from_gap.fitness < from_prior.fitness
    assert steps[7].source == "consecutive" and steps[7].candidates["consecutive"] == "prior"
    assert np.allclose(steps[7].pose, steps[6].pose @ from_prior.transform, atol=1e-12)


# --- the gates on the refined path ------------------------------------------------------
GATED = {  # constraint, where GICP lands (offset from the truth), what the reason names
    "consecutive at 60 m/s": ("consecutive", pose(5.0), "speed 60.0 m/s"),
    "consecutive turning 5 rad/s": ("consecutive", pose(0.0, yaw=0.5), "rotation rate"),
    "consecutive non-finite": ("consecutive", np.full((4, 4), np.nan), "non-finite"),
    "frame gap at 60 m/s": ("frame_gap", pose(20.0), "speed 60.0 m/s"),
}


@pytest.mark.parametrize("case", GATED)
def test_an_implausible_refined_constraint_is_gated(case):
    name, offset, reason = GATED[case]
    truth, k = drive([1.0] * 11, yaw_rate=0.3), 8
    gicp = CorridorGicp(truth)
    # a scene that fits GICP well at a wrong place (periodic or symmetric structure)
    gicp.lands_at[k, k - 1 if name == "consecutive" else k - 4] = (offset, 0.8)
    steps = run(gicp, range(12), frame_gap=4)
    assert steps[k].gated == (name,) and f"{name}: {reason}" in steps[k].reason
    assert steps[k].source == ("frame_gap" if name == "consecutive" else "consecutive")
    assert not steps[k].fallback
    assert error(steps[k].pose, truth[k])[0] < VERIFICATION.max_disagreement_m


def test_a_network_answer_below_min_confidence_is_not_used():
    truth, k = drive([1.0] * 11), 8
    gicp = CorridorGicp(truth)
    gicp.confidence[k] = 0.1
    steps = run(gicp, range(12), frame_gap=4, limits=PlausibilityLimits(min_confidence=0.3))
    # GICP from the consecutive pose on the frame-gap pair stands in for the network's answer
    assert steps[k].candidates["frame_gap"] == "prior" and steps[k].confidence == 0.1
    assert all(steps[i].candidates["frame_gap"] == "network" for i in range(4, 12) if i != k)


# --- the motion prior ---------------------------------------------------------------------
def test_over_a_dropped_scan_on_a_curve_the_prior_turns_by_the_time_ratio():
    truth = drive([1.0] * 3, yaw_rate=0.5)
    gicp = CorridorGicp(truth)
    steps = run(gicp, [0, 1, 3], frame_gap=2)  # stamps 0, 0.1, 0.3: scan 2 lost
    last_motion = tangent(np.linalg.inv(steps[0].pose) @ steps[1].pose)
    initial, _ = gicp.refined[3, 1][0]  # the consecutive GICP's start: the prediction
    predicted = tangent(initial)
    assert abs(last_motion[5]) > 0.04  # the last step turned (0.05 rad)
    assert predicted[5] == pytest.approx(2 * last_motion[5], abs=1e-9)
    assert np.allclose(predicted[:3], 2 * last_motion[:3], atol=1e-9)


# --- the choice among GICP's starts -----------------------------------------------------
def test_the_initial_guess_whose_gicp_fits_best_wins():
    fitness = {"network": 0.6, "prior": 0.9, "frame_gap": 0.5}  # the best neither first nor last
    guesses = {name: pose(3.0 * i) for i, name in enumerate(fitness)}

    def refine_stub(source, target, initial):
        name = next(n for n, g in guesses.items() if np.array_equal(g, initial))
        return Refined(initial, fitness[name], np.eye(6), True)

    best, name = Registrar.best_refined(SimpleNamespace(refine=refine_stub), None, None,
                                        guesses)
    assert name == "prior" and best.fitness == 0.9
    assert np.array_equal(best.transform, guesses["prior"])


# --- GICP's covariance --------------------------------------------------------------------
def room(rng, noise_m, n=20000):
    """Points [about n, 3] sampled on a room's surfaces (floor, ceiling, walls, two pillars),
    each moved by Gaussian noise of ``noise_m`` per axis."""
    def plane(origin, u, v, count):
        a = rng.uniform(0.0, 1.0, (count, 2))
        return np.asarray(origin, float) + a[:, :1] * u + a[:, 1:] * v

    x, y, z = np.eye(3)
    parts = [plane([-10, -6, 0], 20 * x, 12 * y, n // 4),
             plane([-10, -6, 4], 20 * x, 12 * y, n // 8)]
    parts += [plane([-10, side, 0], 20 * x, 4 * z, n // 8) for side in (-6, 6)]
    parts += [plane([end, -6, 0], 12 * y, 4 * z, n // 10) for end in (-10, 10)]
    for cx, cy in ((3, 2), (-4, -1)):
        parts += [plane([cx, cy, 0], x, 4 * z, n // 40), plane([cx, cy, 0], y, 4 * z, n // 40)]
    points = np.concatenate(parts)
    return points + rng.normal(0.0, noise_m, points.shape)


def test_gicp_covariance_matches_the_spread_of_its_estimates():
    # two scans of the room, sampled independently, each with 1 cm of range noise; the
    # covariance GICP reports must be the spread of its estimates over many such pairs
    settings, sigma_m, trials = GicpSettings(), 0.01, 16
    motion = pose(0.5, 0.2, yaw=0.05)
    estimates, predicted = [], []
    for trial in range(trials):
        rng = np.random.default_rng(trial)
        target = room(rng, sigma_m)
        source = (room(rng, sigma_m) - motion[:3, 3]) @ motion[:3, :3]  # in its own frame
        refined = refine(prepare(source, settings, 0.25), prepare(target, settings, 0.25),
                         np.eye(4), settings)
        estimates.append(refined.transform[:3, 3])
        predicted.append(np.linalg.inv(refined.information)[:3, :3])
    spread = np.trace(np.cov(np.array(estimates).T))
    reported = np.trace(np.mean(predicted, axis=0))
    # a sample variance of 16 draws on 3 axes is good to about +-30 %: within a factor 3
    assert reported / 3 < spread < 3 * reported, (spread, reported)


def test_gicp_information_is_its_hessian_over_the_residual_variance():
    import small_gicp

    settings, rng = GicpSettings(), np.random.default_rng(1)
    source, target = (prepare(room(rng, 0.02), settings, 0.25) for _ in range(2))
    start = pose(0.3, -0.2, yaw=0.03)
    result = small_gicp.align(target.cloud, source.cloud, target.tree, init_T_target_source=start,
                              registration_type="GICP",
                              max_correspondence_distance=settings.max_correspondence_m,
                              num_threads=settings.threads, max_iterations=settings.max_iterations)
    # least squares: covariance = s^2 H^-1, s^2 = sum r^2 / (inliers - 6), error = sum r^2 / 2
    variance = 2.0 * result.error / (result.num_inliers - 6)
    order = [3, 4, 5, 0, 1, 2]  # small_gicp's rotation-first order -> translation first
    expected = np.asarray(result.H)[np.ix_(order, order)] / variance
    refined = refine(source, target, start, settings)
    assert np.allclose(refined.information, expected, rtol=1e-6)
    assert not np.isclose(variance, 1.0, rtol=0.5)  # the scaling is not a no-op here
