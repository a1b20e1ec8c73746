"""How late the filter's commands act, estimated from what the robot reports (no ROS).

The robot reports the torque it applied (the sim's joint-state ``effort``; franka_ros2's
commanded ``tau_J_d``). What it applies is no single past command: the FCI low-passes the
command against the torque applied before (libfranka's ``lowpassFilter``, a = dt / (dt +
1/(2 pi f_c))), saturates it at the torque box and limits its rate. But those filters are
known, so for every candidate delay d (whole control periods) the torques the robot would
have applied can be rebuilt from the commands sent: the command answering the state of step
j acts from step j + d (until a newer one does), through the filters, from the torque the
robot reported at the window's start. The estimate is the d whose rebuilt torques are
nearest to the reported ones (least squares over a window); with the right filters and a
fixed delay the residual is zero. A delay that varies (realtime) gives the best single d
and a residual that says how well one d explains the window.
"""

from collections import deque
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class DelayEstimate:
    """``delay`` [s] (whole periods) and ``steps``; ``rms`` [Nm], the residual per joint and
    step of the best d; ``margin``: the next best d's residual over the best's (large =
    clear); ``samples``: the reported states compared."""

    delay: float
    steps: int
    rms: float
    margin: float
    samples: int


class CommandDelayEstimator:
    """Collects the commands sent (by the stamp of the state each answered) and the torques
    the robot reported (by state stamp), and estimates the delay on demand.

    period [s]: the robot's cycle; max_steps: the largest delay tried; window: steps
    compared; cutoff_hz: the robot's command low-pass (0 = none); rate_limit [Nm/s] (0 =
    none); torque_limits [Nm]."""

    def __init__(self, period: float, torque_limits, max_steps: int = 20, window: int = 200,
                 cutoff_hz: float = 100.0, rate_limit: float = 1000.0):
        self.period, self.max_steps, self.window = float(period), int(max_steps), int(window)
        self.limits = np.asarray(torque_limits, dtype=float)
        self.gain = period / (period + 1.0 / (2.0 * np.pi * cutoff_hz)) if cutoff_hz > 0 \
            else 1.0
        self.rate_step = rate_limit * period if rate_limit > 0 else np.inf
        length = self.window + self.max_steps + 2
        self._reported: deque[tuple[int, np.ndarray]] = deque(maxlen=length)
        self._commands: deque[tuple[int, np.ndarray]] = deque(maxlen=length)

    def _index(self, stamp: float) -> int:
        return int(round(stamp / self.period))

    def on_reported(self, stamp: float, applied: np.ndarray) -> None:
        """The torque [Nm] the robot reports in its state at ``stamp`` [s] (applied over the
        step before it)."""
        k = self._index(stamp)
        if self._reported and k <= self._reported[-1][0]:
            if k < self._reported[-1][0] - self.max_steps:
                self.reset()  # time went back: a restart or a replay
            else:
                return  # a duplicate or reordered state: already known
        self._reported.append((k, np.asarray(applied, dtype=float).copy()))

    def on_command(self, stamp: float, command: np.ndarray) -> None:
        """A command [Nm] sent for the state at ``stamp`` [s]."""
        k = self._index(stamp)
        if self._commands and k <= self._commands[-1][0]:
            if k < self._commands[-1][0] - self.max_steps:
                self.reset()
            else:
                return
        self._commands.append((k, np.asarray(command, dtype=float).copy()))

    def reset(self) -> None:
        self._reported.clear()
        self._commands.clear()

    def estimate(self) -> DelayEstimate | None:
        """The best delay over the newest ``window`` steps, or None until they hold enough
        reported states (the first, and at least half: a filter that skips states, as in
        realtime, is compared where it has them)."""
        if len(self._reported) < 2 or len(self._commands) < 2:
            return None
        end = self._reported[-1][0]
        first = end - self.window
        reported = {k: a for k, a in self._reported if k >= first}
        if first not in reported or len(reported) < self.window // 2 + 1:
            return None
        steps = np.arange(first, end + 1)
        seen = np.array([k in reported for k in steps[1:]])  # compared where reported
        applied = np.array([reported[k] for k in steps[1:][seen]])
        command_steps = np.array([k for k, _ in self._commands])
        commands = np.array([u for _, u in self._commands])
        candidates = np.arange(self.max_steps + 1)
        # the torque applied over step j is reported in the state of step j + 1; the
        # command acting at step j under delay d: the newest answering a state <= j - d
        acting_steps = steps[:-1][None, :] - candidates[:, None]  # (C, N)
        which = np.searchsorted(command_steps, acting_steps, side="right") - 1
        known = which >= 0
        if not np.any(known.all(axis=1)):
            return None
        inputs = commands[np.maximum(which, 0)]  # (C, N, n)
        inputs[~known] = 0.0  # before any command: the robot's zero torque
        rebuilt = self._robot(inputs, reported[first])[:, seen]
        error = ((rebuilt - applied[None]) ** 2).mean(axis=(1, 2))
        error[~known.all(axis=1)] = np.inf
        order = np.argsort(error)
        best, second = int(order[0]), int(order[1])
        rms = float(np.sqrt(error[best]))
        margin = float(np.sqrt(error[second] / error[best])) if error[best] > 0 else np.inf
        return DelayEstimate(best * self.period, best, rms, margin, int(seen.sum()))

    def _robot(self, inputs: np.ndarray, start: np.ndarray) -> np.ndarray:
        """The applied torques [Nm] of each candidate's command sequence, (C, N, n): low-pass
        against the torque applied before, torque box, rate limit (FCI order)."""
        a = np.repeat(start[None, :], inputs.shape[0], axis=0)
        out = np.empty_like(inputs)
        gain, limits, step = self.gain, self.limits, self.rate_step
        for j in range(inputs.shape[1]):
            c = np.clip(gain * inputs[:, j] + (1.0 - gain) * a, -limits, limits)
            a = a + np.clip(c - a, -step, step)
            out[:, j] = a
        return out
