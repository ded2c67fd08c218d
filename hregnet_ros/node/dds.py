"""DDS settings for multi-megabyte clouds (Fast DDS, the default RMW of ROS 2 Jazzy).

With Fast DDS's built-in transports, best-effort clouds over about 1 MB (a 110k-point KITTI
scan is 1.9 MB) rarely arrive between processes: they exceed the 512 kB shared-memory
segment and go out as UDP fragments that are dropped. ``fastdds_large_clouds.xml`` gives
shared memory a 32 MB segment; every process of ours that starts ROS 2 points Fast DDS at it
unless the user chose a profile or another RMW.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import MutableMapping

PROFILE = Path(__file__).with_name("fastdds_large_clouds.xml")
PROFILE_VARIABLES = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")


def use_large_cloud_transport(env: MutableMapping[str, str] = os.environ) -> bool:
    """Set the profile in ``env`` (before ``rclpy.init``); False when the user decided otherwise."""
    if env.get("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp") != "rmw_fastrtps_cpp":
        return False
    if any(env.get(name) for name in PROFILE_VARIABLES):
        return False
    env["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(PROFILE)
    return True
