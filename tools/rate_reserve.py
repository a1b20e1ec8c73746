"""Where the rate-limit condition's reserve is a bound and where it is not (docs/method.md,
"A rate-limited robot"): the true setpoint step on the ideal plant at K_max 0.3 J, gamma
50 (the sweep's hardest case), the sim core, the impedance law and the filter core in one
loop, for several beta (``rate_reserve_fraction``).

Per beta it prints the peak energy over K_max; the first step at which the rate barrier
``h_r = K_max - K - R(a)`` went negative, with K and R there; and rho, the share of the
fastest ramp that the arm's own acceleration gives back, ``ddq . a / (r ||dq||_1)`` at
the applied torque a (the reserve R_beta bounds the energy a positive power still adds
while rho <= 1 - beta): its largest value before h_r first went negative, and near K_max.

    .venv/bin/python tools/rate_reserve.py [--betas 0.1 0.05 0.02]
"""

import argparse

import numpy as np

from kecbf_ros.contract import PANDA_HOME, PANDA_TORQUE_RATE_LIMIT
from kecbf_ros.core.energy_filter import EnergyFilter, FilterParams
from kecbf_ros.core.impedance import (
    CartesianImpedance,
    ImpedanceGains,
    ImpedanceLoop,
    SetpointFilter,
    SquareWave,
)
from kecbf_ros.core.rate_limit import reserve_of
from kecbf_ros.core.robot_model import ArmModel
from sim_bridge.panda_sim import PandaSim, SimConfig

K_MAX, GAMMA, STEPS = 0.3, 50.0, 3500  # [J], [1/s], 1 kHz steps: the step and its return
NEAR_K_MAX = 0.8  # "near K_max": K above this share of it


def run(beta: float) -> dict:
    params = FilterParams.paper(gamma=GAMMA, k_max=K_MAX, velocity_rate_limit=(0.0,) * 7,
                                hold_condition=True, torque_rate_limit=PANDA_TORQUE_RATE_LIMIT,
                                rate_reserve_fraction=beta)
    rate = params.torque_rate_limit
    sim, model = PandaSim(SimConfig(plant="ideal")), ArmModel()
    # the controller node's own loop, with the setpoint filter off: the true step
    controller = ImpedanceLoop(CartesianImpedance(model, ImpedanceGains(), np.array(PANDA_HOME)),
                               SquareWave("y", 0.4, 6.0, 0.5), SetpointFilter(1.0))
    core = EnergyFilter(model, params)
    peak, first_negative, rho_before, rho_near = 0.0, None, 0.0, 0.0
    for _ in range(STEPS):
        q, dq, t = sim.q, sim.dq, sim.time
        command = core.step(q, dq, controller.torque(t, q, dq)[0], t).torque
        sim.step(command)
        q, dq, energy = sim.q, sim.dq, sim.kinetic_energy()
        peak = max(peak, energy)
        a, speed = core.applied.torque, float(np.abs(dq).sum())
        if a is None or speed <= 1e-9:
            continue
        reserve = reserve_of(dq, a, beta * rate * speed)
        if first_negative is None and K_MAX - energy - reserve < 0.0:
            first_negative = (sim.time, energy, reserve)
        if float(dq @ a) > 0.0:
            # the ideal plant: gravity compensated by the robot, no external torque
            ddq = model.forward_dynamics(q, dq, a, gravity=False)
            rho = float(ddq @ a) / (rate * speed)
            if first_negative is None:
                rho_before = max(rho_before, rho)
            if energy > NEAR_K_MAX * K_MAX:
                rho_near = max(rho_near, rho)
    return {"beta": beta, "peak_over_k_max": peak / K_MAX, "h_r_first_negative": first_negative,
            "max_rho_before": rho_before, "max_rho_near_k_max": rho_near}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--betas", type=float, nargs="+", default=[0.1, 0.05, 0.02])
    args = parser.parse_args()
    print(f"ideal plant, true step, K_max {K_MAX} J, gamma {GAMMA} 1/s, {STEPS} steps")
    print("| beta | peak / K_max | h_r < 0 first at [s] (K, R [J]) | max rho before | "
          "max rho, K > 0.8 K_max |\n|---|---|---|---|---|")
    for beta in args.betas:
        r = run(beta)
        neg = r["h_r_first_negative"]
        where = "never" if neg is None else f"{neg[0]:.3f} ({neg[1]:.3f}, {neg[2]:.3f})"
        print(f"| {beta:g} | {r['peak_over_k_max']:.3f} | {where} | {r['max_rho_before']:.3g} "
              f"| {r['max_rho_near_k_max']:.3g} |")


if __name__ == "__main__":
    main()
