"""docs/method.md's delay table: peak links' energy [J] of the step scenario (gamma 10, K_max
1 J, 2.5 s) in a closed loop without ROS (test_sampled.step_peak), the command answering
the state of step k applied from step k + d, for d = 0, 1, 2, 5 ms on both plants: the
paper's filter, then the hold condition with ``command_delay`` 0, d/2, d, 2d, d + 2 ms.

    .venv/bin/python tools/delay_table.py RATE_LIMIT

RATE_LIMIT: the rate-limit condition's torque rate [Nm/s] for the compensated columns
(1000 = the node's default, 0 = off). Prints the table's rows (markdown). About 2 min.
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from kecbf_ros.core.energy_filter import FilterParams  # noqa: E402
from test.test_sampled import NO_LIMITER, step_peak  # noqa: E402


def main() -> None:
    rate = float(sys.argv[1])
    base = dict(gamma=10.0, k_max=1.0, velocity_rate_limit=NO_LIMITER)
    print("| plant | d | paper's filter | `command_delay` 0 | d/2 | d | 2d | d + 2 ms |")
    print("|---|---|---|---|---|---|---|---|")
    for plant in ("ideal", "panda"):
        for d in (0, 1, 2, 5):
            cells = [step_peak(plant, d, FilterParams.paper(**base))]
            settings = (0.0, d / 2, d, 2 * d, d + 2) if d else (0.0, None, 0.0, None, 2.0)
            for ms in settings:
                cells.append(None if ms is None else step_peak(plant, d, FilterParams.paper(
                    **base, hold_condition=True, command_delay=ms * 1e-3,
                    torque_rate_limit=rate)))
            text = " | ".join("" if c is None else f"{c:.3f}" for c in cells)
            print(f"| {plant} | {f'{d} ms' if d else '0'} | {text} |", flush=True)


if __name__ == "__main__":
    main()
