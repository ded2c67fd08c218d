"""Traffic: cars and pedestrians that move between scans, each along the road at its own pace.

A car keeps to a lane beside the sensor's car (oncoming on the left, the same direction on
the right); a pedestrian walks along a sidewalk. Each one has its own seeded start, lane and
speed, and is scanned where it is at the scan's time (``World.at``); the sensor's ground
truth does not depend on them. A side of the road with moving cars has no parked cars in its
lane.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hregnet_core.simulator.materials import INDEX

LANE_CLEARANCE_M = 2.1  # lane centre to road centre at least: 0.7 m of the sensor's car,
# a car's half width and 0.4 m between them


@dataclass(frozen=True)
class Traffic:
    """How many objects move, and their speed ranges (m/s). The default: none."""

    cars: int = 0
    pedestrians: int = 0
    car_speed_mps: tuple = (3.0, 14.0)
    pedestrian_speed_mps: tuple = (0.5, 1.8)


class Mover:
    """One moving object: ``parts`` slide along the road at ``speed_mps`` from arc length
    ``s0_m``, ``across_m`` left of the centre line (negative: right); facing its direction.

    ``parts``: boxes ``(along_m, length_m, width_m, z0_m, z1_m)`` in its own frame (z above
    the ground), or for a pedestrian one upright cylinder ``(radius_m, height_m)``.
    """

    def __init__(self, path, ground, kind: str, s0_m: float, speed_mps: float, across_m: float,
                 parts: tuple):
        self.path, self.ground, self.kind = path, ground, kind
        self.s0_m, self.speed_mps, self.across_m, self.parts = s0_m, speed_mps, across_m, parts

    def pose_at(self, time_s: float) -> tuple[np.ndarray, float, float]:
        """Footprint centre ``xy [2]``, ground height (m) and heading (rad) at ``time_s``."""
        xy, _, heading = self.path.at(self.s0_m + self.speed_mps * time_s)
        xy = xy + self.across_m * np.array([-np.sin(heading), np.cos(heading)])
        ground_z = float(self.ground.height(xy.reshape(1, 2))[0])
        return xy, ground_z, float(heading + (np.pi if self.speed_mps < 0 else 0.0))

    def place(self, prims, time_s: float) -> None:
        """Append this object's primitives, posed at ``time_s``, to ``prims``."""
        xy, ground_z, heading = self.pose_at(time_s)
        if self.kind == "pedestrian":
            radius_m, height_m = self.parts[0]
            prims.cylinders.append((xy[0], xy[1], radius_m, ground_z, ground_z + height_m,
                                    INDEX["person"]))
            return
        forward = np.array([np.cos(heading), np.sin(heading)])
        for along_m, length_m, width_m, z0, z1 in self.parts:
            cx, cy = xy + along_m * forward
            prims.boxes.append((cx, cy, ground_z + (z0 + z1) / 2, length_m / 2, width_m / 2,
                                (z1 - z0) / 2, heading, INDEX["car"]))


def _car_parts(rng) -> tuple:
    length, width = rng.uniform(3.8, 4.9), rng.uniform(1.7, 1.95)
    if rng.random() < 0.15:  # a van
        return ((0.0, length + 0.6, width + 0.1, 0.3, rng.uniform(1.9, 2.5)),)
    cabin = (rng.uniform(-0.25, 0.1) * length, 0.5 * length, width - 0.15, 1.05,
             rng.uniform(1.4, 1.6))
    return ((0.0, length, width, 0.3, 1.05), cabin)


def place_traffic(path, ground, prims, traffic: Traffic, seed: int, road_m: float,
                  sidewalk_m: float) -> list[Mover]:
    """The drive's moving objects (from a seed stream of their own); clears their lanes of
    parked cars in ``prims``. ``road_m``: half width of the road, ``sidewalk_m`` its width."""
    movers = []
    lane_m = max(road_m / 2, LANE_CLEARANCE_M)
    start, end = -40.0, path.length_m + 40.0
    for k in range(traffic.cars):
        rng = np.random.default_rng([seed, k, 13])
        side = rng.choice([1, -1])  # left: oncoming, right: the same direction
        speed = rng.uniform(*traffic.car_speed_mps) * (-side)
        movers.append(Mover(path, ground, "car", rng.uniform(start, end), float(speed),
                            side * lane_m, _car_parts(rng)))
    for k in range(traffic.pedestrians):
        rng = np.random.default_rng([seed, k, 17])
        side = rng.choice([1, -1])
        across = side * (road_m + rng.uniform(0.4, max(0.5, sidewalk_m - 0.3)))
        speed = rng.uniform(*traffic.pedestrian_speed_mps) * rng.choice([1, -1])
        parts = ((rng.uniform(0.2, 0.3), rng.uniform(1.5, 1.9)),)
        movers.append(Mover(path, ground, "pedestrian", rng.uniform(start, end), float(speed),
                            float(across), parts))
    for side in {int(np.sign(m.across_m)) for m in movers if m.kind == "car"}:
        _clear_lane(prims, path, side, lane_m + 1.3)
    return movers


def _clear_lane(prims, path, side: int, outer_m: float) -> None:
    """Drop the parked cars on ``side`` that reach within ``outer_m`` of the centre line."""
    kept = []
    for box in prims.boxes:
        cx, cy, _, _, half_width, _, _, material = box
        if material != INDEX["car"]:
            kept.append(box)
            continue
        dist, nearest = path.distance(np.array([[cx, cy]]))
        heading = path.heading[int(nearest[0])]
        offset = np.array([cx, cy]) - path.xy[int(nearest[0])]
        on_side = np.sign(-np.sin(heading) * offset[0] + np.cos(heading) * offset[1]) == side
        if not (on_side and float(dist[0]) - half_width < outer_m):
            kept.append(box)
    prims.boxes[:] = kept
