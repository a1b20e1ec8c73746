"""kecbf: bringup and tools of kecbf_ros (run, demo, experiments, record, play, refilter,
report, recover, param, bench). ``kecbf SUBCOMMAND --help`` for each."""

import argparse
import json
import signal
import sys
import time
from pathlib import Path

from kecbf_ros import __version__
from kecbf_ros.environment import set_defaults
from kecbf_ros.errors import KecbfError


def _sigterm_as_interrupt(*_):
    raise KeyboardInterrupt


def _add_run_arguments(p: argparse.ArgumentParser) -> None:
    from kecbf_ros.bringup.run import FILTERS, MODES, REALTIME_PRIORITY, SCENARIOS, SCHEDULING

    p.add_argument("--scenario", choices=list(SCENARIOS), default="step")
    p.add_argument("--filter", choices=list(FILTERS), default="agnostic")
    p.add_argument("--gamma", type=float, default=10.0, help="[1/s] (default 10)")
    p.add_argument("--k-max", type=float, default=None,
                   help="[J] (default: the scenario's: step 1, contact_loss 1, push 0.3, "
                        "power_injection 0)")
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
    p.add_argument("--fault", action="append", default=[], metavar="KIND:ARG@T",
                   help="inject a fault at sim time T [s]: kill:controller@1.2, "
                        "restart:filter@1.5, k_max:0.3@1.0 (publish a lower limit); "
                        "repeatable")


def cmd_run(a) -> int:
    from kecbf_ros.bringup.run import RunOptions, parse_fault, parse_set, run_scenario

    summary = run_scenario(RunOptions(
        scenario=a.scenario, filter=a.filter, gamma=a.gamma, k_max=a.k_max, solver=a.solver,
        power=a.power, duration=a.duration, mode=a.mode, compose=a.compose,
        out=a.out or f"runs/{a.scenario}", plots=not a.no_plots,
        overrides=parse_set(a.set), faults=tuple(parse_fault(f) for f in a.fault),
        realtime_priority=a.realtime_priority, scheduling=a.scheduling))
    print(f"kecbf run: wrote {summary['bag']}, {Path(summary['bag']).parent / 'summary.json'}"
          + (f" and {len(summary.get('plots', []))} plots" if summary.get("plots") else ""))
    return 0


def cmd_demo(a) -> int:
    from kecbf_ros.bringup.experiments import demo

    return demo(Path(a.out))


def cmd_experiments(a) -> int:
    from kecbf_ros.bringup.experiments import run_all

    return run_all(Path(a.out), quick=a.quick, only=a.only, compose=a.compose, plant=a.plant)


def cmd_record(a) -> int:
    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

    from kecbf_ros.bags.recorder import BagRecorder
    from kecbf_ros.ros.spinning import shut_down

    if not a.topics and not a.all:
        raise KecbfError("kecbf record: name topics or give --all")
    rclpy.init()
    recorder = BagRecorder(a.output, a.topics, all_topics=a.all, compression=a.compression,
                           sim_time=a.use_sim_time)
    executor = SingleThreadedExecutor()
    executor.add_node(recorder)
    print(f"kecbf record: writing {a.output} ({'all topics' if a.all else ', '.join(a.topics)})"
          "; Ctrl-C to stop", flush=True)
    try:
        while rclpy.ok():
            executor.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):  # Ctrl-C, SIGINT via rclpy
        pass
    finally:
        recorder.close()
        print(f"kecbf record: closed {a.output}: {recorder.writer.message_count} messages "
              f"{json.dumps(recorder.counts)}", flush=True)
        shut_down(executor, [recorder])
    return 0


def cmd_play(a) -> int:
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from kecbf_ros.bags.recorder import BagPlayer
    from kecbf_ros.ros.spinning import shut_down

    remaps = {}
    for item in a.remap or []:
        if ":=" not in item:
            raise KecbfError(f"--remap {item!r}: use from:=to")
        src, dst = item.split(":=", 1)
        remaps[src] = dst
    rclpy.init()
    try:
        player = BagPlayer(a.bag, rate=a.rate, topics=a.topics, remaps=remaps,
                           start_offset=a.start_offset, publish_clock=a.clock)
    except ValueError as err:
        rclpy.try_shutdown()
        raise KecbfError(str(err)) from None
    executor = SingleThreadedExecutor()
    executor.add_node(player)
    try:
        # let subscribers match before the first message: until every played topic has a
        # matched subscriber, at most --wait seconds (a recorder started with --all needs
        # more than a second to see, subscribe and be matched)
        deadline = time.monotonic() + a.wait
        while time.monotonic() < deadline and not player.all_matched():
            executor.spin_once(timeout_sec=0.05)
        if not player.all_matched():
            print(f"kecbf play: no subscriber matched on {player.unmatched()} within "
                  f"--wait {a.wait:g} s; publishing anyway (what is sent before a match is "
                  "lost)", file=sys.stderr, flush=True)
        while True:
            n = player.play_once(executor)
            print(f"kecbf play: published {n} messages from {a.bag}", flush=True)
            if not a.loop or not rclpy.ok():
                break
    except KeyboardInterrupt:
        pass
    finally:
        shut_down(executor, [player])
    return 0


