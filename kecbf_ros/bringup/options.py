"""What one ``kecbf run`` is asked to do: its options, checked before anything starts, and
the parsers of ``--set NODE.NAME=VALUE`` and ``--fault KIND:ARG@T``."""

import math
from dataclasses import dataclass, field

from kecbf_ros.bringup.scenarios import SCENARIOS, Scenario
from kecbf_ros.errors import KecbfError
from kecbf_ros.param_table import row
from kecbf_ros.paths import config_dir, read_yaml

FILTERS = ("none", "agnostic", "aware")
MODES = ("lockstep", "realtime")
SCHEDULING = ("batch", "normal")  # --scheduling: see scheduling.batch_scheduling
TRANSPORTS = ("dds", "inprocess")  # --transport: inprocess.py


class RunError(KecbfError):
    """The stack could not run the scenario to its end."""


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


FAULT_KINDS = ("kill", "restart", "k_max", "stop", "release")
# what a run can do to the filter without DDS of its own (--transport inprocess too)
STOP_KINDS = ("stop", "release")


@dataclass(frozen=True)
class Fault:
    """A fault injected at sim time ``at`` [s]: ``kill`` a node's process (SIGKILL),
    ``restart`` it (its process again, same arguments), publish ``k_max`` = ``value``
    [J] on kecbf/k_max (a limit lowered live), or call the filter's protective stop
    (``stop``) or its release (``release``). ``node``: a short name of SET_NODES."""

    kind: str
    at: float
    node: str = ""
    value: float = 0.0

    def describe(self) -> str:
        what = f"k_max {self.value:g} J" if self.kind == "k_max" else f"{self.kind} {self.node}"
        return f"{what} at {self.at:g} s"


def parse_fault(text: str) -> Fault:
    """``--fault KIND:ARG@T``: kill:controller@1.2, restart:filter@1.5, k_max:0.3@1.0,
    stop:filter@1.0, release:filter@6.0."""
    rule = ("KIND:ARG@T with KIND kill or restart and ARG controller or filter, KIND "
            "k_max and ARG a limit [J], or KIND stop or release and ARG filter; T the sim "
            "time [s]")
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
    if kind in STOP_KINDS:
        if arg != "filter":
            raise RunError(f"--fault {text!r}: the protective stop is the filter's")
        return Fault(kind, at_s, node=arg)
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
    # 'dds': the nodes as processes (or composed) over DDS; 'inprocess': their objects
    # stepped in this process without DDS (lockstep only)
    transport: str = "dds"
    # the arm: config/robots/NAME.yaml (robots.py); the nodes' defaults are the Panda's
    robot: str = "panda"

    def _validate_robot(self) -> None:
        if reason := _robot_refusal(self):
            raise RunError(reason)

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
                "controller, the filter and the recorder at 1 kHz (docs/benchmarks.md: about "
                "half of real time, and the recorder's queues overflow); run them as "
                "processes (drop --compose), or compose in lockstep")
        if not (isinstance(self.realtime_priority, int) and 0 <= self.realtime_priority <= 99):
            raise RunError(f"--realtime-priority {self.realtime_priority}: an integer from 1 "
                           "(lowest) to 99, or 0 for normal scheduling")
        if self.scheduling not in SCHEDULING:
            raise RunError(f"--scheduling {self.scheduling!r}: use one of {list(SCHEDULING)}")
        self._validate_robot()
        if self.transport not in TRANSPORTS:
            raise RunError(f"--transport {self.transport!r}: use one of {list(TRANSPORTS)}")
        if self.transport == "inprocess" and (reason := inprocess_refusal(self)):
            raise RunError(reason)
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

    def say(self, text: str) -> None:
        """Progress for the user (``progress`` False: quiet)."""
        if self.progress:
            print(text, flush=True)

    @property
    def spec(self) -> Scenario:
        return SCENARIOS[self.scenario]

    @property
    def description(self) -> str:
        """What the scenario does, on this run's arm (the step's move is the robot's)."""
        if self.scenario != "step" or self.robot == "panda":
            return self.spec.description
        from kecbf_ros.robots import robot

        arm = robot(self.robot)
        return (f"setpoint moved {abs(arm.step_size) * 100:.0f} cm along "
                f"{'-' if arm.step_size < 0 else ''}{arm.step_axis} at 0.5 s and back at 3.5 s")

    @property
    def scheduled(self) -> tuple[Fault, ...]:
        """What the run injects: --fault's, else the scenario's own (the protective stop's
        request and release)."""
        return self.faults or tuple(Fault(kind, at, node="filter")
                                    for kind, at in self.spec.faults)

    @property
    def limit(self) -> float:
        return self.spec.k_max if self.k_max is None else self.k_max

    @property
    def length(self) -> float:
        return self.spec.duration if self.duration is None else self.duration

    @property
    def timestep(self) -> float:
        """The sim's step [s]: the run's --set sim.timestep, config/sim.yaml's, or the
        node's default."""
        from sim_bridge.parameters import PARAMETERS

        if "timestep" in self.overrides.get("sim", {}):
            return float(self.overrides["sim"]["timestep"])
        params = read_yaml(config_dir() / "sim.yaml")
        configured = params["franka_sim"]["ros__parameters"] or {}
        return float(configured.get("timestep", row(PARAMETERS, "timestep").default))


def _robot_refusal(opts: "RunOptions") -> str | None:
    """Why the run cannot be on ``opts.robot`` (None: it can)."""
    from kecbf_ros.errors import KecbfError
    from kecbf_ros.robots import PLANT_NAMES, robot

    try:
        arm = robot(opts.robot)
    except KecbfError as err:
        return str(err)
    plant = opts.overrides.get("sim", {}).get("plant")
    # (a plant that is none: the sim's own rule refuses it, naming what is allowed)
    if plant in PLANT_NAMES and plant not in arm.plants:
        return (f"--set sim.plant={plant}: the plants of {arm.name} are {list(arm.plants)} "
                f"(config/robots/{arm.name}.yaml says why)")
    if arm.name != "panda" and opts.scenario == "power_injection":
        return ("--scenario power_injection runs the paper's velocity rate limiter, whose "
                f"values are the Panda's; there are none for {arm.name}")
    return None


def inprocess_refusal(opts: "RunOptions") -> str | None:
    """Why ``--transport inprocess`` (bringup/inprocess.py) cannot mean what ``opts`` asks
    (None: it can)."""
    if opts.mode != "lockstep":
        return "--transport inprocess steps in lockstep only (realtime is the transport's " \
               "timing: run it over DDS)"
    if opts.compose:
        return "--compose is a DDS transport of its own; --transport inprocess has none"
    if any(f.kind not in STOP_KINDS for f in opts.faults):
        return "--fault kills and restarts processes or publishes on DDS; run faults over DDS"
    if opts.realtime_priority:
        return "--realtime-priority is for processes in realtime; --transport inprocess is " \
               "one process in lockstep"
    return None
