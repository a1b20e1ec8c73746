"""The real stack: three processes (sim, controller, filter) plus the recording bringup,
DDS on loopback; each summary is checked against its bag read by rosbags."""

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader

KECBF = [sys.executable, "-m", "kecbf_ros.cli"]


def kecbf_run(out: Path, *args, timeout=240):
    proc = subprocess.run([*KECBF, "run", "--out", str(out), "--no-plots", *args],
                          capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return json.loads((out / "summary.json").read_text()), proc.stdout


def bag_series(path):
    """Ground truth, status, joint positions and commands as read by rosbags."""
    series = {"truth": [], "status": [], "q": [], "commands": []}
    with AnyReader([Path(path)]) as reader:
        for connection, _, raw in reader.messages():
            msg = reader.deserialize(raw, connection.msgtype)
            if connection.topic == "sim/ground_truth":
                series["truth"].append(msg.data.copy())
            elif connection.topic == "kecbf/status":
                series["status"].append(msg.data.copy())
            elif connection.topic == "franka/joint_states":
                series["q"].append(msg.position.copy())
            elif connection.topic == "franka/torque_command":
                series["commands"].append(msg.effort.copy())
    return {k: np.array(v) for k, v in series.items()}


def assert_no_orphans(out: Path):
    pids = json.loads((out / "logs" / "pids.json").read_text())
    for name, pid in pids.items():
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            continue
        stat = Path(f"/proc/{pid}/stat").read_text().split()[2]
        assert stat == "Z", f"{name} (pid {pid}) still running"


def start_long_run(out: Path):
    """A 30 s step run in the background, returned once its sim is stepping."""
    proc = subprocess.Popen([*KECBF, "run", "--out", str(out), "--no-plots", "--scenario",
                             "step", "--duration", "30"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    wait_for_progress(proc)
    return proc


def wait_for_progress(proc, sim_seconds=0.3):
    """Read the bringup's progress lines until the sim is past ``sim_seconds``."""
    while True:
        line = proc.stdout.readline()
        assert line, "the run ended before it made progress"
        if "t = " in line and float(line.split("t =")[1].split("/")[0]) > sim_seconds:
            return


def check_summary_against_bag(summary, series, k_max):
    truth, status = series["truth"], series["status"]
    assert summary["steps"] == len(truth)
    assert summary["commands"] == len(series["commands"])
    assert summary["max_kinetic_energy"] == pytest.approx(truth[:, 1].max(), rel=1e-12)
    assert summary["time_above_limit_s"] == pytest.approx(
        np.count_nonzero(truth[:, 1] - k_max > summary["energy_tolerance_J"]) * 1e-3)
    if len(status):
        assert summary["max_safety_power"] == pytest.approx(status[:, 5].max(), abs=1e-12)
        assert summary["fraction_active"] == pytest.approx(status[:, 7].mean())
        assert status[:, 5].max() <= 1e-9  # the filter never adds energy


def test_lockstep_three_processes(tmp_path):
    out = tmp_path / "lockstep"
    summary, stdout = kecbf_run(out, "--scenario", "step", "--duration", "1.2")
    assert "kecbf run: wrote" in stdout
    series = bag_series(summary["bag"])
    check_summary_against_bag(summary, series, 1.0)
    assert summary["steps"] == 1201 and summary["missed_commands"] == 0
    assert summary["max_kinetic_energy"] <= 1.0 + 1e-3  # the filter held K_max
    assert summary["fraction_active"] > 0.1
    assert_no_orphans(out)
    # lockstep is deterministic: the same scenario composed in one process gives the same
    # joint trajectory, bit for bit
    composed, _ = kecbf_run(tmp_path / "composed", "--scenario", "step", "--duration", "1.2",
                            "--compose")
    np.testing.assert_array_equal(bag_series(composed["bag"])["q"], series["q"])


def test_realtime_three_processes(tmp_path):
    out = tmp_path / "realtime"
    summary, _ = kecbf_run(out, "--scenario", "push", "--filter", "aware", "--mode", "realtime",
                           "--duration", "1.5")
    series = bag_series(summary["bag"])
    check_summary_against_bag(summary, series, 0.3)
    assert summary["mode"] == "realtime" and summary["steps"] == 1501
    assert summary["recorder_lost_messages"] == 0
    # paced at 1 kHz of wall time: the realtime factor is the recorded steps over the wall
    # time between the first and last ground truth (their source times, from the bag)
    with AnyReader([Path(summary["bag"])]) as reader:
        wall = [t for c, t, _ in reader.messages() if c.topic == "sim/ground_truth"]
    from kecbf_ros.bags.bagfile import BagReader

    sent = [m.publish_time_ns for m in BagReader(summary["bag"]).messages(["sim/ground_truth"])]
    assert summary["realtime_factor"] == pytest.approx(1.5 / ((sent[-1] - sent[0]) * 1e-9),
                                                       rel=1e-3)
    assert 0.4 < summary["realtime_factor"] < 1.1  # lockstep runs at about a third here
    assert sorted(wall) == wall and wall[0] >= sent[0]  # log time = reception, after sending
    # the stack ran on the wall clock, as on a robot: stamps near the reception times
    assert abs(series["truth"][0, 0] - wall[0] * 1e-9) < 1.0
    assert 0 < summary["command_latency_ms_p50"] <= summary["command_latency_ms_p99"] < 1000
    assert 0 <= summary["fresh_command_fraction"] <= 1
    assert summary["commands"] > 0.3 * summary["steps"]  # most states answered
    assert_no_orphans(out)


def test_realtime_composed_is_refused_with_the_reason(tmp_path):
    proc = subprocess.run([*KECBF, "run", "--mode", "realtime", "--compose", "--out",
                           str(tmp_path)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "one Python thread cannot run the sim" in proc.stderr


def test_a_crashing_node_stops_the_run_cleanly(tmp_path):
    out = tmp_path / "crash"
    proc = start_long_run(out)
    os.kill(json.loads((out / "logs" / "pids.json").read_text())["safety_filter"],
            signal.SIGKILL)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 2
    assert "safety_filter died with exit code -9" in stderr
    assert_no_orphans(out)
    # what was recorded until then is a valid bag
    assert (out / "step.mcap").stat().st_size > 0
    bag_series(out / "step.mcap")


def test_bad_run_arguments_are_refused(tmp_path):
    proc = subprocess.run([*KECBF, "run", "--gamma", "-1", "--out", str(tmp_path)],
                          capture_output=True, text=True)
    assert proc.returncode == 2 and "--gamma -1.0: must be > 0 [1/s]" in proc.stderr


def test_ctrl_c_stops_everything_and_keeps_the_bag(tmp_path):
    out = tmp_path / "interrupted"
    proc = start_long_run(out)
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "interrupted" in stderr
    assert_no_orphans(out)
    series = bag_series(out / "step.mcap")  # closed properly: the summary index is there
    assert len(series["truth"]) > 100


def test_lockstep_aware_mode_does_not_depend_on_arrival_order(tmp_path):
    """Aware, the filter waits for the wrench estimate of the state it answers, so the
    processes and the composed stack give the same trajectory under a push."""
    args = ("--scenario", "push", "--filter", "aware", "--duration", "1.2")
    a, _ = kecbf_run(tmp_path / "processes", *args)
    b, _ = kecbf_run(tmp_path / "composed", *args, "--compose")
    qa, qb = bag_series(a["bag"]), bag_series(b["bag"])
    assert qa["status"][:, 6].max() > 1.0  # the push was in the filter's estimate [W]
    np.testing.assert_array_equal(qa["q"], qb["q"])


@pytest.mark.parametrize("item, reason", [
    ("robot.plant=ideal", "unknown node 'robot'; use one of ['sim', 'controller', 'filter']"),
    ("sim.plantt=ideal", "franka_sim has no parameter 'plantt'"),
    ("sim.plant=franka", "parameter 'plant' = 'franka' rejected: must be one of"),
    ("filter.gamma=-3", "gamma"),
    ("controller.setpoint_filter=2.0", "setpoint_filter"),
    ("sim.plant", "use NODE.NAME=VALUE"),
])
def test_set_refuses_unknown_nodes_parameters_and_values_before_starting(tmp_path, item,
                                                                         reason):
    out = tmp_path / "refused"
    proc = subprocess.run([*KECBF, "run", "--out", str(out), "--set", item],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert reason in proc.stderr
    assert not (out / "logs").exists()  # nothing was started


def test_set_overrides_reach_the_nodes(tmp_path):
    """--set sim.plant=ideal and a controller step: the summary and the bag say so."""
    summary, _ = kecbf_run(tmp_path / "ideal", "--scenario", "step", "--duration", "0.8",
                           "--filter", "none", "--set", "sim.plant=ideal",
                           "--set", "controller.setpoint_filter=1.0")
    assert summary["plant"] == "ideal"
    default, _ = kecbf_run(tmp_path / "panda", "--scenario", "step", "--duration", "0.8",
                           "--filter", "none")
    assert default["plant"] == "panda"
    truth = bag_series(default["bag"])["truth"]
    assert truth.shape[1] == 6 and truth[:, 4].max() > 0 and truth[:, 5].max() <= 0.0
    # a true step on the ideal plant is much faster than the smoothed one on the panda
    assert summary["max_kinetic_energy"] > 3 * default["max_kinetic_energy"]


def test_a_delayed_command_is_compensated_end_to_end(tmp_path):
    """Lockstep, the ideal plant, every command applied 2 steps late: the paper's filter
    (no compensation) lets the energy run far over K_max; with command_delay = 2 ms it
    stays within 5 % (energies from the bag, read by rosbags)."""
    common = ("--scenario", "step", "--duration", "1.6", "--set", "sim.plant=ideal",
              "--set", "sim.command_delay_steps=2")
    late, _ = kecbf_run(tmp_path / "late", *common, "--set", "filter.hold_condition=false")
    compensated, _ = kecbf_run(tmp_path / "compensated", *common,
                               "--set", "filter.command_delay=0.002")
    for summary in (late, compensated):
        series = bag_series(summary["bag"])
        check_summary_against_bag(summary, series, 1.0)
        assert summary["missed_commands"] == 0
    assert late["max_kinetic_energy"] > 1.3
    assert compensated["max_kinetic_energy"] <= 1.05
    status = bag_series(compensated["bag"])["status"]
    assert np.all(status[:, 11] == 0.002)  # command_delay in every status


def test_a_second_stack_on_the_same_domain_is_refused(tmp_path):
    """Two stacks on one ROS domain would hear each other's robot: the second refuses to
    start, naming the domain, and the first goes on undisturbed."""
    first = start_long_run(tmp_path / "first")
    try:
        proc = subprocess.run([*KECBF, "run", "--out", str(tmp_path / "second"),
                               "--no-plots", "--duration", "0.5"],
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode == 2, proc.stdout + proc.stderr
        # refused at start when discovery has seen the first stack by then, else at the
        # end from the bag itself (more ground truth than steps)
        assert "another stack is running on ROS_DOMAIN_ID=" in proc.stderr or \
            "another stack published on ROS_DOMAIN_ID=" in proc.stderr
        assert first.poll() is None  # still running
    finally:
        first.send_signal(signal.SIGINT)
        first.communicate(timeout=60)
    assert_no_orphans(tmp_path / "first")
    assert_no_orphans(tmp_path / "second")
