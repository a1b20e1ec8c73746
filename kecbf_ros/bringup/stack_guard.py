"""One stack per ROS domain: two stacks on one domain hear each other (the bag and the
filter would mix both robots), so a run refuses to start beside another and stops when a
second sim appears."""

import os
import time

from kecbf_ros.bringup.options import RunError, RunOptions
from kecbf_ros.contract import GROUND_TRUTH, JOINT_STATES, NOMINAL_TORQUE, STATUS, TORQUE_COMMAND


def expected_publishers(opts: RunOptions) -> list[str]:
    if opts.filter == "none":
        return [TORQUE_COMMAND]
    return [NOMINAL_TORQUE, TORQUE_COMMAND, STATUS]


STACK_NODES = ("franka_sim", "impedance_controller", "kecbf_filter")
# [s] how long the bringup's own participant looks for another stack before its sim starts:
# every kecbf process announces its participant every 200 ms (config/fastdds.xml), so this
# is five announcements; a stack seen later (one started with another profile announces
# every 3 s) is caught during the run (a second sim). Every run, composed ones included,
# pays this once.
DISCOVERY_PERIOD = 1.0


def refuse_another_stack(recorder, executor, opts: RunOptions, stop,
                         grace: float = 25.0) -> None:
    """Two stacks on one ROS domain hear each other: the bag, and the filter, would mix
    both robots' states. Before the sim starts, the stack's nodes publishing this run's
    topics are exactly its own (other publishers, a test's or a tool's, are not a stack).
    A killed node stays in discovery until its DDS lease runs out (about 20 s): extra ones
    are given ``grace`` [s] to leave before the run is refused."""
    own = {t: 1 for t in expected_publishers(opts)}
    # this run's sim publishes its joint states only once the gate is open: none yet
    own[JOINT_STATES] = 0
    # at least one announcement period of the bringup's own participant before saying no
    settled = recorder.created_at + DISCOVERY_PERIOD
    while time.monotonic() < settled and not _crowded(recorder, own):
        stop.check()
        executor.spin_once(timeout_sec=0.1)

    deadline = time.monotonic() + grace
    while (extra := _crowded(recorder, own)) and time.monotonic() < deadline \
            and not _robot_heard(recorder):
        stop.check()
        executor.spin_once(timeout_sec=0.25)
    if extra:
        domain = os.environ.get("ROS_DOMAIN_ID", "0")
        how = "and its robot's states reached this run's recorder" if _robot_heard(recorder) \
            else f"for {grace:.0f} s"
        raise RunError(f"another stack is running on ROS_DOMAIN_ID={domain}: {extra} "
                       f"publish before this run's sim started ({how}); stop it, "
                       "or run this one with another ROS_DOMAIN_ID")


def _robot_heard(recorder) -> bool:
    """Before this run's sim steps, a ground truth in the recorder is another stack's robot,
    running: a killed node's lingering entry (the reason for the grace) sends nothing. (The
    recorder reads no joint states before the gate opens.)"""
    return recorder.counts.get(GROUND_TRUTH, 0) > 0


def _crowded(recorder, own: dict[str, int]) -> dict[str, list[str]]:
    """The topics with more of the stack's nodes publishing than ``own`` expects, each with
    those nodes' names."""
    out = {}
    for topic, expected in own.items():
        nodes = [f"{i.node_namespace.rstrip('/')}/{i.node_name}"
                 for i in recorder.get_publishers_info_by_topic(topic)
                 if i.node_name in STACK_NODES]
        if len(nodes) > expected:
            out[topic] = nodes
    return out


def refuse_a_second_sim(recorder) -> None:
    """During the run: a second franka_sim on the joint states is another stack whose start
    check did not see this one (its states would reach this filter, and the bag). The sim
    is never killed by a fault, so its count is exact."""
    if extra := _crowded(recorder, {JOINT_STATES: 1}):
        domain = os.environ.get("ROS_DOMAIN_ID", "0")
        raise RunError(f"another stack is running on ROS_DOMAIN_ID={domain}: {extra} "
                       "(seen during the run); stop it, or run this one with another "
                       "ROS_DOMAIN_ID")
