"""``summary.json`` of a run: its options, and what its bag says (offline/analysis.py)."""

import os
from pathlib import Path

from kecbf_ros.bringup.options import RunError, RunOptions
from kecbf_ros.bringup.wiring import filter_parameters


def contact_points_of(opts: RunOptions) -> list:
    """The run's contact points (core/contact_energy.ContactPoint; none without a filter)."""
    from kecbf_ros.core.contact_energy import contact_points

    if opts.filter == "none":
        return []
    params = filter_parameters(opts)
    return contact_points(list(params.get("contact_frames") or []),
                          [float(x) for x in params.get("contact_energy_limits") or []],
                          list(params.get("contact_body_regions") or []),
                          bool(params.get("contact_reduced_mass", False)))


def contact_summary(peaks) -> dict:
    """Each contact point's peak energy along its motion, recomputed from the bag
    (analysis.ContactPeaks), against its limit (empty without contact points)."""
    from kecbf_ros.core.contact_energy import energy_ratio

    if peaks is None or not peaks.points:
        return {}
    return {"contact": {p.frame: {
        "limit_J": p.limit, "region": p.region or None,
        "max_energy_J": peaks.peak(p.frame),
        "max_ratio": energy_ratio(peaks.peak(p.frame), p.limit) if peaks.states else 0.0}
        for p in peaks.points}}


def summary_of(opts: RunOptions, figures: dict, bag_path: Path, wall: float, lost: int,
               faults: list, contact: dict | None = None, stop: dict | None = None) -> dict:
    """The summary of a run whose bag is ``bag_path`` (``figures``: what
    run_summary.RunSummary reduced from it), which took ``wall`` [s], whose recorder lost
    ``lost`` messages, with the ``faults`` applied; ``contact`` and ``stop``: the contact
    points' and the protective stop's keys."""
    expected_steps = int(round(opts.length / opts.timestep)) + 1  # one ground truth a step
    if figures["steps"] > expected_steps:
        raise RunError(
            f"another stack published on ROS_DOMAIN_ID={os.environ.get('ROS_DOMAIN_ID', '0')} "
            f"during this run: {bag_path} holds {figures['steps']} ground-truth messages for "
            f"{expected_steps} steps (two robots mixed); run each stack with its own "
            "ROS_DOMAIN_ID")
    summary = {
        "scenario": opts.scenario, "filter": opts.filter, "gamma": opts.gamma,
        "k_max": opts.limit, "solver": opts.solver, "mode": opts.mode,
        "composed": opts.compose, "duration_s": opts.length,
        **figures,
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
    summary.update(stop or {})
    summary.update(contact or {})
    return summary


def steady_window_of(opts: RunOptions) -> float | None:
    """[s] the power-injection figures average over (None for other scenarios)."""
    return min(1.0, opts.length / 3) if opts.scenario == "power_injection" else None


def has_stop(opts: RunOptions) -> bool:
    return any(f.kind in ("stop", "release") for f in opts.scheduled)
