"""A peer's crash never stalls the robot's loop: the three executables standalone in
realtime (as a user drops them in), peers SIGKILLed beside them, the streams watched by a
best-effort probe. Before the stack's DDS profile left shared memory out, a writer pushing
into a dead reader's shared-memory port blocked about 1 s, once or twice, in about 1 kill
of 10 (docs/robustness.md); 29 kills here would miss a 1-in-10 stall with 5 % chance."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from kecbf_ros.contract import (
    DIAGNOSTICS,
    JOINT_STATES,
    NOMINAL_TORQUE,
    STATUS,
    STATUS_FIELDS,
    TORQUE_COMMAND,
    labelled_rows,
)

# The bounds were measured with this module alone on the machine (beside busy loops, not
# other tests): make test runs it after the parallel tests.
pytestmark = pytest.mark.serial
PY = sys.executable
# The bounds below keep 5 standard deviations of the figures' spread as this suite meets
# them with two busy loops beside it (`tools/test_spread.py --runs 6 --busy 2`; the figures
# in docs/robustness.md, "The test's bounds"): the largest gap's mean + 5 sd is 0.21 s,
# while the stall this test exists for stopped the streams for 0.74-3 s.
MAX_GAP_S = 0.25
# The braking windows' answered share less the usual one (the three seconds before the
# kills), there: mean - 5 sd per window and over all seven windows. A filter that stops
# answering fails the first, one that answers half the states on a quiet machine (where
# the usual share is about 0.95) the second.
WINDOW_MARGIN = 0.40
OVERALL_MARGIN = 0.19
NOMINAL_TIMEOUT_S = 0.010  # the filter's nominal_timeout: braking only after it

# A user's tool on ROS's default transports (shared memory + UDP): reliable subscriptions
# of the robot's streams, "ready" once both deliver.
SUBSCRIBER = """
import sys, rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
rclpy.init(); node = rclpy.create_node('peer')
qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
seen = set()
for topic in ('franka/torque_command', 'franka/joint_states'):
    node.create_subscription(JointState, topic, lambda _, t=topic: seen.add(t), qos)
while len(seen) < 2:
    rclpy.spin_once(node, timeout_sec=0.05)
