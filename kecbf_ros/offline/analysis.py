"""A run's data from its bag alone, and the numbers of ``summary.json``."""

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from kecbf_ros.bags.bagfile import RECORDER_METADATA, BagReader
from kecbf_ros.contract import (
    DIAGNOSTICS,
    EXTERNAL_WRENCH,
    GROUND_TRUTH,
    GROUND_TRUTH_FIELDS,
    JOINT_STATES,
    NOMINAL_TORQUE,
    PARAMETER_CHANGE,
    STATUS,
    STATUS_FIELDS,
    TORQUE_COMMAND,
)
from kecbf_ros.errors import BagError, InvalidInput
from kecbf_ros.ros.messages import stamp_to_sec


@dataclass
class RunData:
    """Time series of one run; times [s] (header stamps = sim time), torques [Nm]."""

    joint_t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    q: np.ndarray = field(default_factory=lambda: np.zeros((0, 7)))
    dq: np.ndarray = field(default_factory=lambda: np.zeros((0, 7)))
    nominal_t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    nominal: np.ndarray = field(default_factory=lambda: np.zeros((0, 7)))
    command_t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    # the ground truths' publish times: the sim's wall clock when it sent each [s]
    truth_wall_t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    command: np.ndarray = field(default_factory=lambda: np.zeros((0, 7)))
    status: np.ndarray = field(default_factory=lambda: np.zeros((0, len(STATUS_FIELDS))))
    truth: np.ndarray = field(default_factory=lambda: np.zeros((0, len(GROUND_TRUTH_FIELDS))))
    truth_rows_per_message: int = 1  # the most rows a sim/ground_truth message held
    wrench_t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    wrench: np.ndarray = field(default_factory=lambda: np.zeros((0, 6)))
    sim_diagnostics: dict = field(default_factory=dict)
    # every live parameter change the filter reported, accepted or refused (its
    # /diagnostics): {t [s] like the other times, node, name, value, accepted, reason}
    parameter_changes: list = field(default_factory=list)
    metadata: dict = field(default_factory=dict)

    def metadata_value(self, record: str, key: str, default=None):
        import json

        raw = self.metadata.get(record, {}).get(key)
        return default if raw is None else json.loads(raw)

    def arm_model(self):
        """The arm of the run (ArmModel): the filter's URDF and joints as the bag records
        them, else the run's robot (config/robots/), else the Panda. Made once."""
        if getattr(self, "_arm", None) is None:
            from kecbf_ros.core.robot_model import ArmModel
            from kecbf_ros.robots import robot

            urdf = self.metadata_value("kecbf_filter", "urdf_path")
            joints = self.metadata_value("kecbf_filter", "joint_names")
            if urdf is not None and joints:
                ee = self.metadata_value("kecbf_filter", "ee_frame")
                self._arm = ArmModel(urdf, joints, **({"ee_frame": ee} if ee else {}))
            else:
                arm = robot(self.metadata_value("kecbf_run", "robot", "panda"))
                self._arm = ArmModel(str(arm.urdf), arm.joint_names, ee_frame=arm.ee_frame)
        return self._arm

    def status_field(self, name: str) -> np.ndarray:
        return self.status[:, STATUS_FIELDS.index(name)]

    def truth_field(self, name: str) -> np.ndarray:
        return self.truth[:, GROUND_TRUTH_FIELDS.index(name)]


def _stack(rows, width) -> np.ndarray:
    return np.array(rows, dtype=float).reshape(-1, width) if rows else np.zeros((0, width))


def _stack_blocks(blocks: list[np.ndarray], width: int) -> np.ndarray:
    """``_stack_fields`` of blocks of rows (each (rows, fields)): runs of one field count
    stacked at once."""
    if not blocks:
        return np.full((0, width), np.nan)
    if all(b.shape[1] == width for b in blocks):  # a bag of this version
        return np.vstack(blocks)
    return np.vstack([_stack_fields(b, width) for b in blocks])


def _stack_fields(rows, width) -> np.ndarray:
    """Rows of an append-only field list: a bag from an older version has fewer fields,
    filled with NaN here; fields a newer version appended are cut."""
    out = np.full((len(rows), width), np.nan)
    for i, row in enumerate(rows):
        n = min(len(row), width)
        out[i, :n] = row[:n]
    return out


