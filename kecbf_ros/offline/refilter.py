"""``kecbf refilter``: the filter re-run offline on a recorded bag, to tune gamma and K_max
before touching the robot. Each command goes through the node's own cycle
(ros/filter_cycle.py: the same step, output gate, fallbacks and status rows as the node),
with the inputs the node matched to it, which the recorded status says.

Each recorded command answered one joint state (same stamp) or was the node's zero torque
for a stale state (its status's ``stale_state``; stamped with the node's clock). The
re-filtered command is computed from that state, the nominal torque the node filtered (the
recorded status's ``nominal_age`` says which: with ``command_trigger`` 'state' the newest
one, usually a cycle older; in a bag without the field, the nominal of the same stamp),
zero if there was none (the node then braked only), and, interaction-aware, the external
estimate the node used (the status's ``external_age``; in a bag without it, or one recorded
agnostic, the newest not newer than the state), and with contact rows the person's point the
node aimed at (``human_point_age``, the same way). A stale state's zero torque is kept as it was
(the robot applied it: the rate-limit condition and the predictor remember it). With the
recording's parameters the replay reproduces the recorded commands.

The bag is read once, as it streams by, and the replay written as it goes: what is held
is the last few seconds of inputs (offline/replay_inputs.py), whatever the bag's length."""

from pathlib import Path

import numpy as np

from kecbf_ros.bags.bagfile import BagReader
from kecbf_ros.contract import (
    JOINT_STATES,
    PANDA_EE_FRAME,
    PANDA_JOINTS,
    PANDA_TORQUE_RATE_LIMIT,
    ROBOT_DESCRIPTION,
    STATUS,
    STATUS_FIELDS,
    TORQUE_COMMAND,
    labelled_rows,
)
from kecbf_ros.core.contact_energy import energy_ratio
from kecbf_ros.core.params import FILTER_PARAMETERS, FilterParams
from kecbf_ros.core.robot_model import ArmModel
from kecbf_ros.errors import BagError
from kecbf_ros.offline.progress import Progress
from kecbf_ros.offline.replay_inputs import RecordedCommand, RecordedInputs
from kecbf_ros.offline.replay_output import Comparison, ReplayOutput
from kecbf_ros.param_table import defaults
from kecbf_ros.paths import panda_urdf_path
from kecbf_ros.ros.filter_cycle import FilterCycle
from kecbf_ros.ros.input_matching import Compute, JointStateSample

# [s] of stamps an input is kept behind the newest command replayed, at least
HORIZON_S = 1.0


def recorded_parameters(reader: BagReader) -> dict:
    """The filter parameters of the recording: the bag's kecbf_filter metadata (bags of
    ``kecbf run``), else what the status messages tell (gamma, k_max, aware; and where the
    bag has the fields, command_delay, the hold condition (a hold energy) and the rate
    limit's condition)."""
    meta = reader.metadata_values("kecbf_filter")
    if meta:
        return meta
    first, aware, hold = None, False, False

    def field(name, row):  # None in a bag older than the field
        i = STATUS_FIELDS.index(name)
        return row[i] if i < len(row) else None

    for m in reader.messages([STATUS]):  # streamed: what the rows say, not the rows
        for row in labelled_rows(m.decode()):
            first = row if first is None else first
            aware = aware or field("external_power", row) != 0.0
            hold = hold or bool(field("hold_energy", row))
    if first is None:
        raise BagError("the bag has neither kecbf_filter metadata nor kecbf/status: give "
                       "--gamma and --k-max")
    found = dict(gamma=field("gamma", first), k_max=field("k_max", first),
                 interaction_aware=aware)
    if field("command_delay", first) is not None:  # the compensation's fields
        found.update(command_delay=field("command_delay", first), hold_condition=hold)
    if (rate := field("torque_rate_limit", first)) is not None:
        found.update(rate_limit_condition=rate > 0.0, robot_torque_rate_limit=rate)
    return found


# What a recording ran with where it does not say: every compensation off (a bag recorded
# before one existed ran without it).
UNSTATED = {"command_delay": 0.0, "hold_condition": False, "rate_limit_condition": False}

