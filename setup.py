"""One ament_python package, ``hregnet_ros``, installing both Python packages."""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = "hregnet_ros"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(include=["hregnet_core", "hregnet_core.*", "hregnet_ros", "hregnet_ros.*"]),
    package_data={"hregnet_core": ["weights/*.safetensors", "weights/*.json"],
                  "hregnet_ros": ["fastdds_large_clouds.xml"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/*.yaml") + glob("config/*.rviz")
         + glob("config/*.json")),
        (f"share/{PACKAGE}/launch", glob("launch/*.launch.py")),
    ],
    install_requires=["setuptools", "numpy"],
    zip_safe=False,
    maintainer="hregnet_ros maintainers",
    maintainer_email="maintainers@hregnet-ros.org",
    description="HRegNet LiDAR odometry: core library and ROS 2 node",
    license="MIT",
    entry_points={
        "console_scripts": [
            "hregnet = hregnet_core.cli:main",
            "registration_node = hregnet_ros.registration_node:main",
        ],
        "hregnet.commands": [
            "kitti2bag = hregnet_ros.kitti2bag",
            "replay = hregnet_ros.replay",
            "bench-node = hregnet_ros.bench_node",
        ],
    },
)
