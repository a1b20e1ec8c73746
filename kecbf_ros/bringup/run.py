"""``kecbf run``: the whole stack for one scenario, wired by this script instead of launch.

Starts the sim, the controller and the filter (each its own process, as launch would, or
composed in this process with ``compose=True``; or, ``transport='inprocess'``, their objects
stepped here without DDS: ``inprocess``), records the bag here, stops everything
at the end, on Ctrl-C or when a node dies (children also get SIGTERM if this process is
killed), and writes the bag, ``summary.json`` and plots into the output folder. The pieces:
``options`` (what is asked), ``scenarios``, ``wiring`` (each node's arguments),
``scheduling``, ``processes``, ``stack_guard``, ``recording`` (the run itself), ``summary``."""

import json
from pathlib import Path

from kecbf_ros.bringup.options import RunError, RunOptions  # noqa: F401 - the run's API
from kecbf_ros.bringup.recording import record
from kecbf_ros.bringup.scheduling import (
    batch_scheduling,
    with_permitted_priority,
    with_permitted_scheduling,
)
from kecbf_ros.bringup.summary import summary_of
from kecbf_ros.bringup.wiring import check_overrides, node_arguments


def run_scenario(opts: RunOptions, monitor=None, analyse=None) -> dict:
    """Run one scenario of the whole stack; returns the summary (also in summary.json).
    ``monitor(sim_time_s, pids)``, if given, is called about once a second while the sim
    steps, with the process id of each node (``kecbf bench --soak`` samples memory);
    ``analyse(run)``, if given, adds its figures (a dict) from the run's data to the
    summary (``kecbf sweep``: the step's travel time)."""
    from kecbf_ros.offline.analysis import load_run

    opts.validate()
    opts = with_permitted_scheduling(with_permitted_priority(opts))
    out = Path(opts.out)
    out.mkdir(parents=True, exist_ok=True)
    bag_path = out / f"{opts.scenario}.mcap"
    args = node_arguments(opts)
    if opts.transport == "inprocess":  # no processes: node_values checks the overrides
        from kecbf_ros.bringup.inprocess import run_inprocess

        wall, lost, faults = run_inprocess(opts, bag_path, args)
    else:
        check_overrides(opts, args)
        with batch_scheduling(opts.scheduling == "batch"):
            wall, lost, faults = record(opts, bag_path, args, monitor)
    run = load_run(bag_path)
    summary = summary_of(opts, run, bag_path, wall, lost, faults)
    if analyse is not None:
        summary.update(analyse(run))
    if opts.plots:
        from kecbf_ros.offline.plots import plot_run

        title = f"{opts.scenario}, filter {opts.filter}" + (
            f", gamma {opts.gamma:g}" if opts.filter != "none" else "")
        summary["plots"] = [str(p) for p in plot_run(run, opts.limit, out, title)]
        if summary.get("stop_requested_s") is not None:
            from kecbf_ros.offline.stop_analysis import plot_stop

            summary["plots"].append(str(plot_stop(run, opts.gamma, out)))
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    opts.say(f"kecbf run: {summary['steps']} steps in {wall:.1f} s wall; max K "
             f"{summary['max_kinetic_energy']:.3f} J (K_max {opts.limit:g} J), "
             f"{summary['missed_commands']} missed commands")
    return summary
