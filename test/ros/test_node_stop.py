"""A clean stop: SIGINT under load ends the node with status 0 (a round of
``tools/stop_soak.py``, whose 100 rounds of SIGINT and SIGTERM are the maintainers' check;
SIGTERM from inactive: test_node_lifecycle.py), and a constructor
that fails leaves none of the threads it started behind."""
from __future__ import annotations

import subprocess
import sys
import threading
from pathlib import Path

import pytest
from test_node import in_process_node, rclpy_context, truth_registrar  # noqa: F401  (rclpy)
from test_node_online import HeldNetworkRegistrar

from hregnet_ros.node.registration_node import RegistrationNode

TOOL = Path(__file__).resolve().parents[2] / "tools" / "stop_soak.py"


def test_sigint_under_load_exits_with_status_0(fixture_checkpoint, ros_env):
    result = subprocess.run([sys.executable, str(TOOL), "--stops", "1", "--weights",
                             str(fixture_checkpoint), "--num-points", "1024"], env=ros_env,
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stdout + result.stderr
    out = result.stdout
    assert out.count("(SIGINT): ok") == 1  # SIGTERM: test_node_lifecycle, out


def _node_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name in ("registration", "front-end")]


@pytest.mark.parametrize("registrar", [truth_registrar, HeldNetworkRegistrar],
                         ids=["lockstep", "online"])
def test_a_constructor_that_fails_after_its_threads_started_stops_them(
        rclpy_context, registrar, monkeypatch):  # noqa: F811
    set_up = RegistrationNode._set_up

    def failing(self, *args):
        set_up(self, *args)  # every thread started, every topic made
        raise RuntimeError("a failure at the end of the constructor")

    monkeypatch.setattr(RegistrationNode, "_set_up", failing)
    stand_in = registrar()
    if isinstance(stand_in, HeldNetworkRegistrar):
        stand_in.gate.set()
    with pytest.raises(RuntimeError, match="end of the constructor"):
        with in_process_node("failing", stand_in):
            pass
    assert not _node_threads()


def test_worker_threads_are_not_daemons(rclpy_context):  # noqa: F811
    held = HeldNetworkRegistrar()
    held.gate.set()
    with in_process_node("threads", held) as (node, client):
        threads = _node_threads()
        assert {t.name for t in threads} == {"registration", "front-end"}
        assert not any(t.daemon for t in threads)
    assert not _node_threads()
