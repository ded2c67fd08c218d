"""The online odometry: every scan placed at once by the front end, the network's
frame-gap constraint fused in late, without a jump in the published poses.

Driven by a fake registrar that knows the true sensor poses: its consecutive GICP drifts
(a small bias a scan, as odometry does), its frame-gap registration is exact and much
better informed, and its network can be held inside a registration for as long as a test
wants (a network slower than the LiDAR).
"""
from __future__ import annotations

import contextlib
import math
import threading
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np
import pytest

from hregnet_core.network_worker import LocalNetwork
from hregnet_core.odometry import se3_log
from hregnet_core.online import OnlineOdometry, stream_online
from hregnet_core.refinement import Refined
from hregnet_core.transforms import yaw_matrix

DT_S = 0.1
BASIN_M, BASIN_RAD = 1.0, math.radians(8)
BIAS = np.eye(4)
BIAS[0, 3] = 0.01  # the consecutive GICP's error, a scan: 1 cm forward


def pose(x, yaw=0.0):
    m = yaw_matrix(math.degrees(yaw))
    m[0, 3] = x
    return m


def curve(n, speed_mps=5.0, yaw_rate=0.2):
    poses, step = [np.eye(4)], pose(speed_mps * DT_S, yaw_rate * DT_S)
    for _ in range(n - 1):
        poses.append(poses[-1] @ step)
    return poses


def error_m(a, b):
    return float(np.linalg.norm((np.linalg.inv(a) @ b)[:3, 3]))


@dataclass
class Features:
    index: int
    pyramid: dict | None = None
    observability: None = None


class DriftingRegistrar:
    """Scan i is a cloud whose first value is i. ``gate``: where set, the network waits in
    every registration until it opens (``waiting`` tells that it is inside)."""

    refinement = "gicp"

    def __init__(self, sensor_poses, gate: threading.Event | None = None):
        self.sensor_poses, self.gate = sensor_poses, gate
        self.waiting = threading.Event()
        self.retry_budget_ms = 0.0
        self.network_pairs: list[tuple[int, int]] = []
        # (what ran: GICP's input, refine, sweep, best_refined; on which thread; whether
        # paused() said so)
        self.calls: list[tuple[str, str, bool]] = []
        self.paused = lambda: False

    def truth(self, source, target):
        return np.linalg.inv(self.sensor_poses[target.index]) @ self.sensor_poses[source.index]

    def _record(self, name: str) -> None:
        self.calls.append((name, threading.current_thread().name, self.paused()))

    def extract_front(self, points, exclusive=contextlib.nullcontext):
        with exclusive():
            self._record("GICP's input")
        return Features(int(points[0, 0]))

    def extract_pyramid(self, features):
        features.pyramid = {}
        return features

    def sweep(self, source, target, guess, moves):
        self._record("sweep")
        return ""

    def refine(self, source, target, initial):
        self._record("refine")
        return self._refine(source, target, initial)

    def _refine(self, source, target, initial):
        truth = self.truth(source, target)
        apart = np.linalg.inv(initial) @ truth
        if not (np.linalg.norm(apart[:3, 3]) < BASIN_M
                and np.linalg.norm(se3_log(apart)[3:]) < BASIN_RAD):
            return Refined(initial, 0.1, np.eye(6), True)  # a wrong optimum fits badly
        if source.index - target.index == 1:  # consecutive: drifts, weakly informed
            return Refined(truth @ BIAS, 0.8, np.diag([1e2] * 3 + [1e4] * 3), True)
        return Refined(truth, 0.8, np.diag([1e5] * 3 + [1e7] * 3), True)

    def best_refined(self, source, target, guesses):
        self._record("best_refined")
        fits = [(self._refine(source, target, guess), name) for name, guess in guesses.items()]
        return max(fits, key=lambda fit: fit[0].fitness)

    def network_registration(self, source, target):
        self.network_pairs.append((source.index, target.index))
        if self.gate is not None:
            self.waiting.set()
            assert self.gate.wait(30), "the test never opened the gate"
            self.waiting.clear()
        transform = self.truth(source, target)
        return SimpleNamespace(layers=[transform] * 3, transform=transform, confidence=0.9)


def scan(i):
    return np.full((10, 3), float(i))