def _robot_description(reader: BagReader) -> str:
    """The URDF a recording holds on /robot_description, else the package's Panda's."""
    if ROBOT_DESCRIPTION in reader.topics():
        for msg in reader.messages([ROBOT_DESCRIPTION]):
            return msg.decode().data
    return panda_urdf_path().read_text()


def contact_metadata(params: FilterParams) -> dict:
    """The contact parameters of ``params`` as the node's parameters."""
    points = params.contact_points
    regions = [p.region for p in points]
    given = {"contact_frames": [p.frame for p in points],
             "contact_reduced_mass": any(p.human_mass is not None for p in points),
             "contact_torque_uncertainty": list(params.contact_torque_uncertainty)}
    if points and all(regions):
        return {**given, "contact_body_regions": regions, "contact_energy_limits": []}
    return {**given, "contact_energy_limits": [p.limit for p in points],
            "contact_body_regions": []}


def _as_node_parameters(recorded: dict, frames, limits, regions, reduced_mass) -> dict:
    """The recording's filter parameters under the node's names (a refiltered bag's
    ``torque_rate_limit`` [Nm/s] read back as rate_limit_condition with
    robot_torque_rate_limit; a compensation it does not name: off); contact parameters
    given replace all of the recording's."""
    values = dict(recorded)
    if "torque_rate_limit" in values and "rate_limit_condition" not in values:
        rate = float(values.pop("torque_rate_limit"))
        values.update(rate_limit_condition=rate > 0.0, robot_torque_rate_limit=rate)
    values = {**UNSTATED, **values}
    given = dict(zip(("contact_frames", "contact_energy_limits", "contact_body_regions",
                      "contact_reduced_mass"), (frames, limits, regions, reduced_mass),
                     strict=True))
    if any(x is not None for x in given.values()):
        values.update(given)
    return values


