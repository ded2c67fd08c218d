"""registration_node as a managed node, driven as nav2's lifecycle_manager drives it: through
its ``~/change_state`` and ``~/get_state`` services, called over DDS from another process.

With ``autostart: false`` the node waits unconfigured; configure warms the network up (in a
process of its own), activate subscribes to the clouds, deactivate stops taking them and
keeps the odometry, cleanup ends the network process, and configure works again after it; a
configure that fails leaves the node unconfigured, and may be tried again. With autostart
(the default) the node is active at once, its lifecycle services there all the same.
"""
from __future__ import annotations

import shutil
import signal
from pathlib import Path

import numpy as np
import pytest
from conftest import require_modules

require_modules("ros", "rclpy", "lifecycle_msgs")
from lifecycle_msgs.msg import Transition  # noqa: E402
from lifecycle_msgs.srv import ChangeState, GetState  # noqa: E402
from test_node import (  # noqa: E402
    BASE_TO_LIDAR,
    drive_cloud,
    in_process_node,
    rclpy_context,
    true_pose,
    truth_cloud,
    truth_registrar,
    world_points,
)

from hregnet_ros.bags.messages import odometry_pose  # noqa: E402  (needs rclpy)
from hregnet_ros.harness.client import NodeClient, stamp_s, start_node  # noqa: E402

__all__ = ["rclpy_context"]  # a fixture of these tests

TRANSITIONS = {"configure": Transition.TRANSITION_CONFIGURE,
               "activate": Transition.TRANSITION_ACTIVATE,
               "deactivate": Transition.TRANSITION_DEACTIVATE,
               "cleanup": Transition.TRANSITION_CLEANUP}
TRANSITION_TIMEOUT_S = 300.0  # configure loads the weights and warms up, on a busy machine
ODOM_TIMEOUT_S = 120.0
EXIT_TIMEOUT_S = 30.0
# the smallest network the node tests run, on the street of test_node, whose clouds are the
# LiDAR's own (base_frame velodyne: no mount to wait for)
MANAGED_PARAMS = dict(autostart=False, num_points=1024, frame_gap=3, device="cpu",
                      qos="reliable", base_frame="velodyne", min_observability=0.0)


class Lifecycle:
    """The lifecycle services of the node ``name`` (fully qualified), called from ``client``
    as a lifecycle manager calls them."""

    def __init__(self, client: NodeClient, name: str):
        self._client, self._name = client, name
        # a first call of each service, repeated until answered (see NodeClient.call), so
        # that the transitions, which must not be sent twice, are sent once: the state, and
        # a transition of no such label, which the node refuses and changes nothing for
        self.state()
        probe = ChangeState.Request(transition=Transition(label="no_such_transition"))
        assert not self._call(ChangeState, "change_state", probe).success

    def _call(self, service_type, service: str, request, resend_s: float | None = 5.0):
        return self._client.call(service_type, f"{self._name}/{service}", request,
                                 TRANSITION_TIMEOUT_S, resend_s)

    def state(self) -> str:
        """The node's state: unconfigured, inactive, active or finalized."""
        return self._call(GetState, "get_state", GetState.Request()).current_state.label

    def change(self, transition: str) -> bool:
        """Ask for ``transition`` (configure, activate, deactivate, cleanup) -> its success."""
        request = ChangeState.Request(transition=Transition(id=TRANSITIONS[transition]))
        return self._call(ChangeState, "change_state", request, resend_s=None).success


class ManagedNode:
    """registration_node in a subprocess with ``autostart: false`` in ``namespace``, its
    client and its lifecycle."""

    def __init__(self, namespace: str, weights: Path, log_path: Path):
        params = dict(MANAGED_PARAMS, weights=str(weights))
        arguments = [arg for name, value in params.items()
                     for arg in ("-p", f"{name}:={_ros_value(value)}")]
        self.log_path, self.weights_path = log_path, weights
        self._log = log_path.open("w")
        self.proc = start_node([*arguments, "-r", f"__ns:={namespace}"], self._log)
        self.client = NodeClient(namespace)
        self.client.world = world_points()
        self.lifecycle = Lifecycle(self.client, f"{namespace}/registration_node")

    def network_processes(self) -> list[int]:
        """The node's children that are multiprocessing's spawned processes: its network's."""
        children = [int(pid) for task in Path(f"/proc/{self.proc.pid}/task").iterdir()
                    for pid in (task / "children").read_text().split()]
        return [pid for pid in children if b"spawn_main" in _cmdline(pid)]

    def activate(self) -> None:
        assert self.lifecycle.change("activate") and self.lifecycle.state() == "active"
        self.client.wait_for_node()

    def deactivate(self) -> None:
        assert self.lifecycle.change("deactivate") and self.lifecycle.state() == "inactive"
        self.client.wait(lambda: self.client.points_pub.get_subscription_count() == 0, 30.0,
                         "the node to unsubscribe from the clouds")

    def stop(self, signum: int) -> int:
        """``signum`` (SIGINT as a launch ends the node, SIGTERM as a service manager does)
        -> its exit status."""
        self.proc.send_signal(signum)
        return self.proc.wait(EXIT_TIMEOUT_S)

    def close(self) -> None:
        self.client.close()
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self._log.close()