print('ready', flush=True)
rclpy.spin(node)
"""


def _user_environment():
    """A user's process: discovery on loopback, Fast DDS's own transports (no profile)."""
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    for name in ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE"):
        env.pop(name, None)
    return env


_started: list[subprocess.Popen] = []  # every process a test started: none outlives it


def _record_figures(test: str, **figures) -> None:
    """The figures this run measured, appended as a JSON line to $KECBF_TEST_FIGURES when
    set: how the bounds below were chosen (tools/test_spread.py runs the tests that way)."""
    path = os.environ.get("KECBF_TEST_FIGURES")
    if path:
        import json

        with open(path, "a") as f:
            f.write(json.dumps({"test": test, **figures}) + "\n")


def _start(argv, env=None, nice=0, stdout=subprocess.DEVNULL):
    # the peers start niced: this test measures crash stalls, not the CPU its own
    # start-ups take from the loop on two cores
    proc = subprocess.Popen(["nice", "-n", str(nice), *argv] if nice else argv,
                            env=env or dict(os.environ), stdout=stdout,
                            stderr=subprocess.DEVNULL, text=True)
    _started.append(proc)
    return proc


def _sim():
    return _start([PY, "-m", "sim_bridge.sim_node", "--ros-args", "-p", "mode:=realtime",
                   "-p", "clock:=wall"])


def _controller():
    return _start([PY, "-m", "kecbf_ros.ros.controller_node"])


def _filter():
    return _start([PY, "-m", "kecbf_ros.ros.filter_node", "--ros-args",
                   "-p", "command_trigger:=state"])


class Probe:
    """Best-effort subscriptions nobody spins, drained every few ms: each stream's messages
    with their publishers' source timestamps [s, wall clock]."""

    def __init__(self, context):
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.node import Node
        from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64MultiArray

        from kecbf_ros.ros.inbox import inbox_node

        self.node = Node("peer_crash_probe", context=context)
        self.inbox = inbox_node(self.node, "inbox")
        qos = QoSProfile(depth=5000, reliability=ReliabilityPolicy.BEST_EFFORT,
                         history=HistoryPolicy.KEEP_LAST)
        types = {JOINT_STATES: JointState, TORQUE_COMMAND: JointState, NOMINAL_TORQUE: JointState,
                 STATUS: Float64MultiArray, DIAGNOSTICS: DiagnosticArray}
        self.subs = {t: self.inbox.create_subscription(k, t, lambda _: None, qos, raw=True)
                     for t, k in types.items()}
        self.raw = {t: [] for t in types}  # (source time [s], CDR bytes)

    def watch(self, seconds: float) -> None:
        """Take what arrived, for ``seconds`` [s]; kept as bytes: deserialising 4 streams
        at 1 kHz in Python would take the loop's CPU."""
        from kecbf_ros.ros.inbox import take_all

        end = time.monotonic() + seconds
        while True:
            for topic, sub in self.subs.items():
                self.raw[topic] += [(info["source_timestamp"] * 1e-9, raw)
                                    for raw, info in take_all(sub)]
            if time.monotonic() >= end:
                return
            time.sleep(0.005)

    def messages(self, topic: str, since: float = 0.0, until: float = float("inf")):
        """(source time [s], message) of ``topic`` published from ``since`` to ``until``."""
        from rclpy.serialization import deserialize_message

        kind = self.subs[topic].msg_type
        return [(t, deserialize_message(raw, kind)) for t, raw in self.raw[topic]
                if since <= t <= until]

    def times(self, topic: str, since: float) -> np.ndarray:
        return np.array(sorted(t for t, _ in self.raw[topic] if t >= since))

    def longest_gap(self, topic: str, since: float, until: float) -> tuple[float, float]:
        """(the longest gap [s], where it began [s]) between ``since`` and ``until``."""
        t = self.times(topic, since)
        t = t[t <= until]
        assert len(t) > 100, f"{topic}: {len(t)} messages between the kills"
        gaps = np.diff(t)
        return float(gaps.max()), float(t[gaps.argmax()])

    def across(self, at: float, gap: float) -> str:
        """Whose gap it was, from the sim's diagnostics on either side of it: a sim that
        stopped counts an overrun and its time falls behind the wall clock's; a probe
        that lost messages sees neither."""
        def sim(message):
            for status in message.status:
                if status.name.startswith("franka_sim"):
                    values = {v.key: v.value for v in status.values}
                    return float(values["sim_time"]), int(values["overruns"])
            return None

        diagnostics = [(t, sim(m)) for t, m in self.messages(DIAGNOSTICS)]
        before = [(t, s) for t, s in diagnostics if s and t < at]
        after = [(t, s) for t, s in diagnostics if s and t > at + gap]
        if not (before and after):
            return "no sim diagnostics on both sides"
        (t0, (sim0, over0)), (t1, (sim1, over1)) = before[-1], after[0]
        return f"the sim's time {sim1 - sim0:.3f} s in {t1 - t0:.3f} s of wall clock, " \
               f"{over1 - over0} overruns"

    def close(self) -> None:
        self.inbox.destroy_node()
        self.node.destroy_node()


@pytest.fixture
def probe_context():
    """The probe's context on the stack's own DDS profile: a probe on shared memory would
    itself stall on the killed peers' ports, and lose what it watches while it does."""
    import rclpy

    from kecbf_ros.ros.spinning import init

    context = rclpy.Context()
    init(context=context)
    yield context
    rclpy.try_shutdown(context=context)


@pytest.fixture
def stack(probe_context):
    procs = {"sim": _sim(), "controller": _controller(), "filter": _filter()}
    probe = Probe(probe_context)
    try:
        deadline = time.monotonic() + 60
        while len(probe.raw[TORQUE_COMMAND]) < 3500:  # every process up and answering
            assert time.monotonic() < deadline, "the stack never commanded"
            assert all(p.poll() is None for p in procs.values()), procs
            probe.watch(0.1)
        yield procs, probe
    finally:
        from kecbf_ros.bringup.processes import stop_processes

        stop_processes(list(procs.values()))
        for proc in _started:
            if proc.poll() is None:
                proc.kill()
                proc.wait(timeout=10)
        _started.clear()
        probe.close()


