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
from pathlib import Path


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
    import kecbf_ros

    if not Path(kecbf_ros.__file__).resolve().is_relative_to(source):
        parser.error(f"--source {source}: kecbf_ros came from {kecbf_ros.__file__}")
    try:
        from kecbf_ros.bringup.bench.cycle_math import cycle_math
    except ImportError:
        parser.error(f"--source {source}: a checkout with kecbf_ros/bringup/bench/"
                     "cycle_math.py (older ones: run their own tools/step_cost.py)")
    figures = cycle_math(a.steps, a.rounds)
    for kind in ("filter", "filter_prepare", "filter_step", "controller", "sim"):
        print(f"{kind}: min {figures[kind]['min_us']:.1f} us, median "
              f"{figures[kind]['median_us']:.1f} us per step ({a.steps} steps, {a.rounds} "
              f"rounds; {source})")
    # lockstep: the sim steps, then the controller and the filter's prepare run at once
    # (two processes, two cores), then the filter's step once the nominal comes
    print(f"cycle: {figures['cycle_us']:.1f} us of math on a lockstep cycle's path (sim + the "
          "longer of controller and prepare + step, from the minima)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
