"""ROS 2 bags: KITTI to bags, replay through the running node and its report, the demo."""
