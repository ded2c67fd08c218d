"""``registration_node`` as a subprocess, started one way for the replay, the node
benchmarks and the tests: from an argument list (no shell), found beside this Python, in
the ament index or on PATH, with DDS discovery on loopback unless the user chose otherwise
and the large-cloud transport profile."""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

from hregnet_core.errors import HRegNetError
from hregnet_ros.node.dds import use_large_cloud_transport

DISCOVERY_RANGE = "ROS_AUTOMATIC_DISCOVERY_RANGE"
NODE_EXECUTABLE = "registration_node"


def ros_environment() -> dict[str, str]:
    """The environment of this process with DDS discovery on loopback unless the user set it."""
    env = dict(os.environ)
    env.setdefault(DISCOVERY_RANGE, "LOCALHOST")
    use_large_cloud_transport(env)
    env["PYTHONUNBUFFERED"] = "1"
    return env


def find_node_executable() -> str:
    """``registration_node`` beside this Python (venv), in the ament index (colcon), on PATH."""
    candidates = [Path(sys.executable).parent / NODE_EXECUTABLE]
    try:
        from ament_index_python.packages import get_package_prefix

        candidates.append(Path(get_package_prefix("hregnet_ros")) / "lib" / "hregnet_ros"
                          / NODE_EXECUTABLE)
    except (ImportError, LookupError, OSError):  # no ament index, or the package not in it
        pass
    found = next((str(c) for c in candidates if c.is_file()), None) or shutil.which(NODE_EXECUTABLE)
    if not found:
        raise HRegNetError("registration_node not found beside this Python, in the ament index "
                           "or on PATH; install the package (pip install -e . or colcon build)")
    return found


class NodeProcess:
    """``registration_node`` running as a subprocess, its output in ``log_path``."""

    def __init__(self, arguments: list[str], log_path: Path):
        executable = find_node_executable()
        self.log_path = log_path
        self._log = open(log_path, "wb")
        self.process = subprocess.Popen([executable, *arguments], env=ros_environment(),
                                        stdout=self._log, stderr=subprocess.STDOUT,
                                        preexec_fn=_end_with_parent)

    def alive(self) -> bool:
        """Whether the node is still running."""
        return self.process.poll() is None

    def exit_message(self) -> str:
        """One line: the exit code and the node's last log line."""
        self._log.flush()
        lines = [ln for ln in self.log_path.read_text(errors="replace").splitlines() if ln.strip()]
        last = lines[-1].strip() if lines else "no output"
        return f"registration_node exited with code {self.process.returncode}: {last}"

    def stop(self) -> None:
        """SIGINT (a clean ROS shutdown), then SIGTERM and SIGKILL if it does not exit."""
        for sig, wait_s in ((signal.SIGINT, 10), (signal.SIGTERM, 5), (signal.SIGKILL, 5)):
            if not self.alive():
                break
            self.process.send_signal(sig)
            try:
                self.process.wait(wait_s)
            except subprocess.TimeoutExpired:
                continue
        self._log.close()


def _end_with_parent() -> None:
    """In the child before exec: SIGTERM when replay dies, even by SIGKILL (Linux only)."""
    if sys.platform.startswith("linux"):
        import ctypes

        ctypes.CDLL(None).prctl(1, signal.SIGTERM)  # 1 = PR_SET_PDEATHSIG
