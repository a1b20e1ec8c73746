"""The numbers of ``summary.json``, reduced from a run's bag window by window
(offline/windows.py): what it holds does not grow with the bag.

Fed the whole run as one window (``summarize``, a RunData) or the bag in windows of any
size (``summarize_bag``), it gives the same numbers to the last digit (test_long_bags.py):
every figure is a count, a max, or a mean of rows it keeps (the steady window's), and the
K_max in force at each ground truth is resolved once every status up to its stamp has been
read. A status stamped more than ``LATE_STATUS_S`` behind the newest ground truth when it
arrives in the bag is taken from then on only (a filter that stalled that long: counted in
``statuses_out_of_order`` when it also goes back in time)."""

import json
from pathlib import Path

import numpy as np

from kecbf_ros.bags.bagfile import RECORDER_METADATA, BagReader
from kecbf_ros.contract import (
    DIAGNOSTICS,
    GROUND_TRUTH,
    GROUND_TRUTH_FIELDS,
    STATUS,
    STATUS_FIELDS,
    TORQUE_COMMAND,
)
from kecbf_ros.offline.windows import Window, iter_windows

# Energy above K_max by more than this [J] counts as "above the limit": one millijoule
# absorbs the 1 ms discretisation of a filter that holds K at K_max.
ENERGY_TOLERANCE = 1e-3
# How far [s of stamps] a ground truth waits for the statuses up to its stamp.
LATE_STATUS_S = 1.0
# The first ground truths' publish times kept for the realtime factor (a batch of the
# realtime sim holds far fewer rows).
WALL_HEAD = 1024

_S = {name: STATUS_FIELDS.index(name) for name in (
    "stamp_s", "k_max", "safety_power", "active", "nominal_age", "stale_state")}
_T = {name: GROUND_TRUTH_FIELDS.index(name) for name in (
    "stamp_s", "kinetic_energy", "disturbance_power", "friction_power")}


def _nan_max(a: float | None, b: float) -> float:
    """max that propagates NaN, as numpy's max over the whole column does."""
    if a is None:
        return b
    return float("nan") if np.isnan(a) or np.isnan(b) else max(a, b)


