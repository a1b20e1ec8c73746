"""A run itself: the nodes started (processes or composed), the gate the sim waits for,
the bag recorded in this process, the faults injected at their sim times, and everything
stopped at the end, on Ctrl-C or SIGTERM, or when a node dies."""

import signal
import sys
import threading
import time
from contextlib import contextmanager
from dataclasses import asdict
from pathlib import Path

from kecbf_ros.bringup.options import SET_NODES, STOP_KINDS, Fault, RunError, RunOptions
from kecbf_ros.bringup.processes import ProcessGroup
from kecbf_ros.bringup.stack_guard import (
    expected_publishers,
    refuse_a_second_sim,
    refuse_another_stack,
)
from kecbf_ros.bringup.wiring import (
    MODULES,
    filter_parameters,
    log_rows,
    niceness,
    node_classes,
    realtime_priority,
    uses_sim_time,
)
from kecbf_ros.contract import (
    GROUND_TRUTH,
    JOINT_STATES,
    K_MAX_TOPIC,
    NOMINAL_TORQUE,
    PROTECTIVE_STOP,
    RECORDED_TOPICS,
    ROBOT_FAULT_EXIT,
    STATUS,
    TORQUE_COMMAND,
)


class Stop:
    """Ctrl-C and SIGTERM during a run only set this flag, which the run's own loops check:
    raised as KeyboardInterrupt it would land inside an executor callback (the recorder's
    poll timer runs most of the time) and the C++ executor would swallow it."""

    def __init__(self) -> None:
        self._event = threading.Event()

    def set(self, *_) -> None:
        self._event.set()

    def is_set(self) -> bool:
        return self._event.is_set()

    def check(self) -> None:
        """KeyboardInterrupt once set."""
        if self._event.is_set():
            raise KeyboardInterrupt

    @contextmanager
    def on_signals(self):
        """SIGINT and SIGTERM set this flag while inside; the handlers before are back
        after."""
        handlers = {sig: signal.signal(sig, self.set) for sig in (signal.SIGINT, signal.SIGTERM)}
        try:
            yield self
        finally:
            for sig, handler in handlers.items():
                signal.signal(sig, handler)


def record(opts: RunOptions, bag_path: Path, args: dict, monitor=None) -> tuple:
    """Start the nodes, step the scenario, record the bag and stop everything: (wall time
    of the run [s], messages the recorder lost, the faults applied)."""
    import rclpy

    from kecbf_ros.bags.recorder import BagRecorder
    from kecbf_ros.robots import robot
    from kecbf_ros.ros.spinning import init, make_executor, shut_down

    out = bag_path.parent
    context = rclpy.Context()
    from rclpy.signals import SignalHandlerOptions

    init(context=context, signal_handler_options=SignalHandlerOptions.NO)
    stop = Stop()
    executor = make_executor(context)
    # The recorder's joint-state reader comes last, after the start checks: the sim waits
    # for it before its first step (_open_the_gate).
    recorder = BagRecorder(bag_path, {t: v for t, v in RECORDED_TOPICS.items()
                                      if t != JOINT_STATES},
                           context=context, sim_time=uses_sim_time(opts, "recorder"),
                           robot_description=robot(opts.robot).urdf.read_text())
    executor.add_node(recorder)
    group = ProcessGroup(out / "logs")  # its processes take this thread's policy
    wall_start = time.monotonic()
    opts.say(f"kecbf run: {opts.scenario} ({opts.description}); filter {opts.filter}, "
             f"gamma {opts.gamma:g} 1/s, K_max {opts.limit:g} J, {opts.length:g} s sim, "
             f"{opts.mode}{', composed' if opts.compose else ''}")
    composed, faults = [], []
    try:
        with stop.on_signals():
            if opts.compose:
                composed = _run_composed(args, context, executor, recorder, opts, stop)
            else:
                faults = _run_processes(args, group, executor, recorder, opts, stop, monitor)
            settle = time.monotonic() + 0.3
            while time.monotonic() < settle:
                executor.spin_once(timeout_sec=0.05)
    finally:
        group.stop_all()
        recorder.writer.add_metadata("kecbf_run", {
            **{k: v for k, v in asdict(opts).items() if v is not None},
            "k_max": opts.limit, "duration": opts.length,
            "node_arguments": args})
        if opts.filter != "none":
            recorder.writer.add_metadata("kecbf_filter", filter_parameters(opts))
        if faults:
            recorder.writer.add_metadata("kecbf_faults", {"faults": faults})
        recorder.close()
        shut_down(executor, [*composed, recorder], context)
    wall = time.monotonic() - wall_start
    return wall, sum(recorder.lost.values()), faults


