"""``kecbf run``: the whole stack for one scenario, wired by this script instead of launch.

Starts the sim, the controller and the filter (each its own process, as launch would, or
composed in this process with ``compose=True``), records the bag here, stops everything
at the end, on Ctrl-C or when a node dies (children also get SIGTERM if this process is
killed), and writes the bag, ``summary.json`` and plots into the output folder.
"""

import ctypes
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from kecbf_ros.contract import (
    GROUND_TRUTH,
    JOINT_STATES,
    K_MAX_TOPIC,
    NOMINAL_TORQUE,
    PANDA_VELOCITY_RATE_LIMITS,
    RECORDED_TOPICS,
    STATUS,
    TORQUE_COMMAND,
)
from kecbf_ros.environment import set_defaults
from kecbf_ros.errors import KecbfError
from kecbf_ros.paths import config_dir

FILTERS = ("none", "agnostic", "aware")
MODES = ("lockstep", "realtime")
CONTROLLER_NICENESS = 5  # realtime, outside the robot's loop: see niceness()
SCHEDULING = ("batch", "normal")  # --scheduling: see batch_scheduling()
REALTIME_PRIORITY = 50  # --realtime-priority's suggestion (off by default): realtime_priority()


class RunError(KecbfError):
    """The stack could not run the scenario to its end."""


STOP = threading.Event()  # set by Ctrl-C / SIGTERM during a run


def _raise_if_stopped() -> None:
    if STOP.is_set():
        raise KeyboardInterrupt


@dataclass(frozen=True)
class Scenario:
    """Defaults of one of the paper's experiments: K_max [J], duration [s] of sim time."""

    name: str
    k_max: float
    duration: float
    sim: dict = field(default_factory=dict)
    controller: dict = field(default_factory=dict)
    filter: dict = field(default_factory=dict)
    description: str = ""


SCENARIOS = {
    "step": Scenario(
        "step", 1.0, 6.5,
        controller=dict(square_axis="y", square_step=0.4, square_period=6.0, square_start=0.5),
        description="setpoint moved 40 cm along y at 0.5 s and back at 3.5 s"),
    "contact_loss": Scenario(
        "contact_loss", 1.0, 4.0,
        sim=dict(scenario="contact_loss", release_time=1.5),
        controller=dict(square_axis="z", square_step=0.25, square_period=0.0,
                        square_start=0.0),
        description="a string holds the end effector while the setpoint is 25 cm higher "
                    "(50 N, 6.25 J in the virtual spring); cut at 1.5 s"),
    "push": Scenario(
        "push", 0.3, 3.0,
        sim=dict(scenario="push", push_start=0.5, push_duration=0.6,
                 push_peak=[0.0, 12.0, 0.0], wrench_noise_std=[0.5, 0.5, 0.5, 0.05, 0.05, 0.05],
                 wrench_cutoff_hz=30.0),
        controller=dict(enabled=False),
        description="controller off; a 12 N half-sine push along y for 0.6 s at 0.5 s; "
                    "noisy wrench estimate (0.5 N std, 30 Hz low-pass)"),
    "power_injection": Scenario(
        "power_injection", 0.0, 3.0,
        sim=dict(scenario="power_injection"),
        controller=dict(enabled=False),
        # The paper's velocity rate limiter: at K_max = 0 and high gamma the braking term
        # -gamma K dq / |dq|^2 chatters on the light wrist joint without it (README). And the
        # paper's continuous-time condition: Theorem 2 (K - K_max = P / gamma) is its
        # property; with the hold condition the steady state is (P - hold_energy) / gamma
        # (and the rate limit's reserve is a term of its own).
        filter=dict(velocity_rate_limit=list(PANDA_VELOCITY_RATE_LIMITS),
                    hold_condition=False, rate_limit_condition=False),
        description="controller off; an 8 N push along y for 0.15 s, then a constant "
                    "unmodelled power P_ext along the end-effector velocity"),
}


# --set NODE.NAME=VALUE: the short node names and the executables they mean.
SET_NODES = {"sim": "franka_sim", "controller": "impedance_controller",
             "filter": "safety_filter"}


def parse_set(items) -> dict[str, dict]:
    """``["sim.plant=ideal", ...]`` -> ``{"sim": {"plant": "ideal"}}``; VALUE is YAML.
    Raises RunError naming the item and the rule."""
    import yaml

    out: dict[str, dict] = {}
    for item in items or ():
        key, sep, raw = item.partition("=")
        node, dot, name = key.partition(".")
        if not sep or not dot or not name:
            raise RunError(f"--set {item!r}: use NODE.NAME=VALUE, NODE one of "
                           f"{list(SET_NODES)}")
        if node not in SET_NODES:
            raise RunError(f"--set {item!r}: unknown node {node!r}; use one of "
                           f"{list(SET_NODES)}")
        try:
            value = yaml.safe_load(raw)
        except yaml.YAMLError as err:
            raise RunError(f"--set {item!r}: VALUE is not YAML ({err})") from None
        if value is None or isinstance(value, dict):
            raise RunError(f"--set {item!r}: VALUE must be a number, string, bool or list")
        out.setdefault(node, {})[name] = _as_declared(node, name, value)
    return out