def _wait_for_line(proc, prefix: str, probe, timeout: float = 60.0) -> None:
    """Until ``proc`` prints a line starting with ``prefix``, watching the streams."""
    import selectors

    with selectors.DefaultSelector() as selector:
        selector.register(proc.stdout, selectors.EVENT_READ)
        deadline = time.monotonic() + timeout
        while True:
            assert proc.poll() is None, f"{proc.args} died on its own"
            assert time.monotonic() < deadline, f"{proc.args} never said {prefix!r}"
            if selector.select(timeout=0.05) and proc.stdout.readline().startswith(prefix):
                return
            probe.watch(0.0)


def _kill(proc) -> float:
    """SIGKILL and reap; the wall time of the kill [s]."""
    at = time.time()
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=10)
    return at


def _kill_subscribers(probe, batches: int, size: int) -> list[float]:
    kills = []
    for _ in range(batches):
        peers = [_start([PY, "-c", SUBSCRIBER], env=_user_environment(), nice=10,
                        stdout=subprocess.PIPE) for _ in range(size)]
        for peer in peers:
            _wait_for_line(peer, "ready", probe)
        for peer in peers:
            kills.append(_kill(peer))
            probe.watch(0.15)
        probe.watch(0.3)
    return kills


def _kill_recorders(probe, tmp_path, batches: int, size: int) -> list[float]:
    kills = []
    for b in range(batches):
        recorders = [_start([PY, "-m", "kecbf_ros.cli", "record", JOINT_STATES,
                             TORQUE_COMMAND, "-o", str(tmp_path / f"rec_{b}_{i}.mcap")],
                            nice=10, stdout=subprocess.PIPE) for i in range(size)]
        for recorder in recorders:  # it says so once its subscriptions exist
            _wait_for_line(recorder, "kecbf record: writing", probe)
        probe.watch(1.0)  # matched (announcements every 200 ms) and recording
        for recorder in recorders:
            kills.append(_kill(recorder))
            probe.watch(0.15)
        probe.watch(0.3)
    return kills


def _kill_controllers(procs, probe, times: int) -> list[tuple[float, float]]:
    """(kill, restart) wall times [s] of each controller death; each controller killed
    once it has been commanding for a while, as a running one would be."""
    deaths = []
    for _ in range(times):
        probe.watch(0.3)
        killed = _kill(procs["controller"])
        probe.watch(0.4)
        restarted = time.time()
        procs["controller"] = _controller()
        deadline = time.monotonic() + 60
        while not probe.times(NOMINAL_TORQUE, restarted).size:
            assert time.monotonic() < deadline, "the restarted controller never commanded"
            probe.watch(0.05)
        deaths.append((killed, restarted))
    return deaths


def _answered(probe, since: float, until: float) -> tuple[int, float]:
    """The states published from ``since`` to ``until`` [s] and the share of them that a
    command answers (the same stamp)."""
    states = {(m.header.stamp.sec, m.header.stamp.nanosec)
              for _, m in probe.messages(JOINT_STATES, since, until)}
    commands = {(m.header.stamp.sec, m.header.stamp.nanosec)
                for _, m in probe.messages(TORQUE_COMMAND, since)}
    return len(states), len(states & commands) / max(len(states), 1)


def _steal_s() -> float:
    """CPU time the hypervisor took from this VM since boot [s, summed over its CPUs]: a
    pause of the whole VM stops every process, whatever the stack does."""
    with open("/proc/stat") as stat:
        return int(stat.readline().split()[8]) / os.sysconf("SC_CLK_TCK")


def _stamp_s(msg) -> float:
    return msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9


