"""Which node of a run gets which arguments: the ``--ros-args`` of each process (config
files, the scenario, the run's options, ``--set``), its clock, its priority, and the
check that the nodes named by ``--set`` accept what they are given."""

from kecbf_ros.bringup.options import SET_NODES, RunError, RunOptions
from kecbf_ros.contract import NOMINAL_TORQUE, TORQUE_COMMAND
from kecbf_ros.paths import config_dir, read_yaml

CONTROLLER_NICENESS = 5  # realtime, outside the robot's loop: see niceness()
# realtime: kecbf/status and sim/ground_truth, only logged, 10 rows a message (100 Hz)
# instead of one a step: two fewer messages a 1 kHz cycle (docs/benchmarks.md measures it)
REALTIME_LOG_ROWS = 10
# [s] wall time the sim waits for its subscribers: the publishers' (60 s) and the other
# stack's (25 s) waits and the announcement period, with room
START_TIMEOUT = 120.0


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


CONFIG_FILES = {"franka_sim": ("sim.yaml", "franka_sim"),
                "impedance_controller": ("controller.yaml", "impedance_controller"),
                "safety_filter": ("filter.yaml", "kecbf_filter")}


def configured(executable: str) -> dict:
    """What a node's config/*.yaml sets (its ros__parameters)."""
    file, node = CONFIG_FILES[executable]
    return read_yaml(config_dir() / file)[node]["ros__parameters"] or {}


def sim_parameters(opts: RunOptions) -> dict:
    """The sim's parameters this run sets beyond its config file (its ``-p`` values, but
    use_sim_time)."""
    from kecbf_ros.bags.recorder import readers_node

    subscribers = 2 if opts.filter == "none" else 3  # controller, recorder (+ filter)
    # the sim starts with the others and waits for the gate: the start checks' time too
    sim_params = dict(robot_parameters(opts).get("sim", {}), **opts.spec.sim, mode=opts.mode,
                      duration=opts.length, wait_for_subscribers=subscribers,
                      start_timeout=START_TIMEOUT, wait_for_nodes=[readers_node()],
                      clock="sim" if opts.mode == "lockstep" else "wall",
                      ground_truth_rows_per_message=log_rows(opts))
    sim_params.setdefault("scenario", "none")
    if opts.scenario == "power_injection":
        sim_params["power"] = float(opts.power)
    sim_params.update(opts.overrides.get("sim", {}))
    return sim_params


def node_parameters(opts: RunOptions) -> dict[str, dict]:
    """Each node's parameters this run sets beyond its config file (its ``-p`` values)."""
    spec = opts.spec
    arm = robot_parameters(opts)
    sim_params = {**sim_parameters(opts), "use_sim_time": False}  # the sim owns the clock
    controller = {**spec.controller, **arm.get("controller", {}),
                  "use_sim_time": uses_sim_time(opts, "impedance_controller"),
                  **opts.overrides.get("controller", {})}
    params = {"franka_sim": sim_params, "impedance_controller": controller}
    if opts.filter != "none":
        params["safety_filter"] = {"use_sim_time": uses_sim_time(opts, "safety_filter"),
                                   **filter_parameters(opts)}
    return params


def robot_parameters(opts: RunOptions) -> dict[str, dict]:
    """What the run's arm (config/robots/NAME.yaml) sets on each node: its URDF, joints,
    frames, home, limits, the FCI-like behaviours it has, the step's move; the plant
    ``ideal`` with no rotor inertia or friction. Nothing for the Panda: the nodes' defaults
    are its (a test checks them against config/robots/panda.yaml)."""
    if opts.robot == "panda":
        return {}
    from kecbf_ros.robots import robot

    r = robot(opts.robot)
    zeros, joints, urdf = [0.0] * r.dof, list(r.joint_names), str(r.urdf)
    controller = dict(urdf_path=urdf, joint_names=joints, ee_frame=r.ee_frame,
                      home=list(r.home), **dict(r.gains))
    if opts.scenario == "step":
        controller.update(square_axis=r.step_axis, square_step=r.step_size)
    return {
        "sim": dict(urdf_path=urdf, joint_names=joints, ee_frame=r.ee_frame,
                    base_frame=r.base_frame, home=list(r.home),
                    torque_limits=list(r.torque_limits), torque_rate_limit=r.torque_rate_limit,
                    command_cutoff_hz=r.command_cutoff_hz, plant="ideal", armature=zeros,
                    joint_damping=zeros, joint_friction=zeros),
        "controller": controller,
        "filter": dict(urdf_path=urdf, joint_names=joints, ee_frame=r.ee_frame,
                       base_frame=r.base_frame, armature=zeros,
                       torque_limits=list(r.torque_limits), velocity_rate_limit=zeros,
                       contact_torque_uncertainty=zeros,
                       robot_command_cutoff=r.command_cutoff_hz,
                       robot_torque_rate_limit=r.torque_rate_limit)}