def _as_declared(node: str, name: str, value):
    """A whole number given for a floating-point parameter (``filter.k_max=2``, YAML reads
    an int) as a float, element-wise for lists: ROS would refuse the int's type."""
    from kecbf_ros.ros import controller_node, filter_node
    from sim_bridge import sim_node

    table = {"sim": sim_node, "controller": controller_node, "filter": filter_node}[node]
    declared = next((p.default for p in table.PARAMETERS if p.name == name), None)

    def whole(v) -> bool:
        return isinstance(v, int) and not isinstance(v, bool)

    if isinstance(declared, float) and whole(value):
        return float(value)
    if isinstance(declared, list) and declared and isinstance(declared[0], float) and \
            isinstance(value, list):
        return [float(v) if whole(v) else v for v in value]
    return value


FAULT_KINDS = ("kill", "restart", "k_max")


@dataclass(frozen=True)
class Fault:
    """A fault injected at sim time ``at`` [s]: ``kill`` a node's process (SIGKILL),
    ``restart`` it (its process again, same arguments), or publish ``k_max`` = ``value``
    [J] on kecbf/k_max (a limit lowered live). ``node``: a short name of SET_NODES."""

    kind: str
    at: float
    node: str = ""
    value: float = 0.0

    def describe(self) -> str:
        what = f"k_max {self.value:g} J" if self.kind == "k_max" else f"{self.kind} {self.node}"
        return f"{what} at {self.at:g} s"


def parse_fault(text: str) -> Fault:
    """``--fault KIND:ARG@T``: kill:controller@1.2, restart:filter@1.5, k_max:0.3@1.0."""
    rule = ("KIND:ARG@T with KIND kill or restart and ARG controller or filter, or KIND "
            "k_max and ARG a limit [J]; T the sim time [s]")
    try:
        head, at = text.rsplit("@", 1)
        kind, arg = head.split(":", 1)
        at_s = float(at)
    except ValueError:
        raise RunError(f"--fault {text!r}: use {rule}") from None
    if kind not in FAULT_KINDS or not at_s >= 0:
        raise RunError(f"--fault {text!r}: use {rule}")
    if kind == "k_max":
        try:
            return Fault(kind, at_s, value=float(arg))
        except ValueError:
            raise RunError(f"--fault {text!r}: {arg!r} is not a number [J]") from None
    if arg not in ("controller", "filter"):
        raise RunError(f"--fault {text!r}: only the controller or the filter can be killed "
                       "or restarted (the sim ends the run)")
    return Fault(kind, at_s, node=arg)


@dataclass
class RunOptions:
    scenario: str = "step"
    filter: str = "agnostic"
    gamma: float = 10.0
    k_max: float | None = None  # None: the scenario's
    solver: str = "closed_form"
    power: float = 0.5  # [W], power_injection only
    duration: float | None = None  # [s] sim time; None: the scenario's
    mode: str = "lockstep"
    out: str = "runs/run"
    compose: bool = False
    progress: bool = True
    plots: bool = True
    # per short node name (SET_NODES), parameters that override every other source
    overrides: dict = field(default_factory=dict)
    faults: tuple[Fault, ...] = ()  # injected during the run (--fault)
    # SCHED_FIFO priority of the robot's loop (1-99; 0: normal scheduling)
    realtime_priority: int = 0
    # the Linux policy of every process of the run outside SCHED_FIFO: 'batch' (SCHED_BATCH,
    # no preemption on wake-up) or 'normal' (the caller's, SCHED_OTHER as a rule); see
    # batch_scheduling()
    scheduling: str = "batch"

    def validate(self) -> "RunOptions":
        if self.scenario not in SCENARIOS:
            raise RunError(f"--scenario {self.scenario!r}: use one of {list(SCENARIOS)}")
        if self.filter not in FILTERS:
            raise RunError(f"--filter {self.filter!r}: use one of {list(FILTERS)}")
        if self.mode not in MODES:
            raise RunError(f"--mode {self.mode!r}: use one of {list(MODES)}")
        if not self.gamma > 0:
            raise RunError(f"--gamma {self.gamma}: must be > 0 [1/s]")
        if self.k_max is not None and not self.k_max >= 0:
            raise RunError(f"--k-max {self.k_max}: must be >= 0 [J]")
        if self.duration is not None and not self.duration > 0:
            raise RunError(f"--duration {self.duration}: must be > 0 [s]")
        unknown = [n for n in self.overrides if n not in SET_NODES]
        if unknown:
            raise RunError(f"--set: unknown node {unknown[0]!r}; use one of {list(SET_NODES)}")
        if self.compose and self.mode == "realtime":
            raise RunError(
                "--compose with --mode realtime: one Python thread cannot run the sim, the "
                "controller, the filter and the recorder at 1 kHz on this machine (measured "
                "2026-12-14: 0.47-0.53 x real time, and the recorder's queues overflowed); "
                "run them as processes (drop --compose), or compose in lockstep")
        if not (isinstance(self.realtime_priority, int) and 0 <= self.realtime_priority <= 99):
            raise RunError(f"--realtime-priority {self.realtime_priority}: an integer from 1 "
                           "(lowest) to 99, or 0 for normal scheduling")
        if self.scheduling not in SCHEDULING:
            raise RunError(f"--scheduling {self.scheduling!r}: use one of {list(SCHEDULING)}")
        if self.realtime_priority and self.compose:
            raise RunError("--realtime-priority with --compose: the nodes share this process, "
                           "which records the bag too; run them as processes (drop --compose)")
        if self.filter == "none" and self.overrides.get("filter"):
            raise RunError("--set filter.*: this run has no filter (--filter none)")
        for fault in self.faults:
            if fault.kind in ("kill", "restart") and self.compose:
                raise RunError(f"--fault {fault.describe()}: composed, the nodes share this "
                               "process; run them as processes (drop --compose)")
            if fault.node == "filter" and self.filter == "none":
                raise RunError(f"--fault {fault.describe()}: this run has no filter")
            if fault.kind == "k_max" and not (math.isfinite(fault.value) and fault.value >= 0):
                raise RunError(f"--fault {fault.describe()}: K_max must be >= 0 [J]")
        return self

    @property
    def spec(self) -> Scenario:
        return SCENARIOS[self.scenario]

    @property
    def limit(self) -> float:
        return self.spec.k_max if self.k_max is None else self.k_max

    @property
    def length(self) -> float:
        return self.spec.duration if self.duration is None else self.duration

    @property
    def timestep(self) -> float:
        """The sim's step [s]: config/sim.yaml's, or the run's --set sim.timestep."""
        import yaml

        if "timestep" in self.overrides.get("sim", {}):
            return float(self.overrides["sim"]["timestep"])
        params = yaml.safe_load((config_dir() / "sim.yaml").read_text())
        return float(params["franka_sim"]["ros__parameters"]["timestep"])


