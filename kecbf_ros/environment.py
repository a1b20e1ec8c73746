"""Environment defaults of the executables. Set by the entry points (the node executables,
``kecbf``, the tests), never at import: importing the filter math changes nothing."""

import os
from contextlib import contextmanager

DEFAULTS = {
    # DDS discovery stays on the loopback interface unless the user says otherwise.
    "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
    # MuJoCo picks its GL backend when first imported: headless EGL unless the user chose one.
    "MUJOCO_GL": "egl",
}


# Fast DDS reads its XML profile from one of these (2.x: the first; 3.x: the second).
PROFILE_VARIABLES = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")
# config/: on LOCALHOST, UDP on 127.0.0.1 and no shared memory (a dead peer's shared-memory
# port stalls every publisher for about 1 s); otherwise Fast DDS's transports.
LOOPBACK_PROFILE = "fastdds_loopback.xml"
NETWORK_PROFILE = "fastdds.xml"


def set_defaults(environ=os.environ) -> None:
    """Fill in each default the caller's environment does not already set; and, unless the
    user gave Fast DDS a profile, the package's for the discovery range (config/)."""
    for name, value in DEFAULTS.items():
        environ.setdefault(name, value)
    if not any(environ.get(name) for name in PROFILE_VARIABLES):
        from kecbf_ros.paths import config_dir

        name = LOOPBACK_PROFILE if _discovery_on_localhost(environ) else NETWORK_PROFILE
        profile = config_dir() / name
        if profile.is_file():
            environ[PROFILE_VARIABLES[0]] = str(profile)


def _discovery_on_localhost(environ) -> bool:
    # rcl honours the deprecated ROS_LOCALHOST_ONLY=1 over the range when it is set.
    return (environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE") == "LOCALHOST"
            or environ.get("ROS_LOCALHOST_ONLY") == "1")


def uses_loopback_profile(environ=os.environ) -> bool:
    """Whether this process's DDS is the package's loopback profile (UDP on 127.0.0.1, no
    shared memory): discovery on LOCALHOST, no static peers and the profile file ours."""
    profile = environ.get(PROFILE_VARIABLES[0]) or environ.get(PROFILE_VARIABLES[1]) or ""
    return (_discovery_on_localhost(environ) and not environ.get("ROS_STATIC_PEERS")
            and os.path.basename(profile) == LOOPBACK_PROFILE)


@contextmanager
def rcl_init_environment(environ=os.environ):
    """The environment rcl reads while ``rclpy.init`` runs (it reads the discovery range then,
    once). On LOCALHOST rmw_fastrtps adds a shared-memory transport to any profile's; with
    the package's loopback profile, which confines discovery and data to 127.0.0.1 itself,
    rcl reads SYSTEM_DEFAULT so that the profile's transports stay as written. Restored
    after: child processes and the user see the environment they set."""
    if not uses_loopback_profile(environ):
        yield
        return
    saved = {name: environ.get(name) for name in ("ROS_AUTOMATIC_DISCOVERY_RANGE",
                                                  "ROS_LOCALHOST_ONLY")}
    environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SYSTEM_DEFAULT"
    environ.pop("ROS_LOCALHOST_ONLY", None)
    try:
        yield
    finally:
        for name, value in saved.items():
            if value is None:
                environ.pop(name, None)
            else:
                environ[name] = value
