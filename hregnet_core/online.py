"""Online odometry: every scan placed by a cheap front end, the network's frame-gap
constraint fused in when it arrives.

The network costs 300-600 ms a pair on two CPU cores; a LiDAR sends a scan every 100 ms.
So the work is split in two (``OnlineOdometry``):

Front end, every scan (``process``), about 25 ms:

1. Prepare the scan without the network: its network input, degeneracy check and GICP
   input. GICP's work here and in 3 runs on every thread, and the network is paused
   meanwhile (``network.paused``: its process is stopped, see ``network_worker``).
2. Predict its pose at constant velocity from the last two scans (corrected by the
   network where it reached them).
3. Consecutive constraint: GICP of scan k into k-1 from the prediction, and from the
   prediction turned about the sensor's z by the yaw that lands the most points (a quick
   sweep; with shifts along x too where no velocity is known yet): a shaking vehicle turns
   faster than a constant velocity guesses. The better fit is kept and verified
   (``FrameGapOdometry``'s gates).
4. Publish its pose (the prediction, flagged, where the constraint fails).

Back end, as fast as the hardware allows (``next_job`` then ``run_job``, on a thread of
its own):

5. Take the newest scan not taken yet, compute its feature pyramid, and register it with
   the network against the scan the network already has that lies nearest ``frame_gap``
   scans back; GICP refines it from the network's pose and from the odometry's.
6. Fuse it at scan k as ``FrameGapOdometry`` does: verified, a disagreement settled by GICP
   on the consecutive pair from the frame-gap pose, the two constraints fused by their
   information.
7. The correction moves scan k and every later scan (their consecutive motions stay). The
   published poses take it up over the next scans (``blend`` of what is left per scan), so
   that no message jumps (REP 105's continuous odom).

Where the network keeps up, every scan gets its frame-gap constraint, a scan after its own
pose was published; where it does not, the scans between are placed by the front end alone.
"""
from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass, replace

import numpy as np

from hregnet_core.degeneracy import information_observability
from hregnet_core.network_worker import LocalNetwork
from hregnet_core.odometry import (
    FrameGapOdometry,
    OdometryStep,
    PlausibilityLimits,
    VerificationLimits,
    _Constraint,
    points_and_times,
    scale_motion,
)
from hregnet_core.refinement import covariance, sweep_moves

# the front end's sweeps about its prediction (choices in the README, "Online")
TURNS = sweep_moves(yaws_deg=(-4.0, 4.0, -8.0, 8.0, -12.0, 12.0))
TURNS_AND_SHIFTS = sweep_moves(yaws_deg=(-4.0, 4.0, -8.0, 8.0),
                               shifts_m=(0.0, 0.5, -0.5, 1.0, -1.0, 1.5, -1.5, 2.0, -2.0))
SWEEP_BELOW_FITNESS = 0.05  # a GICP fit this much worse than the last scan's is doubted
HELD_GAPS = 3  # scans held: this many frame gaps (a network that lags finds its targets)


@dataclass
class _Motion:
    """How the front end placed a scan relative to the one before it."""

    transform: np.ndarray    # [4, 4] sensor pose of the scan in the previous scan's frame
    information: np.ndarray  # [6, 6] GICP's
    fitness: float
    guess: str


@dataclass
class _Scan:
    index: int
    stamp_s: float
    features: object
    sensor_pose: np.ndarray           # [4, 4] in the odometry frame, corrected in place
    motion: _Motion | None            # None: the first scan, or placed by the prediction
    taken: bool = False               # given to the network
    network_ready: bool = False       # its pyramid is computed


@dataclass(frozen=True)
class NetworkJob:
    """One run of the network: ``scan`` against ``target`` (None: only its pyramid, so
    that it can be a later scan's target)."""

    scan: _Scan
    target: _Scan | None
    generation: int
    previous: _Scan | None = None  # the scan before ``scan``, for its consecutive constraint


@dataclass(frozen=True)
class Correction:
    """What a network run changed: ``source`` is fused | frame_gap | consecutive (the
    frame-gap constraint was gated or disagreed and lost) | none (only the pyramid)."""

    index: int
    target_index: int | None
    source: str
    moved_m: float          # how far scan ``index`` moved
    lag_scans: int          # scans the front end had placed after it by then
    reason: str = ""
    keypoints: np.ndarray | None = None  # [M, 4] the scan's layer-1 keypoints and sigmas


