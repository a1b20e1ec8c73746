"""``kecbf bench``: what a step costs, and how well the stack keeps the robot's loop.

- ``filter_step``: the filter core alone (mass matrix + solve) per solver [us].
- ``stacked_qp``: the total condition, two contact rows and the box, as the filter solves
  them (the rows' closed form where the box does not bind, else OSQP) and by OSQP alone.
- ``filter_vs_relay``: one probe sends the same state + nominal pairs on a 1 kHz wall-clock
  schedule to a ``safety_filter`` process and to a bare relay process (nominal copied to
  command), in the same run, and times state -> command for each: the ratio is what the
  filter node costs beyond DDS itself.
- ``relay_floor``: the loop with no work in it, right before and right after the stack's
  runs: bare rclpy relays in three processes (controller, filter, recorder) and a sim that
  only publishes, lockstep and on the 1 kHz schedule; ``versus_floor``: the stack's loop
  figures over the floor's, measured in the same bench.
- ``stack_lockstep``: lockstep throughput of the step scenario, processes and composed.
- ``stack_realtime``: the realtime step scenario, three processes + recorder: the
  summary's realtime_factor, command latency and fresh_command_fraction.
- ``--soak SECONDS`` (alone): the realtime stack for that long; memory of each process over
  time, the loop's figures, energy, and the bag's integrity (``soak``).

Timings on a shared machine are noisy: compare ratios measured in one run.
"""

import json
import os
import platform
import subprocess
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from kecbf_ros.bringup.run import (
    REALTIME_PRIORITY,
    RunOptions,
    realtime_priority_refusal,
    run_scenario,
    stop_processes,
)
from kecbf_ros.contract import (
    GROUND_TRUTH,
    JOINT_STATES,
    NOMINAL_TORQUE,
    PANDA_HOME,
    PANDA_JOINTS,
    TORQUE_COMMAND,
)
from kecbf_ros.core.contact_energy import ContactPoint
from kecbf_ros.core.energy_filter import EnergyFilter, FilterParams
from kecbf_ros.core.robot_model import ArmModel
from kecbf_ros.environment import set_defaults

FILTER_VARIANTS = {
    "closed_form": dict(solver="closed_form"),  # the paper's
    "osqp": dict(solver="osqp"),
    "closed_form_hold": dict(solver="closed_form", hold_condition=True),
    # the node's default: the hold condition and the rate limit's condition (random states
    # one after the other: the applied torque is a random walk's, the reserve often binds)
    "closed_form_hold_rate_limit": dict(solver="closed_form", hold_condition=True,
                                        torque_rate_limit=1000.0),
    "closed_form_hold_delay_2ms": dict(solver="closed_form", hold_condition=True,
                                       command_delay=0.002),
    # total + two contact rows (TCP, elbow) + the box: the stacked QP of contact_energy.py
    "osqp_hold_2_contacts": dict(solver="osqp", hold_condition=True, contact_points=(
        ContactPoint("panda_hand_tcp", 0.01), ContactPoint("panda_link4", 0.005))),
}


def filter_latency(samples: int) -> dict:
    """Wall time of EnergyFilter.step (mass matrix + solve) [us], active constraint."""
    model = ArmModel()
    rng = np.random.default_rng(0)
    out = {}
    for name, variant in FILTER_VARIANTS.items():
        core = EnergyFilter(model, FilterParams(k_max=0.05, **variant))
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
        out[name] = {"fraction_active": active / samples,
                       "p50_us": float(np.percentile(t, 50)),
                       "p99_us": float(np.percentile(t, 99)), "max_us": float(t.max())}
    # the node's default on a smooth motion, where the rate box seldom binds and the
    # rate-limit condition's closed form answers (random states take OSQP's path)
    core = EnergyFilter(model, FilterParams(**FILTER_VARIANTS["closed_form_hold_rate_limit"]))
    times, active = [], 0
    for k in range(samples):
        q = np.array(PANDA_HOME) + 0.1 * np.sin(k * 1e-3)
        dq = np.full(7, 0.5) * np.cos(k * 1e-3)
        start = time.perf_counter()
        result = core.step(q, dq, 5.0 * dq, k * 1e-3)
        times.append((time.perf_counter() - start) * 1e6)
        active += int(result.active)
    t = np.array(times)
    out["closed_form_hold_rate_limit_smooth"] = {
        "fraction_active": active / samples, "p50_us": float(np.percentile(t, 50)),
        "p99_us": float(np.percentile(t, 99)), "max_us": float(t.max())}
    return out