def _ros_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, list | tuple):
        return "[" + ",".join(_ros_value(v) for v in value) + "]"
    if isinstance(value, str):
        return f"'{value}'"  # -p values are YAML: a bare y would be true
    return str(value)


def uses_sim_time(opts: RunOptions, node: str) -> bool:
    """Which clock each node of the run keeps. Lockstep: the sim's time (/clock), for the
    filter's staleness checks and the recorder's log times; the controller only needs the
    stamps. Realtime: the wall clock, as on a robot: the sim stamps its states with it and
    publishes no /clock, so no node spends a callback per step on it."""
    return opts.mode == "lockstep" and node in ("safety_filter", "recorder")


def node_arguments(opts: RunOptions) -> dict[str, list[str]]:
    """The ``--ros-args`` of each node of the run."""
    from kecbf_ros.bags.recorder import readers_node

    cfg = config_dir()

    def ros_args(params_file: str, params: dict, remaps: dict | None = None) -> list[str]:
        args = ["--ros-args", "--params-file", str(cfg / params_file)]
        for k, v in params.items():
            args += ["-p", f"{k}:={_ros_value(v)}"]
        for a, b in (remaps or {}).items():
            args += ["-r", f"{a}:={b}"]
        return args

    spec = opts.spec
    subscribers = 2 if opts.filter == "none" else 3  # controller, recorder (+ filter)
    # the sim starts with the others and waits for the gate: the start checks' time too
    sim_params = dict(spec.sim, mode=opts.mode, duration=opts.length,
                      wait_for_subscribers=subscribers, start_timeout=START_TIMEOUT,
                      wait_for_nodes=[readers_node()],
                      clock="sim" if opts.mode == "lockstep" else "wall")
    sim_params.setdefault("scenario", "none")
    if opts.scenario == "power_injection":
        sim_params["power"] = float(opts.power)
    sim_params.update(opts.overrides.get("sim", {}))
    sim_params["use_sim_time"] = False  # the sim owns the clock
    controller = {**spec.controller, "use_sim_time": uses_sim_time(opts, "impedance_controller"),
                  **opts.overrides.get("controller", {})}
    args = {
        "franka_sim": ros_args("sim.yaml", sim_params),
        "impedance_controller": ros_args(
            "controller.yaml", controller,
            {NOMINAL_TORQUE: TORQUE_COMMAND} if opts.filter == "none" else None),
    }
    if opts.filter != "none":
        args["safety_filter"] = ros_args("filter.yaml", {
            "use_sim_time": uses_sim_time(opts, "safety_filter"), **filter_parameters(opts)})
    return args


def niceness(opts: RunOptions, node: str) -> int:
    """How much lower than the robot's loop a node runs. In realtime with the filter
    answering every joint state (command_trigger 'state'), the controller is outside the
    loop sim -> filter -> sim: it yields the CPU to it (measured: see README, "Benchmarks").
    Everything else, and everything in lockstep, runs at the normal priority."""
    if node != "impedance_controller" or opts.mode != "realtime" \
            or in_the_robots_loop(opts, node):
        return 0
    return CONTROLLER_NICENESS


