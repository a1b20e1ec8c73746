"""kecbf_ros: a kinetic-energy control barrier function safety filter for torque-controlled arms.

Califano, Logmans, Roozing, "Limiting Kinetic Energy through Control Barrier Functions:
Analysis and Experimental Validation". The math lives in :mod:`kecbf_ros.energy_filter`
(no rclpy); the nodes only convert messages.
"""

import os

# DDS discovery stays on the loopback interface unless the user says otherwise.
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
# MuJoCo picks its GL backend when first imported: headless EGL unless the user chose one.
os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"
