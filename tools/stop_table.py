"""The protective stop's table and figures (docs/experiments.md, `make experiments`): the
`protective_stop` scenario in process on the panda plant for gamma 5, 10 and 50 (the
node's defaults), the same with the paper's filter configured (its condition alone,
the stop imposing the hold condition), a zero limit alone on the paper's filter instead
of a stop (over DDS: a `k_max` fault), and a stopped arm pushed by a person (the `push`
scenario's 12 N, stopped before it) with the filter agnostic and interaction-aware.

    .venv/bin/python tools/stop_table.py --out runs/experiments_stop
"""

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

PAPER = ["--set", "filter.hold_condition=false", "--set", "filter.rate_limit_condition=false"]


def _run(out: Path, *args) -> dict:
    proc = subprocess.run([sys.executable, "-m", "kecbf_ros.cli", "run", "--out", str(out),
                           *args], capture_output=True, text=True)
    if proc.returncode:
        raise SystemExit(f"kecbf run {' '.join(args)} failed:\n{proc.stdout}{proc.stderr}")
    return json.loads((out / "summary.json").read_text())


def _displacement(bag: str, start: float, end: float) -> float:
    """The TCP's displacement [m] from ``start`` to ``end`` [s]."""
    from kecbf_ros.offline.analysis import load_run
    from kecbf_ros.offline.stop_analysis import tcp_positions

    positions, times = tcp_positions(load_run(bag))
    a, b = (min(int(np.searchsorted(times, t)), len(times) - 1) for t in (start, end))
    return float(np.linalg.norm(positions[b] - positions[a]))


def _pushed(bag: str) -> tuple[float, float, float]:
    """A pushed stopped arm: the TCP's largest displacement from the stop [m], the largest
    command [Nm] while the push lasts, and the filter's last command [s] (before the end:
    its standstill watch handed over to the robot's own stop)."""
    from kecbf_ros.offline.analysis import load_run
    from kecbf_ros.offline.stop_analysis import tcp_positions

    run = load_run(bag)
    positions, times = tcp_positions(run)
    base = positions[np.searchsorted(times, 0.45)]
    during = (times >= 0.45) & (times <= 1.6)
    moved = float(np.linalg.norm(positions[during] - base, axis=1).max())
    pushing = (run.command_t >= 0.5) & (run.command_t <= 1.1)
    return moved, float(np.abs(run.command[pushing]).max()) if pushing.any() else 0.0, \
        float(run.command_t[-1])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="runs/experiments_stop")
    a = parser.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    rows = []
    for label, gamma, extra in (("defaults", 5.0, []), ("defaults", 10.0, []),
                                ("defaults", 50.0, []), ("paper's filter", 10.0, PAPER)):
        s = _run(out / f"{label.split()[0]}_{gamma:g}", "--scenario", "protective_stop",
                 "--transport", "inprocess", "--gamma", str(gamma), *extra)
        rows.append((label, gamma, s))
    print("| filter | gamma [1/s] | K at the request [J] | stop time (K < 1 %) [ms] | "
          "stop distance [mm] | at rest (K < 1e-4 J) [ms] | drift over the hold [mm] |")
    print("|---|---|---|---|---|---|---|")
    for label, gamma, s in rows:
        print(f"| {label} | {gamma:g} | {s['stop_energy_J']:.3f} | {s['stop_time_s'] * 1e3:.0f} "
              f"| {s['stop_distance_m'] * 1e3:.1f} | {s['rest_time_s'] * 1e3:.0f} | "
              f"{s['hold_drift_m'] * 1e3:.3f} |")
    # a zero limit alone on the paper's filter: no stop, no hold condition
    creep = _run(out / "paper_k_max_0", "--scenario", "protective_stop", "--fault",
                 "k_max:0@1.0", *PAPER, "--no-plots")
    print(f"\nThe paper's filter with K_max 0 from 1.0 s instead of a stop: the TCP moved "
          f"{_displacement(creep['bag'], 2.0, 7.0) * 1e3:.1f} mm from 2 s to 7 s "
          f"(max K {creep['max_kinetic_energy']:.3f} J).")
    for mode in ("agnostic", "aware"):
        s = _run(out / f"push_{mode}", "--scenario", "push", "--filter", mode, "--transport",
                 "inprocess", "--fault", "stop:filter@0.2", "--no-plots")
        moved, torque, last = _pushed(s["bag"])
        print(f"Stopped, pushed by 12 N from 0.5 s ({mode}): the TCP moved {moved * 1e3:.1f} "
              f"mm; the largest command {torque:.1f} Nm; the filter's last command at "
              f"{last:.3f} s of {s['duration_s']:g} s.")
    return 0


if __name__ == "__main__":
    sys.exit(main())
