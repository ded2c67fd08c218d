"""Vectorised ray intersections with the world's primitives, over (ray, primitive) pairs.

Every function takes one ray origin ``origin [3]`` (the sensor), unit ray directions
``dirs [R, 3]`` and candidate pairs ``ray [K]``, ``prim [K]`` (indices), and returns the
distance along the ray ``t [K]`` (``inf`` where the ray misses) and the cosine of the
incidence angle ``cos [K]`` (1 when the ray meets the surface head-on).
"""
from __future__ import annotations

import numpy as np


def intersect_boxes(origin, dirs, ray, prim, centers, half_sizes, yaws):
    """Boxes turned by ``yaws [P]`` about z: ``centers [P, 3]``, ``half_sizes [P, 3]``."""
    cos_yaw, sin_yaw = np.cos(yaws).astype(np.float32), np.sin(yaws).astype(np.float32)
    rel = (origin - centers).astype(np.float32)
    local_origin = np.stack([cos_yaw * rel[:, 0] + sin_yaw * rel[:, 1],
                             -sin_yaw * rel[:, 0] + cos_yaw * rel[:, 1], rel[:, 2]], axis=1)
    d = dirs[ray]
    c, s = cos_yaw[prim], sin_yaw[prim]
    local_dir = (c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2])
    o, h = local_origin[prim], half_sizes.astype(np.float32)[prim]
    entry, leave, entry_cos = None, None, None
    with np.errstate(divide="ignore", invalid="ignore"):
        for axis in range(3):
            inv = 1.0 / local_dir[axis]
            t1, t2 = (-h[:, axis] - o[:, axis]) * inv, (h[:, axis] - o[:, axis]) * inv
            near, far = np.minimum(t1, t2), np.maximum(t1, t2)
            axis_cos = np.abs(local_dir[axis])
            if entry is None:
                entry, leave, entry_cos = near, far, axis_cos
            else:
                later = near > entry
                entry = np.where(later, near, entry)
                entry_cos = np.where(later, axis_cos, entry_cos)
                leave = np.minimum(leave, far)
        hit = (leave >= entry) & (entry > 0)
    return np.where(hit, entry, np.inf), entry_cos


def intersect_cylinders(origin, dirs, ray, prim, centers_xy, radii, z_ranges):
    """Vertical cylinders: axis at ``centers_xy [P, 2]``, ``radii [P]``, ``z_ranges [P, 2]``."""
    rel = (origin[:2] - centers_xy).astype(np.float32)[prim]
    d = dirs[ray]
    r = radii.astype(np.float32)[prim]
    a = d[:, 0] ** 2 + d[:, 1] ** 2
    b = rel[:, 0] * d[:, 0] + rel[:, 1] * d[:, 1]
    c = rel[:, 0] ** 2 + rel[:, 1] ** 2 - r ** 2
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (-b - np.sqrt(b * b - a * c)) / a
        z = origin[2] + t * d[:, 2]
        zr = z_ranges.astype(np.float32)[prim]
        hit = (t > 0) & (z >= zr[:, 0]) & (z <= zr[:, 1])
        cos = np.abs((rel[:, 0] + t * d[:, 0]) * d[:, 0] + (rel[:, 1] + t * d[:, 1]) * d[:, 1]) / r
    return np.where(hit, t, np.inf), cos


def intersect_spheres(origin, dirs, ray, prim, centers, radii):
    """Spheres: ``centers [P, 3]``, ``radii [P]``."""
    rel = (origin - centers).astype(np.float32)[prim]
    d = dirs[ray]
    r = radii.astype(np.float32)[prim]
    b = np.einsum("ij,ij->i", rel, d)
    c = np.einsum("ij,ij->i", rel, rel) - r * r
    with np.errstate(invalid="ignore"):
        t = -b - np.sqrt(b * b - c)
        cos = np.abs(b + t) / r
    return np.where(t > 0, t, np.inf), cos


def disc_windows(centers_xy, radii, origin_xy):
    """Seen from ``origin_xy``, the horizontal window of discs ``[P]``: centre azimuth, half
    width (rad; pi when the origin is inside), nearest and farthest distance (m)."""
    offset = centers_xy - origin_xy
    dist = np.hypot(offset[:, 0], offset[:, 1])
    half = np.where(dist > radii, np.arcsin(np.clip(radii / np.maximum(dist, 1e-9), 0, 1)), np.pi)
    return (np.arctan2(offset[:, 1], offset[:, 0]), half, np.maximum(dist - radii, 1e-6),
            dist + radii)


