"""What ``kecbf refilter`` pairs with each recorded command, read as the bag streams by: the
state of its stamp, the nominal the node filtered, the external estimate and the person's
point it used, and the status it published with the command (refilter.py says which, from
the status's ages).

Each input is kept only as long as a command can still ask for it: ``horizon_ns`` of
stamps behind the newest command replayed (longer than any age the node accepts). A
command is replayed once the bag has moved ``LAG_NS`` of log time past it (its own status
and inputs are then in), so what is held does not grow with the bag."""

import bisect
import heapq
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from kecbf_ros.contract import (
    EXTERNAL_JOINT_TORQUES,
    EXTERNAL_WRENCH,
    HUMAN_POINT,
    JOINT_STATES,
    NOMINAL_TORQUE,
    STATUS,
    STATUS_FIELDS,
    TORQUE_COMMAND,
)
from kecbf_ros.errors import BagError, InvalidInput
from kecbf_ros.ros.cdr import JointStateReader, LabelledArrayReader
from kecbf_ros.ros.messages import stamp_to_ns

MATCH_TOLERANCE_NS = 10_000  # a status's float stamp [s] against the ns stamps (wall clock)
# Log time after which a command's status and inputs are all in the bag: the recorder logs
# each topic as it receives it, and a starved controller's nominal was seen logged after
# the filter's status of the next state (so no earlier sign is trusted).
LAG_NS = 5_000_000_000
_AGES = [STATUS_FIELDS.index(name) for name in ("nominal_age", "stale_state",
                                                 "external_age", "human_point_age")]


def nearest(stamps: list, wanted: int) -> int | None:
    """Index of the stamp [ns] of the sorted ``stamps`` nearest ``wanted``, if within
    MATCH_TOLERANCE_NS."""
    j = bisect.bisect_left(stamps, wanted)
    close = [k for k in (j - 1, j) if 0 <= k < len(stamps)
             and abs(stamps[k] - wanted) <= MATCH_TOLERANCE_NS]
    return min(close, key=lambda k: abs(stamps[k] - wanted), default=None)


class Stamped:
    """Values by stamp [ns], sorted (equal stamps in arrival order), trimmed from the
    oldest."""

    def __init__(self):
        self.stamps: list[int] = []
        self.values: list = []

    def add(self, stamp: int, value) -> None:
        if not self.stamps or stamp >= self.stamps[-1]:
            self.stamps.append(stamp)
            self.values.append(value)
        else:  # after its equals: the order a stable sort gives
            j = bisect.bisect_right(self.stamps, stamp)
            self.stamps.insert(j, stamp)
            self.values.insert(j, value)

    def trim(self, before: int) -> None:
        k = bisect.bisect_left(self.stamps, before)
        if k:
            del self.stamps[:k], self.values[:k]

    def __len__(self) -> int:
        return len(self.stamps)


@dataclass
class RecordedCommand:
    """A recorded command [Nm] at ``stamp`` [ns], and what its status says: the ages [s]
    of the nominal, the external estimate and the person's point the node used (None: a
    bag without the field or a command without a status), and whether it was a stale
    state's braking command."""

    stamp: int
    torque: np.ndarray
    nominal_age: float | None
    stale: bool | None
    external_age: float | None
    human_age: float | None


