"""A run's bag read once, message by message, and handed on in windows of rows: what every
bag tool reduces as it goes (offline/analysis.py, report.py), so that its memory is one
window's, whatever the bag's length."""

from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from kecbf_ros.bags.bagfile import BagReader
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
from kecbf_ros.ros.cdr import JointStateReader, LabelledArrayReader

# Messages per window: about 3 MB of rows at most, and few enough calls into numpy.
WINDOW_MESSAGES = 16384
# What a run's bag is read for, by topic.
RUN_TOPICS = (JOINT_STATES, NOMINAL_TORQUE, TORQUE_COMMAND, STATUS, GROUND_TRUTH,
              EXTERNAL_WRENCH, DIAGNOSTICS)


@dataclass
class Window:
    """The rows of one stretch of a bag, in log-time order; times [s] as stamped (sim
    time, or the robot's wall clock), torques [Nm]. ``joint``: t, q, dq; ``nominal`` and
    ``command``: t, u; ``status`` and ``truth``: their fields (a bag of an older version
    NaN-filled, a newer one's extra fields cut); ``truth_wall``: the publish time [s] of
    each truth row's message; ``wrench``: t, F, tau."""

    joint: np.ndarray
    nominal: np.ndarray
    command: np.ndarray
    status: np.ndarray
    truth: np.ndarray
    truth_wall: np.ndarray
    wrench: np.ndarray
    truth_rows_per_message: int = 1  # the most rows one sim/ground_truth message held
    sim_diagnostics: dict | None = None  # the newest sim diagnostics in the stretch
    parameter_changes: list = field(default_factory=list)


def stack_fields(blocks: list[np.ndarray], width: int) -> np.ndarray:
    """Blocks of rows of an append-only field list, as ``width`` fields: a bag from an
    older version has fewer fields, filled with NaN here; fields a newer one appended are
    cut."""
    if not blocks:
        return np.full((0, width), np.nan)
    if all(b.shape[1] == width for b in blocks):  # a bag of this version
        return np.vstack(blocks)
    out = []
    for b in blocks:
        filled = np.full((len(b), width), np.nan)
        n = min(b.shape[1], width)
        filled[:, :n] = b[:, :n]
        out.append(filled)
    return np.vstack(out)


class _Rows:
    """The messages of the window being read: the 1 kHz streams as their CDR bytes (read
    at once at the window's end, bags/cdr_batch.py), the rest as rows."""

    def __init__(self):
        self.raw = {JOINT_STATES: [], NOMINAL_TORQUE: [], TORQUE_COMMAND: [], STATUS: [],
                    GROUND_TRUTH: []}
        self.log_times = {topic: [] for topic in self.raw}
        self.truth_publish: list[int] = []
        self.wrench, self.sim, self.changes, self.messages = [], None, [], 0

    def window(self) -> Window:
        joint, nominal, command = (self._joint_rows(topic) for topic in (
            JOINT_STATES, NOMINAL_TORQUE, TORQUE_COMMAND))
        status = self._labelled(STATUS)
        truth = self._labelled(GROUND_TRUTH)
        sizes = [len(b) for b in truth]
        return Window(
            joint=joint, nominal=nominal, command=command,
            status=stack_fields(status, len(STATUS_FIELDS)),
            truth=stack_fields(truth, len(GROUND_TRUTH_FIELDS)),
            # a batch leaves with its last row: the time of the newest step in it
            truth_wall=np.repeat(np.asarray(self.truth_publish, dtype=np.int64) * 1e-9,
                                 sizes) if sizes else np.zeros(0),
            wrench=self._wrenches(), truth_rows_per_message=max(sizes, default=1),
            sim_diagnostics=self.sim, parameter_changes=self.changes)

    def _wrenches(self) -> np.ndarray:
        from kecbf_ros.bags.cdr_batch import read_wrenches

        try:
            return read_wrenches(self.wrench)
        except Exception as err:  # noqa: BLE001 - rclpy raises several kinds on bad CDR
            raise BagError(f"a WrenchStamped on {EXTERNAL_WRENCH} is not valid CDR: "
                           f"{err}") from err

    def _joint_rows(self, topic: str) -> np.ndarray:
        from kecbf_ros.bags.cdr_batch import read_joint_states

        messages = self.raw[topic]
        if not messages:
            return np.zeros((0, 0))
        try:
            stamps, position, velocity, effort = read_joint_states(messages)
        except InvalidInput:
            self._name_the_bad_one(topic, JointStateReader().read, "a JointState")
            raise
        t = (stamps * 1e-9)[:, None]
        if topic == JOINT_STATES:
            return np.hstack([t, position, velocity])
        return np.hstack([t, effort])

    def _labelled(self, topic: str) -> list[np.ndarray]:
        from kecbf_ros.bags.cdr_batch import read_labelled_arrays

        try:
            return read_labelled_arrays(self.raw[topic])
        except InvalidInput:
            self._name_the_bad_one(topic, LabelledArrayReader().rows, "a labelled array")
            raise

    def _name_the_bad_one(self, topic: str, read, what: str) -> None:
        for cdr, log_time in zip(self.raw[topic], self.log_times[topic], strict=True):
            try:
                read(cdr)
            except InvalidInput as err:
                raise BagError(f"{what} on {topic} (log time {log_time} ns) is not valid "
                               f"CDR: {err}") from None


def iter_windows(bag: str | Path | BagReader, topics: Iterable[str] = RUN_TOPICS,
                 messages: int = WINDOW_MESSAGES) -> Iterator[Window]:
    """The bag's rows on ``topics`` in windows of at most ``messages`` messages (the last
    may be empty). BagError naming the message where the CDR is not valid."""
    reader = bag if isinstance(bag, BagReader) else BagReader(bag)
    present = reader.topics()
    rows = _Rows()
    for msg in reader.messages([t for t in topics if t in present]):
        topic = msg.topic
        if topic in rows.raw and (topic in (STATUS, GROUND_TRUTH)
                                  or msg.type_name.endswith("JointState")):
            rows.raw[topic].append(msg.data)
            rows.log_times[topic].append(msg.log_time_ns)
            if topic == GROUND_TRUTH:
                rows.truth_publish.append(msg.publish_time_ns)
        elif topic == EXTERNAL_WRENCH:
            rows.wrench.append(msg.data)
        elif topic == DIAGNOSTICS:
            for s in msg.decode().status:
                if s.name.startswith("franka_sim"):
                    rows.sim = {kv.key: kv.value for kv in s.values}
                elif s.name == PARAMETER_CHANGE:
                    rows.changes.append(parameter_change(s))
        # a Float64MultiArray nominal or command has no stamp: not a row
        rows.messages += 1
        if rows.messages >= messages:
            yield rows.window()
            rows = _Rows()
    yield rows.window()


def parameter_change(status) -> dict:
    """One live change from its /diagnostics status (its values are text: the value's
    repr, read back as a Python literal): {t [s], node, name, value, accepted, reason}."""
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