def load_run(bag_path: str | Path) -> RunData:
    reader = BagReader(bag_path)
    topics = reader.topics()
    run = RunData(metadata=reader.metadata())
    joints, nominal, command, status, truth, wrench = [], [], [], [], [], []
    truth_wall = []
    wanted = [t for t in (JOINT_STATES, NOMINAL_TORQUE, TORQUE_COMMAND,
                          STATUS, GROUND_TRUTH, EXTERNAL_WRENCH,
                          DIAGNOSTICS) if t in topics]
    from kecbf_ros.ros.cdr import JointStateReader, LabelledArrayReader

    states = JointStateReader()  # JointStates read from their bytes: the bulk of a bag
    arrays = {STATUS: LabelledArrayReader(), GROUND_TRUTH: LabelledArrayReader()}
    for msg in reader.messages(wanted):
        if msg.topic in (JOINT_STATES, NOMINAL_TORQUE, TORQUE_COMMAND) and \
                msg.type_name.endswith("JointState"):
            try:
                js = states.read(msg.data)
            except InvalidInput as err:
                raise BagError(f"a JointState on {msg.topic} (log time {msg.log_time_ns} "
                               f"ns) is not valid CDR: {err}") from None
            t = js.stamp_ns * 1e-9
            if msg.topic == JOINT_STATES:
                joints.append((t, *js.position, *js.velocity))
            elif msg.topic == NOMINAL_TORQUE:
                nominal.append((t, *js.effort))
            else:
                command.append((t, *js.effort))
            continue
        if msg.topic in (STATUS, GROUND_TRUTH):  # labelled arrays, read from their bytes
            try:
                rows = arrays[msg.topic].rows(msg.data)
            except InvalidInput as err:
                raise BagError(f"a labelled array on {msg.topic} (log time "
                               f"{msg.log_time_ns} ns) is not valid CDR: {err}") from None
            if msg.topic == STATUS:
                status.append(rows)
            else:
                truth.append(rows)
                # a batch leaves with its last row: the time of the newest step in it
                truth_wall.extend([msg.publish_time_ns * 1e-9] * len(rows))
                run.truth_rows_per_message = max(run.truth_rows_per_message, len(rows))
            continue
        m = msg.decode()
        if msg.topic in (NOMINAL_TORQUE, TORQUE_COMMAND):  # a Float64MultiArray: no stamp
            continue
        if msg.topic == EXTERNAL_WRENCH:
            f, tq = m.wrench.force, m.wrench.torque
            wrench.append((stamp_to_sec(m.header.stamp), f.x, f.y, f.z, tq.x, tq.y, tq.z))
        elif msg.topic == DIAGNOSTICS:
            for s in m.status:
                if s.name.startswith("franka_sim"):
                    run.sim_diagnostics = {kv.key: kv.value for kv in s.values}
                elif s.name == PARAMETER_CHANGE:
                    run.parameter_changes.append(_parameter_change(s))
    dof = (len(joints[0]) - 1) // 2 if joints else 7  # the arm's joints (7: the Panda)
    j = _stack(joints, 1 + 2 * dof)
    run.joint_t, run.q, run.dq = j[:, 0], j[:, 1:1 + dof], j[:, 1 + dof:]
    n = _stack(nominal, 1 + dof)
    run.nominal_t, run.nominal = n[:, 0], n[:, 1:]
    c = _stack(command, 1 + dof)
    run.command_t, run.command = c[:, 0], c[:, 1:]
    run.truth_wall_t = np.array(truth_wall)
    run.status = _stack_blocks(status, len(STATUS_FIELDS))
    run.truth = _stack_blocks(truth, len(GROUND_TRUTH_FIELDS))
    w = _stack(wrench, 7)
    run.wrench_t, run.wrench = w[:, 0], w[:, 1:]
    if run.sim_diagnostics.get("clock") == "wall" and len(run.truth):
        # stamps from the robot's wall clock: times from the first state, as in sim time
        origin = run.truth[0, 0]
        for name in ("joint_t", "nominal_t", "command_t", "wrench_t"):
            setattr(run, name, getattr(run, name) - origin)
        run.truth[:, 0] -= origin
        if len(run.status):
            run.status[:, 0] -= origin
        for change in run.parameter_changes:
            change["t"] -= origin
    return run