def node_arguments(opts: RunOptions) -> dict[str, list[str]]:
    """The ``--ros-args`` of each node of the run."""
    cfg = config_dir()
    args = {}
    for executable, params in node_parameters(opts).items():
        args[executable] = ["--ros-args", "--params-file",
                            str(cfg / CONFIG_FILES[executable][0])]
        for k, v in params.items():
            args[executable] += ["-p", f"{k}:={_ros_value(v)}"]
    if opts.filter == "none":  # the controller commands the robot itself
        args["impedance_controller"] += ["-r", f"{NOMINAL_TORQUE}:={TORQUE_COMMAND}"]
    return args


def node_values(opts: RunOptions) -> dict[str, dict]:
    """Every parameter's value of each node as it starts in this run: its table's defaults
    (the sim's with its plant's), its config file, the run's ``-p`` values; each checked
    against its rule (a RunError names the node, the parameter and the rule, as the node
    would refuse it). What ``--transport inprocess`` builds the nodes' objects from."""
    from kecbf_ros.core.impedance import CONTROLLER_PARAMETERS
    from kecbf_ros.core.params import FILTER_PARAMETERS
    from kecbf_ros.errors import InvalidParameter
    from kecbf_ros.param_table import defaults
    from sim_bridge.parameters import PARAMETERS as SIM_PARAMETERS
    from sim_bridge.parameters import resolved

    tables = {"franka_sim": SIM_PARAMETERS, "impedance_controller": CONTROLLER_PARAMETERS,
              "safety_filter": FILTER_PARAMETERS}
    values = {}
    for executable, params in node_parameters(opts).items():
        given = {k: v for k, v in {**configured(executable), **params}.items()
                 if k != "use_sim_time"}
        table = tables[executable]
        known = [p.name for p in table]
        unknown = sorted(set(given) - set(known))
        if unknown:
            raise RunError(f"{executable}: no parameter {unknown[0]!r} (its parameters: "
                           f"{known})")
        try:
            if executable == "franka_sim":
                values[executable] = resolved(given)
            else:
                values[executable] = {**defaults(table), **given}
                for p in table:
                    p.validate(values[executable][p.name])
        except InvalidParameter as err:
            raise RunError(f"{executable}: {err}") from None
    return values


def niceness(opts: RunOptions, node: str) -> int:
    """How much lower than the robot's loop a node runs. In realtime with the filter
    answering every joint state (command_trigger 'state'), the controller is outside the
    loop sim -> filter -> sim: it yields the CPU to it (docs/benchmarks.md).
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
    else then waits, the controller's nominals go stale and the filter brakes
    (docs/benchmarks.md)."""
    return opts.realtime_priority if in_the_robots_loop(opts, node) else 0


def log_rows(opts: RunOptions) -> int:
    """Rows a kecbf/status or sim/ground_truth message carries in this run: one in
    lockstep (a message a step, as the in-process runner writes them), several in
    realtime, where each message a cycle costs the robot's loop."""
    return REALTIME_LOG_ROWS if opts.mode == "realtime" else 1


def filter_parameters(opts: RunOptions) -> dict:
    """Every parameter the filter runs with: the node's defaults, config/filter.yaml, the
    scenario's, the run's options (also stored in the bag, so ``kecbf refilter`` can
    reproduce the run)."""
    from kecbf_ros.core.params import FILTER_PARAMETERS
    from kecbf_ros.param_table import defaults

    configured = read_yaml(config_dir() / "filter.yaml")
    params = defaults(FILTER_PARAMETERS)
    params.update(configured["kecbf_filter"]["ros__parameters"] or {})
    params.update(robot_parameters(opts).get("filter", {}))
    params.update(opts.spec.filter)
    params.update(gamma=float(opts.gamma), k_max=float(opts.limit), solver=opts.solver,
                  interaction_aware=opts.filter == "aware")
    if opts.mode == "realtime":  # in the robot's loop: a command per state, at once
        params["command_trigger"] = "state"
    params["status_rows_per_message"] = log_rows(opts)
    if opts.scenario == "collision":  # the point that meets the body, the body's preset
        params.update(collision_contact(opts))
    params.update(opts.overrides.get("filter", {}))
    return params


def collision_contact(opts: RunOptions) -> dict:
    """The filter's contact row of the collision scenario: the sim's collision_link with
    its collision_region's ISO/TS 15066 preset, on the arm's own effective mass (not ISO's
    reduced mass with the body's): 1/2 m_a s^2 bounds all the arm's point can deliver, the
    body's motion after the impact included, where the reduced mass bounds the pad's
    deformation only (docs/experiments.md, experiment 6). The link and the region are the
    sim's own values (its defaults, config file and this run's), read where the sim reads
    them."""
    from kecbf_ros.errors import InvalidParameter
    from sim_bridge.parameters import resolved

    try:
        sim = resolved({**configured("franka_sim"), **sim_parameters(opts)})
    except InvalidParameter as err:
        raise RunError(f"franka_sim: {err}") from None
    return dict(contact_frames=[sim["collision_link"]],
                contact_body_regions=[sim["collision_region"]], contact_reduced_mass=False)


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
    from kecbf_ros.ros.spinning import init

    classes = node_classes()
    context = rclpy.Context()
    init(context=context, args=[])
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


def node_classes() -> dict:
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
