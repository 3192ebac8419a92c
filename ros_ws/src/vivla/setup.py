"""ament_python package for colcon: the same sources as the top-level packages (symlinked here).

    cd ros_ws && colcon build --symlink-install && source install/setup.bash
    ros2 run vivla sim        # or controller / ingest / policy
Python dependencies (torch, mujoco, ruckig, pin, ...) come from ../../requirements.txt.
"""
from setuptools import find_packages, setup

package_name = "vivla"
setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(include=["vivla_ros", "vivla_ros.*", "sim_bridge", "sim_bridge.*", "models", "models.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="vivla developers",
    maintainer_email="dev@vivla.invalid",
    description="One-shot video-conditioned manipulation nodes",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "sim = sim_bridge.node:main",
            "controller = vivla_ros.nodes.controller_node:main",
            "ingest = vivla_ros.nodes.ingest_node:main",
            "policy = vivla_ros.nodes.policy_node:main",
            "vivla = vivla_ros.cli:main",
        ],
    },
)
