"""Which command the filter node computes, and from what: the matching of its inputs by
stamp. Plain Python, no rclpy: the node feeds it stamps and values and runs what it
returns, and the rules are unit-tested on made-up stamps (test_input_matching.py).

The rules (docs/nodes.md, "The safety filter"):

- ``command_trigger`` 'nominal' (the default): one command per new nominal torque,
  computed from the joint state that nominal answers (same stamp). A nominal that arrives
  before its state (DDS does not order topics) waits for it.
- ``command_trigger`` 'state': one command per new joint state, at once, with the newest
  nominal computed from that state or an earlier one, within ``nominal_timeout`` of it
  (else braking, even where a newer nominal is held; nothing waits: the controller is
  outside the robot's loop, and its torque acts one cycle later; a nominal of a state the
  filter has not had yet waits for that state); a nominal only replaces the one held. The
  timeouts below hold the same way; after a nominal that cannot be used, every state
  brakes until a valid one.
- Interaction-aware ('nominal' trigger), the nominal also waits for the external-load
  estimate of its state while that stream is live (its newest sample is within
  ``state_timeout`` of the state): lockstep runs must not depend on arrival order. The
  next joint state ends the wait: the nominal is then filtered with what is there.
- A nominal stamped no later than the newest nominal (a duplicate, or out of order) is
  dropped and counted.
- While no nominal has come for ``nominal_timeout``, one command per joint state with zero
  nominal (braking only). A nominal that cannot be used is treated the same way at once.
- A nominal is applied only to a state within ``nominal_timeout`` of it: one older than
  that when it arrives (a controller that stalled) is dropped and counted
  (``late_nominal``). A nominal of an earlier state makes a command for the newest state
  only if none has answered that state yet, so a burst of late nominals after a stall makes
  no burst of commands for one state (the rest are counted as ``superseded_nominal``); the
  nominal of the state itself (same stamp) is always used.
- A joint state older than ``state_timeout`` by the node's clock is stale: no command is
  computed from it (the node sends zero torque and says why).
- A joint state whose stamp is not newer than the newest one (a duplicate, or one
  delivered out of order) is dropped and counted: nothing is computed from it. A forward
  gap of more than ``state_timeout`` (a late robot, a clock jump) is counted and accepted.
- A person's point (``kecbf/human_point``) is used for a state while its stamp is within
  ``human_point_timeout`` of the state's; otherwise the contact rows fall back to each
  point's own direction of motion.

All stamps and timeouts are integers in nanoseconds.
"""

from collections import deque
from dataclasses import dataclass

import numpy as np

from kecbf_ros.core.params import COMMAND_TRIGGERS, EXTERNAL_SOURCES


@dataclass(frozen=True)
class JointStateSample:
    """One joint state: stamp [ns], q [rad], dq [rad/s]."""

    stamp_ns: int
    q: np.ndarray
    dq: np.ndarray


@dataclass(frozen=True)
class Compute:
    """Compute and publish one command from ``state``; ``nominal`` [Nm] or None for zero
    nominal (braking only), stamped ``nominal_stamp_ns``. ``reason``: 'nominal',
    'stale_nominal' or 'rejected_nominal'."""

    state: JointStateSample
    nominal: np.ndarray | None
    reason: str
    nominal_stamp_ns: int | None = None

    @property
    def nominal_age(self) -> float:
        """How much older than the state the nominal is [s]; -1 without one."""
        if self.nominal is None or self.nominal_stamp_ns is None:
            return -1.0
        return (self.state.stamp_ns - self.nominal_stamp_ns) * 1e-9


