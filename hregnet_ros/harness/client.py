"""The other side of registration_node, for its benchmarks and tests: start it, publish
clouds to it, record its odom, transform and diagnostics."""
from __future__ import annotations

import os
import subprocess
import threading
import time

import rclpy
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import TransformStamped
from nav_msgs.msg import Odometry
from rclpy.executors import SingleThreadedExecutor
from sensor_msgs.msg import PointCloud2

from hregnet_core.runtime import rss_mb
from hregnet_ros.harness.process import find_node_executable, ros_environment
from hregnet_ros.node.status import status_name


def to_time(t_s: float) -> Time:
    """builtin_interfaces/Time of ``t_s`` seconds."""
    sec = int(t_s // 1)
    return Time(sec=sec, nanosec=min(int(round((t_s - sec) * 1e9)), 999_999_999))


def stamp_s(msg) -> float:
    """A message's header stamp in seconds."""
    return msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9


def start_node(ros_args: list[str], log, env: dict[str, str] | None = None) -> subprocess.Popen:
    """The installed registration_node with ``--ros-args *ros_args``, output to ``log``
    (``env``: an environment to start from instead of this process's)."""
    env = dict(ros_environment() if env is None else env, PYTHONUNBUFFERED="1",
               ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    return subprocess.Popen([find_node_executable(), "--ros-args", *ros_args], env=env,
                            stdout=log, stderr=subprocess.STDOUT, text=True)


def process_usage(pid: int) -> dict[str, float]:
    """Resident memory (MB), threads and open file descriptors of a Linux process."""
    return {"rss_mb": rss_mb(pid), "threads": len(os.listdir(f"/proc/{pid}/task")),
            "fds": len(os.listdir(f"/proc/{pid}/fd"))}


class NodeClient:
    """An rclpy node, spun on its own thread, talking to registration_node in ``namespace``.

    Call ``rclpy.init()`` first. ``odom``, ``transforms`` and ``diagnostics`` (the node's own
    reports only) are the messages received so far, oldest first.
    """

    def __init__(self, namespace: str = "", node_name: str = "registration_node"):
        self.status_name = status_name(f"{namespace}/{node_name}")
        self.node = rclpy.create_node("node_client" + namespace.replace("/", "_"))
        self.odom: list[Odometry] = []
        self.transforms: list[TransformStamped] = []
        self.diagnostics: list[DiagnosticArray] = []
        self.points_pub = self.node.create_publisher(PointCloud2, f"{namespace}/points", 50)
        self.node.create_subscription(Odometry, f"{namespace}/odom", self.odom.append, 100)
        self.node.create_subscription(TransformStamped, f"{namespace}/transform",
                                      self.transforms.append, 100)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diagnostics, 10)
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.node)
        self._services = {}
        self._closing = threading.Event()
        self._spinner = threading.Thread(target=self._spin, daemon=True)
        self._spinner.start()

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        if msg.status and msg.status[0].name == self.status_name:
            self.diagnostics.append(msg)

    def _spin(self) -> None:
        while not self._closing.is_set():
            self.executor.spin_once(timeout_sec=0.05)

    @staticmethod
    def wait(predicate, timeout_s: float, what: str) -> None:
        """Poll ``predicate`` until true; TimeoutError naming ``what`` after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while not predicate():
            if time.monotonic() > deadline:
                raise TimeoutError(f"timed out after {timeout_s} s waiting for {what}")
            time.sleep(0.005)

    def call(self, service_type, name: str, request, timeout_s: float = 30.0,
             resend_s: float | None = 5.0):
        """Call the service ``name`` of ``service_type`` with ``request`` -> its response.

        Fast DDS drops a service's answer when the server has not yet matched the caller's
        reader, which can happen to a first call soon after discovery on a loaded machine;
        so the request is sent again each ``resend_s`` seconds until one is answered (None:
        once, for a request that must not be repeated). TimeoutError after ``timeout_s``.
        One client per service name is kept for later calls.
        """
        service = self._services.get(name)
        if service is None:
            service = self._services[name] = self.node.create_client(service_type, name)
        if not service.wait_for_service(timeout_sec=timeout_s):
            raise TimeoutError(f"timed out after {timeout_s} s waiting for {name}")
        deadline = time.monotonic() + timeout_s
        while True:
            future = service.call_async(request)
            wait_s = min(resend_s or timeout_s, max(deadline - time.monotonic(), 0.0))
            try:
                self.wait(future.done, wait_s, f"{name}'s answer")
                return future.result()
            except TimeoutError:
                service.remove_pending_request(future)
                if resend_s is None or time.monotonic() >= deadline:
                    raise TimeoutError(f"timed out after {timeout_s} s waiting for "
                                       f"{name}'s answer") from None

    def wait_for_node(self, timeout_s: float = 60.0) -> None:
        """Wait until registration_node subscribes to the clouds."""
        self.wait(lambda: self.points_pub.get_subscription_count() > 0, timeout_s,
                  "registration_node to subscribe")

    def publish(self, cloud: PointCloud2, wait_for_odom_s: float | None = 30.0) -> None:
        """Publish a cloud; unless ``wait_for_odom_s`` is None, wait for its odometry."""
        self.points_pub.publish(cloud)
        if wait_for_odom_s:
            self.wait(lambda: self.odom and stamp_s(self.odom[-1]) == stamp_s(cloud),
                      wait_for_odom_s, f"odometry of the cloud stamped {stamp_s(cloud):.3f}")

    def status_values(self, timeout_s: float = 5.0) -> dict[str, str]:
        """The key/values of the node's next diagnostics report."""
        seen = len(self.diagnostics)
        self.wait(lambda: len(self.diagnostics) > seen, timeout_s, "a diagnostics report")
        return {kv.key: kv.value for kv in self.diagnostics[-1].status[0].values}

    def close(self) -> None:
        """Stop the spinning thread and destroy the client's node."""
        self._closing.set()
        self._spinner.join()
        self.executor.shutdown()
        self.node.destroy_node()
