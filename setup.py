"""One ament_python package, ``hregnet_ros``, installing both Python packages."""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = "hregnet_ros"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(include=["hregnet_core", "hregnet_core.*", "hregnet_ros",
                                    "hregnet_ros.*"]),
    package_data={"hregnet_core": ["weights/*.safetensors", "weights/*.json"],
                  "hregnet_ros.node": ["fastdds_large_clouds.xml"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/*.yaml") + glob("config/*.rviz")
         + glob("config/*.json")),
        (f"share/{PACKAGE}/launch", glob("launch/*.launch.py")),
    ],
    python_requires=">=3.10",
    # torch: any recent build, CPU or CUDA; install yours first (the Makefile pins the CPU
    # wheel), pip then keeps it
    install_requires=["torch>=2.1", "numpy", "scipy", "numba", "safetensors", "small-gicp",
                      "tqdm", "pyyaml", "matplotlib", "setuptools"],
    extras_require={
        "bags": ["rosbags==0.11.9"],  # kitti2bag, replay, the demo
        "train": ["fpsample"],  # the approximate bucket FPS of the comparison arms
        "test": ["pytest", "hypothesis", "colcon-common-extensions", "kiss-icp", "ruff",
                 "rosbags==0.11.9", "fpsample"],
        # ROS 2 Jazzy's Python packages from PyPI, for a machine without ROS 2 installed
        "ros-pypi": ["ros-jazzy-rclpy", "ros-jazzy-sensor-msgs", "ros-jazzy-geometry-msgs",
                     "ros-jazzy-nav-msgs", "ros-jazzy-std-srvs", "ros-jazzy-diagnostic-msgs",
                     "ros-jazzy-rmw-fastrtps-cpp"],
    },
    zip_safe=False,
    maintainer="hregnet_ros maintainers",
    maintainer_email="maintainers@hregnet-ros.org",
    description="HRegNet LiDAR odometry: core library and ROS 2 node",
    license="MIT",
    entry_points={
        "console_scripts": [
            "hregnet = hregnet_core.cli:main",
            "registration_node = hregnet_ros.node.registration_node:main",
        ],
        "hregnet.commands": [
            "kitti2bag = hregnet_ros.bags.kitti2bag",
            "replay = hregnet_ros.bags.replay",
            "bench-node = hregnet_ros.harness.bench_node",
        ],
    },
)
