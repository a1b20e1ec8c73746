"""The whole stack's loop figures (lockstep throughput, realtime schedule and latency), a
long soak, and the figures over the relay floor's of the same bench."""

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from kecbf_ros.bringup.options import RunOptions
from kecbf_ros.bringup.run import run_scenario
from kecbf_ros.bringup.scheduling import REALTIME_PRIORITY, realtime_priority_refusal
from kecbf_ros.contract import GROUND_TRUTH, labelled_rows

LOOP_KEYS = ("steps", "wall_time_s", "realtime_factor", "command_latency_ms_p50",
             "command_latency_ms_p99", "fresh_command_fraction", "missed_commands",
             "recorder_lost_messages", "max_kinetic_energy", "commands_without_nominal")


# why --quick runs nothing under SCHED_FIFO: it starves whatever runs beside it (the test
# suite runs the quick bench beside other tests; the SCHED_FIFO path has tests of its own)
QUICK_FIFO_REFUSAL = "not in --quick: SCHED_FIFO starves what runs beside it"


def stack_throughput(out: Path, duration: float, fifo: bool = True) -> dict:
    """The lockstep step scenario with the filter on, processes and composed, and the
    processes with SCHED_FIFO (``{"refused": why}`` where it cannot be had, or ``fifo``
    is False): the summary's loop figures (LOOP_KEYS)."""
    result = {}
    refusal = realtime_priority_refusal(REALTIME_PRIORITY) if fifo else QUICK_FIFO_REFUSAL
    for name, how in (("processes", {}), ("composed", {"compose": True}),
                      ("processes_fifo", {"realtime_priority": REALTIME_PRIORITY}),
                      ("inprocess", {"transport": "inprocess"})):
        if how.get("realtime_priority") and refusal is not None:
            result[name] = {"refused": refusal}
            continue
        start = time.monotonic()
        s = run_scenario(RunOptions(scenario="step", duration=duration, out=str(out / name),
                                    progress=False, plots=False, **how))
        # the whole command: start-up, the run, the bag read back for the summary
        result[name] = {**{k: s[k] for k in LOOP_KEYS},
                        "command_wall_s": round(time.monotonic() - start, 3)}
    inprocess, processes = result["inprocess"], result["processes"]
    inprocess["versus_processes"] = round(inprocess["realtime_factor"] /
                                          processes["realtime_factor"], 2)
    inprocess["versus_processes_whole_command"] = round(processes["command_wall_s"] /
                                                        inprocess["command_wall_s"], 2)
    return result


def sweep_scaling(out: Path, cases: int, duration: float, rounds: int = 3) -> dict:
    """The same sweep (the step, ``cases`` K_max x gamma cases of ``duration`` [s]) on one
    worker process and on two: the wall time of each [s] and their ratio, in this process
    and as fresh ``kecbf sweep`` commands. A two-case sweep on two workers runs first,
    untimed: the first timed run in this process would otherwise pay this process's first
    figures (matplotlib's import, its font cache) and the start of the sweep's forkserver
    (its imports, which every later sweep here forks its workers from), and the second
    not. The fresh commands pay both, and their own imports. Right before and after, the
    machine's own parallel floor (``parallel_floor``, ``rounds`` rounds)."""
    from kecbf_ros.bringup.sweep import run_sweep

    side = int(round(cases ** 0.5))
    k_max = [round(0.3 + 0.5 * i, 2) for i in range(side)]
    gamma = [5.0 * (i + 1) for i in range(side)]
    warm_up = out / "sweep_warm_up.yaml"
    warm_up.write_text("base: {scenario: step, duration: 0.05}\ngrid: {k_max: [0.3, 0.8]}\n")
    shutil.rmtree(out / "sweep_warm_up", ignore_errors=True)
    run_sweep(warm_up, out / "sweep_warm_up", workers=2, progress=False)
    spec = out / "sweep_spec.yaml"
    spec.write_text(f"base: {{scenario: step, duration: {duration}}}\n"
                    f"grid: {{k_max: {k_max}, gamma: {gamma}}}\n")
    result = {"cases": side * side, "duration_s": duration,
              "parallel_floor_before": parallel_floor(rounds)}
    for workers in (1, 2):
        folder = out / f"sweep_{workers}"
        shutil.rmtree(folder, ignore_errors=True)  # a sweep skips the cases already done
        start = time.monotonic()
        report = run_sweep(spec, folder, workers=workers, progress=False)
        result[f"wall_s_{workers}_workers"] = round(time.monotonic() - start, 2)
        result[f"failed_{workers}_workers"] = report["failed"]
    for workers in (1, 2):
        folder = out / f"sweep_command_{workers}"
        shutil.rmtree(folder, ignore_errors=True)
        start = time.monotonic()
        proc = subprocess.run([sys.executable, "-m", "kecbf_ros.cli", "sweep", str(spec),
                               "--out", str(folder), "--workers", str(workers)],
                              capture_output=True, text=True)
        if proc.returncode != 0:  # the bench stops, saying why the command failed
            raise RuntimeError(f"kecbf sweep --workers {workers} exited {proc.returncode}: "
                               f"{proc.stderr.strip()[-2000:]}")
        result[f"command_wall_s_{workers}_workers"] = round(time.monotonic() - start, 2)
    result["parallel_floor_after"] = parallel_floor(rounds)
    result["speedup"] = round(result["wall_s_1_workers"] / result["wall_s_2_workers"], 2)
    floor = np.mean([result[f"parallel_floor_{when}"]["two_over_one"]
                     for when in ("before", "after")])
    result["speedup_over_parallel_floor"] = round(result["speedup"] / floor, 3)
    result["command_speedup"] = round(result["command_wall_s_1_workers"] /
                                      result["command_wall_s_2_workers"], 2)
    return result


