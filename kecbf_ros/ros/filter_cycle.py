"""What the filter node does with each input, without rclpy: the input matcher's actions
(input_matching.py) run through the filter core, with the counts, the faults and the
``kecbf/status`` row of every command. The node converts messages to arrays and publishes
what comes out; ``kecbf run --transport inprocess`` drives the same object directly.

Every output is a command, and every command has passed the output gate (core/gate.py):
stamped with the state it answers, or, for a stale state (no state within
``state_timeout`` on the node's clock), the node's clock with the braking command (zero
torque where the robot compensates gravity, else the gravity torque of the last state;
nothing is filtered). A step that raises, whatever the input, becomes that braking
command too, flagged ``fault``, counted and on /diagnostics: no input ends the node.
Inputs beyond physical plausibility (``max_*`` parameters) are refused at the door, with
the reason, as non-finite ones are. The protective stop (protective_stop.py) runs the same
step with a limit of zero and the hold condition, and watches the arm come to rest.
"""

import time
from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from kecbf_ros.core.compiled import max_abs
from kecbf_ros.core.delay_estimate import CommandDelayEstimator
from kecbf_ros.core.energy_filter import EnergyFilter, hold_result
from kecbf_ros.core.params import PLAUSIBILITY_PARAMETERS, TIMEOUT_PARAMETERS, FilterParams
from kecbf_ros.core.result import FilterStatus
from kecbf_ros.errors import InvalidInput
from kecbf_ros.ros.input_matching import Compute, InputMatcher
from kecbf_ros.ros.protective_stop import ProtectiveStop
from kecbf_ros.ros.status import status_values, zero_torque_status

COUNTS = ("commands", "active", "infeasible", "rejected_state", "rejected_nominal",
          "rejected_wrench", "rejected_k_max", "rejected_human_point", "rejected_heartbeat",
          "stale_state",
          "stale_nominal", "stale_wrench", "stale_human_point", "parameter_changes",
          "refused_changes", "faults")


class Command(NamedTuple):
    """One command to publish: stamp [ns], torque [Nm], and its kecbf/status row."""

    stamp_ns: int
    torque: np.ndarray
    status: tuple[float, ...]


def timeouts_ns(values: dict) -> tuple[int, int, int]:
    """state_timeout, nominal_timeout, human_point_timeout [s] as [ns]."""
    return tuple(int(float(values[name]) * 1e9) for name in TIMEOUT_PARAMETERS)


