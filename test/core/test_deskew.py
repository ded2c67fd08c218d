"""Deskew before preprocessing: each point moved to the scan's stamp by the motion prior, from
its time (or azimuth), on every path of the odometry, the default GICP path's included."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from hregnet_core.deskew import Deskew, RevolutionMotion, azimuth_fraction, correct
from hregnet_core.odometry import FrameGapOdometry, scale_motion
from hregnet_core.simulator import ScannerConfig, Simulator
from hregnet_core.sweep import revolution_fraction

STEPS = 400  # azimuth firings per revolution: the geometry of a scan, faster


def _pair(seed: int = 9, frames: int = 20, index: int = 10):
    """The same scan recorded at one instant and while moving, its point times and its
    revolution's motion."""
    still = Simulator(seed=seed, frames=frames, scanner=ScannerConfig(azimuth_steps=STEPS))
    moving = Simulator(seed=seed, frames=frames,
                       scanner=ScannerConfig(azimuth_steps=STEPS, motion_distortion=True))
    distorted, times_s = moving.timed_scan(index)
    motion = RevolutionMotion(np.linalg.inv(still.poses_lidar[index])
                              @ still.poses_lidar[index + 1],
                              still.times[index + 1] - still.times[index])
    return still.scan(index), distorted, times_s, motion


def test_deskew_from_point_times_restores_a_scan_distorted_by_its_motion():
    instant, distorted, times_s, motion = _pair()
    assert np.abs(times_s).max() <= motion.period_s / 2 + 1e-6
    assert np.linalg.norm(distorted[:, :3] - instant[:, :3], axis=1).max() > 0.2
    restored = Deskew("time").apply(distorted, times_s, motion)
    np.testing.assert_allclose(restored[:, :3], instant[:, :3], atol=2e-3)
    np.testing.assert_array_equal(restored[:, 3], distorted[:, 3])  # intensity kept


def test_deskew_from_azimuth_restores_it_nearly_where_the_scan_has_no_times():
    """The azimuth of a distorted point is a little off its firing's, so less exactly."""
    instant, distorted, _, motion = _pair()
    restored = Deskew("azimuth").apply(distorted, None, motion)
    before = np.linalg.norm(distorted[:, :3] - instant[:, :3], axis=1).mean()
    after = np.linalg.norm(restored[:, :3] - instant[:, :3], axis=1).mean()
    assert after < 0.05 * before


def test_azimuth_model_is_kittis_by_default_and_turns_and_starts_where_configured():
    rng = np.random.default_rng(0)
    xyz = rng.normal(size=(500, 3))
    np.testing.assert_allclose(azimuth_fraction(xyz),
                               revolution_fraction(torch.from_numpy(xyz)).numpy(), atol=1e-9)
    ahead, left, behind = np.array([[1.0, 0, 0], [0, 1.0, 0], [-1.0, 1e-9, 0]])
    assert azimuth_fraction(ahead[None])[0] == pytest.approx(0.0)
    # clockwise from behind: the left side fires before the front; counterclockwise after it
    assert azimuth_fraction(left[None])[0] == pytest.approx(-0.25)
    assert azimuth_fraction(left[None], "counterclockwise")[0] == pytest.approx(0.25)
    # a revolution that starts facing forward: the stamp faces behind
    assert azimuth_fraction(behind[None], start=0.0)[0] == pytest.approx(0.0, abs=1e-6)
    assert azimuth_fraction(ahead[None], start=0.0)[0] == pytest.approx(-0.5)


def test_auto_takes_the_time_field_where_the_scan_has_one_and_else_leaves_it_alone():
    _, distorted, times_s, motion = _pair()
    auto = Deskew("auto")
    np.testing.assert_array_equal(auto.apply(distorted, times_s, motion),
                                  Deskew("time").apply(distorted, times_s, motion))
    assert auto.apply(distorted, None, motion) is distorted
    assert Deskew("off").apply(distorted, times_s, motion) is distorted
    assert auto.apply(distorted, times_s, None) is distorted  # no prior yet: the first scans


def test_time_refuses_a_scan_without_point_times_and_bad_settings_are_named():
    _, distorted, _, motion = _pair()
    with pytest.raises(ValueError, match="deskew 'time' needs a per-point time field"):
        Deskew("time").apply(distorted, None, motion)
    with pytest.raises(ValueError, match="point times for"):
        Deskew("time").apply(distorted, np.zeros(3), motion)
    with pytest.raises(ValueError, match="deskew must be one of auto, time, azimuth, off"):
        Deskew("yes")
    with pytest.raises(ValueError, match="deskew_spin"):
        Deskew("azimuth", spin="left")