def _braking_ages(probe, killed: float, restarted: float) -> set[float]:
    """The nominal ages of the commands for the states stamped more than nominal_timeout
    after the killed controller's last nominal, up to the last state published before the
    new controller was started: the states no nominal may be applied to. By the rows' own
    state stamps: a status message carries up to 20 ms of rows (realtime batches them), so
    its publication time does not say which states its rows answered. (Not up to the new
    controller's first nominal as this probe sees it: the filter may discover the new
    publisher before the probe does, and take nominals the probe never got.) The killed
    controller's last nominal is the newest published before the new one was started, not
    before the kill's time: ``_kill`` takes that before it signals, and the controller may
    publish once more in between (a run found a 9.996 ms old nominal applied past a window
    that ended at the kill's time). And it is the newer of the newest the probe got and the
    newest the filter's rows say they applied (a row's stamp less its nominal age): beside
    two busy loops the probe missed the last one, and a row answered with it (8.8 ms old,
    rightly) fell inside a window counted from the one before (fresh-clone run 134). A row
    that applied a nominal older than nominal_timeout is returned wherever it is."""
    age, stamp = STATUS_FIELDS.index("nominal_age"), STATUS_FIELDS.index("stamp_s")
    end = max(_stamp_s(m) for _, m in probe.messages(JOINT_STATES, killed, restarted))
    rows = [row for _, m in probe.messages(STATUS, killed - 1.0) for row in labelled_rows(m)
            if row[stamp] <= end]
    last = max([_stamp_s(m) for _, m in probe.messages(NOMINAL_TORQUE, killed - 1.0,
                                                       restarted)] +
               [row[stamp] - row[age] for row in rows if row[age] >= 0.0])
    # a microsecond of slack: a row exactly nominal_timeout after it, computed in floats
    return {row[age] for row in rows if last + NOMINAL_TIMEOUT_S + 1e-6 < row[stamp] or
            row[age] > NOMINAL_TIMEOUT_S + 1e-6}


@pytest.mark.timeout(300)
def test_peers_killed_beside_the_realtime_stack_never_stall_its_streams(stack, tmp_path):
    procs, probe = stack
    start, steal = time.time(), _steal_s()
    kills = _kill_subscribers(probe, batches=4, size=4)
    kills += _kill_recorders(probe, tmp_path, batches=2, size=3)
    deaths = _kill_controllers(procs, probe, times=7)
    kills += [killed for killed, _ in deaths]
    end, steal = time.time(), _steal_s() - steal
    assert len(kills) >= 29
    gaps = {topic: probe.longest_gap(topic, start, end) for topic in (JOINT_STATES,
                                                                        TORQUE_COMMAND)}
    _, usual = _answered(probe, start - 3.0, start)
    windows = [_answered(probe, killed + NOMINAL_TIMEOUT_S + 0.005, restarted)
               for killed, restarted in deaths]
    _record_figures("kills", gaps={t: g for t, (g, _) in gaps.items()}, usual=usual,
                    windows=[share for _, share in windows],
                    overall=sum(n * share for n, share in windows) /
                    max(sum(n for n, _ in windows), 1))
    for topic in (JOINT_STATES, TORQUE_COMMAND):
        gap, at = gaps[topic]
        kill_times = [round(k - start, 2) for k in kills]
        assert gap <= MAX_GAP_S, \
            f"{topic} stopped for {gap * 1e3:.0f} ms at {at - start:.2f} s " \
            f"({probe.across(at, gap)}; the VM's steal time {steal * 1e3:.0f} ms; " \
            f"kills: {kill_times})"
    # the filter keeps braking for every state after the controller dies, as well as it
    # answered them with the controller alive (a filter still busy with one state when the
    # next arrives takes the newest): held to the usual share less the margins above.
    answered = total = 0
    for (killed, restarted), (states, share) in zip(deaths, windows, strict=True):
        assert states > 200 and share >= min(usual, 0.98) - WINDOW_MARGIN, \
            (states, share, usual)
        assert _braking_ages(probe, killed, restarted) == {-1.0}  # braking only, every one
        answered += share * states
        total += states
    assert answered / total >= min(usual, 0.98) - OVERALL_MARGIN, (answered / total, usual)
    assert all(p.poll() is None for p in procs.values())