class FilterCycle:
    """The filter node's inputs to commands. ``model``: the arm (ArmModel); ``values``: the
    node's parameters by name; ``clock()``: the node's clock [ns] (staleness);
    ``warn(kind, text)``: where rejections and fallbacks are told (the node throttles)."""

    def __init__(self, model, values: dict, clock: Callable[[], int],
                 warn: Callable[[str, str], None] = lambda kind, text: None):
        self.model, self.dof, self.clock, self.warn = model, model.dof, clock, warn
        self.gravity_compensated = bool(values["gravity_compensated"])
        self.filter = EnergyFilter(model, self.params_from(values))
        self.filter.warm_up()  # no first constrained command builds a QP workspace
        state_ns, nominal_ns, human_ns = timeouts_ns(values)
        self.inputs = InputMatcher(state_ns, nominal_ns, self.filter.params.interaction_aware,
                                   values["external_input"], human_ns,
                                   command_trigger=values["command_trigger"])
        # how late the commands act, from the torque the robot reports (diagnostics only)
        self.delay_estimator = CommandDelayEstimator(
            self.filter.params.control_period, self.filter.params.torque_limits,
            cutoff_hz=values["robot_command_cutoff"],
            rate_limit=values["robot_torque_rate_limit"]) \
            if values["estimate_command_delay"] else None
        self.stats = dict.fromkeys(COUNTS, 0)
        self.status_counts = dict.fromkeys((s.value for s in FilterStatus), 0)
        self.bounds = self.bounds_from(values)
        self.fault = ("OK", "waiting for joint states")
        self._gravity = None  # g(q) [Nm] of the last state whose model terms were computed
        self.stop = ProtectiveStop(int(float(values["supervisor_timeout"]) * 1e9),
                                   margin_s=float(values["stop_margin"]))
        self.stop_handover = bool(values["stop_handover"])
        self.binding = ""  # the contact point closest to its limit at the last command

    def params_from(self, values: dict) -> FilterParams:
        """The node's parameters as the core's snapshot (gravity compensation is the
        model's, fixed at start)."""
        return FilterParams.from_node_parameters(
            {**values, "gravity_compensated": self.gravity_compensated}).validate(self.dof)

    @staticmethod
    def bounds_from(values: dict) -> dict:
        """The door's plausibility bounds (PLAUSIBILITY_PARAMETERS) by name."""
        return {name: float(values[name]) for name in PLAUSIBILITY_PARAMETERS}

    def configure(self, values: dict) -> None:
        """A live change, all or nothing: InvalidParameter leaves everything as it was."""
        self.filter.set_params(self.params_from(values))
        self.bounds = self.bounds_from(values)
        state_ns, nominal_ns, human_ns = timeouts_ns(values)
        self.inputs.configure(state_ns, nominal_ns, self.filter.params.interaction_aware,
                              values["external_input"], human_ns)
        self.filter.warm_up()  # the workspaces of new contact points, before their use

    # --- inputs ---------------------------------------------------------------------
    def reject(self, kind: str, text: str, fault: bool = False) -> None:
        """An input that broke the contract: counted (``rejected_<kind>``) and told;
        ``fault``: /diagnostics says so too (ERROR) until the next command."""
        self.stats[f"rejected_{kind}"] += 1
        if fault:
            self.fault = ("ERROR", text)
        self.warn(kind, text)

    def from_the_future(self, stamp_ns: int) -> bool:
        """Stamped later than state_timeout beyond the node's clock: one such message
        would make every real one after it look out of order. (A clock at 0 has not
        started: nothing is refused.)"""
        now = self.clock()
        return now > 0 and stamp_ns - now > self.inputs.state_timeout_ns

    def on_state(self, stamp_ns: int, q: np.ndarray, dq: np.ndarray,
                 effort: np.ndarray | None = None) -> list[Command]:
        """A joint state: q [rad], dq [rad/s], the torque the robot reports [Nm] or None."""
        if self.from_the_future(stamp_ns):
            self.reject("state", "rejected joint state stamped in the future")
            return []
        self.check_supervisor()
        implausible = self.implausible_state(q, dq)
        if implausible:
            self.reject("state", f"rejected joint state: {implausible}", fault=True)
            return []
        if not self.inputs.accepts_state(stamp_ns):  # a duplicate or out of order: counted
            return []
        out = self.run(self.inputs.flush())  # the old state's nominal, before the new state
        if self.delay_estimator is not None and effort is not None:
            self.delay_estimator.on_reported(stamp_ns * 1e-9, effort)
        try:  # now, while the nominal is on its way (a failure: the step says so)
            self.filter.prepare(q, dq, stamp_ns * 1e-9)
            self._gravity = self.filter._prepared.gravity
        except Exception:  # noqa: BLE001 - the step that follows becomes a fault command
            self.filter._prepared = None
        return out + self.run(self.inputs.on_state(stamp_ns, q, dq))

    def implausible_state(self, q: np.ndarray, dq: np.ndarray) -> str:
        """Why a finite joint state cannot be a real arm's ('' if it can)."""
        b = self.bounds
        if max_abs(q) > b["max_joint_position"]:  # compiled.py: a tenth of numpy's time
            return (f"a position of {np.abs(q).max():.6g} rad is beyond max_joint_position "
                    f"({b['max_joint_position']:g} rad)")
        if max_abs(dq) > b["max_joint_velocity"]:
            return (f"a speed of {np.abs(dq).max():.6g} rad/s is beyond max_joint_velocity "
                    f"({b['max_joint_velocity']:g} rad/s)")
        return ""

    def on_nominal(self, stamp_ns: int, u: np.ndarray, ordered: bool = True) -> list[Command]:
        """A nominal torque [Nm]; ``ordered``: stamped by its own header (a JointState)."""
        if self.from_the_future(stamp_ns):
            self.reject("nominal", "rejected nominal torque stamped in the future")
            return []
        limit = self.bounds["max_nominal_torque"]
        if max_abs(u) > limit:
            return self.on_rejected_nominal(f"a torque of {np.abs(u).max():.6g} Nm is beyond "
                                            f"max_nominal_torque ({limit:g} Nm)")
        return self.run(self.inputs.on_nominal(stamp_ns, u, ordered=ordered))

    def on_rejected_nominal(self, text: str, with_state: bool = False) -> list[Command]:
        """A nominal that cannot be used: zero nominal at once (braking), unless it was
        taken when a state came (``with_state``: that state's command brakes instead)."""
        self.reject("nominal", f"rejected nominal torque (treated as zero): {text}")
        braking = self.inputs.on_rejected_nominal()
        return [] if with_state else self.run(braking)

    def on_external(self, source: str, stamp_ns: int, value: np.ndarray) -> list[Command]:
        """An external-load sample: a wrench (6,) [N, Nm] or joint torques (n,) [Nm];
        refused (counted, told) when not finite or beyond the max_external_* bounds."""
        why = self.implausible_external(source, value)
        if why:
            self.reject("wrench", f"rejected external {source}: {why}")
            return []
        return self.run(self.inputs.on_external(source, stamp_ns, value))

    def implausible_external(self, source: str, value: np.ndarray) -> str:
        """Why an external-load sample cannot be used ('' if it can)."""
        if not np.isfinite(value).all():
            return f"non-finite values {np.asarray(value).tolist()}"
        force, torque = self.bounds["max_external_force"], self.bounds["max_external_torque"]
        if source == "wrench":
            if max_abs(value[:3]) > force:
                return (f"a force of {np.abs(value[:3]).max():.6g} N is beyond "
                        f"max_external_force ({force:g} N)")
            if max_abs(value[3:]) > torque:
                return (f"a torque of {np.abs(value[3:]).max():.6g} Nm is beyond "
                        f"max_external_torque ({torque:g} Nm)")
        elif max_abs(value) > torque:
            return (f"a joint torque of {np.abs(value).max():.6g} Nm is beyond "
                    f"max_external_torque ({torque:g} Nm)")
        return ""

    def check_stale(self) -> list[Command]:
        """Joint states stopped while the clock runs: a braking command per call (none once
        the standstill watch handed over to the robot's own stop); the supervisor too."""
        self.check_supervisor()
        if self.stop.handed_over:
            return []
        return [self.stale_state()] if self.inputs.state_is_stale(self.clock()) else []

    # --- the protective stop ----------------------------------------------------------
    def check_supervisor(self) -> None:
        """A silent supervisor stops the filter (once), and says so."""
        if self.stop.check_heartbeat(self.clock()):
            self.fault = ("ERROR", "protective stop: the supervisor went silent (no "
                          "kecbf/heartbeat within supervisor_timeout)")
            self.warn("stop", self.fault[1])

    def request_stop(self, stop: bool) -> tuple[bool, str]:
        """The protective stop service: True stops (always accepted), False releases."""
        accepted, text = self.stop.request(stop, self.clock())
        self.warn("stop", f"protective stop: {text}")
        return accepted, text

    def on_heartbeat(self, stamp_ns: int) -> tuple[bool, str]:
        """The supervisor's heartbeat, stamped ``stamp_ns``; a future one is refused."""
        accepted, text = self.stop.on_heartbeat(stamp_ns, self.clock(),
                                                self.inputs.state_timeout_ns)
        if not accepted:
            self.reject("heartbeat", text)
        return accepted, text

    def step_params(self) -> FilterParams:
        """The parameters a command is computed with: the node's, or, during a protective
        stop, with a limit of zero, the filter on and the hold condition (at rest it
        allows no torque)."""
        params = self.filter.params
        if self.stop.stopped:
            return params.with_changes(k_max=0.0, enabled=True, hold_condition=True)
        return params

    # --- the step -------------------------------------------------------------------
    def run(self, actions: list[Compute]) -> list[Command]:
        out = []
        for action in actions:
            if action.reason == "stale_nominal":
                self.stats["stale_nominal"] += 1
            command = self.compute(action)
            if command is not None:  # None: handed over to the robot's own stop
                out.append(command)
        return out

    def external_torque(self, action: Compute) -> tuple[np.ndarray | None, float]:
        """(the external joint torque [Nm] for this state or None, how much older than the
        state its sample is [s], -1 = none)."""
        sample = self.inputs.external_sample_for(action.state)
        if sample is None:
            return None, -1.0
        stamp_ns, value = sample
        age = (action.state.stamp_ns - stamp_ns) * 1e-9
        if self.inputs.external_source == "joint_torques":
            return value, age
        return self.filter.external_torque_from_wrench(action.state.q, value), age

    def compute(self, action: Compute) -> Command:
        """The command of one action: filtered, braking for a stale state, or, when the
        step raises, the braking command flagged ``fault`` (counted; /diagnostics)."""
        if self.stop.handed_over:
            return None
        if self.inputs.state_is_stale(self.clock()):
            return self.stale_state()
        try:
            return self._filtered(action)
        except Exception as err:  # noqa: BLE001 - no input may end the node: brake, say why
            return self._fault(action, err)

    def _fault(self, action: Compute, err: Exception) -> Command:
        self.stats["faults"] += 1
        self.stats["commands"] += 1
        text = f"fault in the filter step ({type(err).__name__}: {err}): braking"
        self.fault = ("ERROR", text[:500])
        self.warn("fault", text[:500])
        params, state = self.step_params(), action.state
        result = hold_result(state.dq, None, params, FilterStatus.FAULT, self._gravity)
        self.filter.record_command(state.stamp_ns * 1e-9, result.torque)
        self.status_counts[result.status.value] += 1
        return self._sent(Command(state.stamp_ns, result.torque, status_values(
            state.stamp_ns * 1e-9, result, action.nominal_age,
            protective_stop=self.stop.stopped)))

    def _filtered(self, action: Compute) -> Command:
        state, params, faults = action.state, self.step_params(), []
        u_nom = action.nominal
        if u_nom is None:
            u_nom = np.zeros(self.dof)
            faults.append("nominal stale or invalid: braking only")
        tau_ext, external_age = None, -1.0
        if params.interaction_aware:
            tau_ext, external_age = self.external_torque(action)
            if tau_ext is None:
                self.stats["stale_wrench"] += 1
                faults.append("external wrench stale: interaction-agnostic")
                params = params.with_changes(interaction_aware=False)
        human_point, human_point_age = None, -1.0
        if params.contact_points:
            sample = self.inputs.human_point_sample_for(state)
            if sample is not None:
                human_point = sample[1]
                human_point_age = (state.stamp_ns - sample[0]) * 1e-9
            elif self.inputs.human_point is not None:
                self.stats["stale_human_point"] += 1
                faults.append("human point stale: contact rows along each point's motion")
        result = self.filter.step(state.q, state.dq, u_nom, state.stamp_ns * 1e-9,
                                  tau_ext_hat=tau_ext, params=params, human_point=human_point)
        self.binding = result.contact_frame
        self.stats["commands"] += 1
        self.stats["active"] += int(result.active)
        self.status_counts[result.status.value] += 1
        if result.infeasible:
            self.stats["infeasible"] += 1
            faults.append(f"{result.status}: most braking torque in the box")
        if self.stop.stopped:
            faults.insert(0, f"protective stop ({self.stop.cause}): the limit is 0")
            watched = self.stop.watch(state.stamp_ns, result.kinetic_energy, params.gamma)
            if watched:
                self.fault = ("ERROR", f"protective stop failed: {watched}" + (
                    "; handed over to the robot's own stop (no more commands)"
                    if self.stop_handover else ""))
                self.warn("stop", self.fault[1])
                if self.stop_handover:
                    self.stop.handed_over = True
                    return None
        if not self.stop.fault:
            self.fault = ("WARN", "; ".join(faults)) if faults else ("OK", "filtering")
        return self._sent(Command(state.stamp_ns, result.torque, status_values(
            state.stamp_ns * 1e-9, result, action.nominal_age, external_age,
            human_point_age, protective_stop=self.stop.stopped)))

    def stale_state(self) -> Command:
        """The newest joint state is older than state_timeout: the braking command (zero
        torque, or the last state's gravity torque without the robot's compensation),
        ERROR, and a status whose energy is that of the stale state; nothing is filtered."""
        self.stats["stale_state"] += 1
        self.status_counts[FilterStatus.STALE_STATE.value] += 1
        self.fault = ("ERROR", "stale joint state: publishing the braking command")
        stamp_ns = self.clock()
        params = self.step_params()
        torque = hold_result(np.zeros(self.dof), None, params, FilterStatus.STALE_STATE,
                             self._gravity).torque
        self.filter.record_command(stamp_ns * 1e-9, torque)  # it acts too
        state = self.inputs.state
        with np.errstate(all="ignore"):
            energy = self.model.kinetic_energy(state.q, state.dq)
        return self._sent(Command(stamp_ns, torque, zero_torque_status(
            stamp_ns * 1e-9, energy, params, self.stop.stopped)))

    def _sent(self, command: Command) -> Command:
        if self.delay_estimator is not None:
            self.delay_estimator.on_command(command.stamp_ns * 1e-9, command.torque)
        return command

    # --- reports --------------------------------------------------------------------
    def diagnostic_values(self) -> dict:
        """The counts and the running configuration, for /diagnostics."""
        values = dict(self.stats)
        values.update(self.inputs.counts)
        values.update({f"status_{name}": n for name, n in self.status_counts.items() if n})
        commands = self.stats["commands"]
        values["fraction_active"] = self.stats["active"] / commands if commands else 0.0
        params = self.filter.params
        values.update(gamma=params.gamma, k_max=params.k_max, enabled=params.enabled,
                      solver=params.solver, interaction_aware=params.interaction_aware)
        values.update(self.stop.diagnostic_values())
        if params.contact_points:
            values.update(contact_points=",".join(p.frame for p in params.contact_points),
                          contact_limits_J=",".join(f"{p.limit:g}"
                                                    for p in params.contact_points),
                          binding_contact_point=self.binding or "none")
        return values


class DelayReport:
    """The delay estimate's diagnostics, recomputed at most every ``period`` [s] (about 1 ms
    of work over a 200-step window)."""

    def __init__(self, estimator: CommandDelayEstimator, period: float = 0.5):
        self.estimator, self.period = estimator, period
        self._estimate, self._at = None, -1e9

    def values(self) -> dict:
        now = time.monotonic()
        if now - self._at >= self.period:
            self._at = now
            self._estimate = self.estimator.estimate() or self._estimate
        e = self._estimate
        if e is None:
            return {"estimated_command_delay_s": "none yet (needs half the states of 200 "
                                                 "steps, with effort, and commands)"}
        return {"estimated_command_delay_s": e.delay, "command_delay_fit_rms_Nm": e.rms,
                "command_delay_fit_margin": e.margin}


def effort_or_none(order, msg) -> np.ndarray | None:
    """The reported torque of a joint state [Nm], or None (absent or unusable: a bad
    effort only costs the delay estimate this sample, never the state)."""
    if not len(msg.effort):
        return None
    try:
        return order.field(msg, "effort")
    except InvalidInput:
        return None