def _ros_value(value) -> str:
    """``value`` as ``-p NAME:=VALUE`` writes it."""
    return str(value).lower() if isinstance(value, bool) else str(value)


def _cmdline(pid: int) -> bytes:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes()
    except FileNotFoundError:  # ended meanwhile
        return b""


@pytest.fixture()
def managed(rclpy_context, tmp_path):
    """A managed node whose weights file is not there yet (``weights_path``)."""
    weights = tmp_path / "mounted_later" / "weights.pth"
    node = ManagedNode("/managed", weights, tmp_path / "node.log")
    yield node
    node.close()


def _publish_unanswered(node: ManagedNode, scans) -> None:
    for k in scans:
        node.client.publish(drive_cloud(node.client, k), wait_for_odom_s=None)


def _publish(node: ManagedNode, scans) -> None:
    for k in scans:
        node.client.publish(drive_cloud(node.client, k), wait_for_odom_s=ODOM_TIMEOUT_S)


def test_a_lifecycle_manager_configures_activates_deactivates_and_cleans_up_the_node(
        managed, fixture_checkpoint):
    client, lifecycle = managed.client, managed.lifecycle
    assert lifecycle.state() == "unconfigured" and not managed.network_processes()
    # a configure that fails leaves the node unconfigured, with the reason logged once; it
    # may be tried again once the cause is gone
    assert not lifecycle.change("configure")
    assert lifecycle.state() == "unconfigured" and not managed.network_processes()
    errors = [line for line in managed.log_path.read_text().splitlines()
              if "configure failed" in line]
    assert len(errors) == 1 and str(managed.weights_path) in errors[0]
    managed.weights_path.parent.mkdir()
    shutil.copy(fixture_checkpoint, managed.weights_path)
    assert lifecycle.change("configure") and lifecycle.state() == "inactive"
    assert len(managed.network_processes()) == 1  # warm, but not taking clouds
    _publish_unanswered(managed, [0, 1])
    managed.activate()
    _publish(managed, [2, 3, 4])
    managed.deactivate()
    _publish_unanswered(managed, [5, 6])
    managed.activate()
    _publish(managed, [7, 8])
    # no scan while inactive; after it the same odometry goes on (scan 2 at initial_pose)
    assert [stamp_s(m) for m in client.odom] == [
        stamp_s(drive_cloud(client, k)) for k in (2, 3, 4, 7, 8)]
    np.testing.assert_allclose(odometry_pose(client.odom[0]), np.eye(4), atol=1e-6)
    for k, odom in zip((7, 8), client.odom[3:]):  # the drive's true motion since scan 2
        truth = np.linalg.inv(true_pose(2)) @ true_pose(k)
        np.testing.assert_allclose(odometry_pose(odom)[:3, 3], truth[:3, 3], atol=0.5,
                                   err_msg=f"scan {k}")
    values = client.status_values()
    assert (values["processed"], values["resets"]) == ("5", "0")

    managed.deactivate()
    assert lifecycle.change("cleanup") and lifecycle.state() == "unconfigured"
    assert not managed.network_processes()  # the network process has exited
    assert lifecycle.change("configure") and lifecycle.state() == "inactive"
    managed.activate()
    _publish(managed, [9])  # a new odometry: at initial_pose again
    np.testing.assert_allclose(odometry_pose(client.odom[-1]), np.eye(4), atol=1e-6)
    assert len(managed.network_processes()) == 1
    managed.deactivate()
    # from inactive (test_node_stop: SIGINT from active, under load)
    assert managed.stop(signal.SIGTERM) == 0


def test_with_autostart_the_node_is_active_at_once_with_its_lifecycle_services(
        rclpy_context):  # noqa: F811
    with in_process_node("autostarted", truth_registrar(),
                         base_to_lidar=BASE_TO_LIDAR) as (node, client):
        lifecycle = Lifecycle(client, "/autostarted/registration_node")
        assert lifecycle.state() == "active"
        client.publish(truth_cloud(0))
        assert lifecycle.change("deactivate") and lifecycle.state() == "inactive"
        assert node.subscription is None
