"""A Velodyne HDL-64E-like scanner: 64 beams in two blocks, one revolution per scan (or
any other set of beam elevations, e.g. 32 or 128 evenly spaced beams).

Rays are a ``[beams, azimuth_steps]`` grid in the sensor frame (x forward, y left, z up).
For each primitive only the rays inside its window are tested (the beams whose elevation
and the columns whose azimuth can reach its footprint and height), so a scan costs a few
hundred thousand vectorised ray-primitive tests rather than rays x primitives. Rays that
the carrying car's roof hides are never cast.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hregnet_core.simulator import geometry
from hregnet_core.simulator.materials import ALBEDO, DARK, JITTER_M, OPACITY


def hdl64_elevations_deg() -> np.ndarray:
    """Upper block: 32 lasers +2.0..-8.33 deg (1/3 deg apart); lower: 32 lasers -8.83..-24.9 deg."""
    return np.concatenate([np.linspace(2.0, -8.33, 32), np.linspace(-8.83, -24.9, 32)])


def even_elevations_deg(beams: int, upper_deg: float, lower_deg: float) -> tuple[float, ...]:
    """``beams`` elevations evenly spaced from ``upper_deg`` down to ``lower_deg``."""
    return tuple(float(e) for e in np.linspace(upper_deg, lower_deg, beams))


@dataclass(frozen=True)
class ScannerConfig:
    """Scanner parameters; the defaults are KITTI's HDL-64E."""

    azimuth_steps: int = 2083  # 0.173 deg, the HDL-64E at 10 Hz
    max_range_m: float = 120.0
    min_range_m: float = 0.9
    mount_height_m: float = 1.73
    range_noise_m: float = 0.02
    dropout: float = 0.01
    ego_roof_m: tuple = (-1.2, 0.4, 0.7, -0.35)  # x from, x to, half width, top z: hides low beams
    motion_distortion: bool = False  # record each azimuth from where the sensor was (as KITTI)
    elevations_deg: tuple | None = None  # beam elevations, highest first; None: the HDL-64E's
    mount_tilt_deg: tuple = (0.0, 0.0)  # roll, pitch of the sensor against the car (Simulator)


