"""How the run's processes are scheduled: SCHED_BATCH for everything by default (a thread a
message wakes does not preempt the one running), SCHED_FIFO for the robot's loop on
request, and what the system refuses (then said, and the normal policy kept)."""

import os
import sys
import threading
from contextlib import contextmanager
from dataclasses import replace

from kecbf_ros.bringup.options import RunOptions

REALTIME_PRIORITY = 50  # --realtime-priority's suggestion (off by default)


def _policy_refusal(policy: int, priority: int = 0) -> str | None:
    """Why this system refuses the scheduling ``policy`` at ``priority``, or None: tried on
    a thread of this process that then ends."""
    refusal = []

    def probe() -> None:
        try:  # pid 0: this thread only (Linux schedules threads)
            os.sched_setscheduler(0, policy, os.sched_param(priority))
        except OSError as err:
            refusal.append(err.strerror or str(err))

    thread = threading.Thread(target=probe)
    thread.start()
    thread.join()
    return refusal[0] if refusal else None


def realtime_priority_refusal(priority: int) -> str | None:
    """Why SCHED_FIFO ``priority`` cannot be had here (no root, CAP_SYS_NICE or rtprio
    limit), or None."""
    return _policy_refusal(os.SCHED_FIFO, priority)


@contextmanager
def batch_scheduling(enabled: bool = True):
    """This thread under SCHED_BATCH while inside (when ``enabled`` and it runs SCHED_OTHER),
    and so every thread and process it starts meanwhile: DDS's, the nodes'.

    A SCHED_BATCH thread that wakes up does not preempt the one running (Linux's fair class
    preempts on wake-up only between SCHED_OTHER threads); it runs on a free core or at the
    next tick, and keeps its full share of the CPU. At 1 kHz every message wakes a thread
    in each reader: with preemption on wake-up, on two cores, the sim and the filter are
    taken off the CPU in the middle of publishing and of the step, and every process pays
    for the switches (docs/benchmarks.md has what it buys). Restored on the way out.
    (Where the system refuses it, see scheduling_refusal: the run is then told
    ``scheduling='normal'`` before.)"""
    policy = os.sched_getscheduler(0) if enabled and hasattr(os, "SCHED_BATCH") else None
    if policy != getattr(os, "SCHED_OTHER", None):  # a FIFO caller, say: left as it is
        # (and the nodes it starts inherit its policy)
        yield
        return
    os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))
    try:
        yield
    finally:
        os.sched_setscheduler(0, policy, os.sched_param(0))


def scheduling_refusal() -> str | None:
    """Why SCHED_BATCH cannot be had here (not Linux, a seccomp filter), or None. Any user
    may ask for it on Linux."""
    if not hasattr(os, "SCHED_BATCH"):
        return "this system has no SCHED_BATCH"
    return _policy_refusal(os.SCHED_BATCH)


def with_permitted_scheduling(opts: RunOptions) -> RunOptions:
    """``opts``, or with ``scheduling='normal'`` when this system refuses SCHED_BATCH
    (said)."""
    if opts.scheduling != "batch" or (refusal := scheduling_refusal()) is None:
        return opts
    print(f"kecbf run: SCHED_BATCH refused ({refusal}): the run's processes keep the normal "
          "policy", file=sys.stderr, flush=True)
    return replace(opts, scheduling="normal")


def with_permitted_priority(opts: RunOptions) -> RunOptions:
    """``opts``, or without the realtime priority when this machine refuses it (said)."""
    if not opts.realtime_priority:
        return opts
    refusal = realtime_priority_refusal(opts.realtime_priority)
    if refusal is None:
        return opts
    print(f"kecbf run: SCHED_FIFO priority {opts.realtime_priority} refused ({refusal}; it "
          "needs root, CAP_SYS_NICE or an rtprio limit): the robot's loop runs at normal "
          "priority", file=sys.stderr, flush=True)
    return replace(opts, realtime_priority=0)