def cmd_refilter(a) -> int:
    from kecbf_ros.offline.refilter import refilter

    result = refilter(a.bag, a.output, gamma=a.gamma, k_max=a.k_max, solver=a.solver,
                      interaction_aware=True if a.interaction_aware else None,
                      command_delay=a.command_delay, hold_condition=a.hold_condition,
                      torque_rate_limit=a.torque_rate_limit, contact_frames=a.contact_frames,
                      contact_energy_limits=a.contact_limits,
                      contact_body_regions=a.contact_regions,
                      contact_reduced_mass=a.contact_reduced_mass)
    print(json.dumps(result, indent=2))
    return 0


def cmd_report(a) -> int:
    from kecbf_ros.offline.report import report

    paths = report(a.bag, Path(a.out) if a.out else None, csv=a.csv)
    for p in paths:
        print(p)
    return 0


def cmd_recover(a) -> int:
    from kecbf_ros.bags.bagfile import recover

    result = recover(a.bag, a.output)
    print(f"kecbf recover: {result.messages} messages on {result.topics} topics saved into "
          f"{a.output}")
    if result.damage:
        print(f"kecbf recover: {a.bag} is readable up to about byte {result.intact_bytes} of "
              f"{result.input_bytes}; there: {result.damage}")
    return 0


def _typed_parameter(name: str, value, declared):
    """A Parameter of the declared type: ``gamma 20`` means 20.0 for a double (ros2 param
    set would refuse it), ``[]`` an empty list of the declared element type."""
    from rcl_interfaces.msg import ParameterType
    from rclpy.parameter import Parameter

    if declared == ParameterType.PARAMETER_DOUBLE and isinstance(value, int) \
            and not isinstance(value, bool):
        value = float(value)
    if declared == ParameterType.PARAMETER_DOUBLE_ARRAY and isinstance(value, list):
        value = [float(v) if isinstance(v, int) and not isinstance(v, bool) else v
                 for v in value]
    arrays = {ParameterType.PARAMETER_DOUBLE_ARRAY: Parameter.Type.DOUBLE_ARRAY,
              ParameterType.PARAMETER_STRING_ARRAY: Parameter.Type.STRING_ARRAY,
              ParameterType.PARAMETER_INTEGER_ARRAY: Parameter.Type.INTEGER_ARRAY,
              ParameterType.PARAMETER_BOOL_ARRAY: Parameter.Type.BOOL_ARRAY}
    if value == [] and declared in arrays:
        return Parameter(name, arrays[declared], [])
    return Parameter(name, value=value)


def cmd_param(a) -> int:
    """Get or set a node's parameter without ros2cli (what `ros2 param get/set` does)."""
    import rclpy
    import yaml
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient

    rclpy.init()
    node = Node("kecbf_param_client")
    try:
        client = AsyncParameterClient(node, a.node)
        if not client.wait_for_services(timeout_sec=a.timeout):
            raise KecbfError(f"node {a.node!r} not found (is it running, same ROS_DOMAIN_ID?)")
        if a.value is None:
            future = client.get_parameters([a.name])
            rclpy.spin_until_future_complete(node, future, timeout_sec=a.timeout)
            from rcl_interfaces.msg import Parameter as ParameterMsg

            value = Parameter.from_parameter_msg(
                ParameterMsg(name=a.name, value=future.result().values[0])).value
            print(f"{a.node} {a.name} = {value!r}")
            return 0
        pairs = [(a.name, a.value), *[tuple(x) for x in a.also]]
        names = [name for name, _ in pairs]
        types = client.get_parameter_types(names)
        rclpy.spin_until_future_complete(node, types, timeout_sec=a.timeout)
        declared = types.result().types if types.result() else [None] * len(names)
        params = [_typed_parameter(name, yaml.safe_load(text), kind)  # as ros2 param set
                  for (name, text), kind in zip(pairs, declared, strict=True)]
        # several: one atomic change (contact_frames with their limits, say)
        future = client.set_parameters_atomically(params) if len(params) > 1 else \
            client.set_parameters(params)
        rclpy.spin_until_future_complete(node, future, timeout_sec=a.timeout)
        if future.result() is None:
            raise KecbfError(f"{a.node} did not answer within {a.timeout:g} s")
        results = future.result().results if len(params) == 1 else [future.result().result]
        shown = ", ".join(f"{p.name} = {p.value!r}" for p in params)
        if not results[0].successful:
            raise KecbfError(f"{a.node} refused {shown}: {results[0].reason}")
        print(f"{a.node} {shown}: set")
        return 0
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