def _run_processes(args, group: ProcessGroup, executor, recorder, opts: RunOptions,
                   stop: Stop, monitor=None) -> list[dict]:
    # All three start at once: a new process's DDS discovery takes 0 to 3 s here, and the
    # sim's would otherwise come after the others'. The sim steps only once it sees the
    # recorder's joint-state reader, created when the controller's and filter's publishers
    # are seen by the recorder (or the bag misses the first commands) and the start checks
    # have passed.
    for name in ("impedance_controller", "safety_filter", "franka_sim"):
        if name in args:
            group.start(name, [sys.executable, "-m", MODULES[name], *args[name]],
                        niceness(opts, name), realtime_priority(opts, name))
    _wait_for_publishers(recorder, executor, opts, stop, group)
    _open_the_gate(recorder)
    wall_limit = time.monotonic() + 120.0 + 60.0 * opts.length
    next_report = next_sample = next_graph_check = time.monotonic() + 2.0
    timestep = opts.timestep  # [s] read once: it parses the sim's config
    rows = log_rows(opts)
    pending = sorted(opts.scheduled, key=lambda f: f.at)
    applied = []
    k_max_pub = stop_client = None
    if any(f.kind == "k_max" for f in pending):
        from std_msgs.msg import Float64

        k_max_pub = recorder.create_publisher(Float64, K_MAX_TOPIC, 10)
    if any(f.kind in STOP_KINDS for f in pending):
        from std_srvs.srv import SetBool

        stop_client = recorder.create_client(SetBool, PROTECTIVE_STOP)
    rejoining: list[tuple[dict, set]] = []  # restarted, not yet seen again in the graph
    while True:
        executor.spin_once(timeout_sec=0.05)
        stop.check()
        now = recorder.counts.get(GROUND_TRUTH, 0) * rows * timestep  # rows: steps a one
        while pending and now >= pending[0].at:
            fault = pending.pop(0)
            known = _publisher_gids(recorder, opts, fault.node) \
                if fault.kind == "restart" else None
            applied.append(_inject(fault, group, k_max_pub, now, opts, stop_client))
            if known is not None:
                applied[-1]["rejoined_at_s"] = None
                rejoining.append((applied[-1], known))
        for record, known in list(rejoining):
            new = _publisher_gids(recorder, opts, record["node"]) - known
            if {topic for topic, _ in new} == _publisher_topics(opts, record["node"]):
                record["rejoined_at_s"] = now
                rejoining.remove((record, known))
                opts.say(f"  fault: {record['node']} restarted, its publishers seen again "
                             f"at {now:.3f} s sim")
        exited = group.exited()
        if "franka_sim" in exited:
            if exited["franka_sim"] not in (0, ROBOT_FAULT_EXIT):  # a fault ends it too
                raise RunError(f"franka_sim exited with {exited['franka_sim']}:\n"
                               f"{group.log_tail('franka_sim')}")
            return applied
        dead = {n: rc for n, rc in exited.items() if n != "franka_sim"}
        if dead:
            name, rc = next(iter(dead.items()))
            raise RunError(f"{name} died with exit code {rc} before the end:\n"
                           f"{group.log_tail(name)}")
        if time.monotonic() > wall_limit:
            raise RunError(f"the run took longer than {wall_limit:.0f} s of wall time")
        if time.monotonic() > next_graph_check:
            next_graph_check = time.monotonic() + 1.0
            refuse_a_second_sim(recorder)
        if monitor is not None and time.monotonic() > next_sample:
            next_sample = time.monotonic() + 1.0
            monitor(now, {name: proc.pid for name, proc in group.procs.items()
                          if proc.poll() is None})
        if time.monotonic() > next_report:
            next_report = time.monotonic() + 2.0
            opts.say(f"  ... t = {now:5.2f} / {opts.length:g} s sim")


