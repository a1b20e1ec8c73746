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
recording's parameters the replay reproduces the recorded commands."""

import bisect
import csv
from pathlib import Path

import numpy as np

from kecbf_ros.bags.bagfile import BagReader, BagWriter
from kecbf_ros.bags.robot_view import RobotViewWriter
from kecbf_ros.contract import (
    EXTERNAL_JOINT_TORQUES,
    EXTERNAL_WRENCH,
    HUMAN_POINT,
    JOINT_STATES,
    NOMINAL_TORQUE,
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
from kecbf_ros.errors import BagError, InvalidInput
from kecbf_ros.param_table import defaults
from kecbf_ros.paths import panda_urdf_path
from kecbf_ros.ros.filter_cycle import FilterCycle
from kecbf_ros.ros.input_matching import Compute, JointStateSample
from kecbf_ros.ros.messages import joint_state, labelled_array, ns_to_stamp, stamp_to_ns


def recorded_parameters(reader: BagReader) -> dict:
    """The filter parameters of the recording: the bag's kecbf_filter metadata (bags of
    ``kecbf run``), else what the status messages tell (gamma, k_max, aware; and where the
    bag has the fields, command_delay, the hold condition (a hold energy) and the rate
    limit's condition)."""
    meta = reader.metadata_values("kecbf_filter")
    if meta:
        return meta
    status = [row for m in reader.messages([STATUS]) for row in labelled_rows(m.decode())]
    if not status:
        raise BagError("the bag has neither kecbf_filter metadata nor kecbf/status: give "
                       "--gamma and --k-max")
    first = status[0]

    def field(name, row=first):  # None in a bag older than the field
        i = STATUS_FIELDS.index(name)
        return row[i] if i < len(row) else None

    aware = any(field("external_power", row) != 0.0 for row in status)
    found = dict(gamma=field("gamma"), k_max=field("k_max"), interaction_aware=aware)
    if field("command_delay") is not None:  # the compensation's fields
        found.update(command_delay=field("command_delay"),
                     hold_condition=any(field("hold_energy", row) for row in status))
    if (rate := field("torque_rate_limit")) is not None:
        found.update(rate_limit_condition=rate > 0.0, robot_torque_rate_limit=rate)
    return found


# What a recording ran with where it does not say: every compensation off (a bag recorded
# before one existed ran without it).
UNSTATED = {"command_delay": 0.0, "hold_condition": False, "rate_limit_condition": False}

MATCH_TOLERANCE_NS = 10_000  # a status's float stamp [s] against the ns stamps (wall clock)


def _robot_description(reader: BagReader) -> str:
    """The URDF a recording holds on /robot_description, else the package's Panda's."""
    if ROBOT_DESCRIPTION in reader.topics():
        for msg in reader.messages([ROBOT_DESCRIPTION]):
            return msg.decode().data
    return panda_urdf_path().read_text()


def _nearest(stamps: list, wanted: int) -> int | None:
    """Index of the stamp [ns] of the sorted ``stamps`` nearest ``wanted``, if within
    MATCH_TOLERANCE_NS."""
    j = bisect.bisect_left(stamps, wanted)
    close = [k for k in (j - 1, j) if 0 <= k < len(stamps)
             and abs(stamps[k] - wanted) <= MATCH_TOLERANCE_NS]
    return min(close, key=lambda k: abs(stamps[k] - wanted), default=None)


def _recorded_statuses(statuses: list):
    """``f(command stamp [ns]) -> (nominal_age [s], stale_state, external_age [s],
    human_point_age [s])`` from
    the recorded kecbf/status rows (``statuses``, in the order sent): what
    the status the node published with that command says (the one not yet taken nearest
    its stamp, the first sent of equal ones: a stale state's zero torque is stamped with the
    node's clock, which may equal a state's stamp or come within microseconds of it); None
    for a field the bag predates or a command without a status."""
    fields = [STATUS_FIELDS.index(name) for name in ("nominal_age", "stale_state",
                                                     "external_age", "human_point_age")]
    rows = sorted(((round(row[0] * 1e9), n), row) for n, row in enumerate(statuses))
    stamps = [stamp for (stamp, _), _ in rows]
    taken = [False] * len(rows)

    def status_for(stamp: int):
        j = bisect.bisect_left(stamps, stamp - MATCH_TOLERANCE_NS)
        close = []
        while j < len(rows) and stamps[j] <= stamp + MATCH_TOLERANCE_NS:
            if not taken[j]:
                close.append(j)
            j += 1
        if not close:
            return None, None, None, None
        # the nearest (a float stamp is within ~0.1 us of its own), then the first sent
        j = min(close, key=lambda k: (abs(stamps[k] - stamp), rows[k][0][1]))
        taken[j] = True
        row = rows[j][1]
        age, stale, external_age, human_age = (row[i] if len(row) > i else None
                                               for i in fields)
        return age, None if stale is None else bool(stale), external_age, human_age

    return status_for


def _nominal_filtered(nominals: dict, nominal_stamps: list, stamp: int, age):
    """``(u_nom [Nm] or None, age [s])``: the nominal torque the node filtered for the state
    at ``stamp`` [ns] and how much older than it it is, from the status's nominal_age
    (None: a bag without the field, the nominal of the same stamp); (None, -1) for braking
    only."""
    if age is None:
        u = nominals.get(stamp)
        return (u, 0.0) if u is not None else (None, -1.0)
    if age < 0.0:
        return None, -1.0
    k = _nearest(nominal_stamps, stamp - round(age * 1e9))
    return (None, -1.0) if k is None else (nominals[nominal_stamps[k]], age)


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
             contact_reduced_mass=None) -> dict:
    """Re-run the filter on a bag; parameters not given are the recording's (a recording
    older than the compensation ran without it). ``command_delay`` [s]: replay as if the
    commands acted that late (the predictor's horizon); ``hold_condition``: on or off;
    ``torque_rate_limit`` [Nm/s]: the robot's rate limit the condition holds for. An
    ``out`` that is neither ``.csv`` nor ``.mcap`` gets ``.mcap`` appended, so that standard
    readers recognise the file. ``contact_*``: the filter node's contact parameters; any
    one given replaces the recording's contact configuration (frames needed); the
    recorded ``kecbf/human_point`` is used as the node would."""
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

    states, nominals, commands = {}, {}, []
    state_names = ()
    wrench_stamps, wrenches = [], []
    human_stamps, humans = [], []
    statuses = []
    for msg in reader.messages([JOINT_STATES, NOMINAL_TORQUE,
                                TORQUE_COMMAND, EXTERNAL_WRENCH,
                                EXTERNAL_JOINT_TORQUES, HUMAN_POINT, STATUS]):
        m = msg.decode()
        if msg.topic == STATUS:  # no header: its stamp is its first field
            statuses.extend(labelled_rows(m))
            continue
        stamp = stamp_to_ns(m.header.stamp)
        if msg.topic == JOINT_STATES:
            states[stamp] = (np.array(m.position), np.array(m.velocity))
            state_names = state_names or tuple(m.name)
        elif msg.topic == NOMINAL_TORQUE:
            nominals.setdefault(stamp, np.array(m.effort))
        elif msg.topic == TORQUE_COMMAND:
            commands.append((stamp, np.array(m.effort)))
        elif msg.topic == EXTERNAL_WRENCH and external_input == "wrench":
            f, t = m.wrench.force, m.wrench.torque
            wrench_stamps.append(stamp)
            wrenches.append(("wrench", np.array([f.x, f.y, f.z, t.x, t.y, t.z])))
        elif msg.topic == HUMAN_POINT:
            human_stamps.append(stamp)
            humans.append(np.array([m.point.x, m.point.y, m.point.z]))
        elif msg.topic == EXTERNAL_JOINT_TORQUES and external_input == "joint_torques":
            wrench_stamps.append(stamp)
            wrenches.append(("torque", np.array(m.effort)))
    status_for = _recorded_statuses(statuses)
    nominal_stamps = sorted(nominals)
    order = np.argsort(wrench_stamps, kind="stable")
    wrench_stamps = [wrench_stamps[i] for i in order]
    wrenches = [wrenches[i] for i in order]
    order = np.argsort(human_stamps, kind="stable")  # sorted for bisect, as the wrenches
    human_stamps = [human_stamps[i] for i in order]
    humans = [humans[i] for i in order]

    model = ArmModel(recorded.get("urdf_path", ""), recorded.get("joint_names", PANDA_JOINTS),
                     ee_frame=recorded.get("ee_frame", PANDA_EE_FRAME),
                     armature=recorded.get("armature", 0.0))
    # the node's own cycle (its gate, its fallbacks, its status rows), on the bag's clock
    clock = [0]
    cycle = FilterCycle(model, _cycle_values(values, params), lambda: clock[0])
    core = cycle.filter
    out = Path(out)
    if out.suffix not in (".csv", ".mcap"):
        out = out.with_name(out.name + ".mcap")
    rows, diffs = [], []
    new_commands = []
    view_error = None
    without_state = stale_zeros = 0
    source = "wrench" if external_input == "wrench" else "joint_torques"
    for stamp, recorded_u in commands:
        recorded_age, stale, external_age, human_age = status_for(stamp)
        if stale or (stale is None and stamp not in states):
            # the node's braking command for a stale state: nothing to re-filter, but the
            # robot applied it (the rate-limit condition and the predictor remember it)
            core.record_command(stamp * 1e-9, recorded_u)
            stale_zeros += 1
            continue
        if stamp not in states:  # its state is not in the bag (the recorder lost it)
            without_state += 1
            continue
        q, dq = states[stamp]
        u_nom, age = _nominal_filtered(nominals, nominal_stamps, stamp, recorded_age)
        cycle.inputs.external.pop(source, None)
        if params.interaction_aware:
            if recorded_aware and external_age is not None:  # the estimate the node used
                i = None if external_age == -1.0 else \
                    _nearest(wrench_stamps, stamp - round(external_age * 1e9))
            else:  # an older bag, or aware only in the replay: the newest, if fresh
                i = bisect.bisect_right(wrench_stamps, stamp) - 1
                i = i if i >= 0 and stamp - wrench_stamps[i] <= fresh_ns else None
            if i is not None:
                cycle.inputs.external[source] = (wrench_stamps[i], wrenches[i][1])
        cycle.inputs.human_point = None
        if params.contact_points and human_stamps:
            if recorded_contacts and human_age is not None:  # the point the node aimed at
                i = None if human_age == -1.0 else \
                    _nearest(human_stamps, stamp - round(human_age * 1e9))
            else:  # an older bag, or contact rows only in the replay: the newest, if fresh
                i = bisect.bisect_right(human_stamps, stamp) - 1
                i = i if i >= 0 and stamp - human_stamps[i] <= human_timeout_ns else None
            if i is not None:
                cycle.inputs.human_point = (human_stamps[i], humans[i])
        # what the node decided to compute for this command, through the node's own step
        state = JointStateSample(stamp, q, dq)
        cycle.inputs.state, clock[0] = state, stamp
        nominal_stamp = None if u_nom is None else stamp - round(age * 1e9)
        command = cycle.compute(Compute(state, u_nom, "nominal" if u_nom is not None
                                        else "stale_nominal", nominal_stamp))
        row = command.status
        new_commands.append((stamp, command))
        diffs.append(float(np.max(np.abs(command.torque - recorded_u))))
        rows.append((stamp * 1e-9, row, command.torque))

    if out.suffix == ".csv":
        with open(out, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow([*STATUS_FIELDS, *[f"u{j + 1}" for j in range(model.dof)]])
            for _, row, torque in rows:
                w.writerow([*row, *torque])
    else:
        with BagWriter(out) as writer:
            # the arm, for viewers: the recording's description (else the Panda's) and
            # /tf from the recorded states, in time order with the commands
            view = RobotViewWriter(writer, _robot_description(reader))
            view_states = sorted(states)
            for stamp, command in [*new_commands, (None, None)]:
                while view_states and (stamp is None or view_states[0] <= stamp):
                    at = view_states.pop(0)
                    try:
                        view.on_joint_state(at, state_names, states[at][0], at)
                    except InvalidInput as err:  # not this URDF's joints: no /tf
                        view_error, view_states = str(err), []
                if stamp is None:
                    break
                writer.write_message(TORQUE_COMMAND, joint_state(
                    model.joint_names, ns_to_stamp(stamp), effort=command.torque), stamp)
                writer.write_message(STATUS, labelled_array(STATUS_FIELDS, command.status),
                                     stamp)
            writer.add_metadata("kecbf_refilter", {
                "source": str(bag), "gamma": params.gamma, "k_max": params.k_max,
                "solver": params.solver, "interaction_aware": params.interaction_aware,
                "command_delay": params.command_delay,
                "hold_condition": params.hold_condition,
                "torque_rate_limit": params.torque_rate_limit})
            writer.add_metadata("kecbf_filter", {
                "gamma": params.gamma, "k_max": params.k_max, "solver": params.solver,
                "interaction_aware": params.interaction_aware,
                "command_delay": params.command_delay, "hold_condition": params.hold_condition,
                "control_period": params.control_period,
                # the node's names, as a run's bag (read back by from_node_parameters)
                "rate_limit_condition": params.torque_rate_limit > 0.0,
                "robot_torque_rate_limit": params.torque_rate_limit or PANDA_TORQUE_RATE_LIMIT,
                "torque_limits": list(params.torque_limits),
                "velocity_rate_limit": list(params.velocity_rate_limit),
                **contact_metadata(params)})
    summary = {
        "source": str(bag), "output": str(out), "commands": len(new_commands),
        "stale_state_zero_torques": stale_zeros,  # kept as they were, not in ``out``
        "commands_without_state": without_state,  # their states are not in the bag
        "gamma": params.gamma, "k_max": params.k_max, "solver": params.solver,
        "interaction_aware": params.interaction_aware,
        "command_delay": params.command_delay, "hold_condition": params.hold_condition,
        "torque_rate_limit": params.torque_rate_limit,
        "max_abs_diff_to_recorded_Nm": max(diffs) if diffs else None,
        "robot_view": view_error or "ok",
        "max_kinetic_energy_J": max((_field(r, "kinetic_energy") for _, r, _ in rows),
                                    default=None),
        "max_safety_power_W": max((_field(r, "safety_power") for _, r, _ in rows),
                                  default=None),
        "fraction_active": float(np.mean([_field(r, "active") for _, r, _ in rows]))
        if rows else None,
        "faults": cycle.stats["faults"],
    }
    if params.contact_points:
        summary["contact_points"] = contact_metadata(params)
        summary["max_contact_energy_ratio"] = max(
            (energy_ratio(_field(r, "contact_energy"), _field(r, "contact_energy_limit"))
             for _, r, _ in rows), default=None)
    if plot and rows:
        summary["plot"] = str(_plot(bag, rows, commands, params, out))
    return summary


def _field(row, name: str) -> float:
    return row[STATUS_FIELDS.index(name)]


def _cycle_values(values: dict, params: FilterParams) -> dict:
    """The node's parameters for the replay's cycle: the node's defaults, the recording's
    (and the replay's) values, no delay estimate (an advisory figure, not a command)."""
    return {**defaults(FILTER_PARAMETERS), **values,
            "gravity_compensated": params.gravity_compensated,
            "estimate_command_delay": False}


def _plot(bag, rows, commands, params, out: Path) -> Path:
    from kecbf_ros.offline.analysis import load_run
    from kecbf_ros.offline.plots import plt

    run = load_run(bag)
    t_new = np.array([t for t, _, _ in rows])
    fig, axes = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    if len(run.command):
        axes[0].plot(run.command_t, np.linalg.norm(run.command, axis=1), label="recorded |u|")
    axes[0].plot(t_new, [np.linalg.norm(u) for _, _, u in rows], "--",
                 label="re-filtered |u|")
    if len(run.nominal):
        axes[0].plot(run.nominal_t, np.linalg.norm(run.nominal, axis=1), ":", label="|u_nom|")
    axes[0].set_ylabel("torque norm [Nm]")
    if len(run.status):
        axes[1].plot(run.status_field("stamp_s"), run.status_field("k_max"), "r:",
                     label="recorded K_max")
    axes[1].plot(t_new, [_field(r, "kinetic_energy") for _, r, _ in rows],
                 label="K (recorded states)")
    axes[1].axhline(params.k_max, color="m", ls="--", label=f"new K_max {params.k_max:g} J")
    axes[1].set_ylabel("kinetic energy [J]")
    if len(run.status):
        axes[2].plot(run.status_field("stamp_s"), run.status_field("safety_power"),
                     label="recorded safety power")
    axes[2].plot(t_new, [_field(r, "safety_power") for _, r, _ in rows], "--",
                 label=f"re-filtered (gamma {params.gamma:g})")
    axes[2].set(ylabel="power [W]", xlabel="time [s]")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    axes[0].set_title("recorded vs re-filtered (open loop: the states are the recorded ones)")
    path = out.with_name(out.stem + "_comparison.png")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
