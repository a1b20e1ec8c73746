"""Child processes that are always stopped: the nodes of a run, the bench's probes, the
tools' peers. SIGINT, then SIGTERM, then SIGKILL; a child also gets SIGTERM when its
parent dies (Linux)."""

import ctypes
import json
import os
import signal
import subprocess
import time
from pathlib import Path

from kecbf_ros.environment import set_defaults


def _die_with_parent() -> None:
    """Child side of Popen: get SIGTERM if the bringup dies, even by SIGKILL (Linux)."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def _child_setup(niceness: int, priority: int = 0):
    """Child side of Popen: die with the parent, and run ``niceness`` lower in priority, or
    with SCHED_FIFO ``priority`` (every thread the node creates inherits either; otherwise
    the policy is the starting thread's: see batch_scheduling)."""
    def setup() -> None:
        _die_with_parent()
        if niceness:
            os.nice(niceness)
        if priority:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    return setup


class ProcessGroup:
    """Child processes that are always stopped: SIGINT, then SIGTERM, then SIGKILL."""

    def __init__(self, log_dir: Path):
        self.log_dir = log_dir
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.procs: dict[str, subprocess.Popen] = {}
        self.argv: dict[str, list[str]] = {}
        self.niceness: dict[str, int] = {}
        self.priority: dict[str, int] = {}
        self.killed: set[str] = set()  # killed on purpose (a fault): not a failure
        self._logs = {}

    def start(self, name: str, argv: list[str], niceness: int = 0, priority: int = 0) -> None:
        """Start ``name``; ``niceness`` > 0: lower priority; ``priority`` > 0: SCHED_FIFO
        at that priority (a restart keeps both)."""
        mode = "a" if name in self._logs else "w"  # a restart appends to its log
        if name in self._logs:
            self._logs[name].close()
        log = open(self.log_dir / f"{name}.log", mode)  # noqa: SIM115 - closed in stop_all
        self._logs[name] = log
        self.argv[name] = argv
        self.niceness[name] = niceness
        self.priority[name] = priority
        self.killed.discard(name)
        env = dict(os.environ)
        set_defaults(env)  # also when called from Python, not kecbf
        env["PYTHONUNBUFFERED"] = "1"
        self.procs[name] = subprocess.Popen(
            argv, stdout=log, stderr=subprocess.STDOUT, env=env,
            preexec_fn=_child_setup(niceness, priority))
        # for the user (and the tests): which processes this run owns
        (self.log_dir / "pids.json").write_text(json.dumps(
            {n: p.pid for n, p in self.procs.items()}) + "\n")

    def exited(self) -> dict[str, int]:
        return {n: p.returncode for n, p in self.procs.items()
                if p.poll() is not None and n not in self.killed}

    def kill(self, name: str) -> None:
        self.killed.add(name)
        self.procs[name].send_signal(signal.SIGKILL)
        self.procs[name].wait(timeout=10)

    def restart(self, name: str) -> None:
        self.start(name, self.argv[name], self.niceness[name], self.priority[name])

    def log_tail(self, name: str, lines: int = 15) -> str:
        path = self.log_dir / f"{name}.log"
        return "\n".join(path.read_text().splitlines()[-lines:]) if path.exists() else ""

    def stop_all(self) -> None:
        stop_processes(self.procs.values())
        for log in self._logs.values():
            log.close()


def stop_processes(procs, grace_s: float = 5.0) -> None:
    """Stop child processes for sure: SIGINT (a node's clean shutdown), then SIGTERM after
    ``grace_s`` [s], then SIGKILL 2 s later. A child stuck in its DDS teardown must not
    outlive its parent: it would hold the parent's pipes open (and a test's run with them)."""
    alive = [p for p in procs if p.poll() is None]
    for sig, wait in ((signal.SIGINT, grace_s), (signal.SIGTERM, 2.0), (signal.SIGKILL, 2.0)):
        for p in alive:
            try:
                p.send_signal(sig)
            except ProcessLookupError:
                pass
        deadline = time.monotonic() + wait
        for p in alive:
            try:
                p.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
        alive = [p for p in alive if p.poll() is None]
        if not alive:
            return
