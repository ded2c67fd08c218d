"""Other odometry on the same scans, for comparison: KISS-ICP (PyPI ``kiss-icp``) with its
defaults, as its own pipeline runs it."""
from __future__ import annotations

import time

import numpy as np

from hregnet_core.errors import HRegNetError


def kiss_icp_odometry(scans, times_s=None) -> tuple[list[float], np.ndarray]:
    """KISS-ICP over scans ``[N, 3|4]`` -> (latency per scan in ms, poses ``[F, 4, 4]``).

    KITTI-style scans carry no per-point timestamps, so deskewing is off. ``times_s`` is
    accepted for symmetry and unused: KISS-ICP's motion prior is per scan, not per second.
    """
    try:
        from kiss_icp.config import load_config
        from kiss_icp.kiss_icp import KissICP
    except ImportError:
        raise HRegNetError("--compare kiss-icp needs the kiss-icp package "
                           "(pip install kiss-icp)") from None
    config = load_config(None)
    config.data.deskew = False
    odometry = KissICP(config)
    latencies, poses = [], []
    for scan in scans:
        start = time.perf_counter()
        odometry.register_frame(np.asarray(scan)[:, :3].astype(np.float64), np.zeros(len(scan)))
        latencies.append((time.perf_counter() - start) * 1e3)
        poses.append(odometry.last_pose.copy())
    return latencies, np.stack(poses)