def cmd_bench(a) -> int:
    from kecbf_ros.bringup.bench import bench, soak

    if a.soak is not None:
        if not a.soak > 0:
            raise KecbfError(f"--soak {a.soak}: must be > 0 [s]")
        report = soak(Path(a.out), a.soak)
        print(json.dumps({k: v for k, v in report.items() if k != "samples"}, indent=2))
        return 0
    print(json.dumps(bench(Path(a.out), quick=a.quick), indent=2))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="kecbf", description=__doc__)
    parser.add_argument("--version", action="version", version=__version__)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("run", help="one scenario of the whole stack")
    _add_run_arguments(p)
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("demo", help="experiment 1 with the filter on and off (make demo)")
    p.add_argument("--out", default="runs/demo")
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("experiments", help="the paper's four experiments, figures, results.md")
    p.add_argument("--out", default="runs/experiments")
    p.add_argument("--quick", action="store_true", help="short runs, fewer gammas (tests)")
    p.add_argument("--only", type=int, action="append", choices=[1, 2, 3, 4, 5],
                   help="run only these experiments (repeatable)")
    p.add_argument("--compose", action="store_true",
                   help="the nodes of each run in one process (faster; same results)")
    p.add_argument("--plant", choices=["panda", "ideal"], default="panda",
                   help="the sim's plant for every run (default panda)")
    p.set_defaults(func=cmd_experiments)

    p = sub.add_parser("record", help="record topics into an MCAP bag")
    p.add_argument("-o", "--output", required=True)
    p.add_argument("topics", nargs="*")
    p.add_argument("--all", action="store_true", help="every topic that appears")
    p.add_argument("--compression", choices=["zstd", "lz4", "none"], default="zstd")
    p.add_argument("--use-sim-time", action="store_true", help="log times from /clock")
    p.set_defaults(func=cmd_record)

    p = sub.add_parser("play", help="publish a bag with its recorded timing")
    p.add_argument("bag")
    p.add_argument("--rate", type=float, default=1.0)
    p.add_argument("--loop", action="store_true")
    p.add_argument("--topics", nargs="+")
    p.add_argument("--remap", action="append", metavar="FROM:=TO")
    p.add_argument("--start-offset", type=float, default=0.0, help="[s] into the bag")
    p.add_argument("--clock", action="store_true", help="also publish /clock")
    p.add_argument("--wait", type=float, default=5.0,
                   help="[s] at most to wait for a subscriber on every played topic")
    p.set_defaults(func=cmd_play)

    p = sub.add_parser("refilter", help="re-run the filter offline on a bag")
    p.add_argument("bag")
    p.add_argument("-o", "--output", required=True, help="output bag (.mcap) or .csv")
    p.add_argument("--gamma", type=float)
    p.add_argument("--k-max", type=float)
    p.add_argument("--solver", choices=["closed_form", "osqp"])
    p.add_argument("--interaction-aware", action="store_true")
    p.add_argument("--command-delay", type=float, metavar="S",
                   help="[s] replay as if each command acted this late (the predictor)")
    p.add_argument("--contact-frames", nargs="+", metavar="FRAME",
                   help="limit the contact energy of these URDF frames (replaces the run's)")
    p.add_argument("--contact-limits", nargs="+", type=float, metavar="J",
                   help="one energy limit per contact frame [J]")
    p.add_argument("--contact-regions", nargs="+", metavar="REGION",
                   help="one ISO/TS 15066 body region per contact frame")
    p.add_argument("--contact-reduced-mass", action="store_true", default=None,
                   help="ISO's reduced mass with the regions' human masses")
    p.add_argument("--hold-condition", action=argparse.BooleanOptionalAction, default=None,
                   help="the hold-interval condition on or off (default: the recording's)")
    p.add_argument("--torque-rate-limit", type=float, default=None, metavar="NM_PER_S",
                   help="the robot's torque-rate limit the filter holds for, 0 = not "
                        "modelled [Nm/s] (default: the recording's)")
    p.set_defaults(func=cmd_refilter)

    p = sub.add_parser("report", help="standard figures of a run from its bag")
    p.add_argument("bag")
    p.add_argument("--out", help="folder (default: beside the bag)")
    p.add_argument("--csv", action="store_true", help="also export the topics as CSV tables")
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("recover", help="save what is left of a bag whose recorder was killed")
    p.add_argument("bag")
    p.add_argument("-o", "--output", required=True)
    p.set_defaults(func=cmd_recover)

    p = sub.add_parser("param", help="get or set a node's parameter (no ros2cli needed)")
    p.add_argument("node", help="node name, e.g. /kecbf_filter")
    p.add_argument("name")
    p.add_argument("value", nargs="?", help="YAML value to set; omit to get")
    p.add_argument("--and", dest="also", nargs=2, action="append", default=[],
                   metavar=("NAME", "VALUE"),
                   help="set this one too, in the same atomic change (repeatable)")
    p.add_argument("--timeout", type=float, default=5.0, help="[s]")
    p.set_defaults(func=cmd_param)

    p = sub.add_parser("bench", help="filter latency and stack throughput")
    p.add_argument("--out", default="runs/bench")
    p.add_argument("--quick", action="store_true")
    p.add_argument("--soak", type=float, metavar="SECONDS",
                   help="instead: the realtime stack for this long (memory, loop, bag)")
    p.set_defaults(func=cmd_bench)
    return parser


def main(argv=None) -> int:
    set_defaults()
    signal.signal(signal.SIGTERM, _sigterm_as_interrupt)
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except KecbfError as err:
        print(f"kecbf {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"kecbf {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