class OnlineOdometry(FrameGapOdometry):
    """Odometry whose every scan is placed at once and corrected by the network later.

    ``process(points, stamp_s)`` -> the scan's OdometryStep (front end). A worker calls
    ``next_job()`` and ``run_job(job)`` in a loop (``run_pending`` does one); both lock
    what they share with ``process``. The registrar must refine (``refinement="gicp"``).
    ``blend`` (0..1]: the share of a correction that the published poses take up per scan.
    ``network``: where the network runs (``hregnet_core.network_worker``; default: on the
    calling thread, with ``registrar``).
    """

    def __init__(self, registrar, frame_gap: int = 10, *, initial_pose: np.ndarray | None = None,
                 base_to_sensor: np.ndarray | None = None,
                 limits: PlausibilityLimits = PlausibilityLimits(),
                 verification: VerificationLimits = VerificationLimits(), blend: float = 0.3,
                 network=None):
        if not 0 < blend <= 1:
            raise ValueError(f"blend must lie in (0, 1], got {blend}")
        self.lock = threading.RLock()
        self.blend = blend
        self.network = LocalNetwork(registrar) if network is None else network
        self._generation = 0
        super().__init__(registrar, frame_gap, initial_pose=initial_pose,
                         base_to_sensor=base_to_sensor, limits=limits, verification=verification)
        if not self.refines:
            raise ValueError("online odometry needs a registrar that refines (refinement "
                             "'gicp')")

    def reset(self) -> None:
        """Forget every scan; a network run under way is discarded when it ends."""
        with self.lock:
            super().reset()
            self._scans: deque[_Scan] = deque(maxlen=HELD_GAPS * self.frame_gap + 1)
            self._offset = np.eye(4)  # published base pose = offset @ corrected base pose
            self._generation += 1
            self.counts = {"scans": 0, "network_runs": 0, "frame_gap_constraints": 0}
            self.last_lag_scans = 0

    @property
    def last_stamp_s(self) -> float | None:
        """Time stamp [s] of the latest scan, None before the first."""
        return self._scans[-1].stamp_s if self._scans else None

    def set_base_to_sensor(self, base_to_sensor: np.ndarray) -> None:
        """As ``FrameGapOdometry.set_base_to_sensor``."""
        with self.lock:
            if self._scans:
                raise ValueError("base_to_sensor can only change before the first scan (or "
                                 "after a reset)")
            self.base_to_sensor = np.asarray(base_to_sensor, float)
            self._sensor_to_base = np.linalg.inv(self.base_to_sensor)

    def coverage(self) -> float:
        """The share of scans that received a frame-gap constraint (0 before any)."""
        scans = self.counts["scans"]
        return self.counts["frame_gap_constraints"] / scans if scans else 0.0

    def extract(self, points, times_s: np.ndarray | None = None):
        """The front end's preparation of a raw scan (no network), deskewed as
        ``FrameGapOdometry.extract``; the network is paused while GICP's input is made."""
        return self.registrar.extract_front(points, **self._deskew_inputs(times_s),
                                            exclusive=self.network.paused)

    def process(self, points: np.ndarray, stamp_s: float,
                times_s: np.ndarray | None = None) -> OdometryStep:
        """Points [N, 3] of one scan at ``stamp_s`` -> its OdometryStep (front end only)."""
        self._check_stamp(stamp_s)
        return self.process_extracted(self.extract(points, times_s), stamp_s)

    def _last_two(self) -> list:
        with self.lock:
            return list(self._scans)[-2:]

    # --- front end -------------------------------------------------------------------
    def process_extracted(self, features, stamp_s: float) -> OdometryStep:
        """A scan prepared by ``extract`` -> its OdometryStep, published pose included."""
        with self.lock:
            self._check_stamp(stamp_s)
            index = self._next_index
            if not self._scans:
                scan = _Scan(index, stamp_s, features,
                             self.initial_pose @ self.base_to_sensor, None)
                step = OdometryStep(index, stamp_s, self.initial_pose.copy(), None, None,
                                    False, "")
            else:
                step, scan = self._front_step(features, index, stamp_s)
            self._scans.append(scan)
            self._next_index += 1
            self.counts["scans"] += 1
            return step

    def _front_step(self, features, index: int, stamp_s: float):
        last, prior = self._scans[-1], self._predict(stamp_s)
        reason = self._degeneracy(features) or self._degeneracy(last.features)
        rejected: dict[str, str] = {}
        consecutive = None if reason else self._consecutive(features, last, stamp_s, prior,
                                                            rejected)
        if consecutive is None:
            reason = reason or "; ".join(f"{name}: {why}" for name, why in rejected.items())
            scan = _Scan(index, stamp_s, features, prior, None)
            return self._published(OdometryStep(
                index, stamp_s, prior @ self._sensor_to_base, last.index, None, True, reason,
                "fallback", None, None, {}, tuple(rejected))), scan
        motion = _Motion(np.linalg.inv(last.sensor_pose) @ consecutive.pose,
                         consecutive.information, consecutive.fitness, consecutive.guess)
        scan = _Scan(index, stamp_s, features, consecutive.pose, motion)
        return self._published(OdometryStep(
            index, stamp_s, consecutive.pose @ self._sensor_to_base, last.index, None, False,
            "", "consecutive", self._base_covariance(consecutive.information),
            consecutive.fitness, {"consecutive": consecutive.guess}, (),
            self._to_base(covariance(consecutive.information)))), scan

    def _consecutive(self, features, last: _Scan, stamp_s: float, prior: np.ndarray,
                     rejected) -> _Constraint | None:
        """GICP of the scan into ``last`` from the prediction (``_best_fit``), with the
        network stopped meanwhile; the fit, verified."""
        try:
            with self.network.paused():
                refined, name = self._best_fit(features, last,
                                               np.linalg.inv(last.sensor_pose) @ prior)
        except Exception as exc:  # a failing registration must not end the odometry
            rejected["consecutive"] = f"refinement raised {type(exc).__name__}: {exc}"
            return None
        return self._verified(_Constraint("consecutive", last.sensor_pose @ refined.transform,
                                          float(refined.fitness), refined.information, name),
                              last, stamp_s, rejected)

    def _best_fit(self, features, last: _Scan, guess: np.ndarray):
        """GICP from ``guess`` [4, 4] (the prediction in ``last``'s frame); where that fits
        worse than the last scan's by ``SWEEP_BELOW_FITNESS`` (or no velocity is known),
        also from the sweep's best move about it -> (the better fit, its start's name)."""
        refined, name = self.registrar.refine(features, last.features, guess), "prior"
        usual = last.motion.fitness - SWEEP_BELOW_FITNESS if last.motion else 1.0
        if refined.fitness < usual:
            # without a velocity (the second scan, or after a prediction): shifts too
            moves = TURNS if last.motion is not None else TURNS_AND_SHIFTS
            move = self.registrar.sweep(features, last.features, guess, moves)
            if move:
                other = self.registrar.refine(features, last.features, guess @ moves[move])
                if other.fitness > refined.fitness:
                    return other, move
        return refined, name

    def _verified(self, constraint: _Constraint, target, stamp_s: float,
                  rejected) -> _Constraint | None:
        """``FrameGapOdometry``'s gates, and GICP's own degeneracy check: a registration
        whose information barely constrains a direction of translation (a tunnel, an
        empty field) is not believed."""
        score = information_observability(constraint.information)
        if score < self.limits.min_observability:
            rejected[constraint.name] = (f"degenerate scene (GICP information observability "
                                         f"{score:.3f} < {self.limits.min_observability})")
            return None
        return super()._verified(constraint, target, stamp_s, rejected)

    def _published(self, step: OdometryStep) -> OdometryStep:
        """``step`` with the part of the corrections that the published poses have not taken
        up yet, once it has shrunk by ``blend``."""
        self._offset = scale_motion(self._offset, 1.0 - self.blend)
        return replace(step, pose=self._offset @ step.pose)

    def _base_covariance(self, information: np.ndarray) -> np.ndarray:
        return self._to_base(covariance(information, np.repeat(
            [self.verification.position_variance_m2,
             self.verification.orientation_variance_rad2], 3)))

    def _predict(self, stamp_s: float) -> np.ndarray:
        last = self._scans[-1]
        if len(self._scans) < 2:
            return last.sensor_pose.copy()
        before = self._scans[-2]
        motion = np.linalg.inv(before.sensor_pose) @ last.sensor_pose
        fraction = (stamp_s - last.stamp_s) / (last.stamp_s - before.stamp_s)
        return last.sensor_pose @ scale_motion(motion, fraction)

    # --- back end --------------------------------------------------------------------
    def next_job(self) -> NetworkJob | None:
        """The newest scan not given to the network yet, with its target: the scan with a
        pyramid nearest ``frame_gap`` scans before it. None when there is none."""
        with self.lock:
            if not self._scans or self._scans[-1].taken:
                return None
            scan = self._scans[-1]
            scan.taken = True
            ready = [s for s in self._scans if s.network_ready and s.index < scan.index]
            target = min(ready, key=lambda s: abs(scan.index - s.index - self.frame_gap),
                         default=None)
            previous = self._scans[-2] if len(self._scans) > 1 else None
            return NetworkJob(scan, target, self._generation, previous)

    def run_pending(self) -> Correction | None:
        """One network run on the next job, if there is one (lockstep use and tests)."""
        job = self.next_job()
        return None if job is None else self.run_job(job)

    def run_job(self, job: NetworkJob) -> Correction:
        """Run the network on ``job`` and fuse its constraint (see the module's 5-7).

        Only this worker corrects held scans, so what it reads of them stays as read until
        it applies its correction under the lock.
        """
        scan, target = job.scan, job.target
        answer = self.network.run(job, self.registrar.retry_budget_ms)
        scan.network_ready = True
        if target is None:
            return Correction(scan.index, None, "none", 0.0, 0, keypoints=answer.keypoints)
        with self.lock:
            self.counts["network_runs"] += 1
        previous = job.previous
        rejected: dict[str, str] = {}
        network = answer.registration
        try:
            refined, guess = self.registrar.best_refined(scan.features, target.features, {
                "network": network.layers[-1],
                "odometry": np.linalg.inv(target.sensor_pose) @ scan.sensor_pose})
        except Exception as exc:  # a failing registration must not end the odometry
            return Correction(scan.index, target.index, "consecutive", 0.0, 0,
                              f"frame_gap: refinement raised {type(exc).__name__}: {exc}",
                              answer.keypoints)
        gap = self._verified(_Constraint("frame_gap", target.sensor_pose @ refined.transform,
                                         float(refined.fitness), refined.information, guess,
                                         float(network.confidence)),
                             target, scan.stamp_s, rejected)
        consecutive = None
        if previous is not None and scan.motion is not None:
            consecutive = _Constraint("consecutive", previous.sensor_pose @ scan.motion.transform,
                                      scan.motion.fitness, scan.motion.information,
                                      scan.motion.guess)
        if previous is not None:
            consecutive = self._reconcile(consecutive, gap, scan.features, previous,
                                          scan.stamp_s, rejected)
        chosen = self._combine(consecutive, gap)
        reason = "; ".join(f"{name}: {why}" for name, why in rejected.items())
        if chosen is None or chosen[0] == "consecutive" and consecutive.guess != "frame_gap":
            return Correction(scan.index, target.index, "consecutive", 0.0, 0, reason,
                              answer.keypoints)
        return replace(self._apply(job, chosen[0], chosen[1], reason),
                       keypoints=answer.keypoints)

    def _apply(self, job: NetworkJob, source: str, sensor_pose: np.ndarray,
               reason: str) -> Correction:
        """Move ``job.scan`` to ``sensor_pose`` and every later scan with it."""
        with self.lock:
            scan = job.scan  # it may have left the held scans since: the later ones move
            if job.generation != self._generation:
                return Correction(scan.index, job.target.index, "none", 0.0, 0,
                                  "discarded: the odometry was reset")
            correction = sensor_pose @ np.linalg.inv(scan.sensor_pose)
            later = [s for s in self._scans if s.index > scan.index]
            scan.sensor_pose = sensor_pose
            for held in later:
                held.sensor_pose = correction @ held.sensor_pose
            self._offset = self._offset @ np.linalg.inv(correction)
            self.counts["frame_gap_constraints"] += 1
            self.last_lag_scans = self._scans[-1].index - scan.index if self._scans else 0
            return Correction(scan.index, job.target.index, source,
                              float(np.linalg.norm(correction[:3, 3])), self.last_lag_scans,
                              reason)


