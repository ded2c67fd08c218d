"""Large best-effort clouds cross between processes with the shipped Fast DDS profile."""
import subprocess
import sys
import textwrap

from hregnet_ros.node.dds import PROFILE, use_large_cloud_transport

PUBLISHER = textwrap.dedent("""
    import time, rclpy
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import PointCloud2
    rclpy.init()
    node = rclpy.create_node("big_cloud_publisher")
    pub = node.create_publisher(PointCloud2, "big_cloud", qos_profile_sensor_data)
    msg = PointCloud2(height=1, width=120000, point_step=16, row_step=1920000)
    msg.data = bytes(1920000)
    deadline = time.time() + 20
    while pub.get_subscription_count() == 0 and time.time() < deadline:
        time.sleep(0.05)
    time.sleep(0.5)
    for _ in range(10):
        pub.publish(msg)
        time.sleep(0.2)
    rclpy.shutdown()
""")


def test_profile_is_used_unless_the_user_chose_one():
    env = {"RMW_IMPLEMENTATION": "rmw_fastrtps_cpp"}
    assert use_large_cloud_transport(env) and env["FASTRTPS_DEFAULT_PROFILES_FILE"] == str(PROFILE)
    mine = {"FASTRTPS_DEFAULT_PROFILES_FILE": "/etc/my_profile.xml"}
    assert not use_large_cloud_transport(mine) \
        and mine["FASTRTPS_DEFAULT_PROFILES_FILE"] == "/etc/my_profile.xml"
    assert not use_large_cloud_transport({"RMW_IMPLEMENTATION": "rmw_cyclonedds_cpp"})
    assert PROFILE.is_file()


def test_best_effort_kitti_sized_clouds_arrive_between_processes(ros_env):
    import rclpy
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import PointCloud2

    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node("big_cloud_listener", context=context)
    got = []
    node.create_subscription(PointCloud2, "big_cloud", lambda m: got.append(len(m.data)),
                             qos_profile_sensor_data)
    publisher = subprocess.Popen([sys.executable, "-c", PUBLISHER], env=ros_env)
    try:
        executor = rclpy.executors.SingleThreadedExecutor(context=context)
        executor.add_node(node)
        while publisher.poll() is None:
            executor.spin_once(timeout_sec=0.1)
        for _ in range(10):
            executor.spin_once(timeout_sec=0.1)
    finally:
        publisher.wait(timeout=30)
        node.destroy_node()
        rclpy.shutdown(context=context)
    assert publisher.returncode == 0
    assert len(got) >= 8 and set(got) == {1920000}
