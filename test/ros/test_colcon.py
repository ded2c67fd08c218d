"""`colcon build` of the repository, then what `ros2 run hregnet_ros registration_node` does:
find the package prefix through the ament index and start the executable found there."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
VENV_BIN = Path(sys.executable).parent


@pytest.fixture(scope="module")
def colcon_install(tmp_path_factory) -> Path:
    colcon = VENV_BIN / "colcon"
    if not colcon.is_file():
        pytest.skip("colcon is not installed (pip install colcon-common-extensions)")
    work = tmp_path_factory.mktemp("colcon")
    env = dict(os.environ, PATH=f"{VENV_BIN}{os.pathsep}{os.environ['PATH']}")
    result = subprocess.run(
        [str(colcon), "--log-base", str(work / "log"), "build", "--base-paths", str(REPO),
         "--build-base", str(work / "build"), "--install-base", str(work / "install")],
        cwd=work, env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    return work / "install"


def ros2_run_environment(install: Path) -> dict[str, str]:
    """What sourcing install/setup.bash sets for an ament_python package."""
    prefix = install / "hregnet_ros"
    site = prefix / "lib" / f"python{sys.version_info.major}.{sys.version_info.minor}" / \
        "site-packages"
    env = dict(os.environ, AMENT_PREFIX_PATH=str(prefix), PYTHONUNBUFFERED="1",
               ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(site), os.environ.get("PYTHONPATH")]))
    return env


def find_executable(env: dict[str, str], package: str, name: str) -> Path:
    """The lookup of `ros2 run`: ament index -> package prefix -> lib/<package>/<name>."""
    code = ("import sys; from ament_index_python.packages import get_package_prefix; "
            "print(get_package_prefix(sys.argv[1]))")
    prefix = subprocess.run([sys.executable, "-c", code, package], env=env, capture_output=True,
                            text=True, check=True, cwd="/").stdout.strip()
    return Path(prefix) / "lib" / package / name


def test_colcon_install_is_found_and_runs_like_ros2_run(colcon_install, fixture_checkpoint):
    env = ros2_run_environment(colcon_install)
    executable = find_executable(env, "hregnet_ros", "registration_node")
    assert executable.is_relative_to(colcon_install) and os.access(executable, os.X_OK)
    share = colcon_install / "hregnet_ros" / "share" / "hregnet_ros"
    params = share / "config" / "registration_node.yaml"
    assert params.is_file() and (share / "launch" / "registration.launch.py").is_file()

    proc = subprocess.Popen([str(executable), "--ros-args", "--params-file", str(params),
                             "-p", f"weights:={fixture_checkpoint}", "-p", "num_points:=1024"],
                            env=dict(env, PYTHONFAULTHANDLER="1"), cwd="/",
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines, deadline = [], time.monotonic() + 60
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            lines.append(proc.stdout.readline())
            if "ready:" in lines[-1]:
                break
        assert "ready:" in lines[-1], "".join(lines)
        proc.send_signal(signal.SIGINT)
        rest, _ = proc.communicate(timeout=20)
        # Ctrl-C ends it cleanly; on a crash the output carries faulthandler's tracebacks
        assert proc.returncode == 0, "".join(lines) + rest
    finally:
        proc.kill()
        proc.stdout.close()
    code = "import hregnet_ros; print(hregnet_ros.__file__)"
    imported = subprocess.run([sys.executable, "-c", code], env=env, cwd="/", capture_output=True,
                              text=True, check=True).stdout
    assert imported.startswith(str(colcon_install))  # the installed copy, not the source tree


def test_launch_file_compiles_and_starts_the_installed_executable():
    source = (REPO / "launch" / "registration.launch.py").read_text()
    compile(source, "registration.launch.py", "exec")
    assert 'executable="registration_node"' in source and 'package="hregnet_ros"' in source
