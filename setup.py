"""ament_python package kecbf_ros (also installable with pip for the venv workflow)."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = "kecbf_ros"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(include=[PACKAGE, f"{PACKAGE}.*", "sim_bridge"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/*.yaml") + glob("config/*.xml")
         + glob("config/*.json")),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="kecbf_ros developers",
    maintainer_email="kecbf@example.org",
    description="Kinetic-energy CBF safety filter for torque-controlled arms",
    license="BSD-3-Clause",
    entry_points={
        "console_scripts": [
            "safety_filter = kecbf_ros.ros.filter_node:main",
            "impedance_controller = kecbf_ros.ros.controller_node:main",
            "franka_sim = sim_bridge.sim_node:main",
            "kecbf = kecbf_ros.cli:main",
        ],
    },
)
