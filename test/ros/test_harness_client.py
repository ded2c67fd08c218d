"""NodeClient.call sends a repeatable request again when no answer comes in time (as when
Fast DDS drops the answer to a first call), and a request that must not be repeated once."""
from __future__ import annotations

import threading
import time

import pytest
from conftest import require_modules

require_modules("ros", "rclpy", "std_srvs")
from test_node import rclpy_context  # noqa: E402

__all__ = ["rclpy_context"]  # a fixture of these tests

LATE_S = 2.0  # the server answers its first request this late


@pytest.fixture()
def slow_first_answer(rclpy_context):
    """A Trigger service ``/slow_first`` whose first answer comes LATE_S late, and the
    requests it has had (their count)."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from std_srvs.srv import Trigger

    requests = []

    def answer(request, response):
        requests.append(request)
        if len(requests) == 1:
            time.sleep(LATE_S)
        response.success, response.message = True, str(len(requests))
        return response

    node = rclpy.create_node("slow_first_server")
    node.create_service(Trigger, "/slow_first", answer)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    closing = threading.Event()

    def spin():
        while not closing.is_set():
            executor.spin_once(timeout_sec=0.05)

    spinner = threading.Thread(target=spin)
    spinner.start()
    yield requests
    closing.set()
    spinner.join()
    node.destroy_node()


def test_a_repeatable_request_is_sent_again_and_its_answer_returned(slow_first_answer):
    from std_srvs.srv import Trigger

    from hregnet_ros.harness.client import NodeClient

    client = NodeClient("/resend")
    try:
        response = client.call(Trigger, "/slow_first", Trigger.Request(), timeout_s=30.0,
                               resend_s=0.5)
        # the late first answer is not taken for the one asked for
        assert response.success and len(slow_first_answer) >= 2
        assert response.message != "1"
    finally:
        client.close()


def test_a_request_sent_once_times_out_naming_the_service(slow_first_answer):
    from std_srvs.srv import Trigger

    from hregnet_ros.harness.client import NodeClient

    client = NodeClient("/once")
    try:
        with pytest.raises(TimeoutError, match="/slow_first's answer"):
            client.call(Trigger, "/slow_first", Trigger.Request(), timeout_s=0.5,
                        resend_s=None)
        assert len(slow_first_answer) == 1
    finally:
        client.close()