def test_correct_moves_each_point_by_its_share_of_the_motion():
    motion = scale_motion(np.array([[0.0, -1, 0, 2], [1, 0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]),
                          0.05)
    xyz = np.random.default_rng(1).normal(scale=20, size=(100, 3)).astype(np.float32)
    fraction = np.linspace(-0.5, 0.5, 100)
    expected = np.stack([scale_motion(motion, f)[:3, :3] @ p + scale_motion(motion, f)[:3, 3]
                         for p, f in zip(xyz.astype(np.float64), fraction)])
    np.testing.assert_allclose(correct(xyz, fraction, motion), expected, atol=1e-4)


class _SpyRegistrar:
    """The network alone as a test double: a fixed motion per registration, and a record of
    what each extraction was given."""

    refinement = "none"

    def __init__(self, motion: np.ndarray, mode: str = "auto"):
        self.motion, self.deskew, self.calls = motion, Deskew(mode), []

    def extract(self, points, times_s=None, motion=None):
        self.calls.append((times_s, motion))
        return None

    def register(self, source, target):
        from types import SimpleNamespace

        return SimpleNamespace(transform=self.motion, confidence=1.0)


def test_odometry_hands_the_extraction_the_point_times_and_its_last_motion():
    step = scale_motion(np.array([[0.0, -1, 0, 3], [1, 0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]),
                        0.03)
    spy = _SpyRegistrar(step)
    odometry = FrameGapOdometry(spy, frame_gap=1)
    times = np.zeros(5)
    for stamp in (0.0, 0.1, 0.3):  # a scan dropped before the third
        odometry.process(np.zeros((5, 3)), stamp, times)
    assert [c[1] is None for c in spy.calls] == [True, True, False]
    assert spy.calls[2][0] is times
    prior = spy.calls[2][1]
    np.testing.assert_allclose(prior.transform, step, atol=1e-12)
    assert prior.period_s == pytest.approx(0.1)
    # a registrar that does not deskew is given the points alone
    quiet = _SpyRegistrar(step, mode="off")
    FrameGapOdometry(quiet, frame_gap=1).process(np.zeros((5, 3)), 0.0, times)
    assert quiet.calls == [(None, None)]


def test_the_default_gicp_odometry_deskews_each_scan_before_gicp(shipped_weights):
    """The refined default (``refinement gicp``, ``deskew auto``): after two scans, the third
    scan's GICP input lies where the scan taken at one instant does, not where it was
    smeared."""
    from hregnet_core.registrar import Registrar

    frames = 4
    still = Simulator(seed=31, frames=frames, scanner=ScannerConfig(azimuth_steps=STEPS))
    moving = Simulator(seed=31, frames=frames,
                       scanner=ScannerConfig(azimuth_steps=STEPS, motion_distortion=True))
    registrar = Registrar(weights=shipped_weights, retry_below_overlap=0.0)
    assert registrar.refinement == "gicp" and registrar.deskew.mode == "auto"
    odometry = FrameGapOdometry(registrar, frame_gap=1)
    for k in range(2):
        points, times_s = moving.timed_scan(k)
        odometry.process(points, moving.times[k], times_s)
    distorted, times_s = moving.timed_scan(2)
    deskewed = odometry.extract(distorted, times_s).refine_input.cloud.points()[:, :3]
    smeared = registrar.extract(distorted).refine_input.cloud.points()[:, :3]
    truth = cKDTree(still.scan(2)[:, :3])
    off_deskewed, off_smeared = (truth.query(cloud)[0].mean() for cloud in (deskewed, smeared))
    assert off_deskewed < 0.6 * off_smeared


def test_both_streams_hand_each_scans_point_times_to_the_odometry():
    from types import SimpleNamespace

    from hregnet_core.odometry import stream
    from hregnet_core.online import stream_online

    points, times = np.zeros((5, 3)), np.linspace(-0.05, 0.05, 5)
    for run in (stream, lambda odometry, scans, stamps: stream_online(odometry, scans, stamps,
                                                                       rate=100.0)):
        calls = []
        odometry = SimpleNamespace(
            process=lambda p, s, t=None, calls=calls: calls.append((p, s, t)) or
            SimpleNamespace(pose=np.eye(4)),
            next_job=lambda: None, coverage=lambda: 0.0)
        run(odometry, [(points, times), points], [0.0, 0.1])
        assert [(c[0] is points, c[1], c[2] is times) for c in calls] == [
            (True, 0.0, True), (True, 0.1, False)]
        assert calls[1][2] is None