def busy_loop(iterations: int) -> float:
    """Pure Python arithmetic, no I/O and nothing allocated to speak of: its wall time [s]."""
    start, total = time.monotonic(), 0
    for i in range(iterations):
        total += i * i % 7
    return time.monotonic() - start


def parallel_floor(rounds: int, iterations: int = 4_000_000) -> dict:
    """What this machine's cores give two busy processes in this minute: the same
    ``busy_loop`` in one of two worker processes alone, then in both at once, ``rounds``
    times in turn. A round's figure is two at once over one alone (twice the one's time
    over the slower of the two): 2.0 where the two cores are the machine's own, less where
    they are not (a VM whose two vCPUs share a core, a busy host). Two sweep workers do
    not scale past it. The median round's figure, and every round's."""
    from concurrent.futures import ProcessPoolExecutor

    from kecbf_ros.bringup.sweep import worker_context

    figures = []
    with ProcessPoolExecutor(2, mp_context=worker_context()) as pool:
        list(pool.map(busy_loop, [1000, 1000]))  # the workers started, this module imported
        for _ in range(rounds):
            alone = pool.submit(busy_loop, iterations).result()
            both = [f.result() for f in [pool.submit(busy_loop, iterations) for _ in "ab"]]
            figures.append(round(2.0 * alone / max(both), 3))
    return {"two_over_one": float(np.median(figures)), "rounds": figures}


