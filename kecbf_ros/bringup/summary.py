"""``summary.json`` of a run: its options, and what its bag says (offline/analysis.py)."""

import os
from pathlib import Path

from kecbf_ros.bringup.options import RunError, RunOptions
from kecbf_ros.bringup.wiring import filter_parameters


def contact_summary(run, params: dict) -> dict:
    """Each contact point's peak energy along its motion, recomputed from the bag, against
    its limit (empty without contact points)."""
    from kecbf_ros.core.contact_energy import contact_points, energy_ratio
    from kecbf_ros.offline.analysis import contact_energies

    points = contact_points(list(params.get("contact_frames") or []),
                            [float(x) for x in params.get("contact_energy_limits") or []],
                            list(params.get("contact_body_regions") or []),
                            bool(params.get("contact_reduced_mass", False)))
    if not points:
        return {}
    energies = contact_energies(run, [p.frame for p in points],
                                human_masses={p.frame: p.human_mass for p in points})
    return {"contact": {p.frame: {
        "limit_J": p.limit, "region": p.region or None,
        "max_energy_J": float(energies[p.frame].max()) if len(run.q) else 0.0,
        "max_ratio": energy_ratio(float(energies[p.frame].max()), p.limit)
        if len(run.q) else 0.0}
        for p in points}}


def summary_of(opts: RunOptions, run, bag_path: Path, wall: float, lost: int,
               faults: list) -> dict:
    """The summary of a run whose bag is ``bag_path`` (``run``: its data, load_run), which
    took ``wall`` [s], whose recorder lost ``lost`` messages, with the ``faults`` applied."""
    from kecbf_ros.offline.analysis import summarize

    expected_steps = int(round(opts.length / opts.timestep)) + 1  # one ground truth a step
    if len(run.truth) > expected_steps:
        raise RunError(
            f"another stack published on ROS_DOMAIN_ID={os.environ.get('ROS_DOMAIN_ID', '0')} "
            f"during this run: {bag_path} holds {len(run.truth)} ground-truth messages for "
            f"{expected_steps} steps (two robots mixed); run each stack with its own "
            "ROS_DOMAIN_ID")
    summary = {
        "scenario": opts.scenario, "filter": opts.filter, "gamma": opts.gamma,
        "k_max": opts.limit, "solver": opts.solver, "mode": opts.mode,
        "composed": opts.compose, "duration_s": opts.length,
        **summarize(run, opts.limit, dt=opts.timestep,
                    steady_window=min(1.0, opts.length / 3)
                    if opts.scenario == "power_injection" else None),
        "wall_time_s": round(wall, 2),
        # SCHED_FIFO priority of the robot's loop (0: normal scheduling)
        "realtime_priority": opts.realtime_priority,
        # the policy of everything else: 'batch' or 'normal' (scheduling.batch_scheduling)
        "scheduling": opts.scheduling,
        # messages published while the recorder listened that are not in the bag
        "recorder_lost_messages": lost,
        **({"faults": faults} if opts.scheduled else {}),
        "bag": str(bag_path),
    }
    if opts.scenario == "power_injection":
        summary["power"] = opts.power
    if any(f.kind in ("stop", "release") for f in opts.scheduled):
        from kecbf_ros.offline.stop_analysis import stop_figures

        summary.update(stop_figures(run))
    if opts.filter != "none":
        summary.update(contact_summary(run, filter_parameters(opts)))
    return summary
