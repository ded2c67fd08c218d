"""Frame-gap LiDAR odometry: each scan registered against the scan ``frame_gap`` earlier.

Scan k (source) is registered against scan k - frame_gap (target; the oldest scan held
while fewer have arrived) and its pose is ``pose[k - frame_gap] @ T``. Each scan's features
are extracted once and cached for the ``frame_gap`` registrations that use it. A
registration judged implausible (a degenerate scene, non-finite, low confidence, faster than
the limits allow) is replaced by a constant-velocity prediction and flagged. No ROS here:
the node and ``hregnet bench`` both drive this class.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from hregnet_core.degeneracy import DEFAULT_MIN_OBSERVABILITY


@dataclass(frozen=True)
class PlausibilityLimits:
    """What a registration may claim before it is judged failed."""

    min_confidence: float = 0.0
    max_speed_mps: float = 50.0
    max_yaw_rate_radps: float = 3.0  # rotation angle of the relative motion per second
    min_observability: float = DEFAULT_MIN_OBSERVABILITY  # see hregnet_core.degeneracy


@dataclass(frozen=True)
class OdometryStep:
    """The outcome of one scan: ``pose`` [4, 4] of the base frame in the odometry frame."""

    index: int                  # scans processed since the last reset, from 0
    stamp_s: float
    pose: np.ndarray
    target_index: int | None    # the scan registered against; None for the first scan
    confidence: float | None    # the registration's confidence; None if none ran
    fallback: bool              # True: constant-velocity prediction instead of registration
    reason: str                 # why the registration was rejected ("" when accepted)


@dataclass
class _HeldScan:
    index: int
    stamp_s: float
    features: object
    pose: np.ndarray


class FrameGapOdometry:
    """Odometry from a :class:`hregnet_core.Registrar` (or anything with extract/register).

    ``base_to_sensor`` [4, 4] maps sensor points into the base frame: registrations are
    conjugated with it so poses are of the base frame. ``initial_pose`` [4, 4] is the first
    scan's pose. Stamps (seconds) must increase.
    """

    def __init__(self, registrar, frame_gap: int = 10, *, initial_pose: np.ndarray | None = None,
                 base_to_sensor: np.ndarray | None = None,
                 limits: PlausibilityLimits = PlausibilityLimits()):
        if frame_gap < 1:
            raise ValueError(f"frame_gap must be at least 1, got {frame_gap}")
        self.registrar = registrar
        self.frame_gap = frame_gap
        self.limits = limits
        self.initial_pose = np.eye(4) if initial_pose is None else np.asarray(initial_pose, float)
        self.base_to_sensor = np.eye(4) if base_to_sensor is None else np.asarray(base_to_sensor,
                                                                                   float)
        self._sensor_to_base = np.linalg.inv(self.base_to_sensor)
        self.reset()

    def reset(self) -> None:
        """Forget every scan: the next one starts again at ``initial_pose``."""
        self._held: deque[_HeldScan] = deque(maxlen=self.frame_gap)
        self._recent: deque[_HeldScan] = deque(maxlen=2)  # for constant-velocity prediction
        self._next_index = 0

    @property
    def last_stamp_s(self) -> float | None:
        return self._recent[-1].stamp_s if self._recent else None

    def process(self, points: np.ndarray, stamp_s: float) -> OdometryStep:
        """Points [N, 3] of one scan at ``stamp_s`` -> its OdometryStep.

        Raises ValueError (state unchanged) when the scan has too few points or its stamp
        is not after the last one.
        """
        if self.last_stamp_s is not None and not stamp_s > self.last_stamp_s:
            raise ValueError(f"scan stamp {stamp_s:.6f} s is not after the last one "
                             f"({self.last_stamp_s:.6f} s)")
        # Extract the scan's features once; they serve the next frame_gap registrations
        features = self.registrar.extract(points)
        index = self._next_index
        if not self._held:
            step = OdometryStep(index, stamp_s, self.initial_pose.copy(), None, None, False, "")
        else:
            step = self._register_against(self._held[0], features, index, stamp_s)
        scan = _HeldScan(index, stamp_s, features, step.pose)
        self._held.append(scan)
        self._recent.append(scan)
        self._next_index += 1
        return step

    def _register_against(self, target: _HeldScan, features, index: int,
                          stamp_s: float) -> OdometryStep:
        """Register the new scan (source) against ``target``; fall back if implausible."""
        confidence = None
        # A scene that cannot constrain translation makes any registration's answer arbitrary
        reason = self._degeneracy(features) or self._degeneracy(target.features)
        if not reason:
            try:
                result = self.registrar.register(features, target.features)
                confidence = float(result.confidence)
                sensor_motion = np.asarray(result.transform, float)
                motion = self.base_to_sensor @ sensor_motion @ self._sensor_to_base
                reason = self._implausibility(motion, confidence, stamp_s - target.stamp_s)
            except Exception as exc:  # a failing registration must not end the odometry
                reason = f"registration raised {type(exc).__name__}: {exc}"
        if reason:
            return OdometryStep(index, stamp_s, self._predict(stamp_s), target.index,
                                confidence, True, reason)
        return OdometryStep(index, stamp_s, target.pose @ motion, target.index, confidence,
                            False, "")

    def _degeneracy(self, features) -> str:
        """Why a scan's geometry cannot support a registration ("" if it can, or if unmeasured)."""
        measured = getattr(features, "observability", None)  # registrars may not measure it
        if measured is None or measured.ratio >= self.limits.min_observability:
            return ""
        return (f"degenerate scene (observability {measured.ratio:.3f} < "
                f"{self.limits.min_observability} along {measured.weakest_axis})")

    def _implausibility(self, motion: np.ndarray, confidence: float, dt_s: float) -> str:
        """Why a relative base motion [4, 4] over ``dt_s`` is not believable ("" if it is)."""
        if not (np.isfinite(motion).all() and math.isfinite(confidence)):
            return "non-finite registration"
        if confidence < self.limits.min_confidence:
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
        """Constant-velocity pose [4, 4] at ``stamp_s`` from the last two poses."""
        last = self._recent[-1]
        if len(self._recent) < 2:
            return last.pose.copy()
        before = self._recent[0]
        motion = np.linalg.inv(before.pose) @ last.pose
        fraction = (stamp_s - last.stamp_s) / (last.stamp_s - before.stamp_s)
        return last.pose @ scale_motion(motion, fraction)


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


def body_twist(previous_pose: np.ndarray, pose: np.ndarray, dt_s: float):
    """Velocity between two poses [4, 4], in the later pose's frame -> (linear [3], angular [3])."""
    motion = np.linalg.inv(previous_pose) @ pose
    return motion[:3, 3] / dt_s, rotation_vector(motion[:3, :3]) / dt_s