def test_every_scan_is_published_while_the_network_is_busy_and_its_constraint_is_fused_late():
    truth = curve(40)
    gate = threading.Event()
    registrar = DriftingRegistrar(truth, gate)
    odometry = OnlineOdometry(registrar, frame_gap=4)
    steps = [odometry.process(scan(i), i * DT_S) for i in range(3)]
    assert odometry.run_pending().source == "none"  # scan 2: a pyramid, the first target
    steps += [odometry.process(scan(i), i * DT_S) for i in range(3, 7)]
    corrections = []
    worker = threading.Thread(target=lambda: corrections.append(odometry.run_pending()))
    worker.start()
    assert registrar.waiting.wait(10)  # the network is inside a registration, not done
    # the front end places scan after scan while the network is held
    steps += [odometry.process(scan(i), i * DT_S) for i in range(7, 30)]
    assert registrar.waiting.is_set() and odometry.counts["frame_gap_constraints"] == 0
    assert [s.index for s in steps] == list(range(30))
    assert [s.source for s in steps] == ["first"] + ["consecutive"] * 29
    drifted_m = error_m(steps[-1].pose, truth[29])
    assert drifted_m == pytest.approx(29 * 0.01, rel=0.05)  # the front end alone: 1 cm a scan
    gate.set()
    worker.join(10)
    # the network had taken the newest scan, 6, against scan 2: its correction arrives
    # 23 scans late and removes the drift between the two (4 scans, 1 cm each)
    assert registrar.network_pairs == [(6, 2)]
    (late,) = corrections
    assert late.source == "fused" and late.index == 6 and late.lag_scans == 23
    assert late.moved_m == pytest.approx(0.04, abs=0.002)
    after = odometry.process(scan(30), 30 * DT_S)
    assert error_m(after.pose, truth[30]) < error_m(steps[-1].pose, truth[29])
    assert odometry.counts["frame_gap_constraints"] == 1
    assert odometry.coverage() == pytest.approx(1 / 31)  # of the 31 scans placed


def test_a_late_correction_is_taken_up_smoothly_and_completely():
    truth = curve(60, yaw_rate=0.0)  # straight: the drifts add up along x
    registrar = DriftingRegistrar(truth)
    blend = 0.3
    odometry = OnlineOdometry(registrar, frame_gap=10, blend=blend)
    steps = [odometry.process(scan(i), i * DT_S) for i in range(11)]
    odometry.run_pending()  # scan 10: only its pyramid, the first target
    steps += [odometry.process(scan(i), i * DT_S) for i in range(11, 21)]
    job = odometry.next_job()  # the newest scan, 20, against scan 10
    assert (job.scan.index, job.target.index) == (20, 10)
    correction = odometry.run_job(job)
    assert correction.source == "fused" and correction.moved_m > 0.08  # ~10 scans of drift
    steps += [odometry.process(scan(i), i * DT_S) for i in range(21, 60)]
    # every published motion stays within blend of the correction of the true one
    for k in range(21, 60):
        published = np.linalg.inv(steps[k - 1].pose) @ steps[k].pose
        true = np.linalg.inv(truth[k - 1]) @ truth[k]
        assert error_m(published, true) <= blend * correction.moved_m + 0.011
    first_after = error_m(np.linalg.inv(steps[20].pose) @ steps[21].pose,
                          np.linalg.inv(truth[20]) @ truth[21])
    assert first_after > 0.5 * blend * correction.moved_m  # it is taken up at once, in part
    # and in the end completely: the drift since scan 10 is gone from the published pose
    alone = OnlineOdometry(DriftingRegistrar(truth), frame_gap=10)  # the network never runs
    front_only = [alone.process(scan(i), i * DT_S) for i in range(60)]
    assert (error_m(steps[-1].pose, truth[59])
            == pytest.approx(error_m(front_only[-1].pose, truth[59]) - correction.moved_m,
                             abs=0.01))


def test_without_blending_the_same_correction_is_one_jump():
    truth = curve(25)
    odometry = OnlineOdometry(DriftingRegistrar(truth), frame_gap=10, blend=1.0)
    steps = [odometry.process(scan(i), i * DT_S) for i in range(11)]
    odometry.run_pending()
    steps += [odometry.process(scan(i), i * DT_S) for i in range(11, 21)]
    correction = odometry.run_pending()
    steps.append(odometry.process(scan(21), 21 * DT_S))
    published = np.linalg.inv(steps[20].pose) @ steps[21].pose
    true = np.linalg.inv(truth[20]) @ truth[21]
    assert error_m(published, true) == pytest.approx(correction.moved_m, abs=0.012)


