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
    summary = analyse_bag(opts, bag_path, wall, lost, faults, analyse)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    opts.say(f"kecbf run: {summary['steps']} steps in {wall:.1f} s wall; max K "
             f"{summary['max_kinetic_energy']:.3f} J (K_max {opts.limit:g} J), "
             f"{summary['missed_commands']} missed commands")
    return summary


def analyse_bag(opts: RunOptions, bag_path: Path, wall: float, lost: int, faults: list,
                analyse=None) -> dict:
    """The run's summary and its figures from its bag, read once in windows (memory that
    does not grow with the run); ``analyse`` (the sweep's, on runs of seconds) takes the
    run in memory (load_run)."""
    from kecbf_ros.bags.bagfile import BagReader
    from kecbf_ros.bringup.summary import (
        contact_points_of,
        contact_summary,
        has_stop,
        steady_window_of,
    )
    from kecbf_ros.bringup.wiring import node_values
    from kecbf_ros.offline.analysis import ContactPeaks, arm_model_of, load_run
    from kecbf_ros.offline.collision_analysis import collision_watch_of
    from kecbf_ros.offline.progress import Progress
    from kecbf_ros.offline.run_summary import RunSummary, reduce_bag
    from kecbf_ros.offline.stop_analysis import StopWatch

    reader = BagReader(bag_path)
    metadata = reader.metadata()
    numbers = RunSummary(opts.limit, opts.timestep, steady_window_of(opts), metadata)
    reducers: list = [numbers]
    points = contact_points_of(opts)
    peaks = ContactPeaks(arm_model_of(metadata), points) if points else None
    drawn = None
    if opts.plots:  # matplotlib only where figures are drawn (its imports: 0.4 s)
        from kecbf_ros.offline.plots import RunFigures, plot_run

        drawn = RunFigures(metadata)
    watch = StopWatch(arm_model_of(metadata)) if has_stop(opts) else None
    collision = collision_watch_of(node_values(opts)["franka_sim"]) \
        if opts.scenario == "collision" else None
    reducers += [r for r in (peaks, drawn, watch, collision) if r is not None]
    bar = Progress("kecbf run: reading the bag", reader.message_count(),
                   enabled=opts.progress)
    reduce_bag(reader, reducers, progress=bar.update)
    bar.done()
    summary = summary_of(opts, numbers.result(), bag_path, wall, lost, faults,
                         contact=contact_summary(peaks),
                         stop=watch.result() if watch is not None else None)
    if collision is not None:
        summary.update(collision.result())
    if analyse is not None:
        summary.update(analyse(load_run(bag_path)))
    if drawn is not None:
        title = f"{opts.scenario}, filter {opts.filter}" + (
            f", gamma {opts.gamma:g}" if opts.filter != "none" else "")
        summary["plots"] = [str(p) for p in plot_run(drawn, opts.limit, Path(opts.out),
                                                     title)]
        if summary.get("stop_requested_s") is not None:
            from kecbf_ros.offline.stop_analysis import plot_stop

            summary["plots"].append(str(plot_stop(watch, opts.gamma, Path(opts.out))))
    return summary