@pytest.mark.timeout(300)
def test_the_filter_killed_and_restarted_the_sim_keeps_its_loop_and_resumes(stack):
    """The filter SIGKILLed: the sim's states never stop, its watchdog fires (zero torque,
    /diagnostics says why); the filter started again answers again and the robot takes its
    commands."""
    procs, probe = stack
    killed = _kill(procs["filter"])
    probe.watch(0.5)
    procs["filter"] = _filter()
    deadline = time.monotonic() + 60
    while not probe.times(TORQUE_COMMAND, killed + 0.1).size:
        assert time.monotonic() < deadline, "the restarted filter never commanded"
        probe.watch(0.1)
    resumed = probe.times(TORQUE_COMMAND, killed + 0.1)[0]
    probe.watch(1.0)
    gap, at = probe.longest_gap(JOINT_STATES, killed - 1.0, time.time())
    _record_figures("filter_killed", gap=gap)
    assert gap <= MAX_GAP_S, f"the sim's states stopped for {gap * 1e3:.0f} ms"
    said = [(t, s.message) for t, m in probe.messages(DIAGNOSTICS, killed) for s in m.status
            if s.name.startswith("franka_sim")]
    violation = "communication constraints violation"
    assert any(violation in text for t, text in said if t < resumed), said
    # the robot takes the new filter's commands: its watchdog is satisfied again, and the
    # commands flow without a gap from their return on
    assert said[-1][0] > resumed + 0.5 and violation not in said[-1][1], said[-1]
    gap, _ = probe.longest_gap(TORQUE_COMMAND, resumed + 0.1, time.time())
    assert gap <= MAX_GAP_S


# A Foxglove client of kecbf view: subscribes to every channel, reads until killed.
VIEW_CLIENT = """
import json, sys
from websockets.sync.client import connect
ws = connect(sys.argv[1], subprotocols=["foxglove.sdk.v1"], max_size=None)
channels = []
while len(channels) < 9:
    message = ws.recv(timeout=30)
    if isinstance(message, str) and json.loads(message)["op"] == "advertise":
        channels += json.loads(message)["channels"]
ws.send(json.dumps({"op": "subscribe", "subscriptions": [
    {"id": i, "channelId": c["id"]} for i, c in enumerate(channels, 1)]}))
for _ in range(50):
    ws.recv(timeout=30)
print("ready", flush=True)
while True:
    ws.recv(timeout=30)
"""


@pytest.mark.timeout(300)
def test_a_view_client_that_vanishes_stalls_neither_the_stack_nor_the_view(stack):
    """kecbf view beside the realtime stack; its WebSocket clients SIGKILLed mid-stream
    (no close frame): the robot's streams never stop, and the view serves the next one."""
    import socket

    procs, probe = stack
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    view = _start([PY, "-m", "kecbf_ros.cli", "view", "--port", str(port)],
                  stdout=subprocess.PIPE)
    _wait_for_line(view, "kecbf view: Foxglove WebSocket", probe)
    start = time.time()
    for _ in range(4):
        client = _start([PY, "-c", VIEW_CLIENT, f"ws://127.0.0.1:{port}"], nice=10,
                        stdout=subprocess.PIPE)
        _wait_for_line(client, "ready", probe)
        _kill(client)
        probe.watch(0.3)
    end = time.time()
    gaps = {topic: probe.longest_gap(topic, start, end) for topic in (JOINT_STATES,
                                                                        TORQUE_COMMAND)}
    _record_figures("view_clients", gaps={t: g for t, (g, _) in gaps.items()})
    for topic, (gap, at) in gaps.items():
        assert gap <= MAX_GAP_S, f"{topic} stopped for {gap * 1e3:.0f} ms at {at - start:.2f} s"
    assert view.poll() is None  # the view lives on and serves a new client
    client = _start([PY, "-c", VIEW_CLIENT, f"ws://127.0.0.1:{port}"], stdout=subprocess.PIPE)
    _wait_for_line(client, "ready", probe)