class InputMatcher:
    """Keeps the newest inputs and says what to compute when one arrives."""

    def __init__(self, state_timeout_ns: int, nominal_timeout_ns: int,
                 interaction_aware: bool = False, external_source: str = "wrench",
                 human_point_timeout_ns: int = 0, command_trigger: str = "nominal"):
        if command_trigger not in COMMAND_TRIGGERS:
            raise ValueError(f"command_trigger {command_trigger!r}: one of "
                             f"{list(COMMAND_TRIGGERS)}")
        self.command_trigger = command_trigger
        self._nominal_rejected = False  # trigger 'state': brake until a valid nominal
        self.state: JointStateSample | None = None
        self.nominal: tuple[int, np.ndarray] | None = None  # newest (stamp, u)
        # trigger 'state': the newest few, oldest first (a state takes the newest not newer)
        self._recent_nominals: deque[tuple[int, np.ndarray]] = deque(maxlen=8)
        self.pending: tuple[int, np.ndarray] | None = None  # waiting for its state (and load)
        self.external: dict[str, tuple[int, np.ndarray]] = {}  # source -> newest (stamp, value)
        self.human_point: tuple[int, np.ndarray] | None = None  # newest (stamp, p [m])
        self._first_state_ns: int | None = None
        self.counts = dict(duplicate_state=0, out_of_order_state=0, state_gap=0,
                           out_of_order_nominal=0, late_nominal=0, superseded_nominal=0)
        self._answered_ns: int | None = None  # the state a nominal's command answered last
        self.configure(state_timeout_ns, nominal_timeout_ns, interaction_aware,
                       external_source, human_point_timeout_ns)

    def configure(self, state_timeout_ns: int, nominal_timeout_ns: int,
                  interaction_aware: bool, external_source: str,
                  human_point_timeout_ns: int = 0) -> None:
        """New timeouts [ns] and aware-mode settings; what is held stays."""
        if external_source not in EXTERNAL_SOURCES:
            raise ValueError(f"external_source {external_source!r}: one of "
                             f"{list(EXTERNAL_SOURCES)}")
        self.state_timeout_ns = int(state_timeout_ns)
        self.nominal_timeout_ns = int(nominal_timeout_ns)
        self.interaction_aware = bool(interaction_aware)
        self.external_source = external_source
        self.human_point_timeout_ns = int(human_point_timeout_ns)

    # --- arrivals -----------------------------------------------------------------------
    def flush(self) -> list[Compute]:
        """A nominal still waiting for the current state's external estimate, computed with
        what is there. ``on_state`` does this itself; calling it first lets the caller act
        on the old state before it prepares the new one."""
        return self._try_pending(flush=True)

    def accepts_state(self, stamp_ns: int) -> bool:
        """False (and counted) for a state not newer than the newest: a duplicate or one
        out of order; a forward gap beyond state_timeout is counted and accepted."""
        if self.state is None:
            return True
        newest = self.state.stamp_ns
        if stamp_ns == newest:
            self.counts["duplicate_state"] += 1
            return False
        if stamp_ns < newest:
            self.counts["out_of_order_state"] += 1
            return False
        if stamp_ns - newest > self.state_timeout_ns:
            self.counts["state_gap"] += 1
        return True

    def on_state(self, stamp_ns: int, q: np.ndarray, dq: np.ndarray) -> list[Compute]:
        """A new joint state (the caller asked ``accepts_state`` first)."""
        actions = self.flush()
        self.state = JointStateSample(int(stamp_ns), q, dq)
        if self._first_state_ns is None:
            self._first_state_ns = self.state.stamp_ns
        if self.command_trigger == "state":  # at once, the newest nominal not newer
            if self._nominal_rejected:
                return actions + [Compute(self.state, None, "rejected_nominal")]
            # the timeout holds for the nominal this state would get, not the newest held:
            # a restarted controller's first can answer a later state than this one
            usable = self._nominal_not_newer_than(self.state.stamp_ns)
            if usable is None:  # none yet: wait (as 'nominal') until nominal_timeout
                return actions + ([Compute(self.state, None, "stale_nominal")]
                                  if self.nominal_is_stale(self.state.stamp_ns) else [])
            if self.state.stamp_ns - usable[0] > self.nominal_timeout_ns:
                return actions + [Compute(self.state, None, "stale_nominal")]
            return actions + [Compute(self.state, usable[1], "nominal", usable[0])]
        actions += self._try_pending()
        if self.pending is None and self.nominal_is_stale(self.state.stamp_ns):
            actions.append(Compute(self.state, None, "stale_nominal"))
        return actions

    def on_nominal(self, stamp_ns: int, u: np.ndarray, ordered: bool = True) -> list[Compute]:
        """A nominal torque [Nm]. ``ordered``: its stamp is its own (a JointState's), so
        one not newer than the newest nominal (a duplicate, or delivered out of order) is
        dropped and counted; a Float64MultiArray's borrowed stamp is not checked."""
        if ordered and self.nominal is not None and stamp_ns <= self.nominal[0]:
            self.counts["out_of_order_nominal"] += 1
            return []
        self.nominal = (int(stamp_ns), u)
        self._nominal_rejected = False
        if self.command_trigger == "state":  # used by the states from its own on
            self._recent_nominals.append(self.nominal)
            return []
        self.pending = self.nominal
        return self._try_pending()

    def on_rejected_nominal(self) -> list[Compute]:
        """A nominal that cannot be used: brake at once from the newest state (trigger
        'state': and from every state after it until a valid nominal comes)."""
        self._nominal_rejected = self.command_trigger == "state"
        self._recent_nominals.clear()  # none before it is used again either
        return [Compute(self.state, None, "rejected_nominal")] if self.state else []

    def on_external(self, source: str, stamp_ns: int, value: np.ndarray) -> list[Compute]:
        """An external-load sample: a wrench (6,) [N, Nm] or joint torques (n,) [Nm]."""
        if source not in EXTERNAL_SOURCES:
            raise ValueError(f"source {source!r}: one of {list(EXTERNAL_SOURCES)}")
        self.external[source] = (int(stamp_ns), value)
        return self._try_pending()

    def on_human_point(self, stamp_ns: int, point: np.ndarray) -> None:
        """A person's point [m] in the base frame; it changes no pending computation."""
        self.human_point = (int(stamp_ns), point)

    # --- questions ----------------------------------------------------------------------
    def human_point_for(self, state: JointStateSample) -> np.ndarray | None:
        """The person's point for this state, or None when there is none or it is stale."""
        sample = self.human_point_sample_for(state)
        return None if sample is None else sample[1]

    def human_point_sample_for(self, state: JointStateSample) -> tuple[int, np.ndarray] | None:
        """``human_point_for`` with the point's stamp [ns]: (stamp, point) or None."""
        if self.human_point is None or \
                abs(state.stamp_ns - self.human_point[0]) > self.human_point_timeout_ns:
            return None
        return self.human_point

    def _nominal_not_newer_than(self, state_ns: int) -> tuple[int, np.ndarray] | None:
        """The newest (stamp, u) of the recent nominals stamped at or before the state."""
        for stamp, u in reversed(self._recent_nominals):
            if stamp <= state_ns:
                return stamp, u
        return None

    def nominal_is_stale(self, state_ns: int) -> bool:
        """No nominal within nominal_timeout of this state (before the first nominal: since
        the first state)."""
        newest = self._first_state_ns if self.nominal is None else self.nominal[0]
        return newest is not None and state_ns - newest > self.nominal_timeout_ns

    def state_is_stale(self, now_ns: int) -> bool:
        """The newest state is older than state_timeout at ``now_ns`` (a clock at 0 has not
        started: nothing is stale yet)."""
        return self.state is not None and now_ns > 0 and \
            now_ns - self.state.stamp_ns > self.state_timeout_ns

    def external_for(self, state: JointStateSample) -> np.ndarray | None:
        """The external-load sample of the configured source within state_timeout of this
        state, or None (then the filter falls back to interaction-agnostic)."""
        sample = self.external_sample_for(state)
        return None if sample is None else sample[1]

    def external_sample_for(self, state: JointStateSample) -> tuple[int, np.ndarray] | None:
        """``external_for`` with the sample's stamp [ns]: (stamp, value) or None."""
        sample = self.external.get(self.external_source)
        if sample is not None and abs(state.stamp_ns - sample[0]) <= self.state_timeout_ns:
            return sample
        return None

    def _external_ready(self, state_ns: int) -> bool:
        """The estimate of this state is in, or the stream is not live (stale or absent:
        waiting would only delay the agnostic fallback)."""
        if not self.interaction_aware:
            return True
        sample = self.external.get(self.external_source)
        return sample is None or sample[0] >= state_ns or \
            state_ns - sample[0] > self.state_timeout_ns

    def _try_pending(self, flush: bool = False) -> list[Compute]:
        if self.pending is None or self.state is None:
            return []
        stamp, u = self.pending
        state_ns = self.state.stamp_ns
        if stamp > state_ns:
            return []  # its state has not come yet
        if state_ns - stamp > self.nominal_timeout_ns:  # too old for this state
            self.pending = None
            self.counts["late_nominal"] += 1
            return []
        if stamp < state_ns and self._answered_ns == state_ns:  # this state has its command
            self.pending = None
            self.counts["superseded_nominal"] += 1
            return []
        if not flush and not self._external_ready(state_ns):
            return []
        self.pending = None
        self._answered_ns = state_ns
        return [Compute(self.state, u, "nominal", stamp)]
