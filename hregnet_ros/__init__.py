"""ROS 2 side of HRegNet LiDAR odometry: the registration node and its tools.

- ``hregnet_ros.node``: the node (``registration_node``), its parameters, the PointCloud2
  decoding, the messages it publishes, its diagnostics, the DDS profile, the LiDAR mount.
- ``hregnet_ros.bags``: KITTI to ROS 2 bags, replaying a bag through the node and its
  report, the demo.
- ``hregnet_ros.harness``: the other side of a running node (start it, feed it, record it),
  shared by the replay, the node benchmarks and the tests; the node benchmarks.

``hregnet_ros`` imports ``hregnet_core``, never the reverse; ROS messages are imported only
where they are used, so the PointCloud2 decoding can be tested without ROS.
"""
