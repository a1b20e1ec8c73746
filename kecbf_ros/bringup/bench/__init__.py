"""``kecbf bench``: what a step costs, and how well the stack keeps the robot's loop.

- ``filter_step``: the filter core alone (mass matrix + solve) per configuration [us],
  ``node_defaults`` the node's own; each p50 over Pinocchio's ``computeAllTerms`` timed in
  the same process (``compute_all_terms_us``).
- ``stacked_qp``: the total condition, two contact rows and the box, as the filter solves
  them (the rows' closed form where the box does not bind, else OSQP) and by OSQP alone.
- ``filter_vs_relay``: one probe sends the same state + nominal pairs on a 1 kHz wall-clock
  schedule to a ``safety_filter`` process and to a bare relay process (nominal copied to
  command), in the same run, and times state -> command for each: the ratio is what the
  filter node costs beyond DDS itself.
- ``relay_floor``: the loop with no work in it, right before and right after the stack's
  runs: bare rclpy relays in three processes (controller, filter, recorder) and a sim that
  only publishes, lockstep and on the 1 kHz schedule; ``versus_floor``: the stack's loop
  figures over the floor's, measured in the same bench.
- ``stack_lockstep``: lockstep throughput of the step scenario: processes, composed, with
  SCHED_FIFO, and in process (``--transport inprocess``), with the whole command's time.
- ``sweep``: the same ``kecbf sweep`` on one worker and on two, in this process and as
  fresh commands, between two runs of the machine's parallel floor (one busy process
  alone against two at once).
- ``gym_env``: ``kecbf/PandaReach-v0``'s steps per second, one env and AsyncVectorEnv with
  one env per core (``--env`` alone: only this).
- ``stack_realtime``: the realtime step scenario, three processes + recorder: the
  summary's realtime_factor, command latency and fresh_command_fraction, of the median of
  three runs (one each with normal scheduling, with SCHED_FIFO, and on the ideal plant).
- ``cycle_math``: the math on a lockstep cycle's path alone; ``lockstep_bound``: the floor's
  cycle plus that math, the fastest lockstep loop they allow; ``targets``: the loop's
  targets judged on this run's figures.
- ``--soak SECONDS`` (alone): the realtime stack for that long; memory of each process over
  time, the loop's figures, energy, and the bag's integrity (``soak``).

Timings on a shared machine are noisy: compare ratios measured in one run.
"""

import json
import os
import platform
from datetime import UTC, datetime
from pathlib import Path

from kecbf_ros.bringup.bench.core import filter_latency, stacked_qp_latency
from kecbf_ros.bringup.bench.cycle_math import cycle_math
from kecbf_ros.bringup.bench.gym_env import env_throughput
from kecbf_ros.bringup.bench.probes import filter_vs_relay, floor_fresh_fraction, relay_floor
from kecbf_ros.bringup.bench.stack import (
    QUICK_FIFO_REFUSAL,
    soak,
    stack_realtime,
    stack_realtime_median,
    stack_throughput,
    sweep_scaling,
    versus_floor,
)
from kecbf_ros.bringup.bench.table import markdown
from kecbf_ros.bringup.bench.targets import lockstep_bound, targets
from kecbf_ros.bringup.scheduling import REALTIME_PRIORITY

__all__ = ["bench", "filter_latency", "filter_vs_relay", "floor_fresh_fraction",
           "relay_floor", "soak", "stack_realtime", "stack_throughput", "stacked_qp_latency",
           "sweep_scaling", "versus_floor"]


def bench(out: Path, quick: bool = False) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    floor_steps = 300 if quick else 3000
    filter_step, compute_all_terms = filter_latency(200 if quick else 5000)
    report = {
        "date": datetime.now(UTC).isoformat(timespec="seconds"),
        "machine": f"{platform.node()} {platform.machine()}, "
                   f"{os.cpu_count()} cores, Python {platform.python_version()}",
        "filter_step": filter_step,
        "compute_all_terms_us": compute_all_terms,  # the reference of filter_step's ratios
        "stacked_qp": stacked_qp_latency(200 if quick else 5000),
        "filter_vs_relay": filter_vs_relay(500 if quick else 5000),
        "cycle_math": cycle_math(40 if quick else 300, 2 if quick else 10),
        # the bare loop, right before and right after the stack's runs
        "relay_floor": {"before": relay_floor(floor_steps)},
        "stack_lockstep": stack_throughput(out, 0.5 if quick else 5.0, fifo=not quick),
        "sweep": sweep_scaling(out, 4 if quick else 16, 0.3 if quick else 1.5,
                               1 if quick else 3),
        "gym_env": env_throughput(10 if quick else 300),
        "stack_realtime": stack_realtime_median(out, 1.0 if quick else 10.0,
                                                2 if quick else 3),
        # the same with SCHED_OTHER everywhere: what the default SCHED_BATCH changes
        "stack_realtime_normal_scheduling": stack_realtime(out, 1.0 if quick else 10.0,
                                                           scheduling="normal"),
        "stack_realtime_fifo": {"refused": QUICK_FIFO_REFUSAL} if quick else
        stack_realtime(out, 10.0, REALTIME_PRIORITY),
        # the energy limit in realtime on the other plant too
        "stack_realtime_ideal": stack_realtime(out, 1.0 if quick else 10.0, plant="ideal"),
    }
    report["relay_floor"]["after"] = relay_floor(floor_steps)
    report["versus_floor"] = versus_floor(report)
    report["lockstep_bound"] = lockstep_bound(report)
    report["targets"] = targets(report)
    (out / "bench.json").write_text(json.dumps(report, indent=2) + "\n")
    (out / "bench.md").write_text(markdown(report))
    return report