def _inject(fault: Fault, group: ProcessGroup, k_max_pub, now: float,
            opts: RunOptions, stop_client=None) -> dict:
    """Apply one fault; returns it with the sim time [s] it was applied at (a protective
    stop's call is answered asynchronously: the filter's status records when it took)."""
    if fault.kind in STOP_KINDS:
        from std_srvs.srv import SetBool

        stop_client.call_async(SetBool.Request(data=fault.kind == "stop"))
    elif fault.kind == "k_max":
        from std_msgs.msg import Float64

        k_max_pub.publish(Float64(data=float(fault.value)))
    else:
        name = SET_NODES[fault.node]
        group.kill(name) if fault.kind == "kill" else group.restart(name)
    opts.say(f"  fault: {fault.describe()} (applied at {now:.3f} s sim)")
    return {**asdict(fault), "applied_at_s": now}


def _publisher_topics(opts: RunOptions, node: str) -> set[str]:
    """The topics whose publishers tell that a restarted node (a SET_NODES name) is back."""
    if node == "controller":
        return {NOMINAL_TORQUE} if opts.filter != "none" else {TORQUE_COMMAND}
    return {TORQUE_COMMAND, STATUS}


def _publisher_gids(recorder, opts: RunOptions, node: str) -> set[tuple[str, bytes]]:
    """(topic, endpoint GID) of the publishers of a node (a SET_NODES name) in the
    recorder's view of the graph. A killed node's entries stay until its DDS lease ends
    (about 20 s), so a restart is back when every topic has a publisher with a new GID."""
    executable = SET_NODES[node]
    node_name = {"safety_filter": "kecbf_filter"}.get(executable, executable)
    return {(topic, bytes(info.endpoint_gid)) for topic in _publisher_topics(opts, node)
            for info in recorder.get_publishers_info_by_topic(topic)
            if info.node_name == node_name}


def _wait_for_publishers(recorder, executor, opts: RunOptions, stop: Stop, group=None,
                         timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    topics = expected_publishers(opts)
    while any(recorder.count_publishers(t) < 1 for t in topics):
        stop.check()
        if group is not None and group.exited():
            name, rc = next(iter(group.exited().items()))
            raise RunError(f"{name} exited with {rc} at start:\n{group.log_tail(name)}")
        if time.monotonic() > deadline:
            missing = [t for t in topics if recorder.count_publishers(t) < 1]
            raise RunError(f"no publisher on {missing} after {timeout:.0f} s")
        executor.spin_once(timeout_sec=0.05)
    settle = time.monotonic() + 0.3  # discovery is done; let the subscriptions match
    while time.monotonic() < settle:
        executor.spin_once(timeout_sec=0.05)
    refuse_another_stack(recorder, executor, opts, stop)


def _open_the_gate(recorder) -> None:
    """The recorder's joint-state reader, which the sim waits for by its node's name
    (``wait_for_nodes``): with it the sim starts stepping (a new endpoint of known
    participants matches in about a millisecond here)."""
    recorder.record(JOINT_STATES, RECORDED_TOPICS[JOINT_STATES])


def _run_composed(args, context, executor, recorder, opts: RunOptions, stop: Stop) -> list:
    classes = node_classes()
    nodes = {}
    for name in ("impedance_controller", "safety_filter", "franka_sim"):
        if name in args:
            nodes[name] = classes[name](context=context, cli_args=args[name],
                                        use_global_arguments=False)
            executor.add_node(nodes[name])
    _wait_for_publishers(recorder, executor, opts, stop)
    _open_the_gate(recorder)
    nodes["franka_sim"].run(executor, stop=stop.is_set)
    stop.check()
    return list(nodes.values())
