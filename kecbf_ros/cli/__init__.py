"""kecbf: bringup and tools of kecbf_ros (run, demo, experiments, sweep, record, play, refilter,
report, recover, view, render, param, train, bench). ``kecbf SUBCOMMAND --help`` for each."""

import argparse
import signal
import sys

from kecbf_ros import __version__
from kecbf_ros.cli import learn, param, viz
from kecbf_ros.cli.bags import cmd_play, cmd_record, cmd_recover, cmd_refilter, cmd_report
from kecbf_ros.cli.stack import (
    add_run_arguments,
    cmd_bench,
    cmd_demo,
    cmd_experiments,
    cmd_run,
    cmd_sweep,
)
from kecbf_ros.environment import set_defaults
from kecbf_ros.errors import KecbfError


def _sigterm_as_interrupt(*_):
    raise KeyboardInterrupt


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="kecbf", description=__doc__)
    parser.add_argument("--version", action="version", version=__version__)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("run", help="one scenario of the whole stack")
    add_run_arguments(p)
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("demo", help="experiment 1 with the filter on and off (make demo)")
    p.add_argument("--out", default="runs/demo")
    p.add_argument("--robot", default="panda", help="the arm (config/robots/NAME.yaml)")
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("experiments", help="the paper's four experiments, figures, results.md")
    p.add_argument("--out", default="runs/experiments")
    p.add_argument("--quick", action="store_true", help="short runs, fewer gammas (tests)")
    p.add_argument("--only", type=int, action="append", choices=[1, 2, 3, 4, 5, 6],
                   help="run only these experiments (repeatable)")
    p.add_argument("--transport", choices=["inprocess", "dds"], default="inprocess",
                   help="inprocess (default): each run's nodes' objects stepped without DDS "
                        "(the same states bit for bit); dds: the nodes over DDS")
    p.add_argument("--compose", action="store_true",
                   help="with --transport dds: the nodes of each run in one process")
    p.add_argument("--plant", choices=["panda", "ideal"], default="panda",
                   help="the sim's plant for every run (default panda)")
    p.add_argument("--robot", default="panda", help="the arm (config/robots/NAME.yaml); "
                   "another than the Panda runs experiments 1-3 on its ideal plant")
    p.add_argument("--robots", action="store_true",
                   help="instead: the step on every robot of config/robots/ with and without "
                        "the filter (robot_steps.png, robots.md)")
    p.add_argument("--duration", type=float, default=None,
                   help="[s] of sim time of each --robots run (default the step's 6.5)")
    p.set_defaults(func=cmd_experiments)

    p = sub.add_parser("sweep", help="a campaign of runs from a SPEC.yaml: results.csv, figures")
    p.add_argument("spec", metavar="SPEC.yaml")
    p.add_argument("--out", required=True, help="folder of results.csv, the figures, table.md")
    p.add_argument("--workers", type=int, default=None,
                   help="parallel worker processes (default: the machine's cores)")
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                   help="run the cases on this Dask distributed cluster instead")
    p.add_argument("--keep-bags", action="store_true", help="keep each case's bag and summary")
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser("record", help="record topics into an MCAP bag")
    p.add_argument("-o", "--output", required=True)
    p.add_argument("topics", nargs="*")
    p.add_argument("--all", action="store_true", help="every topic that appears")
    p.add_argument("--compression", choices=["zstd", "lz4", "none"], default="zstd")
    p.add_argument("--use-sim-time", action="store_true", help="log times from /clock")
    p.add_argument("--urdf", metavar="PATH",
                   help="the robot_description written with /tf (default: the one published "
                        "on /robot_description, else the package's Panda)")
    p.add_argument("--no-robot-view", dest="robot_view", action="store_false",
                   help="no /robot_description, /tf, /tf_static from the joint states (to "
                        "record those topics as they are published)")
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

    viz.add_parsers(sub)
    param.add_parser(sub)
    learn.add_parser(sub)

    p = sub.add_parser("bench", help="filter latency and stack throughput")
    p.add_argument("--out", default="runs/bench")
    p.add_argument("--quick", action="store_true")
    p.add_argument("--soak", type=float, metavar="SECONDS",
                   help="instead: the realtime stack for this long (memory, loop, bag)")
    p.add_argument("--long", nargs="*", type=float, metavar="SECONDS",
                   help="instead: the bag tools on bags of these lengths (default 60 300): "
                        "their time and peak memory")
    p.add_argument("--env", type=int, metavar="STEPS", nargs="?", const=300,
                   help="instead: kecbf/PandaReach-v0's steps per second, one env and one "
                        "per core (default 300 steps)")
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
