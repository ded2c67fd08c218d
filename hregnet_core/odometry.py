"""LiDAR odometry from HRegNet registrations: refined, verified, continuous.

For each scan k (``FrameGapOdometry.process``):

1. Deskew it (where the registrar does: its per-point times, or azimuths, and the motion
   of the last two scans as the velocity over its sweep; ``hregnet_core.deskew``), then
   extract its features once (network pyramid and GICP input); they serve every
   registration that uses the scan.
2. Predict its pose at constant velocity from the last two scans and their stamps (a
   dropped scan or an irregular rate scales the prediction).
3. Consecutive constraint: GICP of scan k into scan k-1 from that prediction.
4. Frame-gap constraint (the backbone, HRegNet's KITTI protocol): the network registers
   scan k into scan k - ``frame_gap`` with no prior, and GICP refines it.
5. Verify: each constraint needs enough GICP inliers (``min_fitness``) and a plausible
   motion. Where the two disagree, GICP on the consecutive pair from the frame-gap
   constraint's pose decides which one is right (the higher inlier share wins).
6. Publish one continuous pose: scan k-1's pose moved by the consecutive constraint,
   fused with the frame-gap constraint by their information matrices. Only when both
   constraints fail is the prediction published (``fallback``, flagged and counted).

The first ``frame_gap`` scans have no frame-gap partner: they are registered against the
previous scan from the network's pose and the prediction, each refined, the better fit
kept. A registrar that does not refine (``refinement`` none or paper, or a test double
without ``refine``) gives the paper's chained frame-gap odometry,
``pose[k] = pose[k - frame_gap] @ T``.

Poses are of the base frame; registrations are of the sensor and are conjugated with
``base_to_sensor``. No ROS here: the node, ``hregnet bench`` and ``hregnet odometry`` all
drive this class.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from hregnet_core.degeneracy import DEFAULT_MIN_OBSERVABILITY
from hregnet_core.deskew import RevolutionMotion
from hregnet_core.metrics import rte_rre
from hregnet_core.refinement import covariance


@dataclass(frozen=True)
class PlausibilityLimits:
    """What a registration may claim before it is judged failed."""

    min_confidence: float = 0.0  # the network's mean matching confidence, 0..1
    max_speed_mps: float = 50.0
    max_yaw_rate_radps: float = 3.0  # rotation angle of the relative motion per second
    min_observability: float = DEFAULT_MIN_OBSERVABILITY  # see hregnet_core.degeneracy


@dataclass(frozen=True)
class VerificationLimits:
    """How refined registrations are checked against the scans and against each other."""

    min_fitness: float = 0.35  # GICP inlier share below which a registration is gated
    max_disagreement_m: float = 0.3  # consecutive vs frame-gap estimate of the same pose
    max_disagreement_rad: float = 0.02
    fitness_margin: float = 0.02  # how much better a fit must be to overrule the other
    position_variance_m2: float = 1e-4  # added to the GICP covariance (residuals correlate)
    orientation_variance_rad2: float = 1e-6


@dataclass(frozen=True)
class OdometryStep:
    """The outcome of one scan: ``pose`` [4, 4] of the base frame in the odometry frame."""

    index: int                  # scans processed since the last reset, from 0
    stamp_s: float
    pose: np.ndarray
    target_index: int | None    # the frame-gap partner (or previous scan); None for the first
    confidence: float | None    # the network's confidence; None if it did not run
    fallback: bool              # True: constant-velocity prediction instead of registration
    reason: str                 # why a constraint was rejected ("" when none was)
    source: str = "first"       # first | fused | consecutive | frame_gap | network | fallback
    covariance: np.ndarray | None = None  # [6, 6] of this scan's motion, base frame, ROS order
    fitness: float | None = None  # GICP inlier share of the published constraint
    candidates: dict[str, str] = field(default_factory=dict)  # constraint -> winning guess
    gated: tuple[str, ...] = ()  # constraints rejected by verification
    # [6, 6] of the motion from the previous scan, base frame: GICP's own (no floor) of this
    # scan against it; None where no such registration placed the scan
    motion_covariance: np.ndarray | None = None

    def tallies(self) -> list[str]:
        """What this step counts for: ``published_<source>``, ``won_<constraint>_<guess>``
        for each constraint's winning initial guess, ``gated_<constraint>``."""
        return [f"published_{self.source}",
                *(f"won_{name}_{guess}" for name, guess in self.candidates.items()),
                *(f"gated_{name}" for name in self.gated)]


