"""Where a recorded loop's cycle went, from a bag alone: the publishers' source timestamps
(each message's publish time in the bag, the wall clock when its node published it) of the
joint state, the nominal torque and the command that carry the same stamp, hop by hop.

    .venv/bin/python tools/cycle_breakdown.py BAG

Prints p50 / p90 / p99 [us] of: state -> nominal (the controller: its reception, its
torque, its publication), nominal -> command (the filter, after its nominal), state ->
command (the filter's answer to the state; in realtime it answers the state at once, so
this is its hop), command -> next state (the sim: the command's reception, its step and
what it publishes before the state; in realtime its wait for the tick too) and the cycle
(state -> next state). A hop whose two messages are not both in the bag is left out. In
realtime the filter answers each state with an earlier nominal: nominal -> command is then
no hop (mostly negative: the state's own nominal comes after its command), and is said so.
"""

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

HOPS = ("state -> nominal", "nominal -> command", "state -> command",
        "command -> next state", "cycle")


def publish_times(bag) -> dict[str, dict[int, int]]:
    """Per topic (joint states, nominal, command): header stamp [ns] -> publish time [ns];
    the first message of a stamp (a duplicate keeps its first)."""
    from kecbf_ros.bags.bagfile import BagReader
    from kecbf_ros.contract import JOINT_STATES, NOMINAL_TORQUE, TORQUE_COMMAND
    from kecbf_ros.ros.messages import stamp_to_ns

    out = {JOINT_STATES: {}, NOMINAL_TORQUE: {}, TORQUE_COMMAND: {}}
    reader = BagReader(bag)
    for msg in reader.messages([t for t in out if t in reader.topics()]):
        out[msg.topic].setdefault(stamp_to_ns(msg.decode().header.stamp),
                                  msg.publish_time_ns)
    return out


def breakdown(bag) -> dict[str, list[float]]:
    """Each hop's durations [us], in stamp order."""
    from kecbf_ros.contract import JOINT_STATES, NOMINAL_TORQUE, TORQUE_COMMAND

    times = publish_times(bag)
    state, nominal, command = (times[t] for t in (JOINT_STATES, NOMINAL_TORQUE,
                                                  TORQUE_COMMAND))
    stamps = sorted(state)
    hops = {name: [] for name in HOPS}

    def add(name, start, end):
        if start is not None and end is not None:
            hops[name].append((end - start) * 1e-3)

    for k, following in zip(stamps, stamps[1:] + [None], strict=True):
        nxt = state.get(following)
        add("state -> nominal", state[k], nominal.get(k))
        add("nominal -> command", nominal.get(k), command.get(k))
        add("state -> command", state[k], command.get(k))
        add("command -> next state", command.get(k), nxt)
        add("cycle", state[k], nxt)
    return hops


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("bag")
    a = parser.parse_args(argv)
    import numpy as np

    from kecbf_ros.errors import KecbfError

    try:
        hops = breakdown(a.bag)
    except (KecbfError, FileNotFoundError) as err:
        print(f"cycle_breakdown: {err}", file=sys.stderr)
        return 2
    for name, values in hops.items():
        if not values:
            print(f"{name}: no pairs in the bag")
            continue
        p50, p90, p99 = np.percentile(values, [50, 90, 99])
        negative = sum(v < 0 for v in values)
        print(f"{name}: p50 {p50:.0f} us, p90 {p90:.0f} us, p99 {p99:.0f} us "
              f"({len(values)} pairs" + (f"; {negative} negative: the second message came "
                                         "first, this is no hop here" if negative else "")
              + ")")
    return 0


if __name__ == "__main__":
    sys.exit(main())