def _differs(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a != b elementwise, NaN equal to NaN (a limit that is NaN throughout is one)."""
    return ~((a == b) | (np.isnan(a) & np.isnan(b)))


class LimitInForce:
    """The K_max in force at a time: the newest status's at or before it (its breakpoints:
    where the limit changed, a few per run), ``default`` [J] before the first."""

    def __init__(self, default: float):
        self.default = float(default)
        self.stamps: list[float] = []
        self.limits: list[float] = []
        self.newest = -np.inf  # the newest status stamp read [s]
        self.out_of_order = 0

    def add(self, stamps: np.ndarray, limits: np.ndarray) -> None:
        if not len(stamps):
            return
        order = np.argsort(stamps, kind="stable")
        stamps, limits = stamps[order], limits[order]
        if stamps[0] < self.newest:
            self.out_of_order += int(np.count_nonzero(stamps < self.newest))
        previous = np.r_[self.limits[-1] if self.limits else np.nan, limits[:-1]]
        changed = _differs(limits, previous)
        if not self.limits:
            changed[0] = True
        self.stamps.extend(stamps[changed].tolist())
        self.limits.extend(limits[changed].tolist())
        self.newest = max(self.newest, float(stamps[-1]))

    def at(self, times: np.ndarray) -> np.ndarray:
        if not self.stamps:
            return np.full(len(times), self.default)
        index = np.searchsorted(np.asarray(self.stamps), times, side="right") - 1
        return np.where(index >= 0, np.asarray(self.limits)[np.clip(index, 0, None)],
                        self.default)


class RunSummary:
    """summary.json's figures of a run, fed its windows in bag order. ``k_max`` [J]: the
    run's start value; ``dt`` [s] the sim's step; ``steady_window`` [s]: the tail the
    power-injection figures average over (None: none)."""

    topics = (STATUS, GROUND_TRUTH, TORQUE_COMMAND, DIAGNOSTICS)

    def __init__(self, k_max: float, dt: float = 0.001, steady_window: float | None = None,
                 metadata: dict | None = None):
        self.dt, self.steady_window = dt, steady_window
        self.metadata = metadata or {}
        self.limit = LimitInForce(k_max)
        self.statuses = self.truths = self.commands = 0
        self.active_sum = 0.0
        self.max_safety_power: float | None = None
        self.max_energy: float | None = None
        # ground truths waiting for the statuses up to their stamp: stamp [s], K [J]
        self.pending = np.zeros((0, 2))
        self.max_excess, self.above, self.min_limit = -np.inf, 0, np.inf
        self.limit_changes, self.last_limit = 0, None
        self.tail = np.zeros((0, 4))  # the steady window's rows: stamp, K, injected, friction
        self.newest_truth = -np.inf
        self.last_truth: float | None = None
        self.first_truth: float | None = None
        # commands filtered without a nominal, and those not yet known to precede the
        # sim's last step (their stamps [s])
        self.without_nominal, self.unconfirmed = 0, np.zeros(0)
        self.any_nominal_age = False
        self.wall_head, self.wall_last, self.walls = np.zeros(0), None, 0
        self.rows_per_message = 1
        self.sim_diagnostics: dict = {}
        self.parameter_changes: list = []

    def held(self) -> int:
        """How many rows the summary holds now: bounded by the windows', whatever the bag."""
        return len(self.pending) + len(self.tail) + len(self.unconfirmed) + \
            len(self.wall_head) + len(self.limit.stamps)

    def add(self, w: Window) -> None:
        self.commands += len(w.command)
        self.rows_per_message = max(self.rows_per_message, w.truth_rows_per_message)
        if w.sim_diagnostics is not None:
            self.sim_diagnostics = w.sim_diagnostics
        self.parameter_changes.extend(w.parameter_changes)
        if len(w.status):
            self._add_status(w.status)
        if len(w.truth):
            self._add_truth(w.truth, w.truth_wall)
        self._resolve(final=False)

    def _add_status(self, status: np.ndarray) -> None:
        self.statuses += len(status)
        self.active_sum += float(np.sum(status[:, _S["active"]]))
        self.max_safety_power = _nan_max(self.max_safety_power,
                                         float(np.max(status[:, _S["safety_power"]])))
        self.limit.add(status[:, _S["stamp_s"]], status[:, _S["k_max"]])
        age, stale = status[:, _S["nominal_age"]], status[:, _S["stale_state"]]
        self.any_nominal_age |= bool((~np.isnan(age)).any())
        braking = (age < 0) & (stale != 1.0)
        self.unconfirmed = np.r_[self.unconfirmed, status[braking, _S["stamp_s"]]]

    def _add_truth(self, truth: np.ndarray, wall: np.ndarray) -> None:
        stamps, energy = truth[:, _T["stamp_s"]], truth[:, _T["kinetic_energy"]]
        self.truths += len(truth)
        self.max_energy = _nan_max(self.max_energy, float(np.max(energy)))
        self.pending = np.vstack([self.pending, np.column_stack([stamps, energy])])
        if self.first_truth is None:
            self.first_truth = float(stamps[0])
        self.last_truth = float(stamps[-1])
        self.newest_truth = max(self.newest_truth, float(np.max(stamps)))
        if self.steady_window:
            rows = truth[:, [_T["stamp_s"], _T["kinetic_energy"], _T["disturbance_power"],
                             _T["friction_power"]]]
            tail = np.vstack([self.tail, rows])
            self.tail = tail[tail[:, 0] >= self.newest_truth - self.steady_window]
        if len(wall):
            if len(self.wall_head) < WALL_HEAD:
                self.wall_head = np.r_[self.wall_head, wall[:WALL_HEAD - len(self.wall_head)]]
            self.wall_last = float(wall[-1])
            self.walls += len(wall)
        # braking commands up to the sim's newest step are counted
        confirmed = self.unconfirmed <= self.newest_truth
        self.without_nominal += int(np.count_nonzero(confirmed))
        self.unconfirmed = self.unconfirmed[~confirmed]

    def _resolve(self, final: bool) -> None:
        """The limit in force at the waiting ground truths whose statuses have all been
        read (all of them at the end), in the order the bag holds them."""
        if not len(self.pending):
            return
        if final:
            n = len(self.pending)
        else:
            ready = (self.pending[:, 0] < self.limit.newest) | \
                (self.pending[:, 0] < self.newest_truth - LATE_STATUS_S)
            n = len(ready) if ready.all() else int(np.argmin(ready))
        if n == 0:
            return
        rows, self.pending = self.pending[:n], self.pending[n:]
        self._count(rows[:, 0], rows[:, 1])

    def _count(self, times: np.ndarray, energy: np.ndarray) -> None:
        limits = self.limit.at(times)
        excess = energy - limits
        self.max_excess = max(self.max_excess, float(excess.max()))
        self.above += int(np.count_nonzero(excess > ENERGY_TOLERANCE))
        self.min_limit = min(self.min_limit, float(limits.min()))
        previous = limits[0] if self.last_limit is None else self.last_limit
        self.limit_changes += int(np.count_nonzero(np.diff(np.r_[previous, limits])))
        self.last_limit = float(limits[-1])

    def _commands_without_nominal(self) -> int | None:
        if not self.statuses or not self.truths:
            return 0
        if not self.any_nominal_age:
            return None
        return self.without_nominal + int(np.count_nonzero(self.unconfirmed <= self.last_truth))

    def _sim_value(self, key: str) -> float | None:
        try:
            value = float(self.sim_diagnostics.get(key))
        except (TypeError, ValueError):
            return None
        return round(value, 3) if np.isfinite(value) else None

    def _sim_count(self, key: str) -> int | None:
        value = self._sim_value(key)
        return None if value is None else int(value)

    def _loop_figures(self) -> dict:
        """How well the stack kept the robot's loop: sim seconds per wall second of the
        stepping loop (from the sim's source time of the first and the last ground-truth
        message in the bag, one a step, counting those the recorder lost between them), the
        wall time from a state's publication to the arrival of its command at the sim
        (measured by the sim), and the share of steps whose applied command answers one of
        the two newest states."""
        # a bag from before the recorder wrote its losses counts what it holds
        raw = self.metadata.get(RECORDER_METADATA, {}).get("lost_messages")
        lost = (json.loads(raw) if raw is not None else {}).get(GROUND_TRUTH, 0)
        rows = self.rows_per_message  # a lost message held this many steps
        steps = self.truths + int(lost) * rows
        # from the first message's to the last's: the steps they close
        first = min(max(min(rows, self.walls) - 1, 0), max(len(self.wall_head) - 1, 0))
        span = self.wall_last - float(self.wall_head[first]) if self.walls > 1 else 0.0
        steps -= first
        fresh, sim_steps = self._sim_count("fresh_commands"), self._sim_count("steps")
        return {
            "realtime_factor": round((steps - 1) * self.dt / span, 4) if span > 0 else None,
            "command_latency_ms_p50": self._sim_value("command_latency_ms_p50"),
            "command_latency_ms_p99": self._sim_value("command_latency_ms_p99"),
            "fresh_command_fraction": round(fresh / sim_steps, 5)
            if fresh is not None and sim_steps else None,
        }

    def result(self) -> dict:
        """The figures: energies from the plant's ground truth [J], powers from the
        filter's status [W]; the excess against the K_max in force at each step."""
        self._resolve(final=True)
        if not self.truths:  # no ground truth: one zero energy at t = 0
            self._count(np.zeros(1), np.zeros(1))
        sim = self.sim_diagnostics
        changes = [dict(c) for c in self.parameter_changes]
        if sim.get("clock") == "wall" and self.first_truth is not None:
            for change in changes:  # stamps from the robot's wall clock: from the first state
                change["t"] -= self.first_truth
        out = {
            "steps": int(self.truths),
            "max_kinetic_energy": self.max_energy if self.truths else 0.0,
            "max_energy_excess": float(max(self.max_excess, 0.0)),
            "time_above_limit_s": float(self.above * self.dt),
            "energy_tolerance_J": ENERGY_TOLERANCE,
            "min_k_max_in_force": float(self.min_limit),
            "k_max_changes": int(self.limit_changes),
            "max_safety_power": self.max_safety_power if self.statuses else 0.0,
            "fraction_active": self.active_sum / self.statuses if self.statuses else 0.0,
            "commands": int(self.commands),
            "commands_without_nominal": self._commands_without_nominal(),
            **self._loop_figures(),
            "plant": sim.get("plant"),
            "missed_commands": self._sim_count("missed"),
            "saturated_steps": self._sim_count("saturated"),
            "rate_limited_steps": self._sim_count("rate_limited"),
            "watchdog_violations": self._sim_count("watchdog_violations"),
            # a fault of the robot's (e.g. a second commander), None without
            "robot_fault": None if sim.get("robot_fault", "none") == "none"
            else sim["robot_fault"],
            "parameter_changes": changes,
        }
        if self.limit.out_of_order:
            out["statuses_out_of_order"] = self.limit.out_of_order
        if self.steady_window:
            tail = self.tail[self.tail[:, 0] >= self.last_truth - self.steady_window]
            out["steady_kinetic_energy"] = float(tail[:, 1].mean())
            out["steady_window_s"] = self.steady_window
            # Theorem 2 holds for the net unmodelled inflow: what the scenario injects minus
            # what joint friction takes (0 on the ideal plant; NaN in bags without the field)
            injected = float(tail[:, 2].mean())
            friction = float(np.nan_to_num(tail[:, 3]).mean())
            out["steady_friction_power"] = friction
            out["steady_net_power"] = injected + friction
        return out


def reduce_bag(bag, reducers: list, messages: int | None = None,
               progress=None) -> BagReader:
    """Feed every window of ``bag`` (a path or a BagReader) to each reducer's ``add``,
    reading the bag once, on the topics the reducers name (their ``topics``);
    ``progress(messages_done)`` after each window. Returns the reader."""
    from kecbf_ros.offline.windows import WINDOW_MESSAGES

    reader = bag if isinstance(bag, BagReader) else BagReader(bag)
    done = 0
    topics = sorted(set().union(*(r.topics for r in reducers)))
    for window in iter_windows(reader, topics, messages=messages or WINDOW_MESSAGES):
        for reducer in reducers:
            reducer.add(window)
        done += messages or WINDOW_MESSAGES
        if progress is not None:
            progress(done)
    return reader


def summarize_bag(bag: str | Path, k_max: float, dt: float = 0.001,
                  steady_window: float | None = None, messages: int | None = None) -> dict:
    """summary.json's figures of a bag, read once in windows of ``messages``."""
    reader = BagReader(bag)
    summary = RunSummary(k_max, dt, steady_window, reader.metadata())
    reduce_bag(bag, [summary], messages)
    return summary.result()