def _parameter_change(status) -> dict:
    """One live change from its /diagnostics status (its values are text: the value's
    repr, read back as a Python literal)."""
    import ast

    values = {kv.key: kv.value for kv in status.values}

    def literal(text):
        try:
            return ast.literal_eval(text)
        except (ValueError, SyntaxError):
            return text

    return {"t": float(values.get("stamp_s", "nan")), "node": values.get("node", ""),
            "name": values.get("name", ""), "value": literal(values.get("value", "")),
            "accepted": values.get("accepted") == "True", "reason": values.get("reason", "")}


# Energy above K_max by more than this [J] counts as "above the limit": one millijoule
# absorbs the 1 ms discretisation of a filter that holds K at K_max.
ENERGY_TOLERANCE = 1e-3


def _sim_value(run: RunData, key: str) -> float | None:
    """A number from the sim's last diagnostics in the bag (None if absent or not finite)."""
    try:
        value = float(run.sim_diagnostics.get(key))
    except (TypeError, ValueError):
        return None
    return round(value, 3) if np.isfinite(value) else None


def _sim_count(run: RunData, key: str) -> int | None:
    value = _sim_value(run, key)
    return None if value is None else int(value)


def commands_without_nominal(run: RunData) -> int | None:
    """Commands the filter filtered with no usable nominal while the sim stepped (its
    status's nominal_age -1: braking only). Not counted: the zero torques of a stale state
    (stale_state 1: nothing was filtered; a bag from before that field counts them) and
    those sent after the sim stopped. None for a bag without nominal_age."""
    if not len(run.status) or not len(run.truth):
        return 0
    age = run.status_field("nominal_age")
    if np.isnan(age).all():
        return None
    stepping = run.status_field("stamp_s") <= run.truth_field("stamp_s")[-1]
    filtered = run.status_field("stale_state") != 1.0
    return int(np.count_nonzero((age < 0) & stepping & filtered))


def loop_figures(run: RunData, dt: float = 0.001) -> dict:
    """How well the stack kept the robot's loop: sim seconds per wall second of the
    stepping loop (from the sim's source time of the first and the last ground-truth
    message in the bag, one a step, counting those the recorder lost between them), the
    wall time from a state's publication to the arrival of its command at the sim
    (measured by the sim), and the share of steps whose applied command answers one of
    the two newest states."""
    # a bag from before the recorder wrote its losses counts what it holds
    lost = run.metadata_value(RECORDER_METADATA, "lost_messages", {}).get(GROUND_TRUTH, 0)
    rows = run.truth_rows_per_message  # a lost message held this many steps
    steps = len(run.truth) + int(lost) * rows
    wall = run.truth_wall_t
    # from the first message's to the last's: the steps they close
    first = max(min(rows, len(wall)) - 1, 0)
    span = float(wall[-1] - wall[first]) if len(wall) > 1 else 0.0
    steps -= first
    fresh = _sim_count(run, "fresh_commands")
    sim_steps = _sim_count(run, "steps")
    return {
        "realtime_factor": round((steps - 1) * dt / span, 4) if span > 0 else None,
        "command_latency_ms_p50": _sim_value(run, "command_latency_ms_p50"),
        "command_latency_ms_p99": _sim_value(run, "command_latency_ms_p99"),
        "fresh_command_fraction": round(fresh / sim_steps, 5)
        if fresh is not None and sim_steps else None,
    }


def contact_energies(run: RunData, frames, human_points=None,
                     human_masses=None) -> dict[str, np.ndarray]:
    """Each frame's contact energy [J] at each recorded joint state, recomputed from the bag
    with the links' mass matrix (the paper's K): along the point's own motion, or towards
    ``human_points`` [m] (N, 3) when given (approach only); ``human_masses`` {frame: kg}
    for ISO's reduced mass."""
    from kecbf_ros.core.contact_energy import point_energy

    model = run.arm_model()
    ids = [model.frame_id(f) for f in frames]
    out = {f: np.zeros(len(run.q)) for f in frames}
    for i, (q, dq) in enumerate(zip(run.q, run.dq, strict=True)):
        inverse_mass = np.linalg.inv(model.mass_matrix(q))
        kinematics, _ = model.point_kinematics(q, dq, ids)
        for frame, (p, J, _) in zip(frames, kinematics, strict=True):
            direction = None
            if human_points is not None:
                d = human_points[i] - p
                direction = d / np.linalg.norm(d)
            out[frame][i] = point_energy(J, inverse_mass, dq, direction,
                                         (human_masses or {}).get(frame))
    return out