def in_the_robots_loop(opts: RunOptions, node: str) -> bool:
    """Whether the robot's cycle waits for ``node``: the sim, the filter, and the controller
    unless the filter answers each state on its own (command_trigger 'state')."""
    if node == "safety_filter":
        return opts.filter != "none"
    if node != "impedance_controller":
        return True
    return opts.filter == "none" or filter_parameters(opts)["command_trigger"] != "state"


def realtime_priority(opts: RunOptions, node: str) -> int:
    """SCHED_FIFO priority of ``node`` (0: normal scheduling). The nodes of the robot's loop
    take ``opts.realtime_priority``, as a robot's control loop does (libfranka asks for the
    highest): they then run the moment their message comes instead of waiting for another
    process to yield the CPU (in lockstep every node is in the loop). Off by default: in
    realtime, on a machine the loop nearly fills (this one in its slow minutes), everything
    else then waits, the controller's nominals go stale and the filter brakes (measured:
    README, "Benchmarks")."""
    return opts.realtime_priority if in_the_robots_loop(opts, node) else 0


def _policy_refusal(policy: int, priority: int = 0) -> str | None:
    """Why this system refuses the scheduling ``policy`` at ``priority``, or None: tried on
    a thread of this process that then ends."""
    refusal = []

    def probe() -> None:
        try:  # pid 0: this thread only (Linux schedules threads)
            os.sched_setscheduler(0, policy, os.sched_param(priority))
        except OSError as err:
            refusal.append(err.strerror or str(err))

    thread = threading.Thread(target=probe)
    thread.start()
    thread.join()
    return refusal[0] if refusal else None


def realtime_priority_refusal(priority: int) -> str | None:
    """Why SCHED_FIFO ``priority`` cannot be had here (no root, CAP_SYS_NICE or rtprio
    limit), or None."""
    return _policy_refusal(os.SCHED_FIFO, priority)


def filter_parameters(opts: RunOptions) -> dict:
    """Every parameter the filter runs with: config/filter.yaml plus the run's options
    (also stored in the bag, so ``kecbf refilter`` can reproduce the run)."""
    import yaml

    params = yaml.safe_load((config_dir() / "filter.yaml").read_text())
    params = dict(params["kecbf_filter"]["ros__parameters"])
    params.update(opts.spec.filter)
    params.update(gamma=float(opts.gamma), k_max=float(opts.limit), solver=opts.solver,
                  interaction_aware=opts.filter == "aware")
    if opts.mode == "realtime":  # in the robot's loop: a command per state, at once
        params["command_trigger"] = "state"
    params.update(opts.overrides.get("filter", {}))
    return params


def contact_summary(run, params: dict) -> dict:
    """Each contact point's peak energy along its motion, recomputed from the bag, against
    its limit (empty without contact points)."""
    from kecbf_ros.core.contact_energy import contact_points, energy_ratio
    from kecbf_ros.offline.analysis import contact_energies

    points = contact_points(list(params.get("contact_frames") or []),
                            [float(x) for x in params.get("contact_energy_limits") or []],
                            list(params.get("contact_body_regions") or []),
                            bool(params.get("contact_reduced_mass", False)))
    if not points:
        return {}
    energies = contact_energies(run, [p.frame for p in points],
                                human_masses={p.frame: p.human_mass for p in points})
    return {"contact": {p.frame: {
        "limit_J": p.limit, "region": p.region or None,
        "max_energy_J": float(energies[p.frame].max()) if len(run.q) else 0.0,
        "max_ratio": energy_ratio(float(energies[p.frame].max()), p.limit)
        if len(run.q) else 0.0}
        for p in points}}


def check_overrides(opts: RunOptions, args: dict[str, list[str]]) -> None:
    """Build each node named by ``--set`` with the run's arguments, in a private context,
    before anything starts: an unknown parameter or a refused value is a RunError with the
    node's own reason."""
    if not opts.overrides:
        return
    import rclpy
    from rclpy.exceptions import (
        InvalidParameterTypeException,
        InvalidParameterValueException,
        ParameterException,
    )

    from kecbf_ros.errors import InvalidParameter

    classes = _node_classes()
    context = rclpy.Context()
    rclpy.init(context=context, args=[])
    try:
        for short, params in opts.overrides.items():
            executable = SET_NODES[short]
            try:
                node = classes[executable](context=context, cli_args=args[executable],
                                           use_global_arguments=False)
            except (InvalidParameter, InvalidParameterTypeException,
                    InvalidParameterValueException, ParameterException, FileNotFoundError) as err:
                raise RunError(f"--set {short}.*: {executable} refuses it: {err}") from None
            try:
                unknown = [n for n in params if not node.has_parameter(n)]
                if unknown:
                    known = sorted(n for n in node.list_parameters([], 0).names
                                   if n != "use_sim_time")
                    raise RunError(f"--set {short}.{unknown[0]}: {executable} has no parameter "
                                   f"{unknown[0]!r} (it has {known})")
            finally:
                _close_node(node)
    finally:
        rclpy.try_shutdown(context=context)