def refilter(bag, out, gamma=None, k_max=None, solver=None, interaction_aware=None,
             command_delay=None, hold_condition=None, torque_rate_limit=None,
             plot: bool = True,
             contact_frames=None, contact_energy_limits=None, contact_body_regions=None,
             contact_reduced_mass=None, progress: bool = False) -> dict:
    """Re-run the filter on a bag; parameters not given are the recording's (a recording
    older than the compensation ran without it). ``command_delay`` [s]: replay as if the
    commands acted that late (the predictor's horizon); ``hold_condition``: on or off;
    ``torque_rate_limit`` [Nm/s]: the robot's rate limit the condition holds for. An
    ``out`` that is neither ``.csv`` nor ``.mcap`` gets ``.mcap`` appended, so that standard
    readers recognise the file. ``contact_*``: the filter node's contact parameters; any
    one given replaces the recording's contact configuration (frames needed); the
    recorded ``kecbf/human_point`` is used as the node would. ``progress``: a progress
    bar on stderr."""
    reader = BagReader(bag)
    topics = reader.topics()
    for needed in (JOINT_STATES, TORQUE_COMMAND):
        if needed not in topics:
            raise BagError(f"{bag} has no {needed} (it has {sorted(topics)})")
    recorded = recorded_parameters(reader)
    values = _as_node_parameters(recorded, contact_frames, contact_energy_limits,
                                 contact_body_regions, contact_reduced_mass)
    given = dict(gamma=gamma, k_max=k_max, solver=solver or None,
                 interaction_aware=interaction_aware, command_delay=command_delay,
                 hold_condition=hold_condition)
    values.update({k: v for k, v in given.items() if v is not None})
    if torque_rate_limit is not None:
        values.update(rate_limit_condition=torque_rate_limit > 0.0,
                      robot_torque_rate_limit=torque_rate_limit)
    params = FilterParams.from_node_parameters(values).validate()
    external_input = recorded.get("external_input", "wrench")
    recorded_aware = bool(recorded.get("interaction_aware", False))
    recorded_contacts = bool(recorded.get("contact_frames"))
    fresh_ns = int(float(recorded.get("state_timeout", 0.01)) * 1e9)  # as the node
    human_timeout_ns = int(float(recorded.get("human_point_timeout", 0.5)) * 1e9)

    model = ArmModel(recorded.get("urdf_path", ""), recorded.get("joint_names", PANDA_JOINTS),
                     ee_frame=recorded.get("ee_frame", PANDA_EE_FRAME),
                     armature=recorded.get("armature", 0.0))
    # the node's own cycle (its gate, its fallbacks, its status rows), on the bag's clock
    clock = [0]
    cycle = FilterCycle(model, _cycle_values(values, params), lambda: clock[0])
    out = Path(out)
    if out.suffix not in (".csv", ".mcap"):
        out = out.with_name(out.name + ".mcap")
    # inputs are kept while a command can ask for them: longer than any age the node takes
    timeouts = [float(recorded.get(k, 0.0)) for k in (
        "state_timeout", "nominal_timeout", "external_timeout", "human_point_timeout")]
    inputs = RecordedInputs(external_input, int(max(HORIZON_S, 2 * max(timeouts)) * 1e9))
    replay = _Replay(cycle, clock, params, inputs, fresh_ns, human_timeout_ns,
                     recorded_aware, recorded_contacts)
    comparison = Comparison() if plot else None
    tally = _Tally(params, comparison)
    bar = Progress("kecbf refilter", reader.message_count(), enabled=progress)
    with ReplayOutput(out, _robot_description(reader), model, _metadata(bag, params)) \
            as output:
        for n, msg in enumerate(reader.messages(RecordedInputs.topics)):
            stamp, value = inputs.add(msg)
            if comparison is not None:
                comparison.seen(msg.topic, stamp, value)
            for command in inputs.ready():
                tally.add(command, replay.command(command), output, inputs)
            if n % 4096 == 4095:
                bar.update(n + 1)
        for command in inputs.ready(final=True):
            tally.add(command, replay.command(command), output, inputs)
        output.view_states(inputs, None)
    bar.done()
    summary = {
        "source": str(bag), "output": str(out), "commands": tally.commands,
        "stale_state_zero_torques": tally.stale_zeros,  # kept as they were, not in ``out``
        "commands_without_state": tally.without_state,  # their states are not in the bag
        "gamma": params.gamma, "k_max": params.k_max, "solver": params.solver,
        "interaction_aware": params.interaction_aware,
        "command_delay": params.command_delay, "hold_condition": params.hold_condition,
        "torque_rate_limit": params.torque_rate_limit,
        "max_abs_diff_to_recorded_Nm": tally.max_diff,
        "robot_view": output.view_error or "ok",
        "max_kinetic_energy_J": tally.max_energy,
        "max_safety_power_W": tally.max_power,
        "fraction_active": float(tally.active / tally.commands) if tally.commands else None,
        "faults": cycle.stats["faults"],
        # a bag cut off (its writer killed): where it stopped being readable (None: whole)
        "bag_cut": reader.cut,
    }
    if params.contact_points:
        summary["contact_points"] = contact_metadata(params)
        summary["max_contact_energy_ratio"] = tally.max_contact_ratio
    if comparison is not None and tally.commands:
        summary["plot"] = str(comparison.plot(out, params))
    return summary


class _Replay:
    """Each recorded command replayed through the node's cycle with the inputs the node
    used for it (the module docstring says which)."""

    def __init__(self, cycle: FilterCycle, clock: list, params: FilterParams,
                 inputs: RecordedInputs, fresh_ns: int, human_timeout_ns: int,
                 recorded_aware: bool, recorded_contacts: bool):
        self.cycle, self.clock, self.params, self.inputs = cycle, clock, params, inputs
        self.fresh_ns, self.human_timeout_ns = fresh_ns, human_timeout_ns
        self.recorded_aware, self.recorded_contacts = recorded_aware, recorded_contacts
        self.source = "wrench" if inputs.external_input == "wrench" else "joint_torques"

    def command(self, rc: RecordedCommand):
        """The re-filtered command (a FilterCycle command), or 'stale' (a stale state's
        braking command, kept as it was: the robot applied it, the rate-limit condition and
        the predictor remember it) or 'without_state' (the recorder lost its state)."""
        cycle, inputs, stamp = self.cycle, self.inputs, rc.stamp
        if rc.stale or (rc.stale is None and stamp not in inputs.states):
            cycle.filter.record_command(stamp * 1e-9, rc.torque)
            return "stale"
        if stamp not in inputs.states:
            return "without_state"
        q, dq = inputs.states[stamp]
        u_nom, age = inputs.nominal(stamp, rc.nominal_age)
        cycle.inputs.external.pop(self.source, None)
        if self.params.interaction_aware:  # the estimate the node used, or the newest fresh
            i = inputs.by_age(inputs.external, stamp, rc.external_age, self.fresh_ns,
                              self.recorded_aware)
            if i is not None:
                cycle.inputs.external[self.source] = (inputs.external.stamps[i],
                                                      inputs.external.values[i])
        cycle.inputs.human_point = None
        if self.params.contact_points and len(inputs.humans):  # the point the node aimed at
            i = inputs.by_age(inputs.humans, stamp, rc.human_age, self.human_timeout_ns,
                              self.recorded_contacts)
            if i is not None:
                cycle.inputs.human_point = (inputs.humans.stamps[i], inputs.humans.values[i])
        # what the node decided to compute for this command, through the node's own step
        state = JointStateSample(stamp, q, dq)
        cycle.inputs.state, self.clock[0] = state, stamp
        nominal_stamp = None if u_nom is None else stamp - round(age * 1e9)
        return cycle.compute(Compute(state, u_nom, "nominal" if u_nom is not None
                                     else "stale_nominal", nominal_stamp))


