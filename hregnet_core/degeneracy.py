"""Geometric degeneracy of a scan: can its surfaces pin down a translation at all?

A point-to-plane alignment constrains translation only along surface normals, so the
translational information of a scan is ``M = mean(n n^T)`` [3, 3] over its planar patches.
A tunnel (every normal perpendicular to the axis) or an empty field (every normal
vertical) leaves an eigenvalue of ``M`` near zero: no registration, learned or not, can
observe motion along that eigenvector. ``observability = lambda_min / lambda_max`` is
independent of the network's weights, which is why odometry checks it before trusting a
registration (HRegNet returns ~zero motion in a tunnel, with an ordinary confidence).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Between the scores of degenerate scenes (tunnels, empty fields: near 0) and those of real
# and simulated streets; the measured scores are in the README (Degenerate scenes)
DEFAULT_MIN_OBSERVABILITY = 0.025


@dataclass(frozen=True)
class Observability:
    """Eigen-decomposition of a scan's translational information matrix."""

    eigenvalues: np.ndarray        # [3] ascending; they sum to 1 (unit normals)
    weakest_direction: np.ndarray  # [3] unit eigenvector of the smallest eigenvalue
    num_normals: int               # planar patches that contributed

    @property
    def ratio(self) -> float:
        """``lambda_min / lambda_max`` in [0, 1]: 0 = degenerate along weakest_direction."""
        return float(self.eigenvalues[0] / self.eigenvalues[2]) if self.num_normals else 0.0

    @property
    def weakest_axis(self) -> str:
        """The sensor axis (``x``, ``y`` or ``z``) closest to the weakest direction."""
        return "xyz"[int(np.argmax(np.abs(self.weakest_direction)))]


def surface_normals(xyz: np.ndarray, num_samples: int = 1500, neighbours: int = 16,
                    planarity: float = 0.1, seed: int = 0, tree=None) -> np.ndarray:
    """Unit normals [M, 3] (M <= num_samples) of the planar neighbourhoods of ``xyz`` [N, 3].

    Normals come from local PCA over the ``neighbours`` nearest points of a random sample
    of ``num_samples`` points. With covariance eigenvalues e0 <= e1 <= e2, a neighbourhood
    is planar when e0 < planarity * e1 (not a corner, pole or foliage) and
    e1 > planarity * e2 (not a line of points, such as one scan ring, whose "normal" is any
    direction across it). ``tree``: a scipy ``cKDTree`` of ``xyz`` already built.
    """
    from scipy.spatial import cKDTree

    xyz = np.asarray(xyz, np.float64)
    if len(xyz) < neighbours:
        return np.zeros((0, 3))
    rng = np.random.default_rng(seed)
    centres = xyz[rng.choice(len(xyz), min(num_samples, len(xyz)), replace=False)]
    _, idx = (cKDTree(xyz) if tree is None else tree).query(centres, neighbours)
    patches = xyz[idx] - xyz[idx].mean(axis=1, keepdims=True)        # [M, k, 3]
    eigenvalues, eigenvectors = np.linalg.eigh(np.einsum("mki,mkj->mij", patches, patches))
    planar = ((eigenvalues[:, 0] < planarity * eigenvalues[:, 1])
              & (eigenvalues[:, 1] > planarity * eigenvalues[:, 2]))
    return eigenvectors[planar, :, 0]


def observability(xyz: np.ndarray, **normal_options) -> Observability:
    """How well the surfaces of a scan ``xyz`` [N, 3] constrain each direction of translation."""
    normals = surface_normals(xyz, **normal_options)
    if len(normals) == 0:
        return Observability(np.zeros(3), np.array([1.0, 0.0, 0.0]), 0)
    eigenvalues, eigenvectors = np.linalg.eigh(normals.T @ normals / len(normals))
    return Observability(eigenvalues, eigenvectors[:, 0], len(normals))


def information_observability(information: np.ndarray) -> float:
    """``lambda_min / lambda_max`` of the translational block of a registration's
    information ``[6, 6]`` (ROS order, translation first; GICP's): the same question asked
    of the registration itself, free once it has run. GICP's information is a sum of
    ``n n^T`` weighted by each surface's flatness, so its scores differ from
    ``observability``'s (README, "Degenerate scenes")."""
    block = 0.5 * (information[:3, :3] + information[:3, :3].T)
    eigenvalues = np.linalg.eigvalsh(block)
    return float(eigenvalues[0] / eigenvalues[2]) if eigenvalues[2] > 0 else 0.0
