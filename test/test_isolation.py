"""The suite's isolation: a failed test's rclpy node does not outlive it, and each test
module runs on its own ROS domain (conftest.py)."""

import builtins
import os
import time
from pathlib import Path

import pytest

from test.conftest import domain_of, module_domain

INNER = '''
import builtins
import os
import subprocess
from std_msgs.msg import String

def test_fails_while_its_child_process_runs():
    builtins._kecbf_inner_child = subprocess.Popen(["sleep", "60"])
    assert False, "deliberately failing, its child still running"

def test_fails_while_holding_a_publishing_node(ros_context):
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    node = rclpy.create_node("kecbf_leaky_node", context=ros_context)
    node.create_publisher(String, "kecbf_leak", 10)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(node)
    builtins._kecbf_inner = (node, executor, int(os.environ["ROS_DOMAIN_ID"]))
    assert False, "deliberately failing, its node still referenced by this frame"
'''


def _node_names(domain: int, wait_s: float, wanted: str) -> set[str]:
    """The node names a fresh participant on ``domain`` discovers within ``wait_s``."""
    import rclpy

    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain)
    probe = rclpy.create_node("kecbf_isolation_probe", context=context)
    try:
        deadline, names = time.monotonic() + wait_s, set()
        while time.monotonic() < deadline and wanted not in names:
            names = set(probe.get_node_names())
            time.sleep(0.1)
        return names
    finally:
        probe.destroy_node()
        rclpy.try_shutdown(context=context)


def test_a_failed_tests_node_and_process_are_gone_afterwards(pytester):
    pytester.makeconftest((Path(__file__).parent / "conftest.py").read_text())
    pytester.makepyfile(test_inner=INNER)
    domain_before = os.environ["ROS_DOMAIN_ID"]
    try:
        result = pytester.runpytest_inprocess("-p", "no:cacheprovider", "-q")
    finally:
        os.environ["ROS_DOMAIN_ID"] = domain_before
    result.assert_outcomes(failed=2)
    child = builtins._kecbf_inner_child
    del builtins._kecbf_inner_child
    assert child.poll() is not None  # ended by the teardown, not left running
    node, executor, domain = builtins._kecbf_inner
    del builtins._kecbf_inner
    from rclpy.exceptions import InvalidHandle

    with pytest.raises(InvalidHandle):  # destroyed by the fixture's teardown
        node.get_name()
    # and no participant on its domain still announces it (a live one is seen within a
    # fraction of a second here: the probe's own control below)
    assert "kecbf_leaky_node" not in _node_names(domain, 3.0, "kecbf_leaky_node")


def test_the_graph_check_sees_a_live_node():
    """The control of the test above: a node alive on the domain is discovered."""
    import rclpy

    domain = int(os.environ["ROS_DOMAIN_ID"])
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain)
    node = rclpy.create_node("kecbf_live_node", context=context)
    try:
        assert "kecbf_live_node" in _node_names(domain, 10.0, "kecbf_live_node")
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=context)


def test_each_module_has_a_domain_of_its_own():
    here = module_domain(__name__)
    assert int(os.environ["ROS_DOMAIN_ID"]) == here
    others = {module_domain(f"test.other_{i}") for i in range(30)}
    assert here not in others and len(others) == 30


@pytest.mark.parametrize("base", [1, 57, 100])
def test_the_workers_of_a_parallel_run_never_share_a_domain(base):
    """Two pytest-xdist workers (make test) with up to 50 modules each: 100 domains, each
    taken once, all within 1..100."""
    taken = [domain_of(base, worker, 2, place) for worker in (0, 1) for place in range(50)]
    assert sorted(taken) == list(range(1, 101))
