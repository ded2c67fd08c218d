"""Which geometric registration refines HRegNet's pose: small_gicp, Open3D or KISS-ICP.

    python tools/compare_refiners.py ROOT --sequence NN   # a KITTI-format drive with poses

Each library aligns the same scan pairs (consecutive and 10 apart) from the true motion
perturbed by up to 0.5 m / 3 deg, with the settings the odometry uses (0.5 m voxels, 1 m
correspondences, 2 threads). Prints the error against the ground truth and the time for
the preprocessing (per scan) and the alignment. Open3D (``pip install open3d-cpu``; needs
libusb) is optional and not a dependency of the project; libraries that do not import are
left out. Not part of ``make test``.
"""
from __future__ import annotations

import argparse
import time

import numpy as np
from scipy.spatial.transform import Rotation

from hregnet_core.kitti import KittiSequence
from hregnet_core.preprocess import clean_and_crop

VOXEL_M, MAX_CORRESPONDENCE_M, THREADS = 0.5, 1.0, 2


def small_gicp_align(source, target, initial):
    import small_gicp

    start = time.perf_counter()
    (src, _), (tgt, tree) = (small_gicp.preprocess_points(p, VOXEL_M, 10, THREADS)
                             for p in (source, target))
    prepared = time.perf_counter()
    result = small_gicp.align(tgt, src, tree, initial,
                              max_correspondence_distance=MAX_CORRESPONDENCE_M, num_threads=THREADS)
    return result.T_target_source, (prepared - start) / 2, time.perf_counter() - prepared


def open3d_align(source, target, initial):
    import open3d as o3d

    registration = o3d.pipelines.registration
    start = time.perf_counter()
    clouds = []
    for points in (source, target):
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
        cloud = cloud.voxel_down_sample(VOXEL_M)
        cloud.estimate_covariances(o3d.geometry.KDTreeSearchParamKNN(10))
        clouds.append(cloud)
    prepared = time.perf_counter()
    result = registration.registration_generalized_icp(
        clouds[0], clouds[1], MAX_CORRESPONDENCE_M, initial,
        registration.TransformationEstimationForGeneralizedICP(),
        registration.ICPConvergenceCriteria(max_iteration=20))
    return result.transformation, (prepared - start) / 2, time.perf_counter() - prepared


def kiss_icp_align(source, target, initial):
    from kiss_icp.mapping import VoxelHashMap
    from kiss_icp.registration import Registration
    from kiss_icp.voxelization import voxel_down_sample

    start = time.perf_counter()
    voxel_map = VoxelHashMap(voxel_size=2 * VOXEL_M, max_distance=100.0, max_points_per_voxel=20)
    voxel_map.add_points(voxel_down_sample(target, VOXEL_M))
    src = voxel_down_sample(voxel_down_sample(source, VOXEL_M), 3 * VOXEL_M)
    prepared = time.perf_counter()
    registration = Registration(max_num_iterations=500, convergence_criterion=1e-4,
                                max_num_threads=THREADS)
    transform = registration.align_points_to_map(src, voxel_map, initial, 3.0, 1.0 / 3)
    return transform, prepared - start, time.perf_counter() - prepared


def pose_error(estimate, truth):
    delta = np.linalg.inv(truth) @ estimate
    angle = np.degrees(np.arccos(np.clip((np.trace(delta[:3, :3]) - 1) / 2, -1.0, 1.0)))
    return float(np.linalg.norm(delta[:3, 3])), float(angle)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("root")
    parser.add_argument("--sequence", default="00")
    parser.add_argument("--pairs", type=int, default=10, help="pairs per gap (default 10)")
    args = parser.parse_args()
    seq = KittiSequence(args.root, args.sequence)
    rng = np.random.default_rng(0)
    cases = []
    for gap in (1, 10):
        for k in np.linspace(gap + 10, len(seq) - 1, args.pairs).astype(int):
            truth = np.linalg.inv(seq.poses_lidar[k - gap]) @ seq.poses_lidar[k]
            noise = np.eye(4)
            noise[:3, :3] = Rotation.from_euler("z", rng.uniform(-3, 3), degrees=True).as_matrix()
            noise[:3, 3] = rng.uniform(-0.5, 0.5, 3) * [1.0, 1.0, 0.2]
            initial = truth @ noise
            u, _, vt = np.linalg.svd(initial[:3, :3])  # exactly orthogonal (KISS-ICP checks)
            initial[:3, :3] = u @ vt
            cases.append((gap, *(clean_and_crop(seq.scan(i), 0.0, 120.0).astype(np.float64)
                                 for i in (k, k - gap)), truth, initial))
    for name, align in (("small_gicp", small_gicp_align), ("open3d", open3d_align),
                        ("kiss_icp", kiss_icp_align)):
        rows = []
        try:
            for gap, source, target, truth, initial in cases:
                transform, prepare_s, align_s = align(source, target, initial)
                rows.append((gap, *pose_error(transform, truth), prepare_s, align_s))
        except ImportError as exc:
            print(f"{name}: not installed ({exc})")
            continue
        for gap in (1, 10):
            r = np.array([row[1:] for row in rows if row[0] == gap])
            print(f"{name:<11} gap {gap:>2}: error {r[:, 0].mean() * 100:.2f} cm mean, "
                  f"{r[:, 0].max() * 100:.2f} cm max, {r[:, 1].mean():.4f} deg mean; "
                  f"preprocessing {np.median(r[:, 2]) * 1e3:.1f} ms per scan, "
                  f"alignment {np.median(r[:, 3]) * 1e3:.1f} ms")


if __name__ == "__main__":
    main()
