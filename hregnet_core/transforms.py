"""Small rigid-transform helpers that every layer uses (no torch, no ROS)."""
from __future__ import annotations

import numpy as np


def yaw_matrix(yaw_deg: float) -> np.ndarray:
    """Rotation by ``yaw_deg`` about z as a transform [4, 4] (for figures quoted in deg)."""
    return z_rotation(np.radians(yaw_deg))


def z_rotation(yaw: float) -> np.ndarray:
    """Rotation by ``yaw`` (rad) about z as a transform [4, 4]."""
    c, s = np.cos(yaw), np.sin(yaw)
    mat = np.eye(4)
    mat[:2, :2] = [[c, -s], [s, c]]
    return mat
