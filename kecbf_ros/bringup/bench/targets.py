"""The loop's targets, each judged on the figures of one ``kecbf bench`` run (the floor
measured in the same run), and what the lockstep loop could reach at best: the relay
floor's cycle plus the math on the cycle's path."""

import numpy as np

# (what, report figure, comparison, target)
TARGETS = (
    ("filter step, node defaults: p50 [us]", "defaults_p50", "<=", 40.0),
    ("filter step, node defaults: p99 [us]", "defaults_p99", "<=", 120.0),
    ("filter step, node defaults: p50 over computeAllTerms", "defaults_ratio", "<=", 8.0),
    ("filter step, the paper's closed form: p50 [us]", "paper_p50", "<=", 12.0),
    ("filter step, two contact rows: p50 [us]", "contacts_p50", "<=", 80.0),
    ("controller step p50 [us]", "controller_p50", "<=", 25.0),
    ("sim step with what it publishes over mj_step alone", "sim_ratio", "<=", 2.0),
    ("in process: realtime factor", "inprocess", ">=", 4.0),
    ("in process over the DDS lockstep run, whole commands", "inprocess_whole", ">=", 4.0),
    ("sweep: two workers over one", "sweep", ">=", 1.8),
    ("realtime, default scheduling: share of states answered in time", "fresh", ">=", 0.97),
    ("realtime, default scheduling: state -> command p99 [ms]", "p99", "<=", 2.0),
    ("realtime: peak energy over K_max, plant panda", "energy_panda", "<=", 1.0),
    ("realtime: peak energy over K_max, plant ideal", "energy_ideal", "<=", 1.0),
    ("lockstep, three processes + recorder, over the relay floor", "lockstep", ">=", 0.75),
    ("state -> command p50, the filter process over a plain rclpy relay", "filter", "<=", 1.3),
)


def lockstep_bound(report: dict) -> dict:
    """The fastest lockstep loop the floor and the math allow: a step's wall time is at least
    the floor's cycle (three hops of bare relays) plus the math on the path (cycle_math's
    minima); its realtime factor, and over the floor's."""
    floor = float(np.mean([f["lockstep"]["realtime_factor"]
                           for f in report["relay_floor"].values()]))
    floor_ms = 1.0 / floor  # a 1 ms step's wall time [ms]
    math_ms = report["cycle_math"]["cycle_us"] * 1e-3
    bound = 1.0 / (floor_ms + math_ms)
    stack = report["stack_lockstep"]["processes"].get("realtime_factor")
    return {"floor_cycle_ms": round(floor_ms, 3), "math_cycle_ms": round(math_ms, 3),
            "realtime_factor": round(bound, 3), "of_the_floor": round(bound / floor, 3),
            "stack_of_the_bound": None if stack is None else round(stack / bound, 3)}


def _figures(report: dict) -> dict:
    realtime = report["stack_realtime"]
    ideal = report.get("stack_realtime_ideal", {})

    def energy(run: dict):
        if "max_kinetic_energy" not in run or not run.get("k_max"):
            return None
        return run["max_kinetic_energy"] / run["k_max"]

    steps, math = report["filter_step"], report["cycle_math"]
    inprocess = report["stack_lockstep"].get("inprocess", {})
    return {"defaults_p50": steps["node_defaults"]["p50_us"],
            "defaults_p99": steps["node_defaults"]["p99_us"],
            "defaults_ratio": steps["node_defaults"]["over_compute_all_terms"],
            "paper_p50": steps["closed_form"]["p50_us"],
            "contacts_p50": steps["osqp_hold_2_contacts"]["p50_us"],
            "controller_p50": math.get("controller_p50_us"),
            "sim_ratio": math.get("sim_over_mj_step"),
            "inprocess": inprocess.get("realtime_factor"),
            "inprocess_whole": inprocess.get("versus_processes_whole_command"),
            "sweep": report.get("sweep", {}).get("speedup"),
            "fresh": realtime.get("fresh_command_fraction"),
            "p99": realtime.get("command_latency_ms_p99"),
            "energy_panda": energy(realtime), "energy_ideal": energy(ideal),
            "lockstep": report["versus_floor"].get("lockstep_processes"),
            "filter": report["filter_vs_relay"].get("p50_ratio_filter_to_plain_relay")}


def targets(report: dict) -> list[dict]:
    """Each target with this run's figure and whether it is met (None: no figure)."""
    figures = _figures(report)
    out = []
    for what, key, comparison, target in TARGETS:
        figure = figures[key]
        met = None if figure is None else \
            (figure >= target if comparison == ">=" else figure <= target)
        out.append({"what": what, "figure": None if figure is None else round(figure, 4),
                    "target": f"{comparison} {target:g}", "met": met})
    return out
