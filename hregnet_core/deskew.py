"""Motion compensation of a scan before preprocessing (deskew), as KISS-ICP does it.

A spinning LiDAR fires each point from where the sensor was at that moment, so a scan taken
while moving is smeared by the motion of its revolution. With constant velocity over the
sweep (the odometry's motion prior), the sensor's pose at a point's time ``tau`` (s, from
the scan's stamp) is ``scale_motion(motion, tau / period_s)``: the previous scan-to-scan
motion, interpolated between identity (the stamp) and ``motion`` (one period later). The
point as seen from the pose at the stamp is that pose applied to it (``correct``).

Where each point's time comes from is ``Deskew.mode``:

- ``time``: the cloud's per-point time field (``hregnet_ros.node.pointcloud2``; a scan
  without one is refused);
- ``azimuth``: the point's azimuth, for a LiDAR that spins at one revolution per scan period
  (``spin`` and ``start``: the azimuth where a revolution starts, rad; the stamp lies
  mid-revolution, KITTI's HDL-64E convention and the simulator's);
- ``auto``: the time field where the scan has one, else no correction;
- ``off``: no correction (scans that are motion-compensated already).

Layer 1's own solve of each scan's revolution (``solvers.sweep_pose``, with refinement
none) is another thing: it needs no prior and is set by ``solve_revolution``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

DESKEW_MODES = ("auto", "time", "azimuth", "off")
SPINS = ("clockwise", "counterclockwise")  # seen from above (z up)


@dataclass(frozen=True)
class RevolutionMotion:
    """The sensor's motion during one scan period at the prior's constant velocity:
    ``transform`` [4, 4] (the pose one period after the stamp, in the stamp's sensor frame)."""

    transform: np.ndarray
    period_s: float


@dataclass(frozen=True)
class Deskew:
    """How a scan's points are moved to where the sensor saw them at the scan's stamp."""

    mode: str = "auto"
    spin: str = "clockwise"
    start: float = math.pi  # azimuth where a revolution starts, rad (x forward, y left)

    def __post_init__(self):
        if self.mode not in DESKEW_MODES:
            raise ValueError(f"deskew must be one of {', '.join(DESKEW_MODES)}, "
                             f"got '{self.mode}'")
        if self.spin not in SPINS:
            raise ValueError(f"deskew_spin must be one of {', '.join(SPINS)}, got '{self.spin}'")
        if not np.isfinite(self.start):
            raise ValueError(f"deskew_start must be finite, got {self.start}")

    def fractions(self, xyz: np.ndarray, times_s: np.ndarray | None,
                  period_s: float) -> np.ndarray | None:
        """Each point's time from the stamp in scan periods ``[N]`` (None: no correction).
        ValueError for ``time`` without per-point times, or times not one per point."""
        if times_s is not None and len(times_s) != len(xyz):
            raise ValueError(f"{len(times_s)} point times for {len(xyz)} points")
        if self.mode == "off" or (self.mode == "auto" and times_s is None):
            return None
        if self.mode == "azimuth":
            return azimuth_fraction(xyz, self.spin, self.start)
        if times_s is None:
            raise ValueError("deskew 'time' needs a per-point time field (t, time, timestamp "
                             "or offset_time) and the scan has none: use deskew auto, azimuth "
                             "or off")
        return np.nan_to_num(np.asarray(times_s, np.float64) / period_s, nan=0.0)

    def apply(self, points, times_s: np.ndarray | None = None,
              motion: RevolutionMotion | None = None) -> np.ndarray:
        """Points ``[N, 3|4]`` (extra columns kept) as seen from the pose at the stamp;
        unchanged without a ``motion`` prior (the first scans) or a point time."""
        arr = np.asarray(points)
        if arr.ndim != 2 or arr.shape[1] < 3:
            return points  # the preprocessing refuses it with its own message
        fraction = self.fractions(arr, times_s, motion.period_s if motion else 1.0)
        if motion is None or fraction is None:
            return points
        out = np.array(points, dtype=np.float32)
        out[:, :3] = correct(out[:, :3], fraction, motion.transform)
        return out


def azimuth_fraction(xyz: np.ndarray, spin: str = "clockwise",
                     start: float = math.pi) -> np.ndarray:
    """The share of a revolution ``[N]`` in [-0.5, 0.5) between the stamp (mid-revolution)
    and the firing of each point ``[N, 3]``, for a revolution that starts at the azimuth
    ``start`` (rad) and turns ``spin``. Clockwise from pi: ``hregnet_core.sweep``'s
    ``revolution_fraction``."""
    azimuth = np.arctan2(xyz[:, 1], xyz[:, 0])
    turned = start - azimuth if spin == "clockwise" else azimuth - start
    return np.mod(turned, 2 * np.pi) / (2 * np.pi) - 0.5


def correct(xyz: np.ndarray, fraction: np.ndarray, transform: np.ndarray) -> np.ndarray:
    """Points ``[N, 3]`` seen ``fraction [N]`` of ``transform`` [4, 4] after the stamp ->
    as seen at the stamp: ``Rot(f w) p + f t`` (``w`` its rotation vector; Rodrigues), float32."""
    from scipy.spatial.transform import Rotation

    rotvec = Rotation.from_matrix(transform[:3, :3]).as_rotvec()
    angle = float(np.linalg.norm(rotvec))
    f = np.asarray(fraction, np.float32)
    x, y, z = (np.asarray(xyz, np.float32)[:, i] for i in range(3))
    out = np.empty((len(f), 3), np.float32)
    if angle < 1e-12:
        sine = versine = np.zeros_like(f)
        axis = np.zeros(3, np.float32)
    else:
        axis = (rotvec / angle).astype(np.float32)
        sine, versine = np.sin(f * np.float32(angle)), 1 - np.cos(f * np.float32(angle))
    a, b, c = axis
    along = (a * x + b * y + c * z) * versine  # (p . axis)(1 - cos)
    cos = 1 - versine
    shift = transform[:3, 3].astype(np.float32)
    out[:, 0] = x * cos + (b * z - c * y) * sine + a * along + f * shift[0]
    out[:, 1] = y * cos + (c * x - a * z) * sine + b * along + f * shift[1]
    out[:, 2] = z * cos + (a * y - b * x) * sine + c * along + f * shift[2]
    return out