def _close_node(node) -> None:
    sim = getattr(node, "sim", None)
    if sim is not None:
        sim.close()
    node.destroy_node()


def _node_classes() -> dict:
    from kecbf_ros.ros.controller_node import ImpedanceControllerNode
    from kecbf_ros.ros.filter_node import SafetyFilterNode
    from sim_bridge.sim_node import FrankaSimNode

    return {"impedance_controller": ImpedanceControllerNode,
            "safety_filter": SafetyFilterNode, "franka_sim": FrankaSimNode}


MODULES = {
    "franka_sim": "sim_bridge.sim_node",
    "impedance_controller": "kecbf_ros.ros.controller_node",
    "safety_filter": "kecbf_ros.ros.filter_node",
}


def _die_with_parent() -> None:
    """Child side of Popen: get SIGTERM if the bringup dies, even by SIGKILL (Linux)."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


@contextmanager
def batch_scheduling(enabled: bool = True):
    """This thread under SCHED_BATCH while inside (when ``enabled`` and it runs SCHED_OTHER),
    and so every thread and process it starts meanwhile: DDS's, the nodes'.

    A SCHED_BATCH thread that wakes up does not preempt the one running (Linux's fair class
    preempts on wake-up only between SCHED_OTHER threads); it runs on a free core or at the
    next tick, and keeps its full share of the CPU. At 1 kHz every message wakes a thread
    in each reader, 20 a cycle here: with preemption on wake-up, on two cores, the sim and
    the filter were taken off the CPU in the middle of publishing and of the step (py-spy:
    40 % of the filter's time in Publisher.publish), and every process paid for the switches.
    Measured (README, "Benchmarks", three alternating 10 s realtime runs): fresh commands
    0.64-0.79 -> 0.78-0.89, latency p99 2.5-3.0 -> 2.0-2.4 ms. Restored on the way out.
    (Where the system refuses it, see scheduling_refusal: the run is then told
    ``scheduling='normal'`` before.)"""
    policy = os.sched_getscheduler(0) if enabled and hasattr(os, "SCHED_BATCH") else None
    if policy != getattr(os, "SCHED_OTHER", None):  # a FIFO caller, say: left as it is
        # (and the nodes it starts inherit its policy)
        yield
        return
    os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))
    try:
        yield
    finally:
        os.sched_setscheduler(0, policy, os.sched_param(0))


def scheduling_refusal() -> str | None:
    """Why SCHED_BATCH cannot be had here (not Linux, a seccomp filter), or None. Any user
    may ask for it on Linux."""
    if not hasattr(os, "SCHED_BATCH"):
        return "this system has no SCHED_BATCH"
    return _policy_refusal(os.SCHED_BATCH)


def _child_setup(niceness: int, priority: int = 0):
    """Child side of Popen: die with the parent, and run ``niceness`` lower in priority, or
    with SCHED_FIFO ``priority`` (every thread the node creates inherits either; otherwise
    the policy is the starting thread's: see batch_scheduling)."""
    def setup() -> None:
        _die_with_parent()
        if niceness:
            os.nice(niceness)
        if priority:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    return setup


class ProcessGroup:
    """Child processes that are always stopped: SIGINT, then SIGTERM, then SIGKILL."""

    def __init__(self, log_dir: Path):
        self.log_dir = log_dir
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.procs: dict[str, subprocess.Popen] = {}
        self.argv: dict[str, list[str]] = {}
        self.niceness: dict[str, int] = {}
        self.priority: dict[str, int] = {}
        self.killed: set[str] = set()  # killed on purpose (a fault): not a failure
        self._logs = {}

    def start(self, name: str, argv: list[str], niceness: int = 0, priority: int = 0) -> None:
        """Start ``name``; ``niceness`` > 0: lower priority; ``priority`` > 0: SCHED_FIFO
        at that priority (a restart keeps both)."""
        mode = "a" if name in self._logs else "w"  # a restart appends to its log
        if name in self._logs:
            self._logs[name].close()
        log = open(self.log_dir / f"{name}.log", mode)  # noqa: SIM115 - closed in stop_all
        self._logs[name] = log
        self.argv[name] = argv
        self.niceness[name] = niceness
        self.priority[name] = priority
        self.killed.discard(name)
        env = dict(os.environ)
        set_defaults(env)  # also when called from Python, not kecbf
        env["PYTHONUNBUFFERED"] = "1"
        self.procs[name] = subprocess.Popen(
            argv, stdout=log, stderr=subprocess.STDOUT, env=env,
            preexec_fn=_child_setup(niceness, priority))
        # for the user (and the tests): which processes this run owns
        (self.log_dir / "pids.json").write_text(json.dumps(
            {n: p.pid for n, p in self.procs.items()}) + "\n")

    def exited(self) -> dict[str, int]:
        return {n: p.returncode for n, p in self.procs.items()
                if p.poll() is not None and n not in self.killed}

    def kill(self, name: str) -> None:
        self.killed.add(name)
        self.procs[name].send_signal(signal.SIGKILL)
        self.procs[name].wait(timeout=10)

    def restart(self, name: str) -> None:
        self.start(name, self.argv[name], self.niceness[name], self.priority[name])

    def log_tail(self, name: str, lines: int = 15) -> str:
        path = self.log_dir / f"{name}.log"
        return "\n".join(path.read_text().splitlines()[-lines:]) if path.exists() else ""

    def stop_all(self) -> None:
        stop_processes(self.procs.values())
        for log in self._logs.values():
            log.close()


def stop_processes(procs, grace_s: float = 5.0) -> None:
    """Stop child processes for sure: SIGINT (a node's clean shutdown), then SIGTERM after
    ``grace_s`` [s], then SIGKILL 2 s later. A child stuck in its DDS teardown must not
    outlive its parent: it would hold the parent's pipes open (and a test's run with them)."""
    alive = [p for p in procs if p.poll() is None]
    for sig, wait in ((signal.SIGINT, grace_s), (signal.SIGTERM, 2.0), (signal.SIGKILL, 2.0)):
        for p in alive:
            try:
                p.send_signal(sig)
            except ProcessLookupError:
                pass
        deadline = time.monotonic() + wait
        for p in alive:
            try:
                p.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
        alive = [p for p in alive if p.poll() is None]
        if not alive:
            return


def _print(opts: RunOptions, text: str) -> None:
    if opts.progress:
        print(text, flush=True)


def _with_permitted_scheduling(opts: RunOptions) -> RunOptions:
    """``opts``, or with ``scheduling='normal'`` when this system refuses SCHED_BATCH
    (said)."""
    if opts.scheduling != "batch" or (refusal := scheduling_refusal()) is None:
        return opts
    print(f"kecbf run: SCHED_BATCH refused ({refusal}): the run's processes keep the normal "
          "policy", file=sys.stderr, flush=True)
    return replace(opts, scheduling="normal")


def _with_permitted_priority(opts: RunOptions) -> RunOptions:
    """``opts``, or without the realtime priority when this machine refuses it (said)."""
    if not opts.realtime_priority:
        return opts
    refusal = realtime_priority_refusal(opts.realtime_priority)
    if refusal is None:
        return opts
    print(f"kecbf run: SCHED_FIFO priority {opts.realtime_priority} refused ({refusal}; it "
          "needs root, CAP_SYS_NICE or an rtprio limit): the robot's loop runs at normal "
          "priority", file=sys.stderr, flush=True)
    return replace(opts, realtime_priority=0)


def run_scenario(opts: RunOptions, monitor=None) -> dict:
    """Run one scenario of the whole stack; returns the summary (also in summary.json).
    ``monitor(sim_time_s, pids)``, if given, is called about once a second while the sim
    steps, with the process id of each node (``kecbf bench --soak`` samples memory)."""
    from kecbf_ros.offline.analysis import load_run, summarize

    opts.validate()
    opts = _with_permitted_scheduling(_with_permitted_priority(opts))
    out = Path(opts.out)
    out.mkdir(parents=True, exist_ok=True)
    bag_path = out / f"{opts.scenario}.mcap"
    args = node_arguments(opts)
    check_overrides(opts, args)
    with batch_scheduling(opts.scheduling == "batch"):
        wall, lost, faults = _record(opts, bag_path, args, monitor)
    run = load_run(bag_path)
    expected_steps = int(round(opts.length / opts.timestep)) + 1  # one ground truth a step
    if len(run.truth) > expected_steps:
        raise RunError(
            f"another stack published on ROS_DOMAIN_ID={os.environ.get('ROS_DOMAIN_ID', '0')} "
            f"during this run: {bag_path} holds {len(run.truth)} ground-truth messages for "
            f"{expected_steps} steps (two robots mixed); run each stack with its own "
            "ROS_DOMAIN_ID")
    summary = {
        "scenario": opts.scenario, "filter": opts.filter, "gamma": opts.gamma,
        "k_max": opts.limit, "solver": opts.solver, "mode": opts.mode,
        "composed": opts.compose, "duration_s": opts.length,
        **summarize(run, opts.limit, dt=opts.timestep,
                    steady_window=min(1.0, opts.length / 3)
                    if opts.scenario == "power_injection" else None),
        "wall_time_s": round(wall, 2),
        # SCHED_FIFO priority of the robot's loop (0: normal scheduling)
        "realtime_priority": opts.realtime_priority,
        # the policy of everything else: 'batch' or 'normal' (batch_scheduling)
        "scheduling": opts.scheduling,
        # messages published while the recorder listened that are not in the bag
        "recorder_lost_messages": lost,
        **({"faults": faults} if opts.faults else {}),
        "bag": str(bag_path),
    }
    if opts.scenario == "power_injection":
        summary["power"] = opts.power
    if opts.filter != "none":
        summary.update(contact_summary(run, filter_parameters(opts)))
    if opts.plots:
        from kecbf_ros.offline.plots import plot_run

        title = f"{opts.scenario}, filter {opts.filter}" + (
            f", gamma {opts.gamma:g}" if opts.filter != "none" else "")
        summary["plots"] = [str(p) for p in plot_run(run, opts.limit, out, title)]
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    _print(opts, f"kecbf run: {summary['steps']} steps in {wall:.1f} s wall; max K "
                 f"{summary['max_kinetic_energy']:.3f} J (K_max {opts.limit:g} J), "
                 f"{summary['missed_commands']} missed commands")
    return summary


def _record(opts: RunOptions, bag_path: Path, args: dict, monitor=None) -> tuple:
    """Start the nodes, step the scenario, record the bag and stop everything: (wall time
    of the run [s], messages the recorder lost, the faults applied)."""
    import rclpy

    from kecbf_ros.bags.recorder import BagRecorder
    from kecbf_ros.ros.spinning import make_executor, shut_down

    out = bag_path.parent
    context = rclpy.Context()
    # Ctrl-C and SIGTERM only set a flag that this script's own loops check: raised as
    # KeyboardInterrupt it would land inside an executor callback (the recorder's poll
    # timer runs most of the time) and the C++ executor would swallow it.
    from rclpy.signals import SignalHandlerOptions

    rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
    STOP.clear()
    handlers = {sig: signal.signal(sig, lambda *_: STOP.set())
                for sig in (signal.SIGINT, signal.SIGTERM)}
    executor = make_executor(context)
    # The recorder's joint-state reader comes last, after the start checks: the sim waits
    # for it before its first step (_open_the_gate).
    recorder = BagRecorder(bag_path, {t: v for t, v in RECORDED_TOPICS.items()
                                      if t != JOINT_STATES},
                           context=context, sim_time=uses_sim_time(opts, "recorder"))
    executor.add_node(recorder)
    group = ProcessGroup(out / "logs")  # its processes take this thread's policy
    wall_start = time.monotonic()
    _print(opts, f"kecbf run: {opts.scenario} ({opts.spec.description}); filter {opts.filter}"
                 f", gamma {opts.gamma:g} 1/s, K_max {opts.limit:g} J, {opts.length:g} s sim,"
                 f" {opts.mode}{', composed' if opts.compose else ''}")
    composed, faults = [], []
    try:
        if opts.compose:
            composed = _run_composed(args, context, executor, recorder, opts)
        else:
            faults = _run_processes(args, group, executor, recorder, opts, monitor)
        settle = time.monotonic() + 0.3
        while time.monotonic() < settle:
            executor.spin_once(timeout_sec=0.05)
    finally:
        for sig, handler in handlers.items():
            signal.signal(sig, handler)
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
                   monitor=None) -> list[dict]:
    # All three start at once: a new process's DDS discovery takes 0 to 3 s here, and the
    # sim's would otherwise come after the others'. The sim steps only once it sees the
    # recorder's joint-state reader, created when the controller's and filter's publishers
    # are seen by the recorder (or the bag misses the first commands) and the start checks
    # have passed.
    for name in ("impedance_controller", "safety_filter", "franka_sim"):
        if name in args:
            group.start(name, [sys.executable, "-m", MODULES[name], *args[name]],
                        niceness(opts, name), realtime_priority(opts, name))
    _wait_for_publishers(recorder, executor, opts, group)
    _open_the_gate(recorder)
    wall_limit = time.monotonic() + 120.0 + 60.0 * opts.length
    next_report = next_sample = next_graph_check = time.monotonic() + 2.0
    timestep = opts.timestep  # [s] read once: it parses the sim's config
    pending = sorted(opts.faults, key=lambda f: f.at)
    applied = []
    k_max_pub = None
    if any(f.kind == "k_max" for f in pending):
        from std_msgs.msg import Float64

        k_max_pub = recorder.create_publisher(Float64, K_MAX_TOPIC, 10)
    rejoining: list[tuple[dict, set]] = []  # restarted, not yet seen again in the graph
    while True:
        executor.spin_once(timeout_sec=0.05)
        _raise_if_stopped()
        now = recorder.counts.get(GROUND_TRUTH, 0) * timestep  # one a step
        while pending and now >= pending[0].at:
            fault = pending.pop(0)
            known = _publisher_gids(recorder, opts, fault.node) \
                if fault.kind == "restart" else None
            applied.append(_inject(fault, group, k_max_pub, now, opts))
            if known is not None:
                applied[-1]["rejoined_at_s"] = None
                rejoining.append((applied[-1], known))
        for record, known in list(rejoining):
            new = _publisher_gids(recorder, opts, record["node"]) - known
            if {topic for topic, _ in new} == _publisher_topics(opts, record["node"]):
                record["rejoined_at_s"] = now
                rejoining.remove((record, known))
                _print(opts, f"  fault: {record['node']} restarted, its publishers seen again "
                             f"at {now:.3f} s sim")
        exited = group.exited()
        if "franka_sim" in exited:
            if exited["franka_sim"] != 0:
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
            _refuse_a_second_sim(recorder)
        if monitor is not None and time.monotonic() > next_sample:
            next_sample = time.monotonic() + 1.0
            monitor(now, {name: proc.pid for name, proc in group.procs.items()
                          if proc.poll() is None})
        if time.monotonic() > next_report:
            next_report = time.monotonic() + 2.0
            _print(opts, f"  ... t = {now:5.2f} / {opts.length:g} s sim")


def _inject(fault: Fault, group: ProcessGroup, k_max_pub, now: float,
            opts: RunOptions) -> dict:
    """Apply one fault; returns it with the sim time [s] it was applied at."""
    if fault.kind == "k_max":
        from std_msgs.msg import Float64

        k_max_pub.publish(Float64(data=float(fault.value)))
    else:
        name = SET_NODES[fault.node]
        group.kill(name) if fault.kind == "kill" else group.restart(name)
    _print(opts, f"  fault: {fault.describe()} (applied at {now:.3f} s sim)")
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


# [s] wall time the sim waits for its subscribers: the publishers' (60 s) and the other
# stack's (25 s) waits and the announcement period, with room
START_TIMEOUT = 120.0


def _expected_publishers(opts: RunOptions) -> list[str]:
    if opts.filter == "none":
        return [TORQUE_COMMAND]
    return [NOMINAL_TORQUE, TORQUE_COMMAND, STATUS]


def _wait_for_publishers(recorder, executor, opts: RunOptions, group=None,
                         timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    topics = _expected_publishers(opts)
    while any(recorder.count_publishers(t) < 1 for t in topics):
        _raise_if_stopped()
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
    _refuse_another_stack(recorder, executor, opts)


def _open_the_gate(recorder) -> None:
    """The recorder's joint-state reader, which the sim waits for by its node's name
    (``wait_for_nodes``): with it the sim starts stepping (a new endpoint of known
    participants matches in about a millisecond here)."""
    recorder.record(JOINT_STATES, RECORDED_TOPICS[JOINT_STATES])


STACK_NODES = ("franka_sim", "impedance_controller", "kecbf_filter")
# [s] how long the bringup's own participant looks for another stack before its sim starts:
# every kecbf process announces its participant every 200 ms (config/fastdds.xml), so this
# is five announcements; a stack seen later (one started with another profile announces
# every 3 s) is caught during the run (a second sim). Every run, composed ones included,
# pays this once.
DISCOVERY_PERIOD = 1.0


def _refuse_another_stack(recorder, executor, opts: RunOptions, grace: float = 25.0) -> None:
    """Two stacks on one ROS domain hear each other: the bag, and the filter, would mix
    both robots' states. Before the sim starts, the stack's nodes publishing this run's
    topics are exactly its own (other publishers, a test's or a tool's, are not a stack).
    A killed node stays in discovery until its DDS lease runs out (about 20 s): extra ones
    are given ``grace`` [s] to leave before the run is refused."""
    own = {t: 1 for t in _expected_publishers(opts)}
    # this run's sim publishes its joint states only once the gate is open: none yet
    own[JOINT_STATES] = 0
    # at least one announcement period of the bringup's own participant before saying no
    settled = recorder.created_at + DISCOVERY_PERIOD
    while time.monotonic() < settled and not _crowded(recorder, own):
        _raise_if_stopped()
        executor.spin_once(timeout_sec=0.1)

    deadline = time.monotonic() + grace
    while (extra := _crowded(recorder, own)) and time.monotonic() < deadline \
            and not _robot_heard(recorder):
        _raise_if_stopped()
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


def _refuse_a_second_sim(recorder) -> None:
    """During the run: a second franka_sim on the joint states is another stack whose start
    check did not see this one (its states would reach this filter, and the bag). The sim
    is never killed by a fault, so its count is exact."""
    if extra := _crowded(recorder, {JOINT_STATES: 1}):
        domain = os.environ.get("ROS_DOMAIN_ID", "0")
        raise RunError(f"another stack is running on ROS_DOMAIN_ID={domain}: {extra} "
                       "(seen during the run); stop it, or run this one with another "
                       "ROS_DOMAIN_ID")


def _run_composed(args, context, executor, recorder, opts: RunOptions) -> list:
    classes = _node_classes()
    nodes = {}
    for name in ("impedance_controller", "safety_filter", "franka_sim"):
        if name in args:
            nodes[name] = classes[name](context=context, cli_args=args[name],
                                        use_global_arguments=False)
            executor.add_node(nodes[name])
    _wait_for_publishers(recorder, executor, opts)
    _open_the_gate(recorder)
    nodes["franka_sim"].run(executor, stop=STOP.is_set)
    _raise_if_stopped()
    return list(nodes.values())