def test_the_network_takes_the_newest_scan_against_the_scan_nearest_a_frame_gap_back():
    truth = curve(40)
    odometry = OnlineOdometry(DriftingRegistrar(truth), frame_gap=10)
    for i in range(3):
        odometry.process(scan(i), i * DT_S)
    job = odometry.next_job()
    assert (job.scan.index, job.target) == (2, None)  # no pyramid yet: none to register to
    odometry.run_job(job)
    assert odometry.next_job() is None  # nothing new since
    for i in range(3, 9):
        odometry.process(scan(i), i * DT_S)
    job = odometry.next_job()
    assert (job.scan.index, job.target.index) == (8, 2)  # scans 3-7 are skipped
    odometry.run_job(job)
    for i in range(9, 19):
        odometry.process(scan(i), i * DT_S)
    job = odometry.next_job()
    assert (job.scan.index, job.target.index) == (18, 8)  # 8 is nearer 18 - 10 than 2


def test_a_registration_under_way_at_a_reset_is_discarded():
    truth = curve(20)
    odometry = OnlineOdometry(DriftingRegistrar(truth), frame_gap=4)
    for i in range(3):
        odometry.process(scan(i), i * DT_S)
    odometry.run_pending()
    for i in range(3, 8):
        odometry.process(scan(i), i * DT_S)
    job = odometry.next_job()
    odometry.reset()
    first = odometry.process(scan(8), 8 * DT_S)
    assert odometry.run_job(job).reason.startswith("discarded")
    assert np.array_equal(first.pose, np.eye(4)) and odometry.counts["frame_gap_constraints"] == 0


def test_a_frame_gap_constraint_repairs_a_scan_the_front_end_could_not_place():
    truth = curve(30)
    registrar = DriftingRegistrar(truth)
    odometry = OnlineOdometry(registrar, frame_gap=4)
    for i in range(5):
        odometry.process(scan(i), i * DT_S)
    odometry.run_pending()
    for k in range(5, 30):  # a 3 m lurch: outside GICP's basin from the prediction
        truth[k] = pose(3.0) @ truth[k]
    step = odometry.process(scan(5), 5 * DT_S)
    assert step.fallback and error_m(step.pose, truth[5]) > 2.9
    correction = odometry.run_pending()  # the network registers scan 5 against scan 4
    assert correction.source in ("fused", "frame_gap") and correction.moved_m > 2.9
    for i in range(6, 30):
        last = odometry.process(scan(i), i * DT_S)
        odometry.run_pending()
    # the published poses have taken it up: what is left is the front end's drift since the
    # frame-gap targets (1 cm a scan), not the 3 m
    assert error_m(last.pose, truth[29]) < 0.1


class PausingNetwork(LocalNetwork):
    """The network on the caller's thread, which counts the blocks that pause it."""

    def __init__(self, registrar):
        super().__init__(registrar)
        self.pauses = 0

    @contextlib.contextmanager
    def paused(self):
        self.pauses += 1
        try:
            yield
        finally:
            self.pauses -= 1


def test_the_network_is_paused_while_the_front_ends_gicp_runs_and_only_then():
    truth = curve(12)
    registrar = DriftingRegistrar(truth)
    network = PausingNetwork(registrar)
    registrar.paused = lambda: network.pauses > 0
    sweep = registrar.sweep
    registrar.sweep = lambda *args: sweep(*args) or next(iter(args[-1]))  # a turn fits better
    drive = stream_online(OnlineOdometry(registrar, frame_gap=4, network=network),
                          [scan(i) for i in range(12)], [i * DT_S for i in range(12)],
                          rate=20.0)
    assert len(drive.steps) == 12 and network.pauses == 0
    front = {(name, paused) for name, thread, paused in registrar.calls if thread != "network"}
    back = {(name, paused) for name, thread, paused in registrar.calls if thread == "network"}
    assert front == {("GICP's input", True), ("refine", True), ("sweep", True)}
    # the frame-gap constraint's GICP runs beside the front end
    assert ("best_refined", False) in back and all(not paused for _, paused in back)


def test_online_odometry_needs_a_refining_registrar():
    registrar = DriftingRegistrar(curve(3))
    registrar.refinement = "none"
    with pytest.raises(ValueError, match="refines"):
        OnlineOdometry(registrar)
