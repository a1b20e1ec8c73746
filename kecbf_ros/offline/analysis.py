"""A run's data from its bag alone, and the numbers of ``summary.json``."""

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from kecbf_ros.bags.bagfile import BagReader
from kecbf_ros.contract import GROUND_TRUTH_FIELDS, JOINT_STATES, STATUS_FIELDS
from kecbf_ros.offline.run_summary import ENERGY_TOLERANCE, RunSummary
from kecbf_ros.offline.windows import Window, iter_windows

__all__ = ["ENERGY_TOLERANCE", "RunData", "load_run", "summarize"]


def arm_model_of(metadata: dict):
    """The arm of a run (ArmModel) from its bag's metadata: the filter's URDF and joints as
    the bag records them, else the run's robot (config/robots/), else the Panda."""
    import json

    from kecbf_ros.core.robot_model import ArmModel
    from kecbf_ros.robots import robot

    def value(record, key, default=None):
        raw = metadata.get(record, {}).get(key)
        return default if raw is None else json.loads(raw)

    urdf, joints = value("kecbf_filter", "urdf_path"), value("kecbf_filter", "joint_names")
    if urdf is not None and joints:
        ee = value("kecbf_filter", "ee_frame")
        return ArmModel(urdf, joints, **({"ee_frame": ee} if ee else {}))
    arm = robot(value("kecbf_run", "robot", "panda"))
    return ArmModel(str(arm.urdf), arm.joint_names, ee_frame=arm.ee_frame)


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
        """The arm of the run (arm_model_of its metadata). Made once."""
        if getattr(self, "_arm", None) is None:
            self._arm = arm_model_of(self.metadata)
        return self._arm

    def window(self) -> Window:
        """The whole run as one window (run_summary.py reduces it as a bag's)."""
        return Window(
            joint=np.column_stack([self.joint_t, self.q, self.dq]),
            nominal=np.column_stack([self.nominal_t, self.nominal]),
            command=np.column_stack([self.command_t, self.command]),
            status=self.status, truth=self.truth, truth_wall=self.truth_wall_t,
            wrench=np.column_stack([self.wrench_t, self.wrench]),
            truth_rows_per_message=self.truth_rows_per_message,
            sim_diagnostics=self.sim_diagnostics,
            parameter_changes=self.parameter_changes)

    def status_field(self, name: str) -> np.ndarray:
        return self.status[:, STATUS_FIELDS.index(name)]

    def truth_field(self, name: str) -> np.ndarray:
        return self.truth[:, GROUND_TRUTH_FIELDS.index(name)]


def load_run(bag_path: str | Path) -> RunData:
    """The whole run in memory (its windows joined): for the figures of the experiments
    and the sweep, whose runs last seconds. The bag tools reduce the windows instead
    (run_summary.py, report.py), in memory that does not grow with the bag."""
    reader = BagReader(bag_path)
    run = RunData(metadata=reader.metadata())
    windows = list(iter_windows(reader))
    dof = next(((w.joint.shape[1] - 1) // 2 for w in windows if len(w.joint)), 7)

    def joined(name, width):
        blocks = [getattr(w, name) for w in windows if len(getattr(w, name))]
        return np.vstack(blocks) if blocks else np.zeros((0, width))

    j = joined("joint", 1 + 2 * dof)
    run.joint_t, run.q, run.dq = j[:, 0], j[:, 1:1 + dof], j[:, 1 + dof:]
    n = joined("nominal", 1 + dof)
    run.nominal_t, run.nominal = n[:, 0], n[:, 1:]
    c = joined("command", 1 + dof)
    run.command_t, run.command = c[:, 0], c[:, 1:]
    run.truth_wall_t = np.concatenate([w.truth_wall for w in windows])
    run.status = np.vstack([w.status for w in windows])
    run.truth = np.vstack([w.truth for w in windows])
    w = joined("wrench", 7)
    run.wrench_t, run.wrench = w[:, 0], w[:, 1:]
    run.truth_rows_per_message = max(w.truth_rows_per_message for w in windows)
    for window in windows:
        if window.sim_diagnostics is not None:
            run.sim_diagnostics = window.sim_diagnostics
        run.parameter_changes.extend(window.parameter_changes)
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


def summarize(run: RunData, k_max: float, dt: float = 0.001,
              steady_window: float | None = None) -> dict:
    """summary.json's figures of a run in memory (run_summary.RunSummary, fed the run as
    one window): energies [J], powers [W], against the K_max in force at each step,
    ``k_max`` [J] the run's start value."""
    summary = RunSummary(k_max, dt, steady_window, run.metadata)
    summary.add(run.window())
    return summary.result()


def commands_without_nominal(run: RunData) -> int | None:
    """Commands the filter filtered with no usable nominal while the sim stepped (its
    status's nominal_age -1: braking only). Not counted: the zero torques of a stale state
    (stale_state 1: nothing was filtered; a bag from before that field counts them) and
    those sent after the sim stopped. None for a bag without nominal_age."""
    return summarize(run, float("nan"))["commands_without_nominal"]


def contact_energies(run: RunData, frames, human_points=None,
                     human_masses=None) -> dict[str, np.ndarray]:
    """Each frame's contact energy [J] at each recorded joint state of ``run``
    (point_energies)."""
    return point_energies(run.arm_model(), run.q, run.dq, frames, human_points,
                          human_masses)


def point_energies(model, q: np.ndarray, dq: np.ndarray, frames, human_points=None,
                   human_masses=None) -> dict[str, np.ndarray]:
    """Each frame's contact energy [J] at each joint state (q [rad], dq [rad/s]: (n, dof)),
    recomputed with the links' mass matrix (the paper's K): along the point's own motion,
    or towards ``human_points`` [m] (n, 3) when given (approach only); ``human_masses``
    {frame: kg} for ISO's reduced mass."""
    from kecbf_ros.core.contact_energy import point_energy

    ids = [model.frame_id(f) for f in frames]
    out = {f: np.zeros(len(q)) for f in frames}
    for i, (qi, dqi) in enumerate(zip(q, dq, strict=True)):
        inverse_mass = np.linalg.inv(model.mass_matrix(qi))
        kinematics, _ = model.point_kinematics(qi, dqi, ids)
        for frame, (p, J, _) in zip(frames, kinematics, strict=True):
            direction = None
            if human_points is not None:
                d = human_points[i] - p
                direction = d / np.linalg.norm(d)
            out[frame][i] = point_energy(J, inverse_mass, dqi, direction,
                                         (human_masses or {}).get(frame))
    return out


class ContactPeaks:
    """Each contact point's peak energy [J] along its motion over a run's joint states,
    reduced window by window. ``points``: ContactPoints (core/contact_energy.py)."""

    topics = (JOINT_STATES,)

    def __init__(self, model, points):
        self.model, self.points = model, points
        self.peaks = {p.frame: -np.inf for p in points}
        self.states = 0

    def add(self, w: Window) -> None:
        if not len(w.joint):
            return
        dof = (w.joint.shape[1] - 1) // 2
        energies = point_energies(self.model, w.joint[:, 1:1 + dof], w.joint[:, 1 + dof:],
                                  [p.frame for p in self.points],
                                  human_masses={p.frame: p.human_mass for p in self.points})
        for frame, values in energies.items():
            self.peaks[frame] = float(np.max([self.peaks[frame], values.max()]))  # NaN stays
        self.states += len(w.joint)

    def peak(self, frame: str) -> float:
        return self.peaks[frame] if self.states else 0.0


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
