"""The simulated world: a height-field ground and boxes, vertical cylinders and spheres, and
the objects that move between scans (``simulator.traffic``).

The world frame is the LiDAR frame of the drive's first scan (z up). The road follows the
trajectory: its surface is ``mount_height_m`` below the sensor along the sensor's up axis,
and the ground away from the road has gentle seeded relief.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from hregnet_core.simulator.geometry import HeightField, disc_windows, rectangle_windows
from hregnet_core.simulator.materials import INDEX


class RoadPath:
    """The road centre line under the sensor, resampled every metre of arc length."""

    def __init__(self, poses_lidar: np.ndarray, mount_height_m: float):
        below_sensor = np.array([0.0, 0.0, -mount_height_m])
        road = poses_lidar[:, :3, :3] @ below_sensor + poses_lidar[:, :3, 3]
        steps = np.linalg.norm(np.diff(road[:, :2], axis=0), axis=1)
        dist = np.concatenate([[0.0], np.cumsum(steps)])
        self.length_m = float(dist[-1])
        s = np.arange(0.0, self.length_m + 1e-9, 1.0)
        self.s = s if len(s) > 1 else np.array([0.0])
        self.xy = np.column_stack([np.interp(self.s, dist, road[:, 0]),
                                   np.interp(self.s, dist, road[:, 1])])
        self.z = np.interp(self.s, dist, road[:, 2])
        if len(self.s) > 1:
            step = np.gradient(self.xy, axis=0)
            self.heading = np.unwrap(np.arctan2(step[:, 1], step[:, 0]))
        else:
            x_axis = poses_lidar[0, :3, 0]
            self.heading = np.array([np.arctan2(x_axis[1], x_axis[0])])
        self._tree = None

    def at(self, s):
        """Centre-line ``xy [.., 2]``, ``z``, ``heading`` at arc length ``s``, extrapolated
        straight."""
        s = np.asarray(s, np.float64)
        heading = np.interp(s, self.s, self.heading)
        inside = np.clip(s, 0.0, self.s[-1])
        xy = np.stack([np.interp(inside, self.s, self.xy[:, 0]),
                       np.interp(inside, self.s, self.xy[:, 1])], -1)
        beyond = (s - inside)[..., None]
        xy = xy + beyond * np.stack([np.cos(heading), np.sin(heading)], -1)
        return xy, np.interp(inside, self.s, self.z), heading

    def distance(self, xy):
        """Distance (m) from points ``xy [K, 2]`` to the centre line, and the nearest sample."""
        if self._tree is None:
            from scipy.spatial import cKDTree
            self._tree = cKDTree(self.xy)
        return self._tree.query(xy)


def relief_m(xy: np.ndarray, rng: np.random.Generator, amplitude_m: float) -> np.ndarray:
    """Gentle rolling terrain at ``xy [P, 2]`` -> heights ``[P]``: three seeded plane waves."""
    height = np.zeros(len(xy))
    for share, wavelength_m in ((1.0, 190.0), (0.5, 95.0), (0.2, 45.0)):
        angle, phase = rng.uniform(0, 2 * np.pi, 2)
        k = 2 * np.pi / wavelength_m * np.array([np.cos(angle), np.sin(angle)])
        height += amplitude_m * share * np.sin(xy @ k + phase)
    return height


def build_ground(path: RoadPath, rng, margin_m: float, road_half_m: float, sidewalk_m: float,
                 relief_amplitude_m: float, off_road: str) -> HeightField:
    """Ground height field: flat road at the centre line's height, relief beyond the sidewalk."""
    lo = path.xy.min(0) - margin_m
    hi = path.xy.max(0) + margin_m
    cell_m = 1.0 if np.prod((hi - lo) / 1.0) < 4e6 else 2.0
    xs = np.arange(lo[0], hi[0] + cell_m, cell_m)
    ys = np.arange(lo[1], hi[1] + cell_m, cell_m)
    grid = np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 2)
    dist, nearest = path.distance(grid)
    blend = np.clip((dist - road_half_m - sidewalk_m) / 15.0, 0.0, 1.0)
    blend = blend * blend * (3 - 2 * blend)
    heights = path.z[nearest] + blend * relief_m(grid, rng, relief_amplitude_m)
    materials = np.where(dist < road_half_m, INDEX["asphalt"],
                         np.where(dist < road_half_m + sidewalk_m, INDEX["concrete"],
                                  INDEX[off_road]))
    shape = (len(ys), len(xs))
    return HeightField(lo, cell_m, heights.reshape(shape),
                       materials.reshape(shape).astype(np.uint8))


