"""The protective stop (ISO 10218-1 stop category 2: a controlled stop, power kept on) of
the filter node, without rclpy: who asked for it, the supervisor's heartbeat, and the
watch on the arm coming to rest and staying there.

Stopped, the filter runs with a limit of zero and the hold condition (whatever the node's
own ``k_max``, ``enabled`` and ``hold_condition`` say): the discrete-time condition
``h(k+1) >= (1 - gamma dt) h(k)`` with ``h = -K`` makes the energy fall at least as fast as
``K(t0) (1 - gamma dt)^((t - t0) / dt) <= K(t0) exp(-gamma (t - t0))``, and at rest its
quadratic term allows no torque at all, so the arm stays where it stopped while the robot
holds gravity (the paper's continuous condition alone would pass any torque at zero
velocity and let the arm creep). The bound holds from the first command that meets the
condition; before that come the command delay and the robot's torque-rate limit ramping
the torque it applies down (``ramp_s``).

A stop is always accepted; a release is a deliberate call, refused while the supervisor
(``supervisor_timeout`` > 0) is silent. With a supervisor the node starts stopped.
All times are integers in nanoseconds on the node's clock.
"""

import math
from dataclasses import dataclass

# Where the energy counts as "at rest" for the standstill watch [J]: 1e-4 J is the energy
# of the Panda's hand (0.7 kg) at 1.7 cm/s.
REST_ENERGY = 1e-4


@dataclass(frozen=True)
class StopState:
    """What the stop is: stopped or not, by whom ('service', 'heartbeat', 'start': a
    supervised node's start), since when [ns], and the standstill watch's verdict."""

    stopped: bool
    cause: str
    since_ns: int | None
    fault: str


class ProtectiveStop:
    """The stop's state machine. ``supervisor_timeout_ns``: 0 = no supervisor;
    ``gamma`` [1/s] (the node's, for the standstill bound), ``margin_s`` [s]: what the
    watch allows beyond the exponential bound (delay, ramp, the robot's own lag);
    ``drift_energy`` [J]: the energy that, once at rest, counts as moving."""

    def __init__(self, supervisor_timeout_ns: int = 0, margin_s: float = 0.5,
                 drift_energy: float = 10 * REST_ENERGY):
        self.supervisor_timeout_ns = int(supervisor_timeout_ns)
        self.margin_s, self.drift_energy = float(margin_s), float(drift_energy)
        self.stopped = self.supervisor_timeout_ns > 0  # a supervised node starts stopped
        self.cause = "start" if self.stopped else ""
        self.since_ns: int | None = None
        self.last_heartbeat_ns: int | None = None
        self.fault = ""  # the standstill watch's verdict ('' = none)
        self.handed_over = False  # the robot's own stop took over (no more commands)
        self._energy_at_stop: float | None = None
        self._rest_ns: int | None = None
        self.events: list[tuple[int, str]] = []  # (when [ns], what): for /diagnostics

    # --- requests -------------------------------------------------------------------
    def request(self, stop: bool, now_ns: int) -> tuple[bool, str]:
        """The service's call: (accepted, why)."""
        if stop:
            if not self.stopped:
                self._stop("service", now_ns)
                return True, "stopped: the energy limit is 0 until a release"
            return True, f"already stopped (by {self.cause})"
        if not self.stopped:
            return False, "release refused: the filter is not stopped"
        if self.supervisor_silent(now_ns):
            return False, (f"release refused: the supervisor is silent (no kecbf/heartbeat "
                           f"within {self.supervisor_timeout_ns * 1e-9:g} s)")
        if self.handed_over:
            return False, ("release refused: the standstill watch handed over to the "
                           f"robot's own stop ({self.fault}); restart the filter")
        self.stopped, self.cause, self.fault = False, "", ""
        self._energy_at_stop = self._rest_ns = None
        self.events.append((now_ns, "released"))
        return True, "released: the node's own limit again"

    def on_heartbeat(self, stamp_ns: int, now_ns: int, slack_ns: int) -> tuple[bool, str]:
        """A heartbeat stamped ``stamp_ns``; one beyond ``slack_ns`` in the future of the
        node's clock is refused (it would keep a silent supervisor alive)."""
        if now_ns > 0 and stamp_ns - now_ns > slack_ns:
            return False, (f"heartbeat refused: stamped {(stamp_ns - now_ns) * 1e-9:.3f} s "
                           "in the future of the node's clock")
        self.last_heartbeat_ns = now_ns
        return True, ""

    def supervisor_silent(self, now_ns: int) -> bool:
        if self.supervisor_timeout_ns <= 0:
            return False
        return self.last_heartbeat_ns is None or \
            now_ns - self.last_heartbeat_ns > self.supervisor_timeout_ns

    def check_heartbeat(self, now_ns: int) -> bool:
        """Stops (once) when the supervisor went silent; True if it stopped now."""
        if self.supervisor_timeout_ns <= 0 or now_ns <= 0 or self.stopped:
            return False
        if self.supervisor_silent(now_ns):
            self._stop("heartbeat", now_ns)
            return True
        return False

    def _stop(self, cause: str, now_ns: int) -> None:
        self.stopped, self.cause, self.since_ns = True, cause, now_ns
        self._energy_at_stop = self._rest_ns = None
        self.events.append((now_ns, f"stopped by {cause}"))

    # --- the standstill watch -------------------------------------------------------
    def rest_deadline_s(self, energy: float, gamma: float) -> float:
        """How long after the stop the energy may take to fall from ``energy`` [J] to
        REST_ENERGY [s]: ln(K0 / K_rest) / gamma, plus the margin."""
        return math.log(max(energy, REST_ENERGY) / REST_ENERGY) / gamma + self.margin_s

    def watch(self, now_ns: int, energy: float, gamma: float) -> str:
        """The arm's energy [J] at ``now_ns`` while stopped: '' while the stop goes as it
        must; the fault text once it does not (not at rest within the bound, or moving
        again after coming to rest), kept until a release."""
        if not self.stopped or self.fault or not math.isfinite(energy):
            return self.fault
        if self.since_ns is None:  # a supervised start: the watch begins now
            self.since_ns = now_ns
        if self._energy_at_stop is None:
            self._energy_at_stop = energy
        elapsed = (now_ns - self.since_ns) * 1e-9
        if self._rest_ns is None:
            if energy <= REST_ENERGY:
                self._rest_ns = now_ns
            elif elapsed > self.rest_deadline_s(self._energy_at_stop, gamma):
                self.fault = (f"not at rest {elapsed:.2f} s after the stop (K {energy:.3g} J; "
                              f"bound {self.rest_deadline_s(self._energy_at_stop, gamma):.2f}"
                              " s)")
        elif energy > self.drift_energy:
            self.fault = f"moving during the stop (K {energy:.3g} J after coming to rest)"
        if self.fault:
            self.events.append((now_ns, f"standstill fault: {self.fault}"))
        return self.fault

    def state(self) -> StopState:
        return StopState(self.stopped, self.cause, self.since_ns, self.fault)

    def diagnostic_values(self) -> dict:
        values = {"protective_stop": self.stopped,
                  "protective_stop_cause": self.cause or "none",
                  "supervisor_timeout_s": self.supervisor_timeout_ns * 1e-9}
        if self.since_ns is not None and self.stopped:
            values["protective_stop_since_s"] = self.since_ns * 1e-9
        if self.fault:
            values["protective_stop_fault"] = self.fault
        if self.events:
            when, what = self.events[-1]
            values["protective_stop_last_event"] = f"{what} at {when * 1e-9:.3f} s"
        return values
