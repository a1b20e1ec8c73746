"""``kecbf run --transport inprocess``: the nodes' objects stepped in one process without
DDS give the same joint states, to the bit, as the lockstep stack over DDS, and the same
bag topics and summary; what it cannot mean is refused with the reason."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from kecbf_ros.contract import STATUS_FIELDS

KECBF = [sys.executable, "-m", "kecbf_ros.cli"]
# what depends on the transport's timing (wall time, latency), not on the robot's motion
TIMING = {"bag", "wall_time_s", "realtime_factor", "command_latency_ms_p50",
          "command_latency_ms_p99", "plots", "transport"}


def _run(out: Path, *args) -> dict:
    proc = subprocess.run([*KECBF, "run", "--out", str(out), "--no-plots", *args],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return json.loads((out / "summary.json").read_text())


def _messages(bag) -> dict[str, list]:
    from kecbf_ros.bags.bagfile import BagReader

    out = {}
    for m in BagReader(bag).messages():
        out.setdefault(m.topic, []).append(m)
    return out


@pytest.mark.parametrize("scenario, duration", [("step", "2.0"), ("contact_loss", "2.5")])
def test_inprocess_gives_the_lockstep_stacks_joint_states_to_the_bit(tmp_path, scenario,
                                                                     duration):
    dds = _run(tmp_path / "dds", "--scenario", scenario, "--duration", duration,
               "--set", "sim.lockstep_timeout=30")  # no step missed on a loaded machine
    inprocess = _run(tmp_path / "inprocess", "--scenario", scenario, "--duration", duration,
                     "--transport", "inprocess")
    a, b = _messages(dds["bag"]), _messages(inprocess["bag"])
    # the same topics (with messages; DDS may lose the nodes' start-up /parameter_events)
    assert set(a) - {"/parameter_events"} == set(b) - {"/parameter_events"}
    for topic in ("franka/joint_states", "franka/torque_command", "kecbf/nominal_torque",
                  "sim/ground_truth", "franka/external_wrench", "/tf"):
        assert len(a[topic]) == len(b[topic]) > 1000 or topic == "/tf", topic
        assert [m.data for m in a[topic]] == [m.data for m in b[topic]], topic
    # (log times are the transport's: over DDS a command may reach the recorder after the
    # next step's /clock; in process each message is logged at its state's stamp)
    # the status too, but for the solver's time
    status = [np.array([m.decode().data for m in x["kecbf/status"]]) for x in (a, b)]
    keep = [i for i, name in enumerate(STATUS_FIELDS) if name != "solve_time_us"]
    np.testing.assert_array_equal(status[0][:, keep], status[1][:, keep])
    assert inprocess["max_kinetic_energy"] > 0.05  # the arm moved
    assert set(dds) == set(inprocess)
    for key in set(dds) - TIMING:
        assert dds[key] == inprocess[key], key
    assert inprocess["recorder_lost_messages"] == 0 and inprocess["missed_commands"] == 0


def test_inprocess_with_the_filter_aware_and_without_a_filter(tmp_path):
    """The other two ways the stack is wired: the external wrench into the filter, and the
    controller commanding the robot itself."""
    for args in (("--scenario", "push", "--filter", "aware", "--duration", "1.2"),
                 ("--scenario", "power_injection", "--filter", "none", "--duration", "1.0")):
        name = args[1] + args[3]
        dds = _run(tmp_path / f"dds_{name}", *args)
        inprocess = _run(tmp_path / f"in_{name}", *args, "--transport", "inprocess")
        a, b = _messages(dds["bag"]), _messages(inprocess["bag"])
        assert [m.data for m in a["franka/joint_states"]] == \
               [m.data for m in b["franka/joint_states"]], args
        assert dds["max_kinetic_energy"] == inprocess["max_kinetic_energy"]


@pytest.mark.parametrize("args, reason", [
    (["--mode", "realtime"], "lockstep only"),
    (["--compose"], "--compose"),
    (["--fault", "kill:controller@0.5"], "--fault"),
    (["--set", "sim.state_faults=[duplicate]"], "state_faults"),
    (["--set", "filter.no_such_parameter=1"], "no_such_parameter"),
    (["--set", "filter.gamma=-1"], "gamma"),
])
def test_what_inprocess_cannot_mean_is_refused_before_it_runs(tmp_path, args, reason):
    proc = subprocess.run([*KECBF, "run", "--transport", "inprocess", "--out",
                           str(tmp_path / "x"), "--no-plots", "--duration", "0.2", *args],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert reason in proc.stderr and proc.stderr.count("\n") == 1, proc.stderr
    assert not (tmp_path / "x" / "step.mcap").exists()


def test_the_experiments_run_in_process_by_default():
    from kecbf_ros.cli import build_parser

    a = build_parser().parse_args(["experiments"])
    assert a.transport == "inprocess" and not a.compose