@dataclass
class OnlineDrive:
    """What :func:`stream_online` gives back: the published steps, each scan's front-end
    time (ms), each network run's time (ms) and its correction."""

    steps: list[OdometryStep]
    latency_ms: list[float]
    network_ms: list[float]
    corrections: list[Correction]
    coverage: float

    @property
    def poses(self) -> np.ndarray:
        """The published base poses ``[F, 4, 4]``."""
        return np.stack([step.pose for step in self.steps])


def stream_online(odometry: OnlineOdometry, scans, stamps_s, rate: float = 1.0,
                  desc: str = "online") -> OnlineDrive:
    """Run ``odometry`` over ``scans`` (as ``odometry.stream`` takes them: ``[N, 3|4]`` or
    ``(points, times_s)``) as a LiDAR sends them: scan k at
    ``(stamps_s[k] - stamps_s[0]) / rate`` seconds after the first (none waits for the
    network, which runs on a thread of this function's), with progress on stderr."""
    import time

    from hregnet_core.progress import progress

    stamps_s = list(stamps_s)
    drive = OnlineDrive([], [], [], [], 0.0)
    done = threading.Event()

    def network():
        while not done.is_set():
            job = odometry.next_job()
            if job is None:
                time.sleep(0.001)
                continue
            start = time.perf_counter()
            drive.corrections.append(odometry.run_job(job))
            drive.network_ms.append((time.perf_counter() - start) * 1e3)

    worker = threading.Thread(target=network, name="network", daemon=True)
    worker.start()
    began = time.perf_counter()
    try:
        for scan, stamp_s in progress(zip(scans, stamps_s), total=len(stamps_s), desc=desc,
                                      unit="scan"):
            time.sleep(max(0.0, (stamp_s - stamps_s[0]) / rate - (time.perf_counter() - began)))
            start = time.perf_counter()
            points, times_s = points_and_times(scan)
            drive.steps.append(odometry.process(points, float(stamp_s), times_s))
            drive.latency_ms.append((time.perf_counter() - start) * 1e3)
    finally:
        done.set()
        worker.join()
    drive.coverage = odometry.coverage()
    return drive
