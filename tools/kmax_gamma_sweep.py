"""docs/method.md's K_max x gamma sweep: the step scenario's peak links' energy / K_max in a
closed loop without ROS (sim core + impedance law + filter core, test_sampled.step_peak),
K_max in {0.3, 0.5, 1, 2} J x gamma in {5, 10, 25, 50}, 3.5 s each.

    .venv/bin/python tools/kmax_gamma_sweep.py PLANT SETPOINT_FILTER RATE_LIMIT

PLANT: panda or ideal; SETPOINT_FILTER: 0.005 (the controller's default) or 1 (a true
step); RATE_LIMIT: the rate-limit condition's torque rate [Nm/s], 0 = off. The hold
condition is on, the velocity rate limiter off (as config/filter.yaml). Prints each
case's ratio and the largest. About 4 min per call here.
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from kecbf_ros.core.energy_filter import FilterParams  # noqa: E402
from test.test_sampled import NO_LIMITER, step_peak  # noqa: E402


def main() -> None:
    plant, alpha, rate = sys.argv[1], float(sys.argv[2]), float(sys.argv[3])
    ratios = []
    for k_max in (0.3, 0.5, 1.0, 2.0):
        for gamma in (5.0, 10.0, 25.0, 50.0):
            params = FilterParams.paper(gamma=gamma, k_max=k_max, velocity_rate_limit=NO_LIMITER,
                                  hold_condition=True, torque_rate_limit=rate)
            ratio = step_peak(plant, 0, params, alpha=alpha, steps=3500) / k_max
            ratios.append((ratio, k_max, gamma))
            print(f"K_max {k_max:g} J, gamma {gamma:g}: peak / K_max {ratio:.4f}", flush=True)
    worst = max(ratios)
    print(f"{plant}, setpoint_filter {alpha:g}, rate limit {rate:g} Nm/s: largest "
          f"{worst[0]:.4f} (K_max {worst[1]:g} J, gamma {worst[2]:g})")


if __name__ == "__main__":
    main()