class _Tally:
    """The replay's figures, counted as the commands go by (and each written out)."""

    def __init__(self, params: FilterParams, comparison=None):
        self.params, self.comparison = params, comparison
        self.commands = self.stale_zeros = self.without_state = 0
        self.active = 0.0
        self.max_diff = self.max_energy = self.max_power = self.max_contact_ratio = None

    def add(self, rc: RecordedCommand, command, output, inputs: RecordedInputs) -> None:
        if command == "stale":
            self.stale_zeros += 1
            return
        if command == "without_state":
            self.without_state += 1
            return
        row = command.status
        self.commands += 1
        self.max_diff = _larger(self.max_diff, float(np.max(np.abs(command.torque -
                                                                    rc.torque))))
        self.max_energy = _larger(self.max_energy, _field(row, "kinetic_energy"))
        self.max_power = _larger(self.max_power, _field(row, "safety_power"))
        self.active += _field(row, "active")
        if self.params.contact_points:
            self.max_contact_ratio = _larger(self.max_contact_ratio, energy_ratio(
                _field(row, "contact_energy"), _field(row, "contact_energy_limit")))
        output.write(rc.stamp, command, inputs)
        if self.comparison is not None:
            self.comparison.replayed(rc.stamp, command)


def _larger(current, value):
    """max as Python's max over the values in order gives it."""
    return value if current is None or value > current else current


def _field(row, name: str) -> float:
    return row[STATUS_FIELDS.index(name)]


def _metadata(bag, params: FilterParams) -> dict:
    """The replay bag's metadata records: what it replayed, and the filter's parameters
    under the node's names (as a run's bag, read back by from_node_parameters)."""
    return {
        "kecbf_refilter": {
            "source": str(bag), "gamma": params.gamma, "k_max": params.k_max,
            "solver": params.solver, "interaction_aware": params.interaction_aware,
            "command_delay": params.command_delay, "hold_condition": params.hold_condition,
            "torque_rate_limit": params.torque_rate_limit},
        "kecbf_filter": {
            "gamma": params.gamma, "k_max": params.k_max, "solver": params.solver,
            "interaction_aware": params.interaction_aware,
            "command_delay": params.command_delay, "hold_condition": params.hold_condition,
            "control_period": params.control_period,
            "rate_limit_condition": params.torque_rate_limit > 0.0,
            "robot_torque_rate_limit": params.torque_rate_limit or PANDA_TORQUE_RATE_LIMIT,
            "torque_limits": list(params.torque_limits),
            "velocity_rate_limit": list(params.velocity_rate_limit),
            **contact_metadata(params)},
    }


def _cycle_values(values: dict, params: FilterParams) -> dict:
    """The node's parameters for the replay's cycle: the node's defaults, the recording's
    (and the replay's) values, no delay estimate (an advisory figure, not a command)."""
    return {**defaults(FILTER_PARAMETERS), **values,
            "gravity_compensated": params.gravity_compensated,
            "estimate_command_delay": False}
