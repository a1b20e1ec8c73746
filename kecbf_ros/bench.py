"""``kecbf bench``: what a step costs. Filter core latency per solver (the part of the 1 ms
budget the math takes) and the stack's lockstep throughput, processes vs composed."""

import json
import platform
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from .bringup import RunOptions, run_scenario
from .energy_filter import EnergyFilter, FilterParams
from .robot_model import PANDA_HOME, ArmModel


def filter_latency(samples: int) -> dict:
    """Wall time of EnergyFilter.step (mass matrix + solve) [us], active constraint."""
    model = ArmModel()
    rng = np.random.default_rng(0)
    out = {}
    for solver in ("closed_form", "osqp"):
        core = EnergyFilter(model, FilterParams(solver=solver, k_max=0.05))
        times, active = [], 0
        for k in range(samples):
            q = np.array(PANDA_HOME) + rng.normal(size=7) * 0.1
            dq = rng.normal(size=7)
            u_nom = 5.0 * dq + rng.normal(size=7)  # pushes energy in: the constraint acts
            start = time.perf_counter()
            result = core.step(q, dq, u_nom, k * 1e-3)
            times.append((time.perf_counter() - start) * 1e6)
            active += int(result.active)
        t = np.array(times)
        out[solver] = {"fraction_active": active / samples,
                       "p50_us": float(np.percentile(t, 50)),
                       "p99_us": float(np.percentile(t, 99)), "max_us": float(t.max())}
    return out


def stack_throughput(out: Path, duration: float) -> dict:
    """Lockstep steps per wall second of the step scenario with the filter on."""
    result = {}
    for compose in (False, True):
        name = "composed" if compose else "processes"
        s = run_scenario(RunOptions(scenario="step", duration=duration, compose=compose,
                                    out=str(out / name), progress=False, plots=False))
        result[name] = {"steps": s["steps"], "wall_time_s": s["wall_time_s"],
                        "steps_per_s": round(s["steps"] / s["wall_time_s"], 1),
                        "missed_commands": s["missed_commands"]}
    return result


def bench(out: Path, quick: bool = False) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    report = {
        "date": datetime.now(UTC).isoformat(timespec="seconds"),
        "machine": f"{platform.node()} {platform.machine()}, "
                   f"{__import__('os').cpu_count()} cores, Python {platform.python_version()}",
        "filter_step": filter_latency(200 if quick else 5000),
        "stack_lockstep": stack_throughput(out, 0.5 if quick else 5.0),
    }
    (out / "bench.json").write_text(json.dumps(report, indent=2) + "\n")
    return report
