"""Geometric refinement of a registration: GICP (small_gicp) from an initial guess.

The network gives a registration with no prior, good to a few decimetres; GICP started
from it (or from a motion prior) converges to the nearby optimum and says how well the two
scans agree (the inlier share) and how well that optimum is constrained (its information
matrix). Each scan's GICP input (voxelised points with covariances and a KD-tree) is made
once, in ``Registrar.extract``, and cached with its features.

Information and covariance matrices here are ``[6, 6]`` in ROS order: x, y, z, roll,
pitch, yaw (translation first), for a perturbation of the source scan's pose on the right.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hregnet_core.errors import HRegNetError

REFINEMENTS = ("gicp", "none", "paper")  # RegistrarConfig.refinement


@dataclass(frozen=True)
class GicpSettings:
    """small_gicp's GICP as the refinement uses it."""

    voxel_size_m: float = 0.0  # GICP's voxel grid; 0: adaptive (see ``adaptive_voxel_m``)
    neighbours: int = 10              # points per local covariance
    max_correspondence_m: float = 1.0  # farther pairs are outliers (and not inliers)
    max_iterations: int = 20
    threads: int = 2  # small_gicp's threads (the Registrar sets them from its threads)


@dataclass
class RefineInput:
    """One scan's GICP input: ``cloud`` (small_gicp.PointCloud with covariances) and ``tree``."""

    cloud: object
    tree: object

    @property
    def size(self) -> int:
        """Number of points in ``cloud``."""
        return int(self.cloud.size())


@dataclass(frozen=True)
class Refined:
    """GICP's answer: ``transform`` [4, 4] (x_target = T x_source) and how well it fits."""

    transform: np.ndarray
    fitness: float            # inliers / source points, 0..1
    information: np.ndarray   # [6, 6], ROS order, of the source pose
    converged: bool


def _small_gicp():
    try:
        import small_gicp
    except ImportError:
        raise HRegNetError("refinement 'gicp' needs the small-gicp package (pip install "
                           "small-gicp), or use refinement 'none'") from None
    return small_gicp


ADAPTIVE_VOXEL_RANGE_FRACTION = 1 / 20
ADAPTIVE_VOXEL_LIMITS_M = (0.1, 0.5)


def adaptive_voxel_m(xyz: np.ndarray) -> float:
    """GICP's voxel for a scan [N, 3]: a twentieth of its median extent, within 0.1-0.5 m.

    The extent is the median distance of the points from their median point, which for a
    LiDAR scan is about its median range, but does not change when the scan is moved.
    An outdoor scan (KITTI's median range is about 10 m) gets 0.5 m; a close-range scan
    gets a finer grid, so that it keeps enough structure to constrain its rotation.
    """
    sample = xyz[::16]
    if not len(sample):
        return ADAPTIVE_VOXEL_LIMITS_M[1]
    median = float(np.median(np.linalg.norm(sample - np.median(sample, axis=0), axis=1)))
    return float(np.clip(median * ADAPTIVE_VOXEL_RANGE_FRACTION, *ADAPTIVE_VOXEL_LIMITS_M))


def prepare(points: np.ndarray, settings: GicpSettings, voxel_m: float) -> RefineInput:
    """Points [N, 3] -> the scan's GICP input on a grid of ``voxel_m`` (see ``voxel_for``)."""
    small_gicp = _small_gicp()
    xyz = np.ascontiguousarray(points[:, :3], dtype=np.float64)
    cloud, tree = small_gicp.preprocess_points(xyz, voxel_m, settings.neighbours,
                                               settings.threads)
    return RefineInput(cloud, tree)


def voxel_for(scan: np.ndarray, settings: GicpSettings) -> float:
    """GICP's grid for a range-cropped scan [N, 3]: the settings', or adaptive."""
    return settings.voxel_size_m or adaptive_voxel_m(scan)


def refine(source: RefineInput, target: RefineInput, initial: np.ndarray,
           settings: GicpSettings) -> Refined:
    """GICP of ``source`` into ``target`` from ``initial`` [4, 4]."""
    small_gicp = _small_gicp()
    result = small_gicp.align(target.cloud, source.cloud, target.tree,
                              init_T_target_source=np.asarray(initial, np.float64),
                              registration_type="GICP",
                              max_correspondence_distance=settings.max_correspondence_m,
                              num_threads=settings.threads,
                              max_iterations=settings.max_iterations)
    hessian = np.asarray(result.H, np.float64)  # small_gicp's order: rotation, translation
    order = [3, 4, 5, 0, 1, 2]
    information = hessian[np.ix_(order, order)]
    inliers = int(result.num_inliers)
    # least-squares scaling: H^-1 times the residual variance per inlier (error = 0.5 sum r^2)
    residual_variance = 2.0 * float(result.error) / max(inliers - 6, 1)
    if residual_variance > 0:
        information = information / residual_variance
    return Refined(np.asarray(result.T_target_source, np.float64),
                   inliers / max(source.size, 1), information, bool(result.converged))


def covariance(information: np.ndarray, floor: np.ndarray | None = None) -> np.ndarray:
    """Information [6, 6] -> covariance [6, 6]; ``floor`` [6] is added on the diagonal, since
    neighbouring residuals are not independent. An unconstrained direction (a tunnel's
    axis) gets a huge variance, not the pseudo-inverse's zero."""
    symmetric = 0.5 * (information + information.T)
    ridge = 1e-9 * max(float(np.trace(symmetric)), 1e-12)
    cov = np.linalg.inv(symmetric + ridge * np.eye(6))
    if floor is not None:
        cov = cov + np.diag(floor)
    return cov


SWEEP_POINTS = 1000  # source points a sweep moves, evenly spread over its GICP cloud
SWEEP_INLIER_M = 1.0  # a moved point lands where a target point lies this close


def sweep_moves(yaws_deg=(), shifts_m=(0.0,)) -> dict[str, np.ndarray]:
    """Moves of a source scan to try after a guess: each turn about z (deg) after each
    shift along x (m), the forward axis of a vehicle's LiDAR; "" is no move."""
    from hregnet_core.transforms import yaw_matrix

    moves = {}
    for shift_m in shifts_m:
        for yaw_deg in (0.0, *yaws_deg):
            move = yaw_matrix(yaw_deg)
            move[0, 3] = shift_m
            name = " ".join(part for part in (f"shift {shift_m:+g} m" if shift_m else "",
                                              f"turn {yaw_deg:+g} deg" if yaw_deg else "")
                            if part)
            moves.setdefault(name, move)
    return moves


def best_start(source: RefineInput, target: RefineInput, guess: np.ndarray,
               moves: dict[str, np.ndarray]) -> str:
    """Of ``moves`` (name -> [4, 4], applied after ``guess`` [4, 4]), the one that lands the
    most of ``SWEEP_POINTS`` source points within ``SWEEP_INLIER_M`` of a target point: a
    start for GICP where a motion prior is far off (a shaking platform, a scan without a
    velocity yet), at the cost of a few nearest-neighbour queries a move. The earlier of
    ``moves`` wins a tie."""
    points = np.asarray(source.cloud.points())[:, :3]
    points = points[:: max(1, len(points) // SWEEP_POINTS)]
    best, best_landed = "", -1
    for name, move in moves.items():
        start = guess @ move
        moved = points @ start[:3, :3].T + start[:3, 3]
        _, squared = target.tree.batch_nearest_neighbor_search(moved)
        landed = int(np.count_nonzero(np.asarray(squared) < SWEEP_INLIER_M ** 2))
        if landed > best_landed:
            best, best_landed = name, landed
    return best
