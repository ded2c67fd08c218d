"""Surface materials: how a Velodyne return from each surface looks.

Per material: ``albedo`` (reflectance head-on), ``dark`` (share of returns whose reflectance
reads exactly 0, as dark paint and glass do on KITTI), ``opacity`` (chance a ray stops at
the surface rather than passing through a fence or foliage) and ``jitter_m`` (extra range
spread of rough surfaces such as leaves).
"""
from __future__ import annotations

import numpy as np

MATERIALS = {
    # name:      albedo, dark, opacity, jitter_m
    "asphalt":   (0.52, 0.10, 1.0, 0.00),
    "concrete":  (0.62, 0.04, 1.0, 0.00),
    "grass":     (0.58, 0.08, 1.0, 0.04),
    "facade":    (0.46, 0.07, 1.0, 0.00),
    "wall":      (0.42, 0.05, 1.0, 0.00),
    "fence":     (0.48, 0.10, 0.45, 0.00),
    "car":       (0.40, 0.30, 1.0, 0.00),
    "pole":      (0.50, 0.02, 1.0, 0.00),
    "sign":      (0.95, 0.00, 1.0, 0.00),
    "trunk":     (0.36, 0.05, 1.0, 0.00),
    "foliage":   (0.40, 0.12, 0.65, 0.25),
    "curb":      (0.60, 0.03, 1.0, 0.00),
    "tunnel":    (0.45, 0.03, 1.0, 0.00),
    "person":    (0.38, 0.15, 1.0, 0.02),
}
NAMES = list(MATERIALS)
INDEX = {name: i for i, name in enumerate(NAMES)}
ALBEDO, DARK, OPACITY, JITTER_M = (np.array(column, np.float32)
                                   for column in zip(*MATERIALS.values()))