@dataclass
class _HeldScan:
    index: int
    stamp_s: float
    features: object
    sensor_pose: np.ndarray  # [4, 4] of the sensor in the odometry frame


@dataclass
class _Constraint:
    """One refined registration of the new scan against a held one, as a sensor pose."""

    name: str
    pose: np.ndarray          # the new scan's sensor pose it implies
    fitness: float
    information: np.ndarray   # [6, 6], sensor frame of the new scan
    guess: str                # which initial guess won
    confidence: float | None = None


class FrameGapOdometry:
    """Odometry from a :class:`hregnet_core.Registrar` (or anything with extract/register).

    ``base_to_sensor`` [4, 4] maps sensor points into the base frame. ``initial_pose``
    [4, 4] is the first scan's base pose. Stamps (seconds) must increase.
    """

    def __init__(self, registrar, frame_gap: int = 10, *, initial_pose: np.ndarray | None = None,
                 base_to_sensor: np.ndarray | None = None,
                 limits: PlausibilityLimits = PlausibilityLimits(),
                 verification: VerificationLimits = VerificationLimits()):
        if frame_gap < 1:
            raise ValueError(f"frame_gap must be at least 1, got {frame_gap}")
        self.registrar = registrar
        self.frame_gap = frame_gap
        self.limits, self.verification = limits, verification
        self.initial_pose = np.eye(4) if initial_pose is None else np.asarray(initial_pose, float)
        self.base_to_sensor = (np.eye(4) if base_to_sensor is None
                               else np.asarray(base_to_sensor, float))
        self._sensor_to_base = np.linalg.inv(self.base_to_sensor)
        self.refines = (callable(getattr(registrar, "refine", None))
                        and getattr(registrar, "refinement", "gicp") == "gicp")
        # a registrar without ``deskew`` (a test double) takes the points alone
        self.deskews = getattr(getattr(registrar, "deskew", None), "mode", "off") != "off"
        self.reset()

    def reset(self) -> None:
        """Forget every scan: the next one starts again at ``initial_pose``."""
        self._held: deque[_HeldScan] = deque(maxlen=self.frame_gap)
        self._recent: deque[_HeldScan] = deque(maxlen=2)  # for constant-velocity prediction
        self._next_index = 0

    @property
    def last_stamp_s(self) -> float | None:
        """Time stamp [s] of the latest scan, None before the first."""
        return self._recent[-1].stamp_s if self._recent else None

    def set_base_to_sensor(self, base_to_sensor: np.ndarray) -> None:
        """Set the sensor's pose [4, 4] in the base frame (e.g. once it is known from TF).

        Only before the first scan (or after ``reset``): the held scans' poses were made with
        the old one. Raises ValueError otherwise.
        """
        if self._recent:
            raise ValueError("base_to_sensor can only change before the first scan (or after "
                             "a reset)")
        self.base_to_sensor = np.asarray(base_to_sensor, float)
        self._sensor_to_base = np.linalg.inv(self.base_to_sensor)

    def extract(self, points, times_s: np.ndarray | None = None):
        """A raw scan's features as ``process_extracted`` takes them, deskewed at the last
        velocity (``times_s [N]``: each point's time from the scan's stamp, s, or None).
        ValueError where too sparse (or without times where the registrar's deskew needs
        them)."""
        return self.registrar.extract(points, **self._deskew_inputs(times_s))

    def process(self, points: np.ndarray, stamp_s: float,
                times_s: np.ndarray | None = None) -> OdometryStep:
        """Points [N, 3] of one scan at ``stamp_s`` (their times ``times_s``) -> its
        OdometryStep.

        Raises ValueError (state unchanged) when the scan has too few points or its stamp
        is not after the last one.
        """
        self._check_stamp(stamp_s)
        return self.process_extracted(self.extract(points, times_s), stamp_s)

    def revolution_motion(self) -> RevolutionMotion | None:
        """The motion prior of the next scan's sweep: the sensor's motion between the last
        two scans over the gap between their stamps (constant velocity); None before the
        second scan."""
        scans = self._last_two()
        if len(scans) < 2:
            return None
        before, last = scans
        return RevolutionMotion(np.linalg.inv(before.sensor_pose) @ last.sensor_pose,
                                last.stamp_s - before.stamp_s)

    def _last_two(self) -> list:
        """The last two scans (oldest first; fewer before the second)."""
        return list(self._recent)

    def _deskew_inputs(self, times_s) -> dict:
        """What the registrar's extraction deskews with ({} where it does not deskew)."""
        if not self.deskews:
            return {}
        return {"times_s": times_s, "motion": self.revolution_motion()}

    def process_extracted(self, features, stamp_s: float) -> OdometryStep:
        """The same for a scan already extracted by the registrar (whose extraction is the
        validation of a cloud: the node extracts before it touches the odometry's state)."""
        self._check_stamp(stamp_s)
        index = self._next_index
        if not self._held:
            sensor_pose = self.initial_pose @ self.base_to_sensor
            step = OdometryStep(index, stamp_s, self.initial_pose.copy(), None, None, False, "")
        elif self.refines:
            step, sensor_pose = self._robust_step(features, index, stamp_s)
        else:
            step, sensor_pose = self._network_step(features, index, stamp_s)
        scan = _HeldScan(index, stamp_s, features, sensor_pose)
        self._held.append(scan)
        self._recent.append(scan)
        self._next_index += 1
        return step

    def _check_stamp(self, stamp_s: float) -> None:
        if self.last_stamp_s is not None and not stamp_s > self.last_stamp_s:
            raise ValueError(f"scan stamp {stamp_s:.6f} s is not after the last one "
                             f"({self.last_stamp_s:.6f} s)")

    # --- the refined, verified odometry ----------------------------------------------
    def _robust_step(self, features, index: int, stamp_s: float):
        last, prior = self._recent[-1], self._predict(stamp_s)
        reason = self._degeneracy(features) or self._degeneracy(last.features)
        if reason:  # a scene that cannot constrain translation: no registration is believable
            return self._fallback(index, stamp_s, prior, last.index, reason)
        rejected: dict[str, str] = {}
        gap_target = self._held[0] if len(self._held) == self.frame_gap else None
        if gap_target is None or gap_target is last:  # warm-up: the previous scan only
            consecutive = self._network_constraint("consecutive", features, last, stamp_s,
                                                   prior, rejected)
            gap = None
        else:
            consecutive = self._gicp_constraint("consecutive", features, last, stamp_s,
                                                prior, "prior", rejected)
            gap = self._network_constraint(
                "frame_gap", features, gap_target, stamp_s,
                consecutive.pose if consecutive else prior, rejected, agrees_with=consecutive)
            consecutive = self._reconcile(consecutive, gap, features, last, stamp_s, rejected)
        chosen = self._combine(consecutive, gap)
        reason = "; ".join(f"{name}: {why}" for name, why in rejected.items())
        if chosen is None:
            return self._fallback(index, stamp_s, prior, last.index, reason, tuple(rejected))
        source, sensor_pose, information, fitness = chosen
        base_cov = self._to_base(covariance(information, np.repeat(
            [self.verification.position_variance_m2,
             self.verification.orientation_variance_rad2], 3)))
        candidates = {c.name: c.guess for c in (consecutive, gap) if c is not None}
        motion_cov = None if consecutive is None else self._to_base(
            covariance(consecutive.information))
        confidence = next((c.confidence for c in (gap, consecutive)
                           if c is not None and c.confidence is not None), None)
        step = OdometryStep(index, stamp_s, sensor_pose @ self._sensor_to_base,
                            (gap_target or last).index, confidence, False, reason, source,
                            base_cov, fitness, candidates, tuple(rejected), motion_cov)
        return step, sensor_pose

    def _network_constraint(self, name, features, target: _HeldScan, stamp_s, guess_pose,
                            rejected, agrees_with: _Constraint | None = None):
        """The network's registration against ``target`` refined by GICP, and GICP from
        ``guess_pose`` (the new scan's sensor pose as predicted); the better fit, verified.

        When the network's refined pose already agrees with ``agrees_with`` (the consecutive
        constraint), the second GICP would end in the same optimum and is skipped.
        """
        guess = {"prior": np.linalg.inv(target.sensor_pose) @ guess_pose}
        try:
            result = self.registrar.register(features, target.features,
                                             guesses=None if agrees_with else guess)
        except Exception as exc:  # a failing registration must not end the odometry
            rejected[name] = f"registration raised {type(exc).__name__}: {exc}"
            return None
        constraint = _Constraint(name, target.sensor_pose @ result.transform,
                                 float(result.fitness), result.information, result.candidate,
                                 float(result.confidence))
        verified = self._verified(constraint, target, stamp_s, rejected)
        if agrees_with is None or (verified and self._agree(verified.pose, agrees_with.pose)):
            return verified
        from_prior = self._gicp_constraint(name, features, target, stamp_s, guess_pose,
                                           "prior", {})
        if from_prior is not None and (verified is None or from_prior.fitness > verified.fitness):
            rejected.pop(name, None)
            from_prior.confidence = constraint.confidence
            return from_prior
        return verified

    def _gicp_constraint(self, name, features, target: _HeldScan, stamp_s, guess_pose,
                         guess_name, rejected) -> _Constraint | None:
        """GICP alone against ``target`` from ``guess_pose``, verified."""
        try:
            refined = self.registrar.refine(features, target.features,
                                            np.linalg.inv(target.sensor_pose) @ guess_pose)
        except Exception as exc:
            rejected[name] = f"refinement raised {type(exc).__name__}: {exc}"
            return None
        constraint = _Constraint(name, target.sensor_pose @ refined.transform,
                                 float(refined.fitness), refined.information, guess_name)
        return self._verified(constraint, target, stamp_s, rejected)

    def _verified(self, constraint: _Constraint, target: _HeldScan, stamp_s: float,
                  rejected) -> _Constraint | None:
        motion = self._base_motion(np.linalg.inv(target.sensor_pose) @ constraint.pose)
        confidence = constraint.confidence if constraint.guess == "network" else None
        reason = self._implausibility(motion, confidence, stamp_s - target.stamp_s)
        if not reason and not constraint.fitness >= self.verification.min_fitness:
            reason = (f"fitness {constraint.fitness:.2f} below min_fitness "
                      f"{self.verification.min_fitness}")
        if reason:
            rejected[constraint.name] = reason
            return None
        rejected.pop(constraint.name, None)
        return constraint

    def _reconcile(self, consecutive, gap, features, last: _HeldScan, stamp_s, rejected):
        """Where the frame-gap constraint disagrees with (or stands in for) the consecutive
        one, GICP on the consecutive pair from the frame-gap pose: the better fit stays."""
        if gap is None or (consecutive is not None and self._agree(consecutive.pose, gap.pose)):
            return consecutive
        trial = self._gicp_constraint("consecutive", features, last, stamp_s, gap.pose,
                                      "frame_gap", {})
        if trial is None:
            return consecutive
        margin = self.verification.fitness_margin
        if consecutive is None or trial.fitness > consecutive.fitness + margin:
            rejected.pop("consecutive", None)
            return trial
        return consecutive

    def _combine(self, consecutive, gap):
        """(source, sensor pose, information, fitness) to publish, or None if none holds."""
        if consecutive is None and gap is None:
            return None
        if consecutive is None:
            return "frame_gap", gap.pose, gap.information, gap.fitness
        if gap is None or not self._agree(consecutive.pose, gap.pose):
            return "consecutive", consecutive.pose, consecutive.information, consecutive.fitness
        # one Gauss-Newton step of the two-constraint pose graph over the new pose (earlier
        # poses are published and stay): the information-weighted mean in the tangent space
        delta = se3_log(np.linalg.inv(consecutive.pose) @ gap.pose)
        total = consecutive.information + gap.information
        step = np.linalg.solve(total + 1e-12 * np.eye(6), gap.information @ delta)
        return "fused", consecutive.pose @ se3_exp(step), total, consecutive.fitness

    def _agree(self, a: np.ndarray, b: np.ndarray) -> bool:
        apart_m, apart_deg = rte_rre(a, b)
        return bool(apart_m <= self.verification.max_disagreement_m
                    and np.radians(apart_deg) <= self.verification.max_disagreement_rad)

    def _fallback(self, index, stamp_s, sensor_pose, target_index, reason, gated=()):
        step = OdometryStep(index, stamp_s, sensor_pose @ self._sensor_to_base, target_index,
                            None, True, reason, "fallback", None, None, {}, gated)
        return step, sensor_pose

    def _base_motion(self, sensor_motion: np.ndarray) -> np.ndarray:
        """A motion [4, 4] of the sensor -> the same motion of the base frame."""
        return self.base_to_sensor @ sensor_motion @ self._sensor_to_base

    def _to_base(self, sensor_cov: np.ndarray) -> np.ndarray:
        """A covariance [6, 6] of a right perturbation of the sensor pose -> of the base pose."""
        adjoint = se3_adjoint(self.base_to_sensor)
        return adjoint @ sensor_cov @ adjoint.T

    # --- the paper's chained frame-gap odometry (no refinement) ----------------------
    def _network_step(self, features, index: int, stamp_s: float):
        """Register against the oldest held scan; fall back if implausible."""
        target = self._held[0]
        confidence, motion = None, None
        reason = self._degeneracy(features) or self._degeneracy(target.features)
        if not reason:
            try:
                result = self.registrar.register(features, target.features)
                confidence = float(result.confidence)
                motion = np.asarray(result.transform, float)
                reason = self._implausibility(self._base_motion(motion), confidence,
                                              stamp_s - target.stamp_s)
            except Exception as exc:  # a failing registration must not end the odometry
                reason = f"registration raised {type(exc).__name__}: {exc}"
        if reason:
            step, pose = self._fallback(index, stamp_s, self._predict(stamp_s), target.index,
                                        reason, ("frame_gap",))
            return step, pose
        sensor_pose = target.sensor_pose @ motion
        return OdometryStep(index, stamp_s, sensor_pose @ self._sensor_to_base, target.index,
                            confidence, False, "", "network"), sensor_pose

    # --- checks and the motion prior ---------------------------------------------------
    def _degeneracy(self, features) -> str:
        """Why a scan's geometry cannot support a registration ("" if it can, or if unmeasured)."""
        measured = getattr(features, "observability", None)  # registrars may not measure it
        if measured is None or measured.ratio >= self.limits.min_observability:
            return ""
        return (f"degenerate scene (observability {measured.ratio:.3f} < "
                f"{self.limits.min_observability} along {measured.weakest_axis})")

    def _implausibility(self, motion: np.ndarray, confidence: float | None, dt_s: float) -> str:
        """Why a relative base motion [4, 4] over ``dt_s`` is not believable ("" if it is)."""
        if not (np.isfinite(motion).all() and (confidence is None or math.isfinite(confidence))):
            return "non-finite registration"
        if confidence is not None and confidence < self.limits.min_confidence:
            return f"confidence {confidence:.3f} below min_confidence {self.limits.min_confidence}"
        speed_mps = float(np.linalg.norm(motion[:3, 3])) / dt_s
        if speed_mps > self.limits.max_speed_mps:
            return f"speed {speed_mps:.1f} m/s above max_speed {self.limits.max_speed_mps}"
        rate_radps = float(np.linalg.norm(rotation_vector(motion[:3, :3]))) / dt_s
        if rate_radps > self.limits.max_yaw_rate_radps:
            return (f"rotation rate {rate_radps:.2f} rad/s above max_yaw_rate "
                    f"{self.limits.max_yaw_rate_radps}")
        return ""

    def _predict(self, stamp_s: float) -> np.ndarray:
        """Constant-velocity sensor pose [4, 4] at ``stamp_s`` from the last two scans."""
        last = self._recent[-1]
        if len(self._recent) < 2:
            return last.sensor_pose.copy()
        before = self._recent[0]
        motion = np.linalg.inv(before.sensor_pose) @ last.sensor_pose
        fraction = (stamp_s - last.stamp_s) / (last.stamp_s - before.stamp_s)
        return last.sensor_pose @ scale_motion(motion, fraction)


