"""docs/benchmarks.md's figure of what the lockstep stack's ``/clock`` costs its loop: the
bench's relay floor (``kecbf_ros.bringup.bench.probes.relay_floor``: three processes of bare
rclpy relays and this one as the sim) as it is, and with a clock message published before
each state that the filter and the recorder relays take, as the lockstep stack's sim sends
``/clock`` and its filter and recorder keep time by it. Rounds alternate the two.

    .venv/bin/python tools/clock_cost.py [STEPS] [ROUNDS]

Prints each round's lockstep speed (x real time at 1 kHz, and the commands missed) per
kind, then each kind's median and the ratio of the medians (STEPS per run, default 3000;
ROUNDS per kind, default 3). About 7 s a run. DDS stays on loopback
(ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST unless set); ROS_DOMAIN_ID 230 unless set.
"""

import os
import statistics
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("ROS_DOMAIN_ID", "230")

from kecbf_ros.bringup.bench.probes import relay_floor  # noqa: E402
from kecbf_ros.environment import set_defaults  # noqa: E402

set_defaults()


def main(steps: int = 3000, rounds: int = 3) -> None:
    speeds: dict[str, list[float]] = {"floor": [], "floor_with_clock": []}
    for _ in range(rounds):
        for kind in speeds:
            run = relay_floor(steps, clock=kind == "floor_with_clock")
            speed, missed = run["lockstep"]["realtime_factor"], run["lockstep"]["missed_commands"]
            speeds[kind].append(speed)
            print(f"{kind} {speed:.3f} x real time, {missed} missed", flush=True)
    medians = {kind: statistics.median(values) for kind, values in speeds.items()}
    for kind, median in medians.items():
        print(f"median {kind} {median:.3f} x real time")
    print(f"with the clock over without: {medians['floor_with_clock'] / medians['floor']:.3f}")


if __name__ == "__main__":
    main(*(int(a) for a in sys.argv[1:3]))
