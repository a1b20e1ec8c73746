"""Environment defaults of the executables. Set by the entry points (the node executables,
``kecbf``, the tests), never at import: importing the filter math changes nothing."""

import os

DEFAULTS = {
    # DDS discovery stays on the loopback interface unless the user says otherwise.
    "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
    # MuJoCo picks its GL backend when first imported: headless EGL unless the user chose one.
    "MUJOCO_GL": "egl",
}


def set_defaults(environ=os.environ) -> None:
    """Fill in each default the caller's environment does not already set."""
    for name, value in DEFAULTS.items():
        environ.setdefault(name, value)
