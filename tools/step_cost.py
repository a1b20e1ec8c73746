"""docs/benchmarks.md's figure of what one 1 kHz step of the math costs: the filter core with the
node's default parameters (``prepare`` when the state comes, ``step`` with its nominal),
each of the two alone (in the loop ``prepare`` runs while the controller computes, ``step``
once the nominal comes), the controller's torque and the sim's step with what the sim node
publishes of it (the ground truth, the wrench estimate), timed over the states of a closed
loop run first without ROS (the Panda plant, a 10 cm setpoint step, the filter holding
K_max 1 J). A lockstep cycle's math is sim + the longer of controller and prepare + step.

    .venv/bin/python tools/step_cost.py [--source TREE] [--steps N] [--rounds R]

Prints per kind the minimum and the median over R rounds (default 10) of the mean time per
step [us] over N steps (default 1500), then the math on a lockstep cycle's path.
``--source`` measures another checkout of kecbf_ros (``git worktree add /tmp/rev REV``), so
two revisions can be compared in alternation on the same states. About 40 s with the
defaults.
"""

import argparse
import sys
import time
from pathlib import Path


def closed_loop(steps: int):
    """(q, dq, u_nom, command) of each step of a closed loop: sim -> controller -> filter
    -> sim."""
    import numpy as np

    from kecbf_ros.contract import PANDA_HOME, PANDA_JOINTS
    from kecbf_ros.core.energy_filter import EnergyFilter
    from kecbf_ros.core.impedance import CartesianImpedance, ImpedanceGains
    from kecbf_ros.core.robot_model import ArmModel
    from sim_bridge.panda_sim import PandaSim, SimConfig

    model = ArmModel(joint_names=PANDA_JOINTS)
    controller = CartesianImpedance(model, ImpedanceGains(), np.array(PANDA_HOME))
    target = controller.home_position + np.array([0.0, 0.1, 0.0])
    core = EnergyFilter(model, default_params())
    sim = PandaSim(SimConfig())
    states = []
    for k in range(steps):
        q, dq, t = sim.q, sim.dq, k * 1e-3
        u_nom = controller.torque(q, dq, target, controller.home_rotation)
        core.prepare(q, dq, t)
        command = core.step(q, dq, u_nom, t).torque
        states.append((q, dq, u_nom, command))
        sim.step(command)
    return states


def default_params():
    """The filter node's default parameters as the core's FilterParams, K_max 1 J."""
    from kecbf_ros.core.energy_filter import FilterParams
    from kecbf_ros.core.params import FILTER_PARAMETERS as PARAMETERS

    values = {p.name: p.default for p in PARAMETERS}
    values.update(k_max=1.0)
    return FilterParams.from_node_parameters(values).validate()


def time_filter(states, steps: int, part: str = "both") -> float:
    """Mean time per step [us] over the first ``steps`` states of the filter's prepare +
    step (``part`` "both"), or of its ``prepare`` or its ``step`` alone, both called each
    step, the other untimed."""
    from kecbf_ros.contract import PANDA_JOINTS
    from kecbf_ros.core.energy_filter import EnergyFilter
    from kecbf_ros.core.robot_model import ArmModel

    core = EnergyFilter(ArmModel(joint_names=PANDA_JOINTS), default_params())
    total, clock = {"prepare": 0.0, "step": 0.0}, time.perf_counter
    for k, (q, dq, u_nom, _) in enumerate(states[:steps]):
        start = clock()
        core.prepare(q, dq, k * 1e-3)
        middle = clock()
        core.step(q, dq, u_nom, k * 1e-3)
        total["prepare"] += middle - start
        total["step"] += clock() - middle
    return (sum(total.values()) if part == "both" else total[part]) / steps * 1e6


def time_sim(states, steps: int) -> float:
    """Mean time per step [us] of the Panda plant's step with the loop's commands, its
    ground truth and wrench estimate (what the sim node publishes each step)."""
    from sim_bridge.panda_sim import PandaSim, SimConfig

    sim = PandaSim(SimConfig())
    start = time.perf_counter()
    for *_, command in states[:steps]:
        sim.step(command)
        sim.ground_truth()
        sim.wrench_estimate()
    return (time.perf_counter() - start) / steps * 1e6


def time_controller(states, steps: int, controller, target) -> float:
    """Mean time per step [us] of the controller's torque over the first ``steps`` states."""
    start = time.perf_counter()
    for q, dq, *_ in states[:steps]:
        controller.torque(q, dq, target, controller.home_rotation)
    return (time.perf_counter() - start) / steps * 1e6


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--source", default=str(Path(__file__).resolve().parents[1]),
                        help="the kecbf_ros checkout to measure (default: this one)")
    parser.add_argument("--steps", type=int, default=1500)
    parser.add_argument("--rounds", type=int, default=10)
    a = parser.parse_args(argv)
    if a.steps < 1 or a.rounds < 1:
        parser.error("--steps and --rounds must be >= 1")
    source = Path(a.source).resolve()
    sys.path.insert(0, str(source))
    import numpy as np

    import kecbf_ros

    if not Path(kecbf_ros.__file__).resolve().is_relative_to(source):
        parser.error(f"--source {source}: kecbf_ros came from {kecbf_ros.__file__}")

    from kecbf_ros.contract import PANDA_HOME, PANDA_JOINTS
    from kecbf_ros.core.impedance import CartesianImpedance, ImpedanceGains
    from kecbf_ros.core.robot_model import ArmModel

    states = closed_loop(a.steps)
    controller = CartesianImpedance(ArmModel(joint_names=PANDA_JOINTS), ImpedanceGains(),
                                    np.array(PANDA_HOME))
    target = controller.home_position + np.array([0.0, 0.1, 0.0])
    minima = {}
    for kind, measure in (("filter", lambda: time_filter(states, a.steps)),
                          ("filter_prepare",
                           lambda: time_filter(states, a.steps, "prepare")),
                          ("filter_step", lambda: time_filter(states, a.steps, "step")),
                          ("controller",
                           lambda: time_controller(states, a.steps, controller, target)),
                          ("sim", lambda: time_sim(states, a.steps))):
        times = sorted(measure() for _ in range(a.rounds))
        minima[kind] = times[0]
        print(f"{kind}: min {times[0]:.1f} us, median {times[len(times) // 2]:.1f} us per "
              f"step ({a.steps} steps, {a.rounds} rounds; {source})")
    # lockstep: the sim steps, then the controller and the filter's prepare run at once
    # (two processes, two cores), then the filter's step once the nominal comes
    cycle = minima["sim"] + max(minima["controller"], minima["filter_prepare"]) \
        + minima["filter_step"]
    print(f"cycle: {cycle:.1f} us of math on a lockstep cycle's path (sim + the longer of "
          f"controller and prepare + step, from the minima)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
