"""``kecbf record``, ``play``, ``refilter``, ``report``, ``recover``: the bag commands."""

import json
import sys
import time
from pathlib import Path

from kecbf_ros.errors import KecbfError


def cmd_record(a) -> int:
    import rclpy
    from rclpy._rclpy_pybind11 import RCLError
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

    from kecbf_ros.bags.recorder import BagRecorder
    from kecbf_ros.ros.spinning import init, shut_down

    if not a.topics and not a.all:
        raise KecbfError("kecbf record: name topics or give --all")
    description = None
    if a.urdf:
        try:
            description = Path(a.urdf).read_text()
        except OSError as err:
            raise KecbfError(f"--urdf {a.urdf}: {err.strerror}") from None
    init()
    try:
        recorder = BagRecorder(a.output, a.topics, all_topics=a.all, compression=a.compression,
                               sim_time=a.use_sim_time, robot_view=a.robot_view,
                               robot_description=description)
    except KecbfError:
        rclpy.try_shutdown()
        raise
    executor = SingleThreadedExecutor()
    executor.add_node(recorder)
    print(f"kecbf record: writing {a.output} ({'all topics' if a.all else ', '.join(a.topics)})"
          "; Ctrl-C to stop", flush=True)
    try:
        while rclpy.ok():
            executor.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):  # Ctrl-C, SIGINT via rclpy
        pass
    except RCLError:  # SIGINT shut the context down between rclpy.ok() and the wait
        if rclpy.ok():
            raise
    finally:
        recorder.close()
        print(f"kecbf record: closed {a.output}: {recorder.writer.message_count} messages "
              f"{json.dumps(recorder.counts)}", flush=True)
        shut_down(executor, [recorder])
    return 0


def cmd_play(a) -> int:
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from kecbf_ros.bags.recorder import BagPlayer
    from kecbf_ros.ros.spinning import init, shut_down

    remaps = {}
    for item in a.remap or []:
        if ":=" not in item:
            raise KecbfError(f"--remap {item!r}: use from:=to")
        src, dst = item.split(":=", 1)
        remaps[src] = dst
    init()
    try:
        player = BagPlayer(a.bag, rate=a.rate, topics=a.topics, remaps=remaps,
                           start_offset=a.start_offset, publish_clock=a.clock)
    except (ValueError, KecbfError) as err:
        rclpy.try_shutdown()
        raise KecbfError(str(err)) from None
    if player.skipped:
        print(f"kecbf play: not playing {player.skipped}: their message types are not "
              "installed in this Python (tf2_msgs has no wheel)", file=sys.stderr, flush=True)
    executor = SingleThreadedExecutor()
    executor.add_node(player)
    try:
        # let subscribers match before the first message: until every played topic has a
        # matched subscriber, at most --wait seconds (a recorder started with --all needs
        # more than a second to see, subscribe and be matched)
        deadline = time.monotonic() + a.wait
        while time.monotonic() < deadline and not player.all_matched():
            executor.spin_once(timeout_sec=0.05)
        if not player.all_matched():
            print(f"kecbf play: no subscriber matched on {player.unmatched()} within "
                  f"--wait {a.wait:g} s; publishing anyway (what is sent before a match is "
                  "lost)", file=sys.stderr, flush=True)
        while True:
            n = player.play_once(executor)
            print(f"kecbf play: published {n} messages from {a.bag}", flush=True)
            if player.reader.cut:
                print(f"kecbf play: {player.reader.cut}", file=sys.stderr, flush=True)
            if not a.loop or not rclpy.ok():
                break
    except KeyboardInterrupt:
        pass
    finally:
        shut_down(executor, [player])
    return 0


def cmd_refilter(a) -> int:
    from kecbf_ros.offline.refilter import refilter

    result = refilter(a.bag, a.output, gamma=a.gamma, k_max=a.k_max, solver=a.solver,
                      interaction_aware=True if a.interaction_aware else None,
                      command_delay=a.command_delay, hold_condition=a.hold_condition,
                      torque_rate_limit=a.torque_rate_limit, contact_frames=a.contact_frames,
                      contact_energy_limits=a.contact_limits, progress=True,
                      contact_body_regions=a.contact_regions,
                      contact_reduced_mass=a.contact_reduced_mass)
    if result.get("bag_cut"):
        print(f"kecbf refilter: {result['bag_cut']}", file=sys.stderr, flush=True)
    print(json.dumps(result, indent=2))
    return 0


def cmd_report(a) -> int:
    from kecbf_ros.offline.report import report

    paths = report(a.bag, Path(a.out) if a.out else None, csv=a.csv, progress=True)
    for p in paths:
        print(p)
    counts = json.loads(next(p for p in paths if p.name == "status_counts.json").read_text())
    total = sum(counts.values())
    print(f"kecbf report: {total} commands in kecbf/status, by status:")
    for name, n in counts.items():  # total > 0 whenever there is a name
        print(f"  {name:<14} {n:>8}  ({n / total:.1%})")
    return 0


def cmd_recover(a) -> int:
    from kecbf_ros.bags.recovery import recover

    result = recover(a.bag, a.output)
    print(f"kecbf recover: {result.messages} messages on {result.topics} topics saved into "
          f"{a.output}")
    if result.damage:
        print(f"kecbf recover: {a.bag} is readable up to about byte {result.intact_bytes} of "
              f"{result.input_bytes}; there: {result.damage}")
    return 0
