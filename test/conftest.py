"""Shared fixtures: the read-only ../shared folder and a loopback-only ROS 2 environment."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

from hregnet_ros.dds import use_large_cloud_transport

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("HREGNET_SHARED", REPO.parent / "shared")).resolve()

# DDS discovery must stay on loopback; each test session gets its own domain.
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("ROS_DOMAIN_ID", str(100 + os.getpid() % 100))
os.environ.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
use_large_cloud_transport()


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    if not SHARED.is_dir():
        pytest.skip(f"shared folder not found at {SHARED} (set HREGNET_SHARED)")
    return SHARED


@pytest.fixture(scope="session")
def fixture_checkpoint(shared_dir) -> Path:
    """A full model in the official layout (official features, random heads)."""
    return shared_dir / "fixtures" / "parity_kitti_checkpoint.pth"


@pytest.fixture(scope="session")
def official_feats(shared_dir) -> Path:
    return shared_dir / "weights" / "official" / "kitti_feats.pth"


@pytest.fixture()
def ros_env() -> dict[str, str]:
    """Environment for subprocesses that start ROS 2: loopback discovery, own domain."""
    env = dict(os.environ)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["PYTHONUNBUFFERED"] = "1"
    return env