@dataclass
class StreamedDrive:
    """What :func:`stream` gives back: the steps, and each scan's wall and CPU time (ms) of
    ``process``, reading the scan excluded."""

    steps: list[OdometryStep]
    latency_ms: list[float]
    cpu_ms: list[float]

    @property
    def poses(self) -> np.ndarray:
        """The base poses ``[F, 4, 4]``."""
        return np.stack([step.pose for step in self.steps])

    def tallies(self) -> dict[str, int]:
        """How many steps count for each of ``OdometryStep.tallies``."""
        counts: dict[str, int] = {}
        for step in self.steps:
            for key in step.tallies():
                counts[key] = counts.get(key, 0) + 1
        return counts


def points_and_times(scan) -> tuple[np.ndarray, np.ndarray | None]:
    """A streamed scan, ``[N, 3|4]`` or ``(points, times_s)`` -> (points, times_s or None)."""
    return scan if isinstance(scan, tuple) else (scan, None)


def stream(odometry: FrameGapOdometry, scans, stamps_s, desc: str = "odometry") -> StreamedDrive:
    """Run ``odometry`` over ``scans`` (an iterable of ``[N, 3|4]``, or of ``(points,
    times_s)`` with each point's time from the stamp, read lazily if it is a generator) at
    ``stamps_s``, with progress on stderr, as a stream of scans would."""
    import time

    from hregnet_core.progress import progress

    stamps_s = list(stamps_s)
    drive = StreamedDrive([], [], [])
    for scan, stamp_s in progress(zip(scans, stamps_s), total=len(stamps_s), desc=desc,
                                  unit="scan"):
        points, times_s = points_and_times(scan)
        start, start_cpu = time.perf_counter(), time.process_time()
        drive.steps.append(odometry.process(points, float(stamp_s), times_s))
        drive.latency_ms.append((time.perf_counter() - start) * 1e3)
        drive.cpu_ms.append((time.process_time() - start_cpu) * 1e3)
    return drive


