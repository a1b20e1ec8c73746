"""sim_bridge: a MuJoCo Panda that plays the Franka Control Interface (FCI) over ROS 2."""

import os

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
# Headless offscreen rendering (snapshots) unless the user picked another backend.
os.environ.setdefault("MUJOCO_GL", "egl")
