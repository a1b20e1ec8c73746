"""Environment defaults of the executables. Set by the entry points (the node executables,
``kecbf``, the tests), never at import: importing the filter math changes nothing."""

import os

DEFAULTS = {
    # DDS discovery stays on the loopback interface unless the user says otherwise.
    "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
    # MuJoCo picks its GL backend when first imported: headless EGL unless the user chose one.
    "MUJOCO_GL": "egl",
}


# Fast DDS reads its XML profile from one of these (2.x: the first; 3.x: the second).
PROFILE_VARIABLES = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")


def set_defaults(environ=os.environ) -> None:
    """Fill in each default the caller's environment does not already set; and, unless the
    user gave Fast DDS a profile, the package's (config/fastdds.xml: faster discovery)."""
    for name, value in DEFAULTS.items():
        environ.setdefault(name, value)
    if not any(environ.get(name) for name in PROFILE_VARIABLES):
        from kecbf_ros.paths import config_dir

        profile = config_dir() / "fastdds.xml"
        if profile.is_file():
            environ[PROFILE_VARIABLES[0]] = str(profile)