def rotation_vector(rotation: np.ndarray) -> np.ndarray:
    """Rotation matrix [3, 3] -> axis * angle [3] (radians)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(rotation).as_rotvec()


def scale_motion(motion: np.ndarray, fraction: float) -> np.ndarray:
    """A rigid motion [4, 4] scaled by ``fraction``: rotation angle and translation times it."""
    from scipy.spatial.transform import Rotation

    scaled = np.eye(4)
    scaled[:3, :3] = Rotation.from_rotvec(rotation_vector(motion[:3, :3]) * fraction).as_matrix()
    scaled[:3, 3] = motion[:3, 3] * fraction
    return scaled


def se3_log(motion: np.ndarray) -> np.ndarray:
    """A small rigid motion [4, 4] -> (translation [3], rotation vector [3]) in ROS order."""
    return np.concatenate([motion[:3, 3], rotation_vector(motion[:3, :3])])


def se3_exp(vector: np.ndarray) -> np.ndarray:
    """The inverse of :func:`se3_log` (translation applied after the rotation)."""
    from scipy.spatial.transform import Rotation

    motion = np.eye(4)
    motion[:3, :3] = Rotation.from_rotvec(vector[3:]).as_matrix()
    motion[:3, 3] = vector[:3]
    return motion


def se3_adjoint(transform: np.ndarray) -> np.ndarray:
    """Adjoint [6, 6] (translation first) of ``transform``: maps a right perturbation of
    ``X @ transform`` to a right perturbation of ``X``."""
    rotation, t = transform[:3, :3], transform[:3, 3]
    skew = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    adjoint = np.zeros((6, 6))
    adjoint[:3, :3] = adjoint[3:, 3:] = rotation
    adjoint[:3, 3:] = skew @ rotation
    return adjoint


def body_twist(previous_pose: np.ndarray, pose: np.ndarray, dt_s: float):
    """Velocity between two poses [4, 4] in the later pose's own frame (REP 105's child
    frame) -> (linear [3], angular [3])."""
    motion = np.linalg.inv(previous_pose) @ pose
    linear_in_previous = motion[:3, 3] / dt_s
    return motion[:3, :3].T @ linear_in_previous, rotation_vector(motion[:3, :3]) / dt_s
