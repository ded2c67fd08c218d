"""Shared fixtures: the read-only ../shared folder, the project's own parts (shipped weights,
numba, simulator) and a loopback-only ROS 2 environment.

The project's own parts are dependencies, not options: a test that needs one fails when it
is missing. ``HREGNET_ALLOW_MISSING=weights,numba,simulator,ros,tf2_msgs`` (any subset) turns
that failure into a skip, for an installation that leaves them out on purpose (apt-ROS CI);
``ros`` is rclpy with the message packages, required at a test module's top by
``require_modules``. The shared folder is external: without it the tests that need it skip,
saying so.
"""
from __future__ import annotations

import importlib
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from hregnet_core.config import shared_folder
from hregnet_ros.node.dds import use_large_cloud_transport

REPO = Path(__file__).resolve().parents[1]
SHARED = shared_folder()
SHIPPED_WEIGHTS = REPO / "hregnet_core" / "weights" / "hregnet_sim.safetensors"
ALLOW_MISSING = "HREGNET_ALLOW_MISSING"

# DDS discovery must stay on loopback; each test session gets its own domain.
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("ROS_DOMAIN_ID", str(100 + os.getpid() % 100))
os.environ.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
use_large_cloud_transport()


@dataclass
class CliRun:
    """What one ``hregnet`` command did: its exit status and its output."""

    returncode: int
    stdout: str
    stderr: str


@pytest.fixture
def hregnet_cli(capfd):
    """``hregnet ARG...`` run in this process (the console script's own ``main``), with what
    it wrote to file descriptors 1 and 2: the same command as a subprocess, less the start of
    a Python with torch. An unexpected exception fails the test with its traceback."""
    from hregnet_core.cli import main

    def run(*args) -> CliRun:
        capfd.readouterr()
        try:
            code = main([str(arg) for arg in args])
        except SystemExit as exc:  # argparse's usage errors
            code = exc.code if isinstance(exc.code, int) else 2
        out, err = capfd.readouterr()
        return CliRun(code or 0, out, err)

    return run


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    if not SHARED.is_dir():
        pytest.skip(f"the shared folder (external test data) is not at {SHARED}; "
                    "set HREGNET_SHARED to it")
    return SHARED


def require_part(part: str, present: bool, what: str) -> None:
    """Fail when ``what``, a part of the project, is missing, unless HREGNET_ALLOW_MISSING
    names ``part``: then skip, saying so."""
    if present:
        return
    allowed = {name.strip() for name in os.environ.get(ALLOW_MISSING, "").split(",")}
    if part in allowed:
        pytest.skip(f"{what} is missing ({ALLOW_MISSING} allows '{part}')",
                    allow_module_level=True)
    pytest.fail(f"{what} is missing; it is part of the project (set {ALLOW_MISSING}={part} "
                "to skip the tests that need it instead)", pytrace=False)


def _importable(module: str) -> bool:
    """Whether ``module`` imports; a missing dependency *inside* it still raises."""
    try:
        importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name != module and not module.startswith(f"{exc.name}."):
            raise
        return False
    return True


def require_modules(part: str, *modules: str) -> None:
    """``require_part`` for each of ``modules``: at a test module's top (before the imports
    that need them) or in a test. ``part``: the name HREGNET_ALLOW_MISSING gives them."""
    for module in modules:
        require_part(part, _importable(module), module)


@pytest.fixture(scope="session")
def shipped_weights() -> Path:
    """The default weights that ship in the package (hregnet_core/weights)."""
    require_part("weights", SHIPPED_WEIGHTS.is_file(), f"the shipped weights {SHIPPED_WEIGHTS}")
    return SHIPPED_WEIGHTS


@pytest.fixture(scope="session")
def numba_installed() -> None:
    """The compiled CPU kernels (FPS, voxel grid, crop); without numba they fall back to
    their numpy/torch twins silently, so a test comparing the two would compare a twin
    with itself."""
    require_part("numba", _importable("numba"), "numba (the compiled CPU kernels)")


@pytest.fixture(scope="session")
def simulator():
    """The project's LiDAR simulator module, ``hregnet_core.simulator``."""
    require_part("simulator", _importable("hregnet_core.simulator"),
                 "the simulator (hregnet_core.simulator)")
    return importlib.import_module("hregnet_core.simulator")


@pytest.fixture(scope="session")
def fixture_checkpoint(shared_dir) -> Path:
    """A full model in the official layout (official features, random heads)."""
    return shared_dir / "fixtures" / "parity_kitti_checkpoint.pth"


@pytest.fixture(scope="session")
def official_feats(shared_dir) -> Path:
    return shared_dir / "weights" / "official" / "kitti_feats.pth"


@pytest.fixture(scope="session")
def real_pair_motion() -> np.ndarray:
    """The issue's large motion ``[4, 4]`` for the real pair (30 deg yaw, 8 m): the pair's own
    motion is too small for "not registering" to fail a check."""
    from hregnet_core.transforms import yaw_matrix

    motion = yaw_matrix(30.0)
    motion[:3, 3] = [8.0, 0.0, 0.0]
    return motion


@pytest.fixture(scope="session")
def real_pair_moved(shared_dir, real_pair_motion):
    """The shared real scan pair with its target moved by ``real_pair_motion``: ``(source
    [N, 4], target [M, 3], T [4, 4])`` where ``x_target = T x_source``."""
    from hregnet_core.pointio import read_points

    folder = shared_dir / "data" / "real_scans" / "ply_pair"
    source, target = read_points(folder / "source.ply"), read_points(folder / "target.ply")
    rotation, translation = real_pair_motion[:3, :3], real_pair_motion[:3, 3]
    moved = (target[:, :3] @ rotation.T + translation).astype(np.float32)
    return source, moved, real_pair_motion @ np.loadtxt(folder / "T_target_source.txt")


@pytest.fixture()
def ros_env() -> dict[str, str]:
    """Environment for subprocesses that start ROS 2: loopback discovery, own domain."""
    env = dict(os.environ)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["PYTHONUNBUFFERED"] = "1"
    return env
