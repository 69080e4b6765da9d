"""colcon (ament_python) build of the node suite in a regular ROS 2 Jazzy workspace.

Put this repository (or a link to it) in ``<ws>/src`` and run ``colcon build`` there: ``msgs_schemas`` builds
``inf3dp_msgs`` (ament_cmake) and this file installs the ``nodes`` package plus the ROS-free library
``inf3dp_ros`` (the repository root must be importable: ``pip install -e <repo>`` or this build).
Executables (``ros2 run inf3dp_nodes planner`` ...): planner, trajectory, mock_hardware, recorder.
Outside colcon, use the repository's pyproject.toml (``pip install -e .``) instead.
"""

import os

from setuptools import setup

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)

setup(
    name="inf3dp_nodes",
    version="0.1.0",
    package_dir={"nodes": HERE, "inf3dp_ros": os.path.join(ROOT, "inf3dp_ros")},
    packages=["nodes", "inf3dp_ros"] + [f"inf3dp_ros.{p}" for p in
                                        ("fields", "geometry", "toolpath", "motion", "robot", "ros_io")],
    data_files=[
        ("share/ament_index/resource_index/packages", [os.path.join(HERE, "resource", "inf3dp_nodes")]),
        ("share/inf3dp_nodes", [os.path.join(HERE, "package.xml")]),
    ],
    install_requires=["setuptools"],
    zip_safe=False,
    entry_points={
        "console_scripts": [
            "planner = nodes.planner:main",
            "trajectory = nodes.trajectory:main",
            "mock_hardware = nodes.mock_hardware:main",
            "recorder = nodes.recorder:main",
        ],
    },
)
