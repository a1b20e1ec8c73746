"""``kecbf run``, ``demo``, ``experiments``, ``bench``: the stack's commands."""

import argparse
import json
import sys
from pathlib import Path

from kecbf_ros.errors import KecbfError


def add_run_arguments(p: argparse.ArgumentParser) -> None:
    from kecbf_ros.bringup.options import FILTERS, MODES, SCHEDULING, TRANSPORTS
    from kecbf_ros.bringup.scenarios import SCENARIOS
    from kecbf_ros.bringup.scheduling import REALTIME_PRIORITY

    p.add_argument("--scenario", choices=list(SCENARIOS), default="step")
    p.add_argument("--filter", choices=list(FILTERS), default="agnostic")
    p.add_argument("--gamma", type=float, default=10.0, help="[1/s] (default 10)")
    p.add_argument("--k-max", type=float, default=None,
                   help="[J] (default: the scenario's: step 1, contact_loss 1, push 0.3, "
                        "power_injection 0, protective_stop 1, collision 1000: its contact "
                        "row is the limit)")
    p.add_argument("--solver", choices=["closed_form", "osqp"], default="closed_form")
    p.add_argument("--power", type=float, default=0.5, help="[W] power_injection P_ext")
    p.add_argument("--duration", type=float, default=None, help="[s] of sim time")
    p.add_argument("--mode", choices=list(MODES), default="lockstep")
    p.add_argument("--compose", action="store_true",
                   help="run the three nodes in this process instead of one process each")
    p.add_argument("--out", default=None, help="output folder (default runs/<scenario>)")
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--set", action="append", default=[], metavar="NODE.NAME=VALUE",
                   help="override one parameter of one node (NODE: sim, controller, filter; "
                        "VALUE in YAML), e.g. --set sim.plant=ideal; repeatable")
    p.add_argument("--realtime-priority", type=int, default=0, metavar="N",
                   help="run the robot's loop (realtime: the sim and the filter; lockstep: "
                        f"every node) with SCHED_FIFO priority N (1-99, e.g. "
                        f"{REALTIME_PRIORITY}; default 0: normal scheduling; needs root or "
                        "CAP_SYS_NICE, else said and run at normal); in realtime on a loaded "
                        "machine the controller then waits")
    p.add_argument("--scheduling", choices=list(SCHEDULING), default="batch",
                   help="the Linux policy of the run's processes outside SCHED_FIFO: batch "
                        "(default: SCHED_BATCH, a thread a message wakes does not preempt "
                        "the one running) or normal (SCHED_OTHER)")
    p.add_argument("--robot", default="panda", metavar="NAME",
                   help="the arm, config/robots/NAME.yaml: panda (default), ur5, xarm7")
    p.add_argument("--transport", choices=list(TRANSPORTS), default="dds",
                   help="dds (default): the nodes over DDS; inprocess: their objects stepped "
                        "in this process without DDS, lockstep only (bit-identical states)")
    p.add_argument("--fault", action="append", default=[], metavar="KIND:ARG@T",
                   help="inject a fault at sim time T [s]: kill:controller@1.2, "
                        "restart:filter@1.5, k_max:0.3@1.0 (publish a lower limit); "
                        "repeatable")


def cmd_run(a) -> int:
    from kecbf_ros.bringup.options import RunOptions, parse_fault, parse_set
    from kecbf_ros.bringup.run import run_scenario

    summary = run_scenario(RunOptions(
        scenario=a.scenario, filter=a.filter, gamma=a.gamma, k_max=a.k_max, solver=a.solver,
        power=a.power, duration=a.duration, mode=a.mode, compose=a.compose,
        out=a.out or f"runs/{a.scenario}", plots=not a.no_plots,
        overrides=parse_set(a.set), faults=tuple(parse_fault(f) for f in a.fault),
        realtime_priority=a.realtime_priority, scheduling=a.scheduling,
        transport=a.transport, robot=a.robot))
    print(f"kecbf run: wrote {summary['bag']}, {Path(summary['bag']).parent / 'summary.json'}"
          + (f" and {len(summary.get('plots', []))} plots" if summary.get("plots") else ""))
    if summary["robot_fault"]:
        from kecbf_ros.contract import ROBOT_FAULT_EXIT

        print(f"kecbf run: robot fault: {summary['robot_fault']}", file=sys.stderr)
        return ROBOT_FAULT_EXIT
    return 0


def cmd_demo(a) -> int:
    from kecbf_ros.bringup.experiments import demo

    return demo(Path(a.out), robot=a.robot)


def cmd_experiments(a) -> int:
    from kecbf_ros.bringup.experiments import run_all

    if a.robots:
        from kecbf_ros.bringup.robot_steps import robot_steps

        return robot_steps(Path(a.out), duration=a.duration)
    if a.duration is not None:
        raise KecbfError("--duration is --robots' (the experiments have their own)")
    if a.compose and a.transport == "inprocess":
        raise KecbfError("--compose is a DDS transport: give --transport dds with it")
    how = {"transport": "inprocess"} if a.transport == "inprocess" else {"compose": a.compose}
    return run_all(Path(a.out), quick=a.quick, only=a.only, how=how, plant=a.plant,
                   robot=a.robot)


def cmd_sweep(a) -> int:
    from kecbf_ros.bringup.options import RunError
    from kecbf_ros.bringup.sweep import run_sweep

    if a.workers is not None and a.workers < 1:
        raise KecbfError(f"--workers {a.workers}: at least 1")
    try:
        report = run_sweep(a.spec, a.out, workers=a.workers, scheduler=a.scheduler,
                           keep_bags=a.keep_bags)
    except RunError as err:
        raise KecbfError(str(err)) from None
    print(f"kecbf sweep: {report['cases']} cases ({report['ran']} run, {report['skipped']} "
          f"already in results.csv, {report['failed']} failed): {report['results']}"
          + "".join(f", {p}" for p in report["figures"])
          + (f", {report['table']}" if "table" in report else ""))
    return 1 if report["failed"] else 0


def cmd_bench(a) -> int:
    from kecbf_ros.bringup.bench import bench, soak

    if a.long is not None:
        from kecbf_ros.bringup.bench.long_bags import long_bags

        lengths = tuple(a.long) or (60.0, 300.0)
        if len(lengths) < 2 or not all(x > 0 for x in lengths):
            raise KecbfError(f"--long {' '.join(map(str, a.long))}: two or more lengths "
                             "> 0 [s]")
        print(json.dumps(long_bags(Path(a.out) / "long", lengths), indent=2))
        return 0
    if a.env is not None:
        from kecbf_ros.bringup.bench.gym_env import env_throughput

        if a.env < 1:
            raise KecbfError(f"--env {a.env}: at least 1 step")
        print(json.dumps(env_throughput(a.env), indent=2))
        return 0
    if a.soak is not None:
        if not a.soak > 0:
            raise KecbfError(f"--soak {a.soak}: must be > 0 [s]")
        report = soak(Path(a.out), a.soak)
        print(json.dumps({k: v for k, v in report.items() if k != "samples"}, indent=2))
        return 0
    print(json.dumps(bench(Path(a.out), quick=a.quick), indent=2))
    return 0