def stacked_qp_latency(samples: int) -> dict:
    """The stacked QP alone [us]: the total condition with the hold (K_max binding), two
    contact rows (TCP, elbow) whose limits are 80 % of their energies now (binding), the
    box. The model terms (Jacobians, D^-1, the rows) are outside the timing. Each problem
    is solved as the filter does (the rows' closed form where the box does not bind, else
    OSQP: ``solvers`` counts which answered) and with OSQP alone (``osqp_only``), in
    alternating order; ``max_diff_to_osqp_Nm`` is the largest difference of the answers."""
    from kecbf_ros.core.sampled import condition, sampled_state, solve_sampled

    model = ArmModel()
    base = FilterParams(solver="osqp", hold_condition=True,
                        contact_points=FILTER_VARIANTS["osqp_hold_2_contacts"]["contact_points"])
    core = EnergyFilter(model, base)
    limits = np.asarray(base.torque_limits)
    rng = np.random.default_rng(1)
    times = {True: [], False: []}
    statuses, solvers, diffs = [], [], []
    while len(statuses) < samples:
        q = np.array(PANDA_HOME) + rng.normal(size=7) * 0.1
        dq = rng.normal(size=7) * 0.5
        u_nom = 5.0 * dq + rng.normal(size=7)
        state = sampled_state(model, q, dq)
        energies = [r.energy for r in core.contact_rows(q, dq, base, state.inverse_mass)]
        if min(energies) <= 0.0:
            continue
        params = base.with_changes(
            k_max=0.9 * state.kinetic_energy,
            contact_points=tuple(ContactPoint(p.frame, 0.8 * e)
                                 for p, e in zip(base.contact_points, energies, strict=True)))
        G, A, c, _ = condition(state, params.gamma, params.k_max, params.control_period)
        rows = core.contact_rows(q, dq, params, state.inverse_mass)
        bound = min(0.0, G(u_nom))

        def g_total(v, G=G, bound=bound):
            return G(v) - bound

        def grad(v, A=A, c=c, hold=params.control_period):
            return hold * (A @ v) + c

        # from the total condition's own answer, as the filter does
        first = solve_sampled(state, u_nom, params.gamma, params.k_max,
                              params.control_period).torque
        answers = {}
        for closed_form in (True, False) if len(statuses) % 2 else (False, True):
            start = time.perf_counter()
            u, status = core.stacked_qp(rows, g_total, grad, u_nom, first, limits,
                                        state.mass @ dq, closed_form=closed_form)
            times[closed_form].append((time.perf_counter() - start) * 1e6)
            answers[closed_form] = u
            if closed_form:
                statuses.append(status)
                solvers.append(core.last_stack_solver)
        if answers[True] is not None and answers[False] is not None:
            diffs.append(float(np.max(np.abs(answers[True] - answers[False]))))

    def figures(t):
        t = np.array(t)
        return {"p50_us": float(np.percentile(t, 50)), "p99_us": float(np.percentile(t, 99)),
                "max_us": float(t.max())}

    return {"samples": samples, **figures(times[True]),
            "statuses": {s: statuses.count(s) for s in sorted(set(statuses))},
            "solvers": {s: solvers.count(s) for s in sorted(set(solvers))},
            "osqp_only": figures(times[False]),
            "max_diff_to_osqp_Nm": max(diffs, default=None)}


def _percentile_ms(latencies_ms: np.ndarray, q: float) -> float | None:
    """The ``q``-th percentile of latencies [ms], to the microsecond; None without any."""
    return round(float(np.percentile(latencies_ms, q)), 3) if len(latencies_ms) else None