@dataclass
class Primitives:
    """Lists of primitives under construction; ``arrays()`` gives the ray caster's arrays."""

    boxes: list = field(default_factory=list)      # (cx, cy, cz, hx, hy, hz, yaw, material)
    cylinders: list = field(default_factory=list)  # (cx, cy, radius, z0, z1, material)
    spheres: list = field(default_factory=list)    # (cx, cy, cz, radius, material)

    def arrays(self) -> dict[str, np.ndarray]:
        """The primitives as the ray caster's arrays: centres, sizes, yaws, radii, materials."""
        box = np.array(self.boxes, np.float64).reshape(-1, 8)
        cyl = np.array(self.cylinders, np.float64).reshape(-1, 6)
        sph = np.array(self.spheres, np.float64).reshape(-1, 5)
        return {"box_centers": box[:, :3], "box_half_sizes": box[:, 3:6], "box_yaws": box[:, 6],
                "box_materials": box[:, 7].astype(np.int64),
                "cyl_centers_xy": cyl[:, :2], "cyl_radii": cyl[:, 2], "cyl_z_ranges": cyl[:, 3:5],
                "cyl_materials": cyl[:, 5].astype(np.int64),
                "sph_centers": sph[:, :3], "sph_radii": sph[:, 3],
                "sph_materials": sph[:, 4].astype(np.int64)}


class World:
    """Ground plus primitive arrays: boxes, vertical cylinders, spheres (``z_ranges`` of each).

    ``movers``: objects that move (``traffic.Mover``); ``at(time_s)`` places them.
    """

    def __init__(self, ground: HeightField, primitives: Primitives, movers=()):
        self.ground, self.primitives, self.movers = ground, primitives, tuple(movers)
        a = primitives.arrays()
        self.__dict__.update(a)
        half = a["box_half_sizes"]
        sph_z = a["sph_centers"][:, 2:3] + np.column_stack([-a["sph_radii"], a["sph_radii"]])
        box_z = a["box_centers"][:, 2:3] + np.column_stack([-half[:, 2], half[:, 2]])
        self.z_ranges = {"box": box_z, "cyl": a["cyl_z_ranges"], "sph": sph_z}

    def __len__(self) -> int:
        return sum(len(z) for z in self.z_ranges.values())

    def at(self, time_s: float) -> World:
        """The world as scanned at ``time_s``: the static one with every mover where it is then."""
        if not self.movers:
            return self
        prims = Primitives(list(self.primitives.boxes), list(self.primitives.cylinders),
                           list(self.primitives.spheres))
        for mover in self.movers:
            mover.place(prims, time_s)
        return World(self.ground, prims)

    def windows(self, kind: str, origin_xy: np.ndarray):
        """Horizontal windows of one kind of primitive seen from ``origin_xy`` (for culling):
        azimuth ``[P]``, half width ``[P]``, nearest and farthest distance ``[P]`` (m)."""
        if kind == "box":
            return rectangle_windows(self.box_centers[:, :2], self.box_half_sizes[:, :2],
                                     self.box_yaws, origin_xy)
        if kind == "cyl":
            return disc_windows(self.cyl_centers_xy, self.cyl_radii, origin_xy)
        return disc_windows(self.sph_centers[:, :2], self.sph_radii, origin_xy)
