"""Test session setup: DDS on loopback, a ROS domain of this session's own."""

import os
import random

# Before anything imports rclpy: never discover over a network interface, and never hear
# another test session (parallel or repeated runs) on the same machine.
from kecbf_ros.environment import set_defaults  # noqa: E402 - imports nothing else

set_defaults()
os.environ["ROS_DOMAIN_ID"] = os.environ.get("KECBF_TEST_DOMAIN_ID",
                                             str(random.SystemRandom().randint(1, 100)))

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def arm_model():
    from kecbf_ros.core.robot_model import ArmModel

    return ArmModel()


@pytest.fixture
def ros_context():
    """A fresh rclpy context per test, shut down afterwards."""
    import rclpy

    context = rclpy.Context()
    rclpy.init(context=context)
    yield context
    rclpy.try_shutdown(context=context)
