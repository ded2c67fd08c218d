"""Point-to-plane ICP, to refine a pair's ground truth before training on real data.

The paper refined KITTI's ground-truth relative poses with ICP: the GNSS/INS poses are off
by decimetres, which the transformation loss would otherwise teach. Simulated drives have
exact poses and need none of this.
"""
from __future__ import annotations

import numpy as np

from hregnet_core.preprocess import voxel_downsample


def _normals(xyz: np.ndarray, tree, k: int = 10) -> np.ndarray:
    """Unit normals from the smallest principal axis of each point's k neighbours."""
    _, idx = tree.query(xyz, k=k)
    neighbours = xyz[idx] - xyz[idx].mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", neighbours, neighbours)
    return np.linalg.eigh(cov)[1][:, :, 0]


def _small_motion(x: np.ndarray) -> np.ndarray:
    """The 4x4 motion of rotation vector ``x[:3]`` (Rodrigues) and translation ``x[3:]``."""
    angle = np.linalg.norm(x[:3])
    k = np.array([[0, -x[2], x[1]], [x[2], 0, -x[0]], [-x[1], x[0], 0]])
    rot = np.eye(3)
    if angle > 1e-12:
        k = k / angle
        rot = np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k
    motion = np.eye(4)
    motion[:3, :3], motion[:3, 3] = rot, x[3:]
    return motion


def icp_refine(source: np.ndarray, target: np.ndarray, initial: np.ndarray,
               max_distance_m: float = 1.0, voxel_size_m: float = 0.3,
               iterations: int = 30) -> tuple[np.ndarray, float, bool]:
    """Refine ``initial`` (4x4, maps source points into the target frame) by point-to-plane ICP.

    Both clouds are thinned on a ``voxel_size_m`` grid; pairs further apart than
    ``max_distance_m`` (halved after the first half of the iterations) are ignored.
    Returns the refined transform, its fitness (the share of source points with a target
    point within the final distance) and whether it converged (the last update below
    0.01 mm and 0.01 mrad).
    """
    from scipy.spatial import cKDTree

    src = voxel_downsample(np.asarray(source, np.float32), voxel_size_m).astype(np.float64)
    tgt = voxel_downsample(np.asarray(target, np.float32), voxel_size_m).astype(np.float64)
    tree = cKDTree(tgt)
    normals = _normals(tgt, tree)
    transform, fitness, converged = np.array(initial, np.float64), 0.0, False
    for step in range(iterations):
        limit = max_distance_m if step < iterations // 2 else max_distance_m / 2
        moved = src @ transform[:3, :3].T + transform[:3, 3]
        dist, idx = tree.query(moved, distance_upper_bound=limit)
        near = np.isfinite(dist)
        fitness = float(near.mean())
        if near.sum() < 6:
            break
        p, q, n = moved[near], tgt[idx[near]], normals[idx[near]]
        a = np.hstack([np.cross(p, n), n])
        b = -np.einsum("ij,ij->i", p - q, n)
        x = np.linalg.solve(a.T @ a + 1e-9 * np.eye(6), a.T @ b)
        transform = _small_motion(x) @ transform
        converged = bool(np.linalg.norm(x) < 1e-5)
        if converged and step >= iterations // 2:
            break
    return transform, fitness, converged
