"""Scene presets: a seeded town along the trajectory, a featureless tunnel, an empty field.

``urban``: lots along both sides of the road (facades with setbacks and bays, walls, fences,
rows of trees, open ground, cross-street gaps), parked cars, poles with signs and lamp arms,
curbs; the building density rises and falls along the drive so some stretches are open.
``tunnel``: a straight tunnel of constant section, nothing else (degenerate along the axis).
``flat``: an empty flat field (degenerate in x, y and yaw).

``TownStyle`` varies the town (how built-up, how open, how wide the road); ``Traffic`` adds
moving cars and pedestrians (urban only).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hregnet_core.simulator.materials import INDEX
from hregnet_core.simulator.traffic import Traffic, place_traffic
from hregnet_core.simulator.world import Primitives, RoadPath, World, build_ground

SCENES = ("urban", "tunnel", "flat")
LOT_KINDS = ("facade", "wall", "fence", "trees", "open", "gap")


@dataclass(frozen=True)
class TownStyle:
    """The urban scene's town; the defaults are the shipped town.

    ``density`` scales how built-up each stretch is (1: as shipped, 0: no buildings along the
    road); ``open_stretch`` adds that share of open lots (fields, parks);
    ``road_half_width_m`` is the range the road's half width is drawn from.
    """

    density: float = 1.0
    open_stretch: float = 0.0
    road_half_width_m: tuple = (4.0, 6.0)


class _Placer:
    """Puts primitives at (arc length, lateral offset) along the road, off the road itself."""

    def __init__(self, path: RoadPath, ground, prims: Primitives):
        self.path, self.ground, self.prims = path, ground, prims

    def frame(self, s, side, across_m):
        xy, _, heading = self.path.at(s)
        normal = np.array([-np.sin(heading), np.cos(heading)])
        return xy + side * across_m * normal, heading

    def ground_z(self, xy):
        return float(self.ground.height(np.asarray(xy, np.float64).reshape(1, 2))[0])

    def clear(self, xy, heading, along_m, across_m, clearance_m):
        """Whether a footprint keeps ``clearance_m`` from every part of the road centre line."""
        u = np.linspace(-along_m / 2, along_m / 2, max(2, int(along_m / 2) + 2))
        v = np.linspace(-across_m / 2, across_m / 2, max(2, int(across_m / 2) + 2))
        uu, vv = (g.ravel() for g in np.meshgrid(u, v))
        c, s = np.cos(heading), np.sin(heading)
        pts = xy + np.column_stack([c * uu - s * vv, s * uu + c * vv])
        return self.path.distance(pts)[0].min() >= clearance_m

    def box(self, s, side, across_m, along_m, depth_m, z0, z1, material, clearance_m,
            yaw_offset=0.0):
        xy, heading = self.frame(s, side, across_m)
        heading = heading + yaw_offset
        if not self.clear(xy, heading, along_m, depth_m, clearance_m):
            return False
        g = self.ground_z(xy)
        self.prims.boxes.append((xy[0], xy[1], g + (z0 + z1) / 2, along_m / 2, depth_m / 2,
                                 (z1 - z0) / 2, heading, INDEX[material]))
        return True

    def cylinder(self, s, side, across_m, radius_m, z0, z1, material, clearance_m):
        xy, heading = self.frame(s, side, across_m)
        if not self.clear(xy, heading, 2 * radius_m, 2 * radius_m, clearance_m):
            return False
        g = self.ground_z(xy)
        self.prims.cylinders.append((xy[0], xy[1], radius_m, g + z0, g + z1, INDEX[material]))
        return True

    def sphere(self, s, side, across_m, radius_m, z_m, material, clearance_m):
        xy, heading = self.frame(s, side, across_m)
        if not self.clear(xy, heading, 2 * radius_m, 2 * radius_m, clearance_m):
            return False
        self.prims.spheres.append((xy[0], xy[1], self.ground_z(xy) + z_m, radius_m,
                                   INDEX[material]))
        return True


def _tree(p: _Placer, rng, s, side, across_m, clearance_m):
    trunk_m = rng.uniform(2.0, 4.0)
    if p.cylinder(s, side, across_m, rng.uniform(0.12, 0.3), -0.3, trunk_m, "trunk", clearance_m):
        radius = rng.uniform(1.5, 3.5)
        p.sphere(s, side, across_m, radius, trunk_m + 0.6 * radius, "foliage", clearance_m - 2.0)


def _facade_lot(p: _Placer, rng, s0, s1, side, road_m, sidewalk_m):
    s = s0
    while s < s1 - 4:
        width = min(rng.uniform(8, 22), s1 - s)
        setback, depth, height = rng.uniform(0.5, 6), rng.uniform(8, 16), rng.uniform(5, 18)
        front = road_m + sidewalk_m + setback
        p.box(s + width / 2, side, front + depth / 2, width, depth, -1.0, height, "facade",
              road_m + sidewalk_m, rng.normal(0, 0.03))
        for _ in range(rng.integers(0, 4)):  # bays, porches, shop fronts: breaks the plane
            bay_w, bay_d, bay_h = rng.uniform(1.5, 4), rng.uniform(0.4, 1.5), rng.uniform(1.5, 3.5)
            z0 = rng.choice([0.0, rng.uniform(2.5, max(2.6, height - bay_h))])
            p.box(rng.uniform(s + bay_w / 2, s + width - bay_w / 2), side, front - bay_d / 2,
                  bay_w, bay_d, z0 - 0.3, z0 + bay_h, "facade", road_m + 1.0)
        s += width + rng.choice([0.0, rng.uniform(2, 8)])


def _lot(p: _Placer, rng, kind, s0, s1, side, road_m, sidewalk_m):
    length = s1 - s0
    if kind == "facade":
        _facade_lot(p, rng, s0, s1, side, road_m, sidewalk_m)
    elif kind in ("wall", "fence"):
        thick, height = ((0.3, rng.uniform(1.2, 2.8)) if kind == "wall"
                         else (0.06, rng.uniform(1.0, 2.0)))
        across = road_m + sidewalk_m + rng.uniform(0, 1.5)
        pieces = int(np.ceil(length / 10.0))  # short pieces keep the ray culling tight
        for k in range(pieces):
            p.box(s0 + (k + 0.5) * length / pieces, side, across, length / pieces, thick,
                  -0.3, height, kind, road_m + sidewalk_m - 0.5)
    elif kind == "trees":
        for s in np.arange(s0 + rng.uniform(0, 4), s1, rng.uniform(4, 10)):
            _tree(p, rng, s, side, road_m + rng.uniform(1.0, sidewalk_m + 6), road_m + 0.5)
    elif kind == "open":
        for s in np.arange(s0, s1, rng.uniform(6, 14)):
            r = rng.uniform(0.4, 1.2)
            p.sphere(s, side, road_m + sidewalk_m + rng.uniform(1, 15), r, 0.3 * r, "foliage",
                     road_m + 1)
    if kind in ("wall", "fence", "open") and rng.random() < 0.5:  # a building further back
        _facade_lot(p, rng, s0, s1, side, road_m, sidewalk_m + rng.uniform(8, 25))
    if kind == "facade" and rng.random() < 0.7:  # street trees in front of the buildings
        for s in np.arange(s0 + rng.uniform(2, 8), s1, rng.uniform(8, 14)):
            _tree(p, rng, s, side, road_m + sidewalk_m * 0.5, road_m + 0.3)


def _car(p: _Placer, rng, s, side, road_m):
    length, width = rng.uniform(3.8, 4.9), rng.uniform(1.7, 1.95)
    yaw = rng.normal(0, 0.04)
    across = road_m - 0.2 - width / 2
    clearance = across - width / 2 - 0.3
    if rng.random() < 0.15:  # a van
        p.box(s, side, across, length + 0.6, width + 0.1, 0.3, rng.uniform(1.9, 2.5), "car",
              clearance, yaw)
    elif p.box(s, side, across, length, width, 0.3, 1.05, "car", clearance, yaw):
        shift = rng.uniform(-0.25, 0.1) * length
        p.box(s + shift, side, across, 0.5 * length, width - 0.15, 1.05, rng.uniform(1.4, 1.6),
              "car", clearance, yaw)


def _pole(p: _Placer, rng, s, side, road_m):
    height = rng.uniform(3.5, 9.0)
    if not p.cylinder(s, side, road_m + 0.4, rng.uniform(0.06, 0.15), -0.3, height, "pole",
                      road_m + 0.1):
        return
    if rng.random() < 0.35:  # a sign facing the traffic
        p.box(s, side, road_m + 0.4, 0.04, rng.uniform(0.5, 0.9), 2.0, 2.0 + rng.uniform(0.5, 0.9),
              "sign", road_m - 0.5)
    elif height > 6 and rng.random() < 0.5:  # a lamp arm over the road
        p.box(s, side, road_m - 0.5, 0.15, 1.8, height - 0.2, height, "pole", road_m - 1.5)


def _urban(p: _Placer, rng, road_m, sidewalk_m, town: TownStyle = TownStyle()):
    length = p.path.length_m
    start, end = -60.0, length + 60.0
    wave_m, phase = rng.uniform(250, 500), rng.uniform(0, 2 * np.pi)
    for side in (1, -1):
        s = start + rng.uniform(0, 10)
        while s < end:
            lot_m = rng.uniform(8, 30)
            wave = 0.5 + 0.5 * np.sin(2 * np.pi * s / wave_m + phase)  # town <-> open stretch
            density = wave * town.density
            weights = np.array([0.55 * density + 0.05, 0.1, 0.1, 0.15,
                                0.35 * (1 - density) + 0.05 + town.open_stretch, 0.1])
            kind = rng.choice(LOT_KINDS, p=weights / weights.sum())
            _lot(p, rng, kind, s, s + lot_m, side, road_m, sidewalk_m)
            if kind != "gap":
                for piece in np.arange(s, s + lot_m, 2.5):
                    p.box(piece + 1.25, side, road_m + 0.12, 2.5, 0.25, -0.2, 0.14, "curb",
                          road_m - 0.2)
                for slot in np.arange(s + 3, s + lot_m - 3, 6.5):
                    if rng.random() < 0.2 + 0.3 * density:
                        _car(p, rng, slot, side, road_m)
            s += lot_m
        s = start + rng.uniform(0, 20)
        while s < end:
            _pole(p, rng, s, side, road_m)
            s += rng.uniform(18, 45)
        _hinterland(p, rng, side, start, end, road_m + sidewalk_m)


def _hinterland(p: _Placer, rng, side, start, end, front_m):
    """Buildings and tree clumps 25-75 m off the road, seen through gaps and over walls."""
    s = start + rng.uniform(0, 30)
    while s < end:
        across = rng.uniform(25, 75)
        if rng.random() < 0.6:
            p.box(s, side, across, rng.uniform(10, 35), rng.uniform(10, 25), -1.0,
                  rng.uniform(6, 25), "facade", front_m + 5, rng.uniform(-0.4, 0.4))
        else:
            for _ in range(rng.integers(3, 8)):
                _tree(p, rng, s + rng.uniform(-10, 10), side, across + rng.uniform(-8, 8),
                      front_m + 3)
        s += rng.uniform(15, 40)


def _tunnel(p: _Placer, half_width_m=5.0, height_m=6.0, piece_m=20.0):
    for s in np.arange(-150.0, p.path.length_m + 150.0, piece_m):
        for side in (1, -1):
            p.box(s + piece_m / 2, side, half_width_m + 0.25, piece_m, 0.5, -0.5, height_m + 0.5,
                  "tunnel", half_width_m)
        p.box(s + piece_m / 2, 1, 0.0, piece_m, 2 * half_width_m + 1, height_m, height_m + 0.5,
              "tunnel", 0.0)


def build_world(poses_lidar: np.ndarray, seed: int, scene: str = "urban",
                mount_height_m: float = 1.73, max_range_m: float = 120.0,
                town: TownStyle = TownStyle(), traffic: Traffic = Traffic()) -> World:
    """The world of one drive: ``poses_lidar [F, 4, 4]`` (the sensor in the first scan's frame)."""
    if scene not in SCENES:
        raise ValueError(f"unknown scene {scene!r}: choose one of {', '.join(SCENES)}")
    if scene != "urban" and (traffic.cars or traffic.pedestrians):
        raise ValueError(f"moving objects need the urban scene (scene {scene!r} has no street)")
    rng = np.random.default_rng(seed)
    path = RoadPath(poses_lidar, mount_height_m)
    road_m, sidewalk_m = rng.uniform(*town.road_half_width_m), rng.uniform(2.0, 3.5)
    if scene == "urban":
        ground = build_ground(path, rng, max_range_m + 10, road_m, sidewalk_m, 0.6, "grass")
    elif scene == "tunnel":
        ground = build_ground(path, rng, max_range_m + 10, 5.0, 0.0, 0.0, "concrete")
    else:
        ground = build_ground(path, rng, max_range_m + 10, 0.0, 0.0, 0.0, "grass")
    prims = Primitives()
    placer = _Placer(path, ground, prims)
    movers = []
    if scene == "urban":
        _urban(placer, rng, road_m, sidewalk_m, town)
        movers = place_traffic(path, ground, prims, traffic, seed, road_m, sidewalk_m)
    elif scene == "tunnel":
        _tunnel(placer)
    return World(ground, prims, movers)
