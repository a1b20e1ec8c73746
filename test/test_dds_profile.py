"""The DDS profile every kecbf process takes: on LOCALHOST, UDP on 127.0.0.1 and no shared
memory (a dead peer's shared-memory port stalls a publisher: test_peer_crash); the user's
own profile and any other discovery range left as the user set them."""

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from kecbf_ros.environment import (
    LOOPBACK_PROFILE,
    NETWORK_PROFILE,
    rcl_init_environment,
    set_defaults,
    uses_loopback_profile,
)


@pytest.mark.parametrize("given, profile", [
    ({}, LOOPBACK_PROFILE),
    ({"ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}, LOOPBACK_PROFILE),
    ({"ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET"}, NETWORK_PROFILE),
    ({"ROS_AUTOMATIC_DISCOVERY_RANGE": "SYSTEM_DEFAULT", "ROS_LOCALHOST_ONLY": "1"},
     LOOPBACK_PROFILE),
])
def test_the_package_profile_follows_the_discovery_range(given, profile):
    environ = dict(given)
    set_defaults(environ)
    assert Path(environ["FASTRTPS_DEFAULT_PROFILES_FILE"]).name == profile
    assert Path(environ["FASTRTPS_DEFAULT_PROFILES_FILE"]).is_file()


def test_a_users_profile_is_kept():
    for name in ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE"):
        environ = {name: "/home/me/my_profile.xml"}
        set_defaults(environ)
        assert environ[name] == "/home/me/my_profile.xml"
        assert not uses_loopback_profile(environ)


def test_rcl_reads_system_default_only_during_init_and_only_with_the_loopback_profile():
    environ = {}
    set_defaults(environ)
    before = dict(environ)
    with rcl_init_environment(environ):
        # the profile confines discovery to loopback; rmw_fastrtps would add shared memory
        # to it on LOCALHOST
        assert environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "SYSTEM_DEFAULT"
    assert environ == before
    deprecated = dict(before, ROS_LOCALHOST_ONLY="1")
    with rcl_init_environment(deprecated):
        assert "ROS_LOCALHOST_ONLY" not in deprecated
    assert deprecated["ROS_LOCALHOST_ONLY"] == "1"
    for kept in ({"FASTRTPS_DEFAULT_PROFILES_FILE": "/home/me/my_profile.xml"},
                 {"ROS_STATIC_PEERS": "192.168.1.7"},
                 {"ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET"}):
        environ = dict(kept)
        set_defaults(environ)
        given = dict(environ)
        with rcl_init_environment(environ):
            assert environ == given


def _udp_sockets(pid: int) -> list[str]:
    """The local addresses (hex, as /proc/net/udp has them) of ``pid``'s UDP sockets."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    addresses = []
    for line in Path(f"/proc/{pid}/net/udp").read_text().splitlines()[1:]:
        fields = line.split()
        if fields[9] in inodes:
            addresses.append(fields[1])
    return addresses


def test_a_node_process_uses_no_shared_memory_and_only_loopback_udp():
    """A real safety_filter process: no Fast DDS shared-memory segment mapped, every UDP
    socket bound to 127.0.0.1, and it still talks to a process on the default transports."""
    env = dict(os.environ)
    node = subprocess.Popen([sys.executable, "-m", "kecbf_ros.ros.filter_node"], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    user_env = dict(env, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    user_env.pop("FASTRTPS_DEFAULT_PROFILES_FILE", None)
    try:
        deadline = time.monotonic() + 60
        while len(_udp_sockets(node.pid)) < 3:  # its participant is up
            assert node.poll() is None and time.monotonic() < deadline
            time.sleep(0.2)
        shared = [line for line in Path(f"/proc/{node.pid}/maps").read_text().splitlines()
                  if "/dev/shm/fastrtps" in line or "/dev/shm/fastdds" in line]
        assert not shared, shared
        addresses = _udp_sockets(node.pid)
        assert addresses and all(a.startswith("0100007F:") for a in addresses), addresses
        # a user's process (shared memory + UDP) finds the node and reads its parameter
        probe = ("import rclpy, sys\n"
                 "from rclpy.parameter_client import AsyncParameterClient\n"
                 "rclpy.init(); n = rclpy.create_node('user_tool')\n"
                 "c = AsyncParameterClient(n, 'kecbf_filter')\n"
                 "assert c.wait_for_services(timeout_sec=30)\n"
                 "f = c.get_parameters(['k_max']); rclpy.spin_until_future_complete(n, f)\n"
                 "print(f.result().values[0].double_value)\n")
        out = subprocess.run([sys.executable, "-c", probe], env=user_env,
                             capture_output=True, text=True, timeout=90)
        assert out.returncode == 0, out.stderr
        assert float(out.stdout.split()[-1]) > 0
    finally:
        node.terminate()
        node.wait(timeout=20)
