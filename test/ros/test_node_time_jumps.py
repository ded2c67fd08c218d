"""Time going back, over DDS: a bag that loops (in stamps and in use_sim_time's /clock)
restarts the odometry and the node keeps publishing; out-of-order clouds that keep coming
restart it too."""
from __future__ import annotations

import time

import numpy as np
from test_node import (  # noqa: F401  (rclpy_context is a fixture)
    BASE_TO_LIDAR,
    DT_S,
    START_S,
    in_process_node,
    rclpy_context,
    true_pose,
    truth_cloud,
    truth_registrar,
)

from hregnet_ros.bags.messages import odometry_pose
from hregnet_ros.harness.client import to_time

LOOP_SCANS = 20  # 2 s at 10 Hz, less than loop_reset_s (3 s by default)


def _clock_publisher(client):
    from rosgraph_msgs.msg import Clock

    publisher = client.node.create_publisher(Clock, "/clock", 10)
    return lambda t_s: publisher.publish(Clock(clock=to_time(t_s)))


def test_a_bag_looping_every_2_s_keeps_the_node_publishing(rclpy_context):  # noqa: F811
    with in_process_node("looping", truth_registrar(), base_to_lidar=BASE_TO_LIDAR,
                         frame_gap=2, use_sim_time=True) as (node, client):
        clock = _clock_publisher(client)
        for _ in range(3):
            for k in range(LOOP_SCANS):  # as ros2 bag play --loop: /clock, then the cloud
                t_s = START_S + k * DT_S
                clock(t_s)
                client.publish(truth_cloud(k, t_s=t_s))  # waits for its odometry
            poses = [odometry_pose(m) for m in client.odom[-LOOP_SCANS:]]
            for k, pose in enumerate(poses):  # each loop starts again at the initial pose
                np.testing.assert_allclose(pose, np.linalg.inv(true_pose(0)) @ true_pose(k),
                                           atol=1e-6)
        assert len(client.odom) == 3 * LOOP_SCANS
        assert node.status.counts["resets"] == 2  # one a loop, by the stamps or the clock


def test_the_clock_going_back_before_the_last_scan_resets_the_state(rclpy_context):  # noqa: F811
    with in_process_node("clock_back", truth_registrar(), base_to_lidar=BASE_TO_LIDAR,
                         frame_gap=2, use_sim_time=True) as (node, client):
        clock = _clock_publisher(client)
        for k in range(5):
            clock(START_S + k * DT_S)
            client.publish(truth_cloud(k))
        clock(START_S + 4.5 * DT_S)  # forward: nothing happens
        time.sleep(0.5)
        assert node.status.counts["resets"] == 0
        clock(START_S - 10.0)
        client.wait(lambda: node.status.counts["resets"] == 1, 10.0, "a reset by the clock")
        assert node.odometry.last_stamp_s is None


def test_out_of_order_clouds_that_keep_coming_for_loop_reset_s_restart(rclpy_context):  # noqa: F811
    with in_process_node("stuck", truth_registrar(), base_to_lidar=BASE_TO_LIDAR,
                         frame_gap=2, loop_reset_s=0.5) as (node, client):
        for k in range(3):
            client.publish(truth_cloud(k))
        last_s = START_S + 2 * DT_S
        for i in range(100):  # each a little before the last scan's: dropped, until 0.5 s
            late_s = last_s - 0.5 * DT_S + i * 1e-4
            client.publish(truth_cloud(3, t_s=late_s), wait_for_odom_s=None)
            if node.status.counts["resets"]:
                break
            time.sleep(DT_S)
        assert node.status.counts["resets"] == 1 and node.status.counts["out_of_order"] >= 4
        client.wait(lambda: len(client.odom) == 4, 10.0, "the odometry of the restart")
        np.testing.assert_allclose(odometry_pose(client.odom[-1]), np.eye(4), atol=1e-6)