def travel_time(run: RunData, axis: int, start: float, distance: float,
                fraction: float = 0.9) -> float:
    """Time [s] from ``start`` [s] until the end effector has moved ``fraction`` of
    ``distance`` [m] along base ``axis`` (0 x, 1 y, 2 z) from where it was at ``start``;
    NaN if it never does."""
    after = run.joint_t >= start
    if not np.any(after):
        return float("nan")
    position = run.arm_model().ee_positions(run.q[after])[:, axis]
    moved = (position - position[0]) * np.sign(distance)
    reached = np.flatnonzero(moved >= fraction * abs(distance))
    return float(run.joint_t[after][reached[0]] - start) if len(reached) else float("nan")


def limit_in_force(run: RunData, times: np.ndarray, k_max: float) -> np.ndarray:
    """The K_max [J] in force at each of ``times`` [s]: the one of the newest
    ``kecbf/status`` at or before it (the filter reports the limit each command was
    computed with, so a limit tuned live counts from when it took effect), ``k_max`` before
    the first status or without any."""
    if not len(run.status):
        return np.full(len(times), float(k_max))
    stamps, limits = run.status_field("stamp_s"), run.status_field("k_max")
    order = np.argsort(stamps, kind="stable")
    stamps, limits = stamps[order], limits[order]
    index = np.searchsorted(stamps, times, side="right") - 1
    return np.where(index >= 0, limits[np.clip(index, 0, None)], float(k_max))


def summarize(run: RunData, k_max: float, dt: float = 0.001,
              steady_window: float | None = None) -> dict:
    """Numbers of summary.json from the bag: energies from the plant's ground truth [J],
    powers from the filter's status [W]. The excess is against the K_max in force at each
    step (``limit_in_force``), ``k_max`` [J] being the run's start value."""
    energy = run.truth_field("kinetic_energy") if len(run.truth) else np.zeros(1)
    times = run.truth_field("stamp_s") if len(run.truth) else np.zeros(1)
    limits = limit_in_force(run, times, k_max)
    excess = energy - limits
    out = {
        "steps": int(len(run.truth)),
        "max_kinetic_energy": float(energy.max()),
        "max_energy_excess": float(max(excess.max(), 0.0)),
        "time_above_limit_s": float(np.count_nonzero(excess > ENERGY_TOLERANCE) * dt),
        "energy_tolerance_J": ENERGY_TOLERANCE,
        "min_k_max_in_force": float(limits.min()),
        "k_max_changes": int(np.count_nonzero(np.diff(limits))) if len(limits) > 1 else 0,
        "max_safety_power": float(run.status_field("safety_power").max()) if len(run.status)
        else 0.0,
        "fraction_active": float(run.status_field("active").mean()) if len(run.status) else 0.0,
        "commands": int(len(run.command_t)),
        "commands_without_nominal": commands_without_nominal(run),
        **loop_figures(run, dt),
        "plant": run.sim_diagnostics.get("plant"),
        "missed_commands": _sim_count(run, "missed"),
        "saturated_steps": _sim_count(run, "saturated"),
        "rate_limited_steps": _sim_count(run, "rate_limited"),
        "watchdog_violations": _sim_count(run, "watchdog_violations"),
        # a fault of the robot's (e.g. a second commander), None without
        "robot_fault": None if run.sim_diagnostics.get("robot_fault", "none") == "none"
        else run.sim_diagnostics["robot_fault"],
        "parameter_changes": run.parameter_changes,
    }
    if steady_window:
        t = run.truth_field("stamp_s")
        tail = t >= t[-1] - steady_window
        out["steady_kinetic_energy"] = float(energy[tail].mean())
        out["steady_window_s"] = steady_window
        # Theorem 2 holds for the net unmodelled inflow: what the scenario injects minus
        # what joint friction takes (0 on the ideal plant; NaN in bags without the field)
        injected = float(run.truth_field("disturbance_power")[tail].mean())
        friction = float(np.nan_to_num(run.truth_field("friction_power")[tail]).mean())
        out["steady_friction_power"] = friction
        out["steady_net_power"] = injected + friction
    return out
