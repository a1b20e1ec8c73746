"""Test session setup: DDS on loopback, a ROS domain of each test module's own, and
rclpy contexts whose nodes and executors end with the test, pass or fail."""

import os
import random

# Before anything imports rclpy: never discover over a network interface, and never hear
# another test session (parallel or repeated runs) on the same machine.
from kecbf_ros.environment import set_defaults  # noqa: E402 - imports nothing else

set_defaults()
# The session's base domain, drawn once (pytest-xdist's workers inherit it from the
# controller); each module takes the next one of its worker's own (module_domain), so a
# node that outlived a failed test cannot be heard by the next module's stacks, nor by
# the other worker's.
_BASE_DOMAIN = int(os.environ.setdefault("KECBF_TEST_DOMAIN_ID",
                                         str(random.SystemRandom().randint(1, 100))))
# pytest-xdist: this worker's index and the number of workers (0 and 1 without it)
_WORKER = int(os.environ.get("PYTEST_XDIST_WORKER", "gw0")[2:] or 0)
_WORKERS = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
os.environ["ROS_DOMAIN_ID"] = str(1 + (_BASE_DOMAIN - 1 + _WORKER) % 100)  # domain_of(.., 0)
_modules_seen: list[str] = []

import pytest  # noqa: E402

pytest_plugins = ["pytester"]


def module_domain(module_name: str) -> int:
    """The ROS domain of a test module, within 1..100: the session's base plus the module's
    place in its worker's run, the workers interleaved (worker k of n takes base + k,
    base + k + n, ...): disjoint while no worker runs over 100 / n modules."""
    if module_name not in _modules_seen:
        _modules_seen.append(module_name)
    return domain_of(_BASE_DOMAIN, _WORKER, _WORKERS, _modules_seen.index(module_name))


def domain_of(base: int, worker: int, workers: int, place: int) -> int:
    """The domain of the ``place``-th module (from 0) of worker ``worker`` of ``workers``."""
    return 1 + (base - 1 + worker + workers * place) % 100


@pytest.fixture(autouse=True, scope="module")
def _module_ros_domain(request):
    """Each module on its own ROS domain (processes it starts inherit it)."""
    os.environ["ROS_DOMAIN_ID"] = str(module_domain(request.module.__name__))
    yield


@pytest.fixture(autouse=True)
def _no_process_outlives_its_test():
    """Every child process a test starts (subprocess.Popen) is ended when the test ends,
    pass or fail: SIGTERM, then SIGKILL; its own children die with it (the bringup's
    children ask for SIGTERM when their parent dies). A module's shared stack, started by
    a module fixture, is that fixture's to end."""
    import signal
    import subprocess

    started = []
    popen_init = subprocess.Popen.__init__

    def tracked(self, *args, **kwargs):
        popen_init(self, *args, **kwargs)
        started.append(self)

    subprocess.Popen.__init__ = tracked
    try:
        yield
    finally:
        subprocess.Popen.__init__ = popen_init
    for proc in started:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
    for proc in started:
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)


@pytest.fixture(scope="session")
def arm_model():
    from kecbf_ros.core.robot_model import ArmModel

    return ArmModel()


@pytest.fixture
def ros_context(monkeypatch):
    """A fresh rclpy context per test. Every executor and node made on it during the test
    is shut down and destroyed afterwards, whatever the test did, and then the context:
    a failed test's traceback keeps its frame, and so its nodes, alive, and a live node on
    the session's domain would disturb the tests after it."""
    import rclpy
    import rclpy.experimental
    from rclpy.executors import Executor
    from rclpy.node import Node

    context = rclpy.Context()
    rclpy.init(context=context)
    nodes, executors = [], []
    node_init, executor_init = Node.__init__, Executor.__init__

    def tracked_node(self, *args, **kwargs):
        node_init(self, *args, **kwargs)
        if self.context is context:
            nodes.append(self)

    def tracked_executor(self, *args, **kwargs):
        executor_init(self, *args, **kwargs)
        executors.append(self)

    events_executor = rclpy.experimental.EventsExecutor  # a factory of a C++ executor

    def tracked_events_executor(*args, **kwargs):
        executor = events_executor(*args, **kwargs)
        executors.append(executor)
        return executor

    monkeypatch.setattr(Node, "__init__", tracked_node)
    monkeypatch.setattr(Executor, "__init__", tracked_executor)
    monkeypatch.setattr(rclpy.experimental, "EventsExecutor", tracked_events_executor)
    yield context
    end_ros(context, nodes, executors)


def end_ros(context, nodes, executors) -> list[str]:
    """Shut the executors down, destroy the nodes, shut the context down (the safe order,
    kecbf_ros.ros.spinning); returns what refused, for the teardown's own test."""
    import rclpy

    refused = []
    for executor in executors:
        try:
            executor.shutdown(timeout_sec=2.0)
        except Exception as err:  # noqa: BLE001 - one refusal must not spare the rest
            refused.append(f"executor: {err!r}")
    for node in reversed(nodes):
        try:
            node.destroy_node()
        except Exception as err:  # noqa: BLE001
            refused.append(f"node {node!r}: {err!r}")
    rclpy.try_shutdown(context=context)
    return refused


# The slowest files first (make test's --durations, summed per file), so that the two
# workers of make test, each taking a whole file at a time, finish together instead of
# one of them starting the longest file last. A file not listed keeps its place after them.
_SLOWEST_FIRST = ("test_stack", "test_experiments", "test_bag_tools", "test_inprocess",
                  "test_robots", "test_filter_node", "test_long_bags", "test_robot_view",
                  "test_sweep",
                  "test_protective_stop", "test_collision", "test_sampled",
                  "test_contact_energy")


def pytest_collection_modifyitems(items):
    def rank(item) -> int:
        module = getattr(item, "module", None)
        name = module.__name__.rsplit(".", 1)[-1] if module else ""
        return _SLOWEST_FIRST.index(name) if name in _SLOWEST_FIRST else len(_SLOWEST_FIRST)

    items.sort(key=rank)  # stable: each file's own order kept