class RecordedInputs:
    """The bag's inputs as they stream by (``add`` each decoded message, in log order) and
    the commands ready to replay (``ready``)."""

    topics = (JOINT_STATES, NOMINAL_TORQUE, TORQUE_COMMAND, EXTERNAL_WRENCH,
              EXTERNAL_JOINT_TORQUES, HUMAN_POINT, STATUS)

    def __init__(self, external_input: str, horizon_ns: int, lag_ns: int = LAG_NS):
        self.external_input, self.horizon_ns, self.lag_ns = external_input, horizon_ns, lag_ns
        self.states: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.state_order: deque[int] = deque()  # states by arrival, to trim
        self.unviewed: list[int] = []  # a heap of the state stamps not yet given to the view
        self.state_names: tuple = ()
        self.nominals: dict[int, np.ndarray] = {}
        self.nominal_stamps: list[int] = []
        self.external, self.humans = Stamped(), Stamped()
        # statuses by (stamp [ns], arrival), with whether a command has taken each
        self.status_keys: list[tuple[int, int]] = []
        self.status_rows: list = []
        self.taken: list[bool] = []
        self.arrivals = 0
        self.commands: deque[tuple[int, int, np.ndarray]] = deque()  # log time, stamp, u
        self.newest_state = -1
        self.log_time = 0
        self._states, self._arrays = JointStateReader(), LabelledArrayReader()

    def held(self) -> int:
        """How many inputs are held now (bounded by the horizon, whatever the bag)."""
        return len(self.states) + len(self.nominal_stamps) + len(self.external) + \
            len(self.humans) + len(self.status_keys) + len(self.commands)

    def add(self, msg) -> tuple[int | None, object]:
        """A BagMessage, in log order; returns what it held for the figure: its stamp [ns]
        and its effort [Nm] (a torque), or None and its rows (a status). The 1 kHz streams
        are read from their bytes (ros/cdr.py), the rest decoded by rclpy."""
        self.log_time = msg.log_time_ns
        topic = msg.topic
        if topic == STATUS:  # no header: its stamp is its first field
            rows = self._read(msg, self._arrays.rows).tolist()
            for row in rows:
                key = (round(row[0] * 1e9), self.arrivals)
                self.arrivals += 1
                j = bisect.bisect_right(self.status_keys, key)
                self.status_keys.insert(j, key)
                self.status_rows.insert(j, row)
                self.taken.insert(j, False)
            return None, rows
        if topic in (JOINT_STATES, NOMINAL_TORQUE, TORQUE_COMMAND) and \
                msg.type_name.endswith("JointState"):
            js = self._read(msg, self._states.read)
            stamp = js.stamp_ns
            if topic == JOINT_STATES:
                if stamp not in self.states:
                    self.state_order.append(stamp)
                    heapq.heappush(self.unviewed, stamp)
                self.states[stamp] = (np.array(js.position), np.array(js.velocity))
                self.newest_state = max(self.newest_state, stamp)
                self.state_names = self.state_names or tuple(js.name)
            elif topic == NOMINAL_TORQUE:
                if stamp not in self.nominals:
                    self.nominals[stamp] = np.array(js.effort)
                    bisect.insort(self.nominal_stamps, stamp)
            else:
                self.commands.append((msg.log_time_ns, stamp, np.array(js.effort)))
            return stamp, js.effort
        if topic in (NOMINAL_TORQUE, TORQUE_COMMAND):  # a Float64MultiArray: no stamp
            return None, None
        m = msg.decode()
        stamp = stamp_to_ns(m.header.stamp)
        if topic == EXTERNAL_WRENCH and self.external_input == "wrench":
            f, t = m.wrench.force, m.wrench.torque
            self.external.add(stamp, np.array([f.x, f.y, f.z, t.x, t.y, t.z]))
        elif topic == EXTERNAL_JOINT_TORQUES and self.external_input == "joint_torques":
            self.external.add(stamp, np.array(m.effort))
        elif topic == HUMAN_POINT:
            self.humans.add(stamp, np.array([m.point.x, m.point.y, m.point.z]))
        return stamp, None

    @staticmethod
    def _read(msg, read):
        try:
            return read(msg.data)
        except InvalidInput as err:
            raise BagError(f"a {msg.type_name} message on {msg.topic} (log time "
                           f"{msg.log_time_ns} ns) is not valid CDR: {err}") from None

    def ready(self, final: bool = False) -> Iterator[RecordedCommand]:
        """The recorded commands whose status and inputs are all in (every one left, at the
        end), in the bag's order, each with what its status says."""
        while self.commands:
            log_time, stamp, torque = self.commands[0]
            if not final and self.log_time < log_time + self.lag_ns:
                return
            self.commands.popleft()
            yield RecordedCommand(stamp, torque, *self._status_for(stamp))
            self._trim(stamp - self.horizon_ns)

    def _status_for(self, stamp: int):
        """What the status the node published with the command at ``stamp`` says: the one
        not yet taken nearest its stamp, the first sent of equal ones (a stale state's zero
        torque is stamped with the node's clock, which may equal a state's stamp or come
        within microseconds of it)."""
        keys = self.status_keys
        j = bisect.bisect_left(keys, (stamp - MATCH_TOLERANCE_NS, -1))
        close = []
        while j < len(keys) and keys[j][0] <= stamp + MATCH_TOLERANCE_NS:
            if not self.taken[j]:
                close.append(j)
            j += 1
        if not close:
            return None, None, None, None
        # the nearest (a float stamp is within ~0.1 us of its own), then the first sent
        j = min(close, key=lambda k: (abs(keys[k][0] - stamp), keys[k][1]))
        self.taken[j] = True
        row = self.status_rows[j]
        age, stale, external_age, human_age = (row[i] if len(row) > i else None
                                               for i in _AGES)
        return age, None if stale is None else bool(stale), external_age, human_age

    def _trim(self, before: int) -> None:
        """Forget what no command can ask for any more: stamps before ``before`` [ns]."""
        while self.state_order and self.state_order[0] < before and \
                (not self.unviewed or self.unviewed[0] > self.state_order[0]):
            self.states.pop(self.state_order.popleft(), None)
        k = bisect.bisect_left(self.nominal_stamps, before)
        for s in self.nominal_stamps[:k]:
            del self.nominals[s]
        del self.nominal_stamps[:k]
        self.external.trim(before)
        self.humans.trim(before)
        k = bisect.bisect_left(self.status_keys, (before, -1))
        if k:
            del self.status_keys[:k], self.status_rows[:k], self.taken[:k]

    def nominal(self, stamp: int, age):
        """``(u_nom [Nm] or None, age [s])``: the nominal torque the node filtered for the
        state at ``stamp`` [ns] and how much older than it it is, from the status's
        nominal_age (None: a bag without the field, the nominal of the same stamp);
        (None, -1) for braking only."""
        if age is None:
            u = self.nominals.get(stamp)
            return (u, 0.0) if u is not None else (None, -1.0)
        if age < 0.0:
            return None, -1.0
        k = nearest(self.nominal_stamps, stamp - round(age * 1e9))
        return (None, -1.0) if k is None else (self.nominals[self.nominal_stamps[k]], age)

    def by_age(self, series: Stamped, stamp: int, age, fresh_ns: int, recorded: bool):
        """Index in ``series`` of the input the node used for the command at ``stamp``: the
        one ``age`` [s] older, where the recording says (``recorded``; -1: none), else the
        newest not newer than it, if within ``fresh_ns``."""
        if recorded and age is not None:
            return None if age == -1.0 else nearest(series.stamps, stamp - round(age * 1e9))
        i = bisect.bisect_right(series.stamps, stamp) - 1
        return i if i >= 0 and stamp - series.stamps[i] <= fresh_ns else None

    def viewed_up_to(self, stamp: int | None) -> Iterator[int]:
        """The state stamps not yet given to the view up to ``stamp`` (None: all), sorted;
        also those a horizon older than the newest state (a bag whose commands stopped)."""
        if stamp is not None:
            stamp = max(stamp, self.newest_state - self.horizon_ns)
        while self.unviewed and (stamp is None or self.unviewed[0] <= stamp):
            yield heapq.heappop(self.unviewed)
