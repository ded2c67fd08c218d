"""ROS 2 side of HRegNet LiDAR odometry: the registration node and its tools.

``hregnet_ros`` imports ``hregnet_core``, never the reverse; ROS messages are imported only
where they are used, so the PointCloud2 decoding can be tested without ROS.
"""
