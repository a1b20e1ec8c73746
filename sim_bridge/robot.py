"""The simulated robot's cycle, without rclpy: which command each step applies (lockstep:
the one answering its state, through the command delay; realtime: the newest, held),
the FCI's watchdog, and the counts. The sim node publishes and waits around it; ``kecbf
run --transport inprocess`` drives the same object directly."""

import numpy as np

from .command_path import CommandDelay, CommandWatchdog
from .panda_sim import PandaSim

COUNTS = ("steps", "missed", "refused", "refused_wrench", "stale_commands", "overruns",
          "watchdog_violations", "saturated", "rate_limited", "fresh_commands",
          "injected_duplicate", "injected_reorder", "injected_jump", "injected_late")


class SimulatedRobot:
    """``sim`` stepped one timestep per cycle; ``watchdog`` and ``delay`` the FCI's."""

    def __init__(self, sim: PandaSim, watchdog: CommandWatchdog, delay: CommandDelay):
        self.sim, self.watchdog, self.delay = sim, watchdog, delay
        self.step_index = 0
        self.stats = dict.fromkeys(COUNTS, 0)
        self.command_step = -1  # realtime: the step whose state the held command answers

    def ground_truth(self, stamp_ns: int) -> tuple[float, ...]:
        """The sim/ground_truth row of the state now, stamped ``stamp_ns`` [ns]."""
        return (stamp_ns * 1e-9, *self.sim.ground_truth())

    def lockstep(self, command: np.ndarray | None) -> None:
        """One lockstep cycle: ``command`` [Nm] answers this step's state (None: missed,
        zero torque), applied through the delay."""
        if command is None:
            self.stats["missed"] += 1
            self.watchdog.command_for(self.sim.time)  # keeps the violation count
        else:
            self.watchdog.accept(command, self.sim.time)
            self.watchdog.command_for(self.sim.time)
            command, answered = self.delay.apply(self.step_index, command)
            if answered >= self.step_index - 1:
                self.stats["fresh_commands"] += 1
        self.step(command)

    def hold(self, command: np.ndarray, answered_step: int) -> None:
        """Realtime: a command [Nm] arrived, answering the state of ``answered_step`` (-1:
        none of ours); it is held from now on."""
        self.watchdog.accept(command, self.sim.time)
        self.command_step = answered_step

    def realtime(self) -> None:
        """One realtime cycle: the newest command held (zero after the watchdog's timeout);
        fresh when it answers the newest state or the one before."""
        command = self.watchdog.command_for(self.sim.time)
        if command is not None and self.command_step >= self.step_index - 1:
            self.stats["fresh_commands"] += 1
        self.step(command)

    def diagnostic(self, mode: str, clock: str, latencies_s: np.ndarray,
                   fault: str | None = None, final: bool = False) -> tuple[str, str, dict]:
        """The sim's /diagnostics status: (level, message, values). ``latencies_s`` [s]:
        state publication to its command's arrival; the last 1000 (a cheap window for the
        1 kHz loop), all of them in the ``final`` one."""
        if fault:
            level, text = "ERROR", f"{fault}: the robot takes commands from one publisher; " \
                                   "control stopped (zero torque)"
        elif self.watchdog.violated:
            level, text = "ERROR", "communication constraints violation: no valid command " \
                                   f"for {self.watchdog.timeout * 1e3:.0f} ms, zero torque"
        elif self.stats["missed"] or self.stats["refused"]:
            level, text = "WARN", f"{self.stats['missed']} missed, {self.stats['refused']} " \
                                  "refused commands"
        else:
            level, text = "OK", f"{mode} at t = {self.sim.time:.3f} s"
        latency = (latencies_s if final else latencies_s[-1000:]) * 1e3
        values = dict(self.stats, sim_time=self.sim.time, mode=mode,
                      plant=self.sim.config.plant, clock=clock,
                      kinetic_energy=self.sim.kinetic_energy(),
                      command_latency_ms_p50=float(np.percentile(latency, 50))
                      if len(latency) else float("nan"),
                      command_latency_ms_p99=float(np.percentile(latency, 99))
                      if len(latency) else float("nan"), robot_fault=fault or "none")
        body = self.sim.body
        if body is not None:  # the collision scenario's body: what it takes now
            values.update(contact_force=body.force(self.sim), body_energy=body.energy(self.sim),
                          collision_region=body.spec.region.name)
        return level, text, values

    def step(self, command: np.ndarray | None) -> None:
        info = self.sim.step(command)
        self.step_index += 1
        self.stats["steps"] = self.step_index
        self.stats["saturated"] += int(info.saturated)
        self.stats["rate_limited"] += int(info.rate_limited)
        self.stats["watchdog_violations"] = self.watchdog.violations


class OneCommander:
    """The robot takes commands from one publisher, as the FCI takes one control connection:
    the session's commander is the node publishing the commands when it starts (or the first
    to appear); another node publishing beside it is a fault. The same node's name again (a
    restart, whose killed process lingers in discovery a while) is the same commander."""

    def __init__(self) -> None:
        self.commander: str | None = None
        self.fault: str | None = None

    def start(self, publishers: set[str]) -> str | None:
        """The publishers at the session's start: the fault (two already) or None."""
        if len(publishers) > 1:
            self.fault = f"second_commander: {', '.join(sorted(publishers))}"
        elif publishers:
            self.commander = next(iter(publishers))
        return self.fault

    def observe(self, publishers: set[str]) -> str | None:
        """The publishers now (fully qualified node names): the fault, once there is one."""
        if self.fault is None:
            if self.commander is None or self.commander not in publishers:
                if len(publishers) > 1:
                    self.fault = f"second_commander: {', '.join(sorted(publishers))}"
                elif publishers:  # the first, or a new one after the commander left
                    self.commander = next(iter(publishers))
            elif len(publishers) > 1:
                others = sorted(publishers - {self.commander})
                self.fault = f"second_commander: {', '.join(others)}"
        return self.fault


def build_robot(values: dict) -> SimulatedRobot:
    """The simulated robot of the sim node's parameter ``values`` (every one, as the node
    resolves them: parameters.resolved): the plant with the scenario's disturbance, the
    FCI's watchdog and the command delay. The node and the in-process runner both build it
    here."""
    from .collision import collision_body_spec
    from .disturbances import PowerInjection, PushProfile, StringHold
    from .panda_sim import SimConfig
    from .parameters import SIM_CONFIG_PARAMETERS

    delay = CommandDelay(values["command_delay_steps"], values["command_delay_jitter_steps"],
                         values["seed"])
    sim = PandaSim(SimConfig(plant=values["plant"],
                             **{name: values[name] for name in SIM_CONFIG_PARAMETERS}))
    scenario = values["scenario"]
    if scenario == "contact_loss":
        sim.add_disturbance(StringHold(release_time=values["release_time"]))
    elif scenario == "push":
        sim.add_disturbance(PushProfile(values["push_start"], values["push_duration"],
                                        values["push_peak"]))
    elif scenario == "power_injection":
        sim.add_disturbance(PowerInjection(power=values["power"]))
    elif scenario == "collision":
        sim.set_body(collision_body_spec(values))
    return SimulatedRobot(sim, CommandWatchdog(sim.dof, values["command_timeout"]), delay)