def _spin_for(executor, seconds: float) -> None:
    """Spin ``executor`` for ``seconds`` [s] of wall time."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        executor.spin_once(timeout_sec=0.05)


def _spin_until(executor, tick: float) -> None:
    """Spin ``executor`` until ``time.perf_counter()`` reaches ``tick`` [s]."""
    while (left := tick - time.perf_counter()) > 0:
        executor.spin_once(timeout_sec=left)


def _start_probe(argvs, node_name: str, namespace: str = ""):
    """A probe's start: its peer processes (``argvs``, on loopback by default, output
    dropped), a context of its own and its node on an executor: (processes, context,
    node, executor)."""
    import rclpy
    from rclpy.node import Node

    from kecbf_ros.ros.spinning import make_executor

    env = dict(os.environ)
    set_defaults(env)  # also when called from Python, not kecbf
    procs = [subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL) for argv in argvs]
    context = rclpy.Context()
    rclpy.init(context=context)
    node = Node(node_name, namespace=namespace, context=context)
    executor = make_executor(context)
    executor.add_node(node)
    return procs, context, node, executor


def _stop_probe(executor, node, context, procs) -> None:
    """A probe's end: its node and context shut down, its peer processes stopped (killed if
    one is still there after a few seconds)."""
    from kecbf_ros.ros.spinning import shut_down

    shut_down(executor, [node], context)
    stop_processes(procs)


def relay_main() -> None:
    """``python -m kecbf_ros.bringup.bench relay``: the bare relay of ``filter_vs_relay``; it
    subscribes like the filter (joint states and nominal) and copies nominal to command."""
    relay_process("filter", "bare_relay")


def filter_vs_relay(steps: int) -> dict:
    """State -> command latency [ms] of a safety_filter process and of a bare relay, timed
    by one probe in the same run (the same states, the same schedule). The filter runs as
    in realtime (``command_trigger`` state: it answers the state, the relay the nominal
    sent right after it)."""
    from sensor_msgs.msg import JointState

    from kecbf_ros.ros.messages import (
        CONTROL_INPUT_QOS,
        CONTROL_QOS,
        JointStateWriter,
        ns_to_stamp,
        stamp_to_ns,
    )

    targets = {
        # a state timeout of 1 s: the probe's schedule slips on a loaded machine, and this
        # measures the filtering path, not the stale-state one
        "filter": [sys.executable, "-m", "kecbf_ros.ros.filter_node", "--ros-args", "-r",
                   "__ns:=/bench_filter", "-p", "state_timeout:=1.0",
                   "-p", "nominal_timeout:=1.0", "-p", "command_trigger:=state"],
        "relay": [sys.executable, "-m", "kecbf_ros.bringup.bench", "relay", "--ros-args", "-r",
                  "__ns:=/bench_relay"],
    }
    procs, context, node, executor = _start_probe(targets.values(), "bench_probe")
    sent: dict[int, float] = {}
    got = {name: {} for name in targets}
    pubs = {}
    writer = JointStateWriter(PANDA_JOINTS)
    for name in targets:
        ns = f"/bench_{name}"
        pubs[name] = (node.create_publisher(JointState, f"{ns}/franka/joint_states",
                                            CONTROL_QOS),
                      node.create_publisher(JointState, f"{ns}/kecbf/nominal_torque",
                                            CONTROL_QOS))
        node.create_subscription(
            JointState, f"{ns}/franka/torque_command",
            lambda m, name=name: got[name].setdefault(stamp_to_ns(m.header.stamp),
                                                      time.perf_counter()),
            CONTROL_INPUT_QOS)
    try:
        deadline = time.monotonic() + 60.0
        while any(p.get_subscription_count() < 1 for pair in pubs.values() for p in pair) \
                or any(node.count_publishers(f"/bench_{n}/franka/torque_command") < 1
                       for n in targets):
            if time.monotonic() > deadline:
                raise RuntimeError("bench: the filter or the relay did not come up in 60 s")
            executor.spin_once(timeout_sec=0.05)
        _spin_for(executor, 1.0)
        q, dq = np.array(PANDA_HOME), np.full(7, 0.01)
        tick = time.perf_counter()
        start_ns = time.time_ns()
        for k in range(steps):
            stamp_ns = start_ns + k * 1_000_000
            stamp = ns_to_stamp(stamp_ns)
            sent[stamp_ns] = time.perf_counter()
            for state_pub, nominal_pub in pubs.values():
                state_pub.publish(writer.fill(stamp, q, dq, np.zeros(7)))
                nominal_pub.publish(writer.fill(stamp, effort=np.zeros(7)))
            tick += 1e-3
            _spin_until(executor, tick)
        _spin_for(executor, 0.5)
    finally:
        _stop_probe(executor, node, context, procs)
    out = {}
    for name in targets:
        lat = np.array([got[name][s] - sent[s] for s in sent if s in got[name]]) * 1e3
        out[name] = {"answered": round(len(lat) / steps, 4),
                     "p50_ms": _percentile_ms(lat, 50), "p99_ms": _percentile_ms(lat, 99)}
    if out["filter"]["p50_ms"] and out["relay"]["p50_ms"]:
        out["p50_ratio_filter_to_relay"] = round(out["filter"]["p50_ms"]
                                                 / out["relay"]["p50_ms"], 3)
    return out


# --- the relay floor: the stack's loop with no work in it -----------------------------
FLOOR_NS = "/bench_floor"
FLOOR_ROLES = ("controller", "filter", "recorder")


def floor_role_main(role: str) -> None:
    """``python -m kecbf_ros.bringup.bench floor ROLE``: one process of ``relay_floor``."""
    if role not in FLOOR_ROLES:
        raise SystemExit(f"bench floor: role '{role}', expected one of {list(FLOOR_ROLES)}")
    relay_process(role, f"floor_{role}", FLOOR_NS)


def relay_process(role: str, name: str, namespace: str | None = None) -> None:
    """A process of bare rclpy relays on the stack's topics and QoS, rclpy messages, no
    math, until shutdown: the controller answers each joint state with a nominal, the
    filter (subscribed to the state too, as the filter is) each nominal with a command,
    the recorder takes all three as CDR bytes (rosbag2's way). ``namespace`` None: the
    command line's (``--ros-args -r __ns:=...``)."""
    from rclpy.node import Node
    from sensor_msgs.msg import JointState

    from kecbf_ros.ros.messages import CONTROL_INPUT_QOS, CONTROL_QOS, JointStateWriter
    from kecbf_ros.ros.spinning import run_node

    def make_node():
        node = Node(name, **({} if namespace is None else {"namespace": namespace}))
        writer = JointStateWriter(PANDA_JOINTS)

        def relay(source: str, target: str, field: str) -> None:
            pub = node.create_publisher(JointState, target, CONTROL_QOS)
            node.create_subscription(JointState, source, lambda m: pub.publish(
                writer.fill(m.header.stamp, effort=getattr(m, field))), CONTROL_INPUT_QOS)

        if role == "controller":
            relay(JOINT_STATES, NOMINAL_TORQUE, "position")
        elif role == "filter":
            node.create_subscription(JointState, JOINT_STATES, lambda m: None,
                                     CONTROL_INPUT_QOS)
            relay(NOMINAL_TORQUE, TORQUE_COMMAND, "effort")
        else:
            for topic in (JOINT_STATES, NOMINAL_TORQUE, TORQUE_COMMAND):
                node.create_subscription(JointState, topic, lambda m: None, CONTROL_QOS,
                                         raw=True)
        return node

    run_node(make_node, name)


def floor_fresh_fraction(sent: dict[int, float], got: dict[int, float]) -> float:
    """The sim's fresh_command_fraction for a stand-in that publishes state k at
    ``sent[k]`` and takes the commands just before it publishes the next one: the share of
    states k >= 2 at whose publication the newest command received answers state k - 1
    or k - 2 (the two newest then) [0-1]. ``got[k]``: when the command answering state k
    came [s]."""
    stamps = sorted(sent)
    arrivals = sorted((t, k) for k, t in got.items())
    fresh, newest, i = 0, -1, 0
    for k in stamps[2:]:
        while i < len(arrivals) and arrivals[i][0] <= sent[k]:
            newest = max(newest, arrivals[i][1])
            i += 1
        fresh += newest >= k - 2
    return fresh / max(len(stamps) - 2, 1)


def relay_floor(steps: int) -> dict:
    """What the stack's loop costs with no work in it, on this machine, now: three
    processes of bare rclpy relays (controller, filter, recorder: ``floor_role_main``) and
    this process as the sim, which publishes a JointState per step and (lockstep) waits
    for its command, or (realtime) keeps a 1 kHz wall-clock schedule without waiting.
    As ``../shared/bench/relay_floor.py`` with the stack's QoS. Lockstep: x real time at
    1 kHz and the commands missed (0.5 s each); realtime: the schedule kept (x wall
    time), the share of states answered, state -> command latency p50 / p99 [ms] and the
    fresh share as the sim counts it (``floor_fresh_fraction``). The latency runs from
    before the state's publication to the command's callback (as the shared script's);
    the sim's runs from after it to the command's reception by DDS, so the floor's holds
    a publication and a callback more."""
    from sensor_msgs.msg import JointState

    from kecbf_ros.ros.messages import (
        CONTROL_INPUT_QOS,
        CONTROL_QOS,
        JointStateWriter,
        ns_to_stamp,
        stamp_to_ns,
    )

    procs, context, node, executor = _start_probe(
        [[sys.executable, "-m", "kecbf_ros.bringup.bench", "floor", role]
         for role in FLOOR_ROLES], "floor_sim", FLOOR_NS)
    got: dict[int, float] = {}
    pub = node.create_publisher(JointState, JOINT_STATES, CONTROL_QOS)
    node.create_subscription(JointState, TORQUE_COMMAND, lambda m: got.setdefault(
        stamp_to_ns(m.header.stamp), time.perf_counter()), CONTROL_INPUT_QOS)
    writer = JointStateWriter(PANDA_JOINTS)
    q, dq, zero = np.array(PANDA_HOME), np.zeros(7), np.zeros(7)

    def publish(k: int) -> float:
        start = time.perf_counter()
        pub.publish(writer.fill(ns_to_stamp(k), q, dq, zero))
        return start

    try:
        deadline = time.monotonic() + 60.0
        while pub.get_subscription_count() < len(FLOOR_ROLES) \
                or node.count_publishers(f"{FLOOR_NS}/{TORQUE_COMMAND}") < 1:
            if time.monotonic() > deadline:
                raise RuntimeError("bench: the relay floor's processes did not come up "
                                   "in 60 s")
            executor.spin_once(timeout_sec=0.05)
        _spin_for(executor, 1.0)
        missed, start = 0, time.perf_counter()
        for k in range(1, steps + 1):
            publish(k)
            wait = time.perf_counter() + 0.5
            while k not in got and time.perf_counter() < wait:
                executor.spin_once(timeout_sec=0.01)
            missed += k not in got
        lockstep_x = steps * 1e-3 / (time.perf_counter() - start)
        got.clear()
        sent, offset = {}, steps + 1  # realtime stamps after the lockstep ones
        tick = time.perf_counter()
        for k in range(offset, offset + steps):
            sent[k] = publish(k)
            tick += 1e-3
            _spin_until(executor, tick)
        _spin_for(executor, 0.3)
    finally:
        _stop_probe(executor, node, context, procs)
    answered = {k: t for k, t in got.items() if k in sent}
    lat = np.array([t - sent[k] for k, t in answered.items()]) * 1e3
    return {
        "lockstep": {"realtime_factor": round(lockstep_x, 4), "missed_commands": missed},
        "realtime": {
            "realtime_factor": round((steps - 1) * 1e-3 / (sent[offset + steps - 1]
                                                          - sent[offset]), 4),
            "answered": round(len(lat) / steps, 4),
            "command_latency_ms_p50": _percentile_ms(lat, 50),
            "command_latency_ms_p99": _percentile_ms(lat, 99),
            "fresh_command_fraction": round(floor_fresh_fraction(sent, answered), 4)},
    }


LOOP_KEYS = ("steps", "wall_time_s", "realtime_factor", "command_latency_ms_p50",
             "command_latency_ms_p99", "fresh_command_fraction", "missed_commands",
             "recorder_lost_messages", "max_kinetic_energy", "commands_without_nominal")


def stack_throughput(out: Path, duration: float) -> dict:
    """The lockstep step scenario with the filter on, processes and composed, and the
    processes with SCHED_FIFO (``{"refused": why}`` where it cannot be had): the
    summary's loop figures (LOOP_KEYS)."""
    result = {}
    refusal = realtime_priority_refusal(REALTIME_PRIORITY)
    for name, compose, priority in (("processes", False, 0), ("composed", True, 0),
                                    ("processes_fifo", False, REALTIME_PRIORITY)):
        if priority and refusal is not None:
            result[name] = {"refused": refusal}
            continue
        s = run_scenario(RunOptions(scenario="step", duration=duration, compose=compose,
                                    out=str(out / name), progress=False, plots=False,
                                    realtime_priority=priority))
        result[name] = {k: s[k] for k in LOOP_KEYS}
    return result


def stack_realtime(out: Path, duration: float, priority: int = 0,
                   scheduling: str = "batch") -> dict:
    """The realtime step scenario, three processes + recorder; ``priority``: the robot's
    loop with SCHED_FIFO at that priority (``{"refused": why}`` where it cannot be had);
    ``scheduling``: the policy of the rest (RunOptions.scheduling)."""
    if priority and (refusal := realtime_priority_refusal(priority)) is not None:
        return {"refused": refusal}
    name = (f"realtime_fifo{priority}" if priority else "realtime") + \
        ("" if scheduling == "batch" else f"_{scheduling}")
    s = run_scenario(RunOptions(scenario="step", duration=duration, mode="realtime",
                                out=str(out / name), progress=False, plots=False,
                                realtime_priority=priority, scheduling=scheduling))
    return {k: s[k] for k in LOOP_KEYS}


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
    with AnyReader([bag]) as reader:
        for connection, _, raw in reader.messages():
            reader.deserialize(raw, connection.msgtype)  # every message decodes
            counts[connection.topic] = counts.get(connection.topic, 0) + 1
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
        "bag_intact": counts.get(GROUND_TRUTH, 0) == summary["steps"],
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


def bench(out: Path, quick: bool = False) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    floor_steps = 300 if quick else 3000
    report = {
        "date": datetime.now(UTC).isoformat(timespec="seconds"),
        "machine": f"{platform.node()} {platform.machine()}, "
                   f"{os.cpu_count()} cores, Python {platform.python_version()}",
        "filter_step": filter_latency(200 if quick else 5000),
        "stacked_qp": stacked_qp_latency(200 if quick else 5000),
        "filter_vs_relay": filter_vs_relay(500 if quick else 5000),
        # the bare loop, right before and right after the stack's runs
        "relay_floor": {"before": relay_floor(floor_steps)},
        "stack_lockstep": stack_throughput(out, 0.5 if quick else 5.0),
        "stack_realtime": stack_realtime(out, 1.0 if quick else 10.0),
        # the same with SCHED_OTHER everywhere: what the default SCHED_BATCH changes
        "stack_realtime_normal_scheduling": stack_realtime(out, 1.0 if quick else 10.0,
                                                           scheduling="normal"),
        "stack_realtime_fifo": stack_realtime(out, 1.0 if quick else 10.0,
                                              REALTIME_PRIORITY),
    }
    report["relay_floor"]["after"] = relay_floor(floor_steps)
    report["versus_floor"] = versus_floor(report)
    (out / "bench.json").write_text(json.dumps(report, indent=2) + "\n")
    return report


if __name__ == "__main__" and sys.argv[1:2] == ["relay"]:
    relay_main()
elif __name__ == "__main__" and sys.argv[1:2] == ["floor"]:
    floor_role_main(sys.argv[2] if len(sys.argv) > 2 else "")
