"""``kecbf run --transport inprocess``: the nodes' objects stepped in one process without
DDS give the same joint states, to the bit, as the lockstep stack over DDS, and the same
bag topics and summary; what it cannot mean is refused with the reason."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from kecbf_ros.contract import STATUS_FIELDS, labelled_rows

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


def _recorded_match(a: dict, b: dict, dds_bag, topics) -> dict[str, int]:
    """Every message the DDS run's recorder got on ``topics`` is the in-process run's, bit
    for bit and in order, and each one it missed is counted lost in its bag (a recorder
    starved on a loaded machine: two busy loops beside the suite made it lose 8 of 1001
    joint states). ``a``, ``b``: the DDS and the in-process runs' messages by topic (the
    in-process recorder loses nothing). Returns what the DDS recorder lost, per topic."""
    from kecbf_ros.bags.bagfile import RECORDER_METADATA, BagReader

    lost = BagReader(dds_bag).metadata_values(RECORDER_METADATA).get("lost_messages", {})
    for topic in topics:
        got, every = [m.data for m in a[topic]], [m.data for m in b[topic]]
        rest = iter(every)
        assert all(any(x == y for y in rest) for x in got), topic  # in order, to the bit
        assert len(every) - len(got) == lost.get(topic, 0), (topic, lost)
    return lost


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
    topics = ("franka/joint_states", "franka/torque_command", "kecbf/nominal_torque",
              "sim/ground_truth", "franka/external_wrench")
    for topic in topics:
        assert len(b[topic]) > 1000, topic
    lost = _recorded_match(a, b, dds["bag"], topics)
    if not lost.get("franka/joint_states"):  # /tf: the recorder's, of the states it got
        assert [m.data for m in a["/tf"]] == [m.data for m in b["/tf"]]
    # (log times are the transport's: over DDS a command may reach the recorder after the
    # next step's /clock; in process each message is logged at its state's stamp)
    # the status too, but for the solver's time: each row the DDS recorder got
    keep = [i for i, name in enumerate(STATUS_FIELDS) if name != "solve_time_us"]
    stamp = STATUS_FIELDS.index("stamp_s")
    rows = [{row[stamp]: np.array(row)[keep] for m in x["kecbf/status"]
             for row in labelled_rows(m.decode())} for x in (a, b)]
    assert len(rows[1]) > 1000 and set(rows[0]) <= set(rows[1])
    assert len(rows[1]) - len(rows[0]) == lost.get("kecbf/status", 0)
    for s, row in rows[0].items():
        np.testing.assert_array_equal(row, rows[1][s])
    assert inprocess["max_kinetic_energy"] > 0.05  # the arm moved
    assert set(dds) == set(inprocess)
    assert inprocess["recorder_lost_messages"] == 0 and inprocess["missed_commands"] == 0
    assert dds["recorder_lost_messages"] == sum(lost.values()) and dds["missed_commands"] == 0
    if not any(lost.values()):  # the summaries of whole bags (a summary reads what its bag holds)
        for key in set(dds) - TIMING:
            assert dds[key] == inprocess[key], key


def test_inprocess_with_the_filter_aware_and_without_a_filter(tmp_path):
    """The other two ways the stack is wired: the external wrench into the filter, and the
    controller commanding the robot itself."""
    for args in (("--scenario", "push", "--filter", "aware", "--duration", "1.2"),
                 ("--scenario", "power_injection", "--filter", "none", "--duration", "1.0")):
        name = args[1] + args[3]
        dds = _run(tmp_path / f"dds_{name}", *args)
        inprocess = _run(tmp_path / f"in_{name}", *args, "--transport", "inprocess")
        a, b = _messages(dds["bag"]), _messages(inprocess["bag"])
        assert len(b["franka/joint_states"]) > 1000, args
        lost = _recorded_match(a, b, dds["bag"], ("franka/joint_states", "sim/ground_truth"))
        if lost.get("sim/ground_truth"):
            # the peak of the ground truth the DDS recorder got, none it did not
            assert dds["max_kinetic_energy"] <= inprocess["max_kinetic_energy"], args
        else:
            assert dds["max_kinetic_energy"] == inprocess["max_kinetic_energy"], args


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
