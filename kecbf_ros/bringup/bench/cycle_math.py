"""The math on a lockstep cycle's path, without ROS: the sim's step (with the ground truth
and the wrench estimate the sim node publishes), then the longer of the controller's torque
and the filter's ``prepare`` (two processes on two cores run them at once), then the
filter's ``step`` once the nominal comes; each timed over the states of a closed loop run
first (the Panda plant, a 10 cm setpoint step, the filter holding K_max 1 J, the node's
default parameters). ``kecbf bench`` and ``tools/step_cost.py`` report it."""

import time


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


def time_mj_step(steps: int) -> float:
    """Mean time per step [us] of MuJoCo's ``mj_step`` alone on the Panda plant's model:
    the floor of the sim's step."""
    import mujoco

    from sim_bridge.panda_sim import PandaSim, SimConfig

    sim = PandaSim(SimConfig())
    model, data = sim.model, sim.data
    start = time.perf_counter()
    for _ in range(steps):
        mujoco.mj_step(model, data)
    return (time.perf_counter() - start) / steps * 1e6


def controller_p50(states, controller, target) -> float:
    """The median time [us] of one controller step over the states, each timed alone."""
    import numpy as np

    times, clock = [], time.perf_counter
    for q, dq, *_ in states:
        start = clock()
        controller.torque(q, dq, target, controller.home_rotation)
        times.append(clock() - start)
    return float(np.median(times)) * 1e6


def cycle_math(steps: int = 300, rounds: int = 10) -> dict:
    """Per kind the minimum and the median over ``rounds`` of the mean time per step [us]
    over ``steps`` states; ``cycle_us``: the minima's sum on the lockstep path;
    ``controller_p50_us``: the controller's median step; ``sim_over_mj_step``: the sim's
    step with what it publishes over ``mj_step`` alone on the same model."""
    import numpy as np

    from kecbf_ros.contract import PANDA_HOME, PANDA_JOINTS
    from kecbf_ros.core.impedance import CartesianImpedance, ImpedanceGains
    from kecbf_ros.core.robot_model import ArmModel

    states = closed_loop(steps)
    controller = CartesianImpedance(ArmModel(joint_names=PANDA_JOINTS), ImpedanceGains(),
                                    np.array(PANDA_HOME))
    target = controller.home_position + np.array([0.0, 0.1, 0.0])
    out = {}
    for kind, measure in (("filter", lambda: time_filter(states, steps)),
                          ("filter_prepare", lambda: time_filter(states, steps, "prepare")),
                          ("filter_step", lambda: time_filter(states, steps, "step")),
                          ("controller",
                           lambda: time_controller(states, steps, controller, target)),
                          ("sim", lambda: time_sim(states, steps)),
                          ("mj_step", lambda: time_mj_step(steps))):
        times = sorted(measure() for _ in range(rounds))
        out[kind] = {"min_us": round(times[0], 1), "median_us": round(times[len(times) // 2], 1)}
    out["controller_p50_us"] = round(min(controller_p50(states, controller, target)
                                         for _ in range(rounds)), 1)
    # the sim's step with what its node publishes, over MuJoCo's step alone
    out["sim_over_mj_step"] = round(out["sim"]["min_us"] / out["mj_step"]["min_us"], 2)
    minima = {kind: figures["min_us"] for kind, figures in out.items()
              if isinstance(figures, dict)}
    out["cycle_us"] = round(minima["sim"] + max(minima["controller"], minima["filter_prepare"])
                            + minima["filter_step"], 1)
    out.update(steps=steps, rounds=rounds)
    return out
