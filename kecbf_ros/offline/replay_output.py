"""What ``kecbf refilter`` writes as it replays: the re-filtered commands and status rows
(an MCAP bag with the arm's view, or a CSV table), and its comparison figure from
envelopes of the recorded and the re-filtered series (offline/envelope.py)."""

import csv
from pathlib import Path

import numpy as np

from kecbf_ros.bags.bagfile import BagWriter
from kecbf_ros.bags.robot_view import RobotViewWriter
from kecbf_ros.contract import NOMINAL_TORQUE, STATUS, STATUS_FIELDS, TORQUE_COMMAND
from kecbf_ros.errors import InvalidInput
from kecbf_ros.offline.envelope import Envelope
from kecbf_ros.ros.cdr import SerializedJointStateWriter, SerializedLabelledArrayWriter

_ENERGY, _POWER, _K_MAX = (STATUS_FIELDS.index(n) for n in (
    "kinetic_energy", "safety_power", "k_max"))


class ReplayOutput:
    """The replay's file: ``out`` ending in .csv (a row per command: the status fields,
    then the torque) or .mcap (the commands and status rows, the recording's URDF
    ``description`` and /tf from the recorded states in time order with the commands,
    and ``metadata`` records)."""

    def __init__(self, out: Path, description: str, model, metadata: dict):
        self.out, self.model, self.metadata = out, model, metadata
        self.view_error = None
        if out.suffix == ".csv":
            self._file = open(out, "w", newline="")  # noqa: SIM115 - closed in close()
            self._csv = csv.writer(self._file)
            self._csv.writerow([*STATUS_FIELDS, *[f"u{j + 1}" for j in range(model.dof)]])
            self._writer = self._view = None
        else:
            self._csv = None
            self._writer = BagWriter(out)
            self._view = RobotViewWriter(self._writer, description)
            # the node's own encoders: each message's bytes from a template
            self._command_cdr = SerializedJointStateWriter(model.joint_names, ("effort",))
            self._status_cdr = SerializedLabelledArrayWriter(STATUS_FIELDS)
            self._topics_added = False

    def write(self, stamp: int, command, inputs) -> None:
        """The re-filtered ``command`` at ``stamp`` [ns]; before it, in the bag, the arm at
        every recorded state up to its stamp (``inputs``: RecordedInputs)."""
        if self._csv is not None:
            self._csv.writerow([*command.status, *command.torque])
            return
        self.view_states(inputs, stamp)
        if not self._topics_added:
            self._writer.add_topic(TORQUE_COMMAND, "sensor_msgs/msg/JointState")
            self._writer.add_topic(STATUS, "std_msgs/msg/Float64MultiArray")
            self._topics_added = True
        self._writer.write(TORQUE_COMMAND, self._command_cdr.fill(stamp, command.torque),
                           stamp)
        self._writer.write(STATUS, self._status_cdr.fill(command.status), stamp)

    def view_states(self, inputs, stamp: int | None) -> None:
        """/tf of the recorded states not yet drawn up to ``stamp`` [ns] (None: all)."""
        if self._view is None:
            return
        for at in inputs.viewed_up_to(stamp):
            if self.view_error is not None:
                continue
            try:
                self._view.on_joint_state(at, inputs.state_names, inputs.states[at][0], at)
            except InvalidInput as err:  # not this URDF's joints: no /tf
                self.view_error = str(err)

    def close(self) -> None:
        if self._csv is not None:
            self._file.close()
        elif not self._writer.closed:
            for name, values in self.metadata.items():
                self._writer.add_metadata(name, values)
            self._writer.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class Comparison:
    """The recorded and the re-filtered series of the comparison figure, as envelopes:
    |u| [Nm], |u_nom|, K and K_max [J], the safety power [W]; times [s] as stamped."""

    def __init__(self):
        self.recorded_u, self.new_u, self.nominal = Envelope(), Envelope(), Envelope()
        self.recorded_k_max, self.energy = Envelope(), Envelope()
        self.recorded_power, self.new_power = Envelope(), Envelope()

    def seen(self, topic: str, stamp: int | None, value) -> None:
        """A recorded message, as RecordedInputs.add read it: ``stamp`` [ns], ``value``
        its effort [Nm] (a torque) or its rows (a status)."""
        if topic in (TORQUE_COMMAND, NOMINAL_TORQUE) and stamp is not None:
            series = self.recorded_u if topic == TORQUE_COMMAND else self.nominal
            series.add_one(stamp * 1e-9, float(np.linalg.norm(value)))
        elif topic == STATUS:
            rows = np.array(value, dtype=float)
            if rows.ndim == 2 and rows.shape[1] > max(_K_MAX, _POWER):
                self.recorded_k_max.add(rows[:, 0], rows[:, _K_MAX])
                self.recorded_power.add(rows[:, 0], rows[:, _POWER])

    def replayed(self, stamp: int, command) -> None:
        t = stamp * 1e-9
        self.new_u.add_one(t, float(np.linalg.norm(command.torque)))
        self.energy.add_one(t, command.status[_ENERGY])
        self.new_power.add_one(t, command.status[_POWER])

    def plot(self, out: Path, params) -> Path:
        from kecbf_ros.offline.plots import plt

        fig, axes = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
        if len(self.recorded_u):
            axes[0].plot(*self.recorded_u.line(), label="recorded |u|")
        axes[0].plot(*self.new_u.line(), "--", label="re-filtered |u|")
        if len(self.nominal):
            axes[0].plot(*self.nominal.line(), ":", label="|u_nom|")
        axes[0].set_ylabel("torque norm [Nm]")
        if len(self.recorded_k_max):
            axes[1].plot(*self.recorded_k_max.line(), "r:", label="recorded K_max")
        axes[1].plot(*self.energy.line(), label="K (recorded states)")
        axes[1].axhline(params.k_max, color="m", ls="--",
                        label=f"new K_max {params.k_max:g} J")
        axes[1].set_ylabel("kinetic energy [J]")
        if len(self.recorded_power):
            axes[2].plot(*self.recorded_power.line(), label="recorded safety power")
        axes[2].plot(*self.new_power.line(), "--",
                     label=f"re-filtered (gamma {params.gamma:g})")
        axes[2].set(ylabel="power [W]", xlabel="time [s]")
        for ax in axes:
            ax.grid(alpha=0.3)
            ax.legend(loc="upper right", fontsize=8)
        axes[0].set_title("recorded vs re-filtered (open loop: the states are the recorded "
                          "ones)")
        path = out.with_name(out.stem + "_comparison.png")
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)
        return path
