"""Metrics checked against independent, hand-derived values."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hregnet_core import metrics


def yaw(angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def drive(steps: list[np.ndarray]) -> np.ndarray:
    """Chain relative motions ``[4, 4]`` into poses ``[len(steps) + 1, 4, 4]`` from the identity."""
    poses = [np.eye(4)]
    for step in steps:
        poses.append(poses[-1] @ step)
    return np.array(poses)


def motion(forward_m: float, yaw_rad: float = 0.0) -> np.ndarray:
    step = np.eye(4)
    step[:3, :3] = yaw(yaw_rad)
    step[0, 3] = forward_m
    return step


def test_identical_trajectories_have_zero_error():
    gt = drive([motion(1.2, 0.01)] * 400)
    summary = metrics.odometry_summary(gt, gt.copy())
    for key in ("t_err_pct", "r_err_deg_per_100m", "ate_m", "rpe_trans_rmse_m", "rpe_rot_mean_deg"):
        assert summary[key] == pytest.approx(0.0, abs=1e-6), key


def constant_speed_segments(frames: int, step_m: float) -> list[tuple[float, int]]:
    """(length, frames spanned) of the devkit's segments on a drive of equal steps, in closed
    form: a segment of length L from every 10th frame ends at the first frame past L."""
    segments = []
    for length in (100, 200, 300, 400, 500, 600, 700, 800):
        span = int(np.floor(length / step_m + 1e-9)) + 1
        segments += [(float(length), span)] * len(range(0, frames - span, 10))
    return segments


def test_translations_scaled_by_one_percent_give_one_percent_drift_on_a_straight_drive():
    gt = drive([motion(1.0)] * 900)
    est = gt.copy()
    est[:, :3, 3] *= 1.01
    t_err_pct, r_err = metrics.kitti_drift(gt, est)
    # A segment spanning n frames is estimated 1.01 n m long: an error of 0.01 n m over L.
    expected = np.mean([100 * 0.01 * span * 1.0 / length
                        for length, span in constant_speed_segments(901, 1.0)])
    assert t_err_pct == pytest.approx(expected, rel=1e-6)
    assert t_err_pct == pytest.approx(1.0, abs=0.01)
    assert r_err == pytest.approx(0.0, abs=1e-9)


def test_constant_yaw_rate_error_gives_the_expected_degrees_per_100_m():
    speed_m, yaw_error_rad = 1.5, np.radians(0.01)
    gt = drive([motion(speed_m)] * 1200)
    est = drive([motion(speed_m, yaw_error_rad)] * 1200)
    # Each frame of a segment adds yaw_error_rad of rotation error.
    expected = np.mean([100 * np.degrees(yaw_error_rad) * span / length
                        for length, span in constant_speed_segments(1201, speed_m)])
    _, r_err = metrics.kitti_drift(gt, est)
    assert r_err == pytest.approx(expected, rel=1e-6)
    assert r_err == pytest.approx(100 * np.degrees(yaw_error_rad) / speed_m, rel=0.01)


def test_drift_is_undefined_for_a_drive_shorter_than_100_m():
    gt = drive([motion(1.0)] * 90)
    assert metrics.kitti_drift(gt, gt) == (None, None)
    assert metrics.odometry_summary(gt, gt)["t_err_pct"] is None


def test_ate_aligns_a_rigidly_moved_estimate_but_sees_a_deformed_one():
    gt = drive([motion(1.0, 0.02)] * 200)
    offset = np.eye(4)
    offset[:3, :3] = Rotation.from_euler("zyx", [40, 5, -3], degrees=True).as_matrix()
    offset[:3, 3] = [10.0, -4.0, 2.0]
    assert metrics.ate_errors_m(gt, offset @ gt).max() < 1e-9
    bent = gt.copy()
    bent[:, 2, 3] += 0.5 * np.sign(np.arange(len(gt)) % 2 - 0.5)  # zero-mean +-0.5 m zig-zag in z
    assert np.sqrt(np.mean(metrics.ate_errors_m(gt, bent) ** 2)) == pytest.approx(0.5, rel=0.02)


def test_rpe_at_a_gap_sees_a_per_frame_scale_error():
    gt = drive([motion(1.0)] * 50)
    est = drive([motion(1.02)] * 50)
    out = metrics.rpe(gt, est, gap=10)
    assert out["rpe_trans_rmse_m"] == pytest.approx(10 * 0.02, rel=1e-9)
    assert out["rpe_rot_mean_deg"] == pytest.approx(0.0, abs=1e-6)


def test_rte_and_rre_of_a_known_perturbation():
    gt = motion(5.0, 0.3)
    est = gt.copy()
    axis = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    est[:3, :3] = gt[:3, :3] @ Rotation.from_rotvec(np.radians(3.0) * axis).as_matrix()
    est[:3, 3] += [0.3, -0.4, 0.0]
    rte, rre = metrics.rte_rre(est, gt)
    assert rte == pytest.approx(0.5)
    assert rre == pytest.approx(3.0, rel=1e-6)
    # Rounding pushes (trace - 1) / 2 past 1 for identical rotations: clipped, not NaN.
    assert metrics.rotation_angle_deg(np.eye(3) * (1 + 1e-12)) == 0.0


def test_registration_summary_takes_mean_and_std_over_successful_pairs_only():
    rte = np.array([0.1, 0.3, 2.5, 0.2])
    rre = np.array([0.5, 1.5, 0.1, 6.0])  # pair 3 fails on RTE, pair 4 on RRE
    out = metrics.registration_summary(rte, rre)
    assert out["recall"] == 0.5 and out["successful"] == 2
    assert out["rte_mean_m"] == pytest.approx(0.2) and out["rte_std_m"] == pytest.approx(0.1)
    assert out["rre_mean_deg"] == pytest.approx(1.0) and out["rre_std_deg"] == pytest.approx(0.5)
    assert metrics.registration_summary(np.array([3.0]), np.array([1.0]))["rte_mean_m"] is None


def test_layer_attribution_tells_coarse_misses_from_pairs_the_fine_layers_lost():
    # pairs: both fine | coarse off by 3 m, recovered | coarse fine, lost (RRE 6 deg) |
    # both off | coarse off by 7 deg of RRE, final fine
    rte, rre = np.array([0.1, 0.2, 0.3, 4.0, 0.1]), np.array([0.5, 0.4, 6.0, 1.0, 0.2])
    coarse_rte = np.array([0.5, 3.0, 0.6, 5.0, 1.0])
    coarse_rre = np.array([1.0, 1.0, 2.0, 9.0, 7.0])
    out = metrics.layer_attribution(rte, rre, coarse_rte, coarse_rre)
    counts = {k: v for k, v in out.items() if k not in ("recovered", "not_recovered")}
    assert counts == {"coarse_registered": 2, "failed": 2, "coarse_missed": 1, "lost_by_fine": 1,
                      "recovered_by_fine": 2}
    # how far off the coarse layer was: recovered pairs 2 and 5, the unrecovered pair 4
    assert out["recovered"]["coarse_rte_m_median"] == pytest.approx(2.0)
    assert out["recovered"]["coarse_rre_deg_p90"] == pytest.approx(1.0 + 0.9 * 6.0)
    assert out["not_recovered"] == {"coarse_rte_m_median": 5.0, "coarse_rte_m_p90": 5.0,
                                    "coarse_rre_deg_median": 9.0, "coarse_rre_deg_p90": 9.0}
    none_missed = metrics.layer_attribution(rte[:1], rre[:1], coarse_rte[:1], coarse_rre[:1])
    assert set(none_missed["not_recovered"].values()) == {None}
    # the final and the coarse poses are not interchangeable
    swapped = metrics.layer_attribution(coarse_rte, coarse_rre, rte, rre)
    assert swapped["failed"] == 3 and swapped["lost_by_fine"] == 2


def test_recall_curve_counts_pairs_below_each_threshold():
    curve = metrics.recall_curve(np.array([0.1, 0.5, 0.5, 1.9]), np.array([0.0, 0.5, 0.6, 2.0]))
    np.testing.assert_allclose(curve, [0.0, 0.25, 0.75, 1.0])


def _pose(yaw_deg=0.0, roll_deg=0.0, shift=(0.0, 0.0, 0.0)):
    yaw, roll = np.radians(yaw_deg), np.radians(roll_deg)
    rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    rx = np.array([[1, 0, 0], [0, np.cos(roll), -np.sin(roll)], [0, np.sin(roll), np.cos(roll)]])
    pose = np.eye(4)
    pose[:3, :3] = rz @ rx
    pose[:3, 3] = shift
    return pose


def test_error_components_split_the_miss_along_across_and_up_and_into_yaw_and_tilt():
    truth = _pose(yaw_deg=20.0, shift=(6.0, 8.0, 0.1))  # travels along (0.6, 0.8)
    # 0.5 m too short along the travel, 0.2 m to its left, 0.05 m too high
    shift = truth[:3, 3] + [-0.5 * 0.6 - 0.2 * 0.8, -0.5 * 0.8 + 0.2 * 0.6, 0.05]
    est = _pose(yaw_deg=20.0 + 1.5, roll_deg=0.4, shift=shift)
    parts = metrics.error_components(est, truth)
    assert set(parts) == set(metrics.ERROR_COMPONENTS)
    assert np.isclose(parts["along_m"], -0.5) and np.isclose(parts["cross_m"], 0.2)
    assert np.isclose(parts["vertical_m"], 0.05)
    assert np.isclose(parts["yaw_deg"], 1.5, atol=0.01)
    assert np.isclose(parts["tilt_deg"], 0.4, atol=0.01)
    # the parts of the translation make up the RTE; a pure roll error has no yaw
    rte, _ = metrics.rte_rre(est, truth)
    assert np.isclose(np.hypot(np.hypot(parts["along_m"], parts["cross_m"]),
                               parts["vertical_m"]), rte)
    rolled = metrics.error_components(_pose(roll_deg=0.7), _pose())
    assert abs(rolled["yaw_deg"]) < 1e-9 and np.isclose(rolled["tilt_deg"], 0.7)
    # a batch gives one value per pair; a pair that does not move takes x as its travel
    batch = metrics.error_components(np.stack([est, _pose(shift=(0.3, 0, 0))]),
                                     np.stack([truth, _pose()]))
    assert batch["along_m"].shape == (2,) and np.isclose(batch["along_m"][1], 0.3)
