"""What the FCI does with a torque command before the joints get it, and when: libfranka's
command path (low-pass, saturation, rate limit), its communication watchdog, and the
lockstep sim's command delay. No rclpy, no MuJoCo."""

import math
from typing import NamedTuple

import numpy as np

from kecbf_ros.core.compiled import f64
from kecbf_ros.errors import InvalidParameter

from . import compiled


class Applied(NamedTuple):
    """The torque the joints get [Nm], and whether saturation or the rate limit cut it."""

    torque: np.ndarray
    saturated: bool
    rate_limited: bool


class CommandPath:
    """libfranka's path of a torque command: the first-order low-pass against the torque
    applied before (its ``lowpassFilter``: ``y = a u + (1 - a) y_last``, ``a = dt / (dt +
    1/(2 pi f))``, 0 Hz = off), saturation at ``limits`` [Nm], then the rate limit ``rate``
    [Nm/s] (0 = off) over one ``timestep`` [s]."""

    def __init__(self, limits: np.ndarray, rate: float, timestep: float, cutoff_hz: float):
        self.limits = np.asarray(limits, dtype=float)
        self.rate, self.timestep = rate, timestep
        if cutoff_hz > 0:
            tau = 1.0 / (2.0 * math.pi * cutoff_hz)
            self.lowpass_gain = timestep / (timestep + tau)
        else:
            self.lowpass_gain = 1.0

    def apply(self, u: np.ndarray, previous: np.ndarray) -> Applied:
        """The torque applied for finite command ``u`` [Nm] after ``previous`` [Nm] was."""
        loops = compiled.loops  # compiled.py: the same numbers, a tenth of the time
        if loops is not None and len(u) <= loops.MAX_JOINTS:
            out = np.empty(len(u))
            saturated, rate_limited = loops.command_path(
                f64(u), f64(previous), self.limits, self.lowpass_gain,
                self.rate * self.timestep if self.rate > 0 else 0.0, out)
            return Applied(out, saturated, rate_limited)
        if self.lowpass_gain < 1.0:
            u = self.lowpass_gain * u + (1.0 - self.lowpass_gain) * previous
        # np.minimum / np.maximum: np.clip's values, without its Python wrapper (finite u)
        limits = self.limits
        saturated_u = np.minimum(np.maximum(u, -limits), limits)
        saturated = bool((saturated_u != u).any())
        limited = saturated_u
        rate_limited = False
        if self.rate > 0:
            max_delta = self.rate * self.timestep
            limited = previous + np.minimum(np.maximum(
                saturated_u - previous, -max_delta), max_delta)
            rate_limited = bool((np.abs(limited - saturated_u) > 1e-12).any())
        return Applied(limited, saturated, rate_limited)


class CommandWatchdog:
    """libfranka's communication watchdog: a command older than ``timeout`` [s] of sim
    time is not used; zero torque is applied and the violation is flagged until valid
    commands return."""

    def __init__(self, dof: int, timeout: float = 0.02):
        if not timeout > 0:
            raise InvalidParameter("command_timeout", timeout, "> 0 [s]")
        self.dof, self.timeout = dof, timeout
        self._command: np.ndarray | None = None
        self._stamp = -np.inf
        self.violated = False
        self.violations = 0

    def accept(self, command: np.ndarray, now: float) -> None:
        self._command, self._stamp = command, now

    def command_for(self, now: float) -> np.ndarray | None:
        """The command to hold at ``now`` [s], or None (zero torque) after the timeout."""
        if self._command is None or now - self._stamp > self.timeout + 1e-12:
            if not self.violated and self._command is not None:
                self.violations += 1
            self.violated = self._command is not None
            return None
        self.violated = False
        return self._command


class CommandDelay:
    """Lockstep command delay: the command answering the state of step k acts from step
    k + d (+ a seeded uniform jitter of 0..jitter steps); until the first one acts, zero
    torque. Each step applies the newest command that is due."""

    def __init__(self, steps: int, jitter: int = 0, seed: int = 0):
        if steps < 0 or jitter < 0:
            raise InvalidParameter("command_delay_steps", (steps, jitter), ">= 0 steps")
        self.steps, self.jitter = steps, jitter
        self._rng = np.random.default_rng(seed + 7919)
        self._waiting: list[tuple[int, int, np.ndarray]] = []  # (due step, answered step, u)
        self._acting: tuple[int, np.ndarray | None] = (-1, None)

    def apply(self, step: int, command: np.ndarray) -> tuple[np.ndarray | None, int]:
        """The torque to apply at ``step`` given the command answering it; returns it (None
        = zero torque) and the step whose state it answers (-1: none yet)."""
        if self.steps == 0 and self.jitter == 0:
            return command, step
        delay = self.steps + (int(self._rng.integers(0, self.jitter + 1)) if self.jitter else 0)
        self._waiting.append((step + delay, step, command))
        due = [w for w in self._waiting if w[0] <= step]
        if due:
            newest = max(due, key=lambda w: w[1])
            if newest[1] > self._acting[0]:
                self._acting = (newest[1], newest[2])
            self._waiting = [w for w in self._waiting if w[0] > step]
        return self._acting[1], self._acting[0]