def stack_realtime_median(out: Path, duration: float, runs: int) -> dict:
    """The default realtime run ``runs`` times: the figures of the run whose fresh share is
    the median (the lower one of an even count), and every run's fresh share and p99. One
    10 s run is one sample of this machine's minute: the targets are judged on the median."""
    results = [stack_realtime(out, duration, run=k) for k in range(runs)]
    ranked = sorted(results, key=lambda r: r["fresh_command_fraction"] or 0.0)
    return {**ranked[(runs - 1) // 2], "runs": runs,
            "fresh_command_fractions": [r["fresh_command_fraction"] for r in results],
            "command_latency_ms_p99s": [r["command_latency_ms_p99"] for r in results]}


def stack_realtime(out: Path, duration: float, priority: int = 0,
                   scheduling: str = "batch", plant: str = "panda", run: int = 0) -> dict:
    """The realtime step scenario, three processes + recorder; ``priority``: the robot's
    loop with SCHED_FIFO at that priority (``{"refused": why}`` where it cannot be had);
    ``scheduling``: the policy of the rest (RunOptions.scheduling); ``plant``: the sim's;
    ``run``: which of repeated runs (its folder)."""
    if priority and (refusal := realtime_priority_refusal(priority)) is not None:
        return {"refused": refusal}
    name = (f"realtime_fifo{priority}" if priority else "realtime") + \
        ("" if scheduling == "batch" else f"_{scheduling}") + \
        ("" if plant == "panda" else f"_{plant}") + (f"_{run + 1}" if run else "")
    s = run_scenario(RunOptions(scenario="step", duration=duration, mode="realtime",
                                out=str(out / name), progress=False, plots=False,
                                realtime_priority=priority, scheduling=scheduling,
                                overrides={"sim": {"plant": plant}}))
    return {**{k: s[k] for k in LOOP_KEYS}, "k_max": s["k_max"]}


def _rss_mb(pid: int) -> float | None:
    """Resident memory of a process [MB] (Linux /proc), None once it is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except (FileNotFoundError, ProcessLookupError):
        return None
    return None


def soak(out: Path, seconds: float) -> dict:
    """The whole stack in realtime for ``seconds`` of the step scenario (a 40 cm step every
    3 s): each process's memory over time, the loop's figures, energy against K_max, and
    the bag's size and integrity at the end (read back by rosbags, an independent reader,
    message for message against the recorder's counts)."""
    from rosbags.highlevel import AnyReader

    samples: list[dict] = []

    def monitor(sim_time: float, pids: dict) -> None:
        sample = {"wall_s": time.monotonic(), "sim_s": round(sim_time, 3),
                  "bringup": _rss_mb(os.getpid())}
        sample.update({name: _rss_mb(pid) for name, pid in pids.items()})
        samples.append(sample)

    summary = run_scenario(RunOptions(scenario="step", mode="realtime", duration=seconds,
                                      out=str(out / "soak"), plots=False), monitor=monitor)
    start = samples[0]["wall_s"] if samples else 0.0
    for s in samples:
        s["wall_s"] = round(s["wall_s"] - start, 2)
    bag = Path(summary["bag"])
    counts: dict[str, int] = {}
    truth_rows = 0  # the steps the bag's ground truths hold (several a message in realtime)
    with AnyReader([bag]) as reader:
        for connection, _, raw in reader.messages():
            msg = reader.deserialize(raw, connection.msgtype)  # every message decodes
            counts[connection.topic] = counts.get(connection.topic, 0) + 1
            if connection.topic == GROUND_TRUTH:
                truth_rows += len(labelled_rows(msg))
    names = [k for k in samples[-1] if k not in ("wall_s", "sim_s")] if samples else []
    memory = {}
    for name in names:
        series = [(s["wall_s"], s[name]) for s in samples if s.get(name) is not None]
        if len(series) >= 2:
            (_, m0), (t1, m1) = series[0], series[-1]
            # growth over the second half: start-up allocations are done by then
            half = [x for x in series if x[0] >= t1 / 2]
            slope = (half[-1][1] - half[0][1]) / max(half[-1][0] - half[0][0], 1e-9) * 60
            memory[name] = {"first_mb": round(m0, 1), "last_mb": round(m1, 1),
                            "max_mb": round(max(m for _, m in series), 1),
                            "second_half_growth_mb_per_min": round(slope, 3)}
    report = {
        "seconds": seconds, "memory": memory, "samples": samples,
        "steps": summary["steps"], "realtime_factor": summary["realtime_factor"],
        "command_latency_ms_p50": summary["command_latency_ms_p50"],
        "command_latency_ms_p99": summary["command_latency_ms_p99"],
        "fresh_command_fraction": summary["fresh_command_fraction"],
        "watchdog_violations": summary["watchdog_violations"],
        "max_kinetic_energy": summary["max_kinetic_energy"],
        "max_energy_excess": summary["max_energy_excess"],
        "time_above_limit_s": summary["time_above_limit_s"],
        "recorder_lost_messages": summary["recorder_lost_messages"],
        "bag_bytes": bag.stat().st_size, "bag_messages": counts,
        "ground_truth_rows": truth_rows,
        "bag_intact": truth_rows == summary["steps"],
    }
    (out / "soak.json").write_text(json.dumps(report, indent=2) + "\n")
    return report


def versus_floor(report: dict) -> dict:
    """The stack's loop figures over the relay floor's of the same bench (the mean of the
    floor's runs before and after the stack's): how close to the bare loop it comes."""
    floors = report["relay_floor"].values()

    def ratio(value, mode: str, key: str) -> float | None:
        """value over the floor's mean; None where either has no figure (nothing answered)."""
        values = [f[mode][key] for f in floors]
        if value is None or None in values or not np.mean(values):
            return None
        return round(value / float(np.mean(values)), 3)

    out = {}
    for name, loop in report["stack_lockstep"].items():
        if "refused" not in loop:
            out[f"lockstep_{name}"] = ratio(loop["realtime_factor"], "lockstep",
                                            "realtime_factor")
    loop = report["stack_realtime"]
    for key in ("command_latency_ms_p50", "command_latency_ms_p99", "fresh_command_fraction"):
        out[f"realtime_{key}"] = ratio(loop[key], "realtime", key)
    return out