def rectangle_windows(centers_xy, half_xy, yaws, origin_xy):
    """The same window for rectangles ``[P]`` turned by ``yaws``, exact from their corners."""
    c, s = np.cos(yaws), np.sin(yaws)
    rel = origin_xy - centers_xy
    local = np.abs(np.column_stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1]]))
    outside = np.maximum(local - half_xy, 0.0)
    d_near = np.maximum(np.hypot(outside[:, 0], outside[:, 1]), 1e-6)
    signs = np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]], np.float64)
    u, v = signs[None, :, 0] * half_xy[:, :1], signs[None, :, 1] * half_xy[:, 1:]
    rotated = np.stack([c[:, None] * u - s[:, None] * v, s[:, None] * u + c[:, None] * v], -1)
    corners = rotated - rel[:, None]
    d_far = np.hypot(corners[..., 0], corners[..., 1]).max(1)
    centre_az = np.arctan2(-rel[:, 1], -rel[:, 0])
    corner_az = np.arctan2(corners[..., 1], corners[..., 0])
    spread = np.angle(np.exp(1j * (corner_az - centre_az[:, None])))
    lo, hi = spread.min(1), spread.max(1)
    inside = (local[:, 0] <= half_xy[:, 0]) & (local[:, 1] <= half_xy[:, 1])
    return centre_az + (lo + hi) / 2, np.where(inside, np.pi, (hi - lo) / 2), d_near, d_far


class HeightField:
    """Ground ``z = h(x, y)`` on a regular grid: ``heights [ny, nx]``, ``materials [ny, nx]``.

    Cell (0, 0) is centred at ``origin_xy``; cells are ``cell_m`` wide; outside the grid the
    border values continue.
    """

    def __init__(self, origin_xy, cell_m, heights, materials):
        self.origin_xy = np.asarray(origin_xy, np.float32)
        self.cell_m = float(cell_m)
        self.heights = heights.astype(np.float32)
        self.materials = materials
        gy, gx = np.gradient(self.heights, self.cell_m)
        self.slopes = np.stack([gx, gy], axis=-1).astype(np.float32)
        self._last_cell = (np.array(self.heights.shape[::-1]) - 1 - 1e-3).astype(np.float32)

    def _cells(self, xy):
        f = ((xy - self.origin_xy) / self.cell_m).astype(np.float32)
        f = np.minimum(np.maximum(f, 0), self._last_cell)
        corner = np.floor(f)
        return corner.astype(np.int64), f - corner

    def height(self, xy):
        """Bilinear height at ``xy [K, 2]``: ``[K]``."""
        i, w = self._cells(xy)
        flat = self.heights.ravel()
        corner = i[:, 1] * self.heights.shape[1] + i[:, 0]
        wx, wy = w[:, 0], w[:, 1]
        top = flat[corner] + wx * (flat[corner + 1] - flat[corner])
        row = corner + self.heights.shape[1]
        bottom = flat[row] + wx * (flat[row + 1] - flat[row])
        return top + wy * (bottom - top)

    def intersect(self, origin, dirs, max_range_m, iterations=6, tolerance_m=0.005):
        """Rays that meet the ground: ``(ray [K], t [K], cos [K], material [K])``.

        Secant iterations on ``f(t) = o_z + t d_z - h(o + t d)``, starting from the plane at
        the sensor's ground height; a ray is done once ``|f| < tolerance_m`` (rays that do
        not converge, grazing far-away relief, are dropped).
        """
        origin = np.asarray(origin, np.float32)
        h0 = self.height(origin[None, :2])[0]
        ray = np.nonzero(dirs[:, 2] < -1e-3)[0]
        t_prev = (h0 - origin[2]) / dirs[ray, 2]
        keep = t_prev < 2 * max_range_m
        ray, t_prev = ray[keep], t_prev[keep]
        d = dirs[ray]

        def residual(t, d):
            return origin[2] + t * d[:, 2] - self.height(origin[:2] + t[:, None] * d[:, :2])

        f_prev = residual(t_prev, d)
        t = t_prev - f_prev / d[:, 2]
        active = np.arange(len(ray))
        t_final = np.full(len(ray), np.nan, np.float32)
        for _ in range(iterations):
            f = residual(t, d)
            done = np.abs(f) < tolerance_m
            t_final[active[done]] = t[done]
            todo = ~done
            active, t, f = active[todo], t[todo], f[todo]
            t_prev, f_prev, d = t_prev[todo], f_prev[todo], d[todo]
            with np.errstate(divide="ignore", invalid="ignore"):
                slope = (f - f_prev) / (t - t_prev)
            slope = np.where(np.abs(slope) > 1e-6, slope, d[:, 2])
            t_prev, f_prev = t, f
            t = np.clip(t - f / slope, 0.0, 2 * max_range_m)
        keep = (t_final > 0) & (t_final < max_range_m)
        ray, t = ray[keep], t_final[keep]
        d = dirs[ray]
        i, _ = self._cells(origin[:2] + t[:, None] * d[:, :2])
        slope = self.slopes[i[:, 1], i[:, 0]]
        normal = np.column_stack([-slope, np.ones(len(slope), np.float32)])
        normal /= np.linalg.norm(normal, axis=1, keepdims=True)
        cos = np.abs(np.einsum("ij,ij->i", normal, d))
        return ray, t, cos, self.materials[i[:, 1], i[:, 0]]