class Scanner:
    """Casts one revolution of rays into a :class:`World` from a sensor pose."""

    def __init__(self, config: ScannerConfig = ScannerConfig()):
        self.config = config
        elevations = config.elevations_deg
        if elevations is None:
            elevations = hdl64_elevations_deg()
        self.elevations = np.radians(np.asarray(elevations, np.float64))
        if np.any(np.diff(self.elevations) >= 0):
            raise ValueError("ScannerConfig.elevations_deg must go from the highest beam down")
        steps = config.azimuth_steps
        self.azimuth_step = 2 * np.pi / steps
        azimuths = np.pi - (np.arange(steps) + 0.5) * self.azimuth_step  # from behind, clockwise
        el, az = np.meshgrid(self.elevations, azimuths, indexing="ij")
        self.directions = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)],
                                   -1).reshape(-1, 3).astype(np.float32)
        self.unblocked = np.nonzero(~self._hits_ego_roof(self.directions))[0]
        self.compact_index = np.full(len(self.directions), -1)  # grid ray -> cast ray, -1 if hidden
        self.compact_index[self.unblocked] = np.arange(len(self.unblocked))
        self.cast_directions = self.directions[self.unblocked]

    def _hits_ego_roof(self, dirs: np.ndarray) -> np.ndarray:
        """Rays ``[R, 3]`` (sensor frame) stopped by the roof of the car carrying the sensor."""
        x0, x1, half_width, top = self.config.ego_roof_m
        with np.errstate(divide="ignore", invalid="ignore"):
            t = top / dirs[:, 2]
        x, y = t * dirs[:, 0], t * dirs[:, 1]
        return (dirs[:, 2] < 0) & (x > x0) & (x < x1) & (np.abs(y) < half_width)

    def _candidate_pairs(self, windows, z_ranges, rotation, origin):
        """(ray, primitive) index pairs whose ray can reach the primitive.

        ``windows``: each primitive's horizontal window from the sensor (azimuth, half width,
        nearest and farthest distance), ``z_ranges [P, 2]`` its heights; together they give
        the beams and azimuth columns to test. The sensor's tilt widens both.
        """
        az, half_az, d_near, d_far = windows
        near = np.nonzero(d_near < self.config.max_range_m)[0]
        az, half_az, d_near, d_far = az[near], half_az[near], d_near[near], d_far[near]
        z_ranges = z_ranges[near]
        tilt = np.arccos(np.clip(rotation[2, 2], -1, 1))
        top, bottom = z_ranges[:, 1] - origin[2], z_ranges[:, 0] - origin[2]
        el_hi = np.arctan2(top, np.where(top > 0, d_near, d_far)) + tilt
        el_lo = np.arctan2(bottom, np.where(bottom < 0, d_near, d_far)) - tilt
        ascending = -self.elevations  # beams ordered from the highest elevation down
        b0 = np.searchsorted(ascending, -el_hi, "left")
        b1 = np.searchsorted(ascending, -el_lo, "right")
        # A tilted sensor sees a world azimuth shifted by about tilt * tan(elevation).
        steepest = np.maximum(np.abs(np.tan(np.clip(el_hi, -1.4, 1.4))),
                              np.abs(np.tan(np.clip(el_lo, -1.4, 1.4))))
        half_az = half_az + tilt * (steepest + tilt)
        az = az - np.arctan2(rotation[1, 0], rotation[0, 0])
        steps = self.config.azimuth_steps
        first = np.floor((np.pi - az - half_az) / self.azimuth_step - 0.5).astype(np.int64)
        count = np.minimum(np.ceil(2 * half_az / self.azimuth_step).astype(np.int64) + 2, steps)
        sizes = np.maximum(b1 - b0, 0) * count
        prim = np.repeat(np.arange(len(near)), sizes)
        local_index = np.arange(sizes.sum()) - np.repeat(np.cumsum(sizes) - sizes, sizes)
        width = count[prim]
        beam = b0[prim] + local_index // width
        column = (first[prim] + local_index % width) % steps
        return beam * steps + column, near[prim]

    def _cast(self, world, rotation, origin, dirs, rng):
        """Nearest hit per ray: ``t [R]`` (inf for none), incidence cosine, material."""
        t_best = np.full(len(dirs), np.inf, np.float32)
        ray_g, t_g, cos_g, mat_g = world.ground.intersect(origin, dirs, self.config.max_range_m)
        hits = [(ray_g, t_g.astype(np.float32), cos_g, mat_g.astype(np.int64))]
        kinds = {
            "box": lambda ray, prim: geometry.intersect_boxes(
                origin, dirs, ray, prim, world.box_centers, world.box_half_sizes, world.box_yaws),
            "cyl": lambda ray, prim: geometry.intersect_cylinders(
                origin, dirs, ray, prim, world.cyl_centers_xy, world.cyl_radii, world.cyl_z_ranges),
            "sph": lambda ray, prim: geometry.intersect_spheres(
                origin, dirs, ray, prim, world.sph_centers, world.sph_radii),
        }
        for kind, intersect in kinds.items():
            if not len(world.z_ranges[kind]):
                continue
            ray, prim = self._candidate_pairs(world.windows(kind, origin[:2]), world.z_ranges[kind],
                                              rotation, origin)
            ray = self.compact_index[ray]
            ray, prim = ray[ray >= 0], prim[ray >= 0]
            t, cos = intersect(ray, prim)
            material = getattr(world, f"{kind}_materials")[prim]
            keep = np.isfinite(t)
            # fences and leaves let some through
            porous = np.nonzero(keep & (OPACITY[material] < 1))[0]
            keep[porous] = rng.random(len(porous), np.float32) < OPACITY[material[porous]]
            hits.append((ray[keep], t[keep].astype(np.float32), cos[keep], material[keep]))
        ray, t, cos, material = (np.concatenate(column) for column in zip(*hits))
        np.minimum.at(t_best, ray, t)
        winner = t == t_best[ray]
        cos_best = np.zeros(len(dirs), np.float32)
        mat_best = np.zeros(len(dirs), np.int64)
        cos_best[ray[winner]] = cos[winner]
        mat_best[ray[winner]] = material[winner]
        return t_best, cos_best, mat_best

    def scan(self, world, pose: np.ndarray, rng: np.random.Generator,
             revolution_motion: np.ndarray | None = None) -> np.ndarray:
        """One revolution from sensor ``pose [4, 4]`` (world frame): float32 ``[N, 4]`` x y z r.

        ``revolution_motion [4, 4]``: the sensor's motion during one revolution (in its own
        frame); when given, each point is recorded from where the sensor was when that
        azimuth fired, as KITTI's uncompensated scans are. ``pose`` is the pose when the
        lasers face forward (mid-revolution), as KITTI's poses are.
        """
        return self.timed_scan(world, pose, rng, revolution_motion)[0]

    def timed_scan(self, world, pose: np.ndarray, rng: np.random.Generator,
                   revolution_motion: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
        """``scan``'s points and the share of the revolution ``[N]`` float32 in [-0.5, 0.5)
        from the pose's moment to each point's firing (its azimuth column's)."""
        cfg = self.config
        rotation, origin = pose[:3, :3], pose[:3, 3].astype(np.float64)
        r = rotation.astype(np.float32)
        d = self.cast_directions  # rotated column by column: no BLAS threads for a 3x3 product
        dirs = d[:, 0:1] * r[:, 0] + d[:, 1:2] * r[:, 1] + d[:, 2:3] * r[:, 2]
        t, cos, material = self._cast(world, rotation, origin, dirs, rng)
        hit = np.nonzero(t < cfg.max_range_m)[0]
        ray = self.unblocked[hit]
        t, cos, material = t[hit], np.clip(cos[hit], 0.0, 1.0), material[hit]
        n = len(t)
        f32 = np.float32
        measured = t + cfg.range_noise_m * rng.standard_normal(n, f32)
        measured += JITTER_M[material] * (2 * rng.random(n, f32) - 1)
        # Weak returns are lost: grazing incidence, far range, dark surfaces.
        albedo = ALBEDO[material]
        energy = albedo * (0.15 + 0.85 * cos) / (1 + (t / 40.0) ** 2)
        lost = rng.random(n, f32) < cfg.dropout + np.clip(0.1 - energy, 0, None) / 0.1
        reflectance = albedo * (0.35 + 0.65 * cos) * (1 + 0.12 * rng.standard_normal(n, f32))
        reflectance[rng.random(n, f32) < DARK[material]] = 0.0
        keep = ~lost & (measured > cfg.min_range_m) & (measured < cfg.max_range_m)
        points = np.empty((int(keep.sum()), 4), np.float32)
        points[:, :3] = self.directions[ray[keep]] * measured[keep, None]
        points[:, 3] = np.clip(reflectance[keep], 0.0, 1.0)
        fraction = (ray[keep] % cfg.azimuth_steps + 0.5) / cfg.azimuth_steps - 0.5
        if revolution_motion is not None:
            points[:, :3] = _seen_from_moved_sensor(points[:, :3], fraction, revolution_motion)
        return points, fraction.astype(np.float32)


def _seen_from_moved_sensor(xyz: np.ndarray, fraction: np.ndarray,
                            motion: np.ndarray) -> np.ndarray:
    """Points ``[K, 3]`` re-expressed in the sensor frame after ``fraction [K]`` of ``motion``.

    The partial motion is ``exp(fraction * log(motion))``, taken as rotation by ``fraction``
    of the rotation vector and translation by ``fraction`` of the translation.
    """
    from scipy.spatial.transform import Rotation

    rotvec = Rotation.from_matrix(motion[:3, :3]).as_rotvec()
    angle = np.linalg.norm(rotvec)
    v = xyz - fraction[:, None] * motion[:3, 3]
    if angle < 1e-12:
        return v.astype(np.float32)
    axis = rotvec / angle
    theta = -fraction * angle  # the inverse rotation, applied by Rodrigues' formula
    cos, sin = np.cos(theta)[:, None], np.sin(theta)[:, None]
    rotated = v * cos + np.cross(axis, v) * sin + axis * (v @ axis)[:, None] * (1 - cos)
    return rotated.astype(np.float32)
