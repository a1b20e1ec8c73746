"""The short version of `kecbf experiments` (the full run is a command of its own)."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from kecbf_ros.bringup.wiring import REALTIME_LOG_ROWS


def test_quick_experiments(tmp_path):
    # Two halves at once (in process, the default: lockstep, the results do not depend on
    # the load), to halve the suite's longest test.
    domain = int(os.environ["ROS_DOMAIN_ID"])
    halves = {"a": ([1, 2, 3], domain), "b": ([4, 5, 6], domain % 100 + 101)}
    procs = {}
    try:
        for half, (numbers, half_domain) in halves.items():
            only = [arg for n in numbers for arg in ("--only", str(n))]
            with open(tmp_path / f"{half}.log", "w") as log:
                procs[half] = subprocess.Popen(
                    [sys.executable, "-m", "kecbf_ros.cli", "experiments", "--quick",
                     *only, "--out", str(tmp_path / half)],
                    stdout=log, stderr=subprocess.STDOUT,
                    env={**os.environ, "ROS_DOMAIN_ID": str(half_domain)})
        for half, proc in procs.items():
            assert proc.wait(timeout=600) == 0, (tmp_path / f"{half}.log").read_text()
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                proc.kill()
    results = (tmp_path / "a" / "results.md").read_text() + \
        (tmp_path / "b" / "results.md").read_text()
    for section in ("## 1. Step response", "## 2. Contact loss", "## 3. External interaction",
                    "## 4. Kinetic energy error", "## 5. Contact energy", "## 6. A collision"):
        assert section in results
    for half, figure in (("a", "exp1_step_response.png"), ("a", "exp1_torques.png"),
                         ("a", "exp2_contact_loss.png"), ("a", "exp2_snapshots.png"),
                         ("a", "exp3_interaction.png"), ("b", "exp4_energy_error.png"),
                         ("b", "exp5_contact_energy.png"), ("b", "exp6_collision_chest.png")):
        assert (tmp_path / half / figure).stat().st_size > 10_000, figure
    runs = [r for half in halves
            for r in json.loads((tmp_path / half / "summaries.json").read_text())]
    filtered = [r for r in runs if r["filter"] != "none"]
    # never positive, up to the solvers' tolerance (1e-6 W: the stacked QP's)
    assert all(r["max_safety_power"] <= 1e-6 for r in filtered)
    by_name = {r["bag"].split("/")[-2]: r for r in runs}
    # the filter holds K_max where the unfiltered arm goes far over it
    assert by_name["exp1_none"]["max_kinetic_energy"] > 1.5
    assert by_name["exp1_gamma10"]["max_kinetic_energy"] <= 1.0 + 1e-3
    assert by_name["exp2_gamma10"]["max_kinetic_energy"] <= 1.0 + 1e-3
    # interaction-aware beats agnostic under a push
    assert (by_name["exp3_aware"]["time_above_limit_s"]
            < by_name["exp3_agnostic"]["time_above_limit_s"])
    fits = json.loads((tmp_path / "b" / "exp4_fits.json").read_text())
    for fit in fits:
        assert abs(fit["ratio"] - 1.0) < 0.05, fit
    # contact energy, recomputed from the bags: every limited point within 2 %, and the
    # contact-limited step arrives sooner than the total-limited one at the same E
    contact = {r["run"]: r
               for r in json.loads((tmp_path / "b" / "exp5_contact.json").read_text())}
    assert contact["exp5_none"]["panda_hand_tcp"]["max_ratio"] > 1.05
    for name in ("exp5_contact", "exp5_two_points"):
        for frame in contact[name]["points"]:
            energy = contact[name][frame]["max_energy_J"]
            assert energy <= 1.02 * contact[name][frame]["limit_J"], (name, frame, energy)
    assert contact["exp5_two_points"]["panda_link4"]["max_energy_J"] < \
        contact["exp5_contact"]["panda_link4"]["max_energy_J"]  # the elbow's row acts
    assert contact["exp5_total"]["time_to_90_percent_s"] > \
        1.3 * contact["exp5_contact"]["time_to_90_percent_s"]
    # the collision (quick: the chest, 1.2 s): past ISO unfiltered, within it under the
    # total limit and under the chest's contact preset
    hits = {r["mode"]: r
            for r in json.loads((tmp_path / "b" / "exp6_collision.json").read_text())}
    assert hits["none"]["max_impact_force"] > hits["none"]["iso_max_force"]
    for mode in ("total", "contact"):
        assert hits[mode]["max_impact_force"] < hits[mode]["iso_max_force"], mode
        assert hits[mode]["max_body_energy"] < hits[mode]["iso_max_energy"], mode


def test_quick_bench(tmp_path):
    """The quick bench's report, whole and well-formed; none of its timings is asserted,
    and it runs nothing under SCHED_FIFO (the full bench does), so it runs beside other
    tests."""
    proc = subprocess.run([sys.executable, "-m", "kecbf_ros.cli", "bench", "--quick",
                           "--out", str(tmp_path)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    report = json.loads((tmp_path / "bench.json").read_text())
    from kecbf_ros.bringup.bench.table import markdown

    # bench.md is the report's table, the one docs/benchmarks.md carries
    assert (tmp_path / "bench.md").read_text() == markdown(report)
    assert "relay floor before" in markdown(report) and report["date"] in markdown(report)
    for solver in ("closed_form", "osqp"):
        assert 0 < report["filter_step"][solver]["p50_us"]
    # with two binding contact rows the step is measured, not held to the budget: under
    # the suite's load it passed 1 ms (539 us p50 on a quiet machine)
    assert report["filter_step"]["osqp_hold_2_contacts"]["p50_us"] > 0
    smooth = report["filter_step"]["closed_form_hold_rate_limit_smooth"]
    assert 0 < smooth["p50_us"] <= smooth["p99_us"] and 0 < smooth["fraction_active"] <= 1
    env = report["gym_env"]  # the Gymnasium env's steps per second, both action scales
    assert env["inactive"]["active_share"] == 0 < env["active"]["active_share"]
    for scale in ("inactive", "active"):
        assert env[scale]["one_env_steps_per_s"] > 0 and env[scale]["vector_steps_per_s"] > 0
    assert "PandaReach-v0" in markdown(report)
    sweep = report["sweep"]  # in this process and as fresh commands, each on 1 and 2 workers
    for workers in (1, 2):
        assert sweep[f"failed_{workers}_workers"] == 0
        assert sweep[f"wall_s_{workers}_workers"] > 0 < sweep[f"command_wall_s_{workers}_workers"]
    assert f"as fresh commands {sweep['command_wall_s_1_workers']:g}" in markdown(report)
    for when in ("before", "after"):  # the machine's own: two busy processes over one
        floor = sweep[f"parallel_floor_{when}"]
        assert len(floor["rounds"]) == 1 and floor["two_over_one"] == floor["rounds"][0] > 0
    assert "parallel floor before / after" in markdown(report)
    stacked = report["stacked_qp"]
    assert stacked["statuses"] == {"active": stacked["samples"]}
    assert sum(stacked["solvers"].values()) == stacked["samples"]
    assert stacked["max_diff_to_osqp_Nm"] <= 1e-3  # the same answers (OSQP's eps 1e-4)
    assert 0 < stacked["osqp_only"]["p50_us"] <= stacked["osqp_only"]["p99_us"]
    from kecbf_ros.bringup.bench.stack import QUICK_FIFO_REFUSAL

    # nothing under SCHED_FIFO in --quick: said so where the full bench has its figures
    assert report["stack_lockstep"]["processes_fifo"] == {"refused": QUICK_FIFO_REFUSAL}
    assert report["stack_realtime_fifo"] == {"refused": QUICK_FIFO_REFUSAL}
    for mode in ("processes", "composed"):
        lockstep = report["stack_lockstep"][mode]
        # every step in the bag or counted lost (a starved recorder says so)
        assert 501 - lockstep["steps"] <= lockstep["recorder_lost_messages"]
        assert lockstep["missed_commands"] == 0
        assert lockstep["fresh_command_fraction"] == 1.0  # lockstep answers every state
    normal = report["stack_realtime"]  # the median of repeated runs (two in --quick)
    assert normal["runs"] == len(normal["fresh_command_fractions"]) == 2
    assert normal["fresh_command_fraction"] == min(normal["fresh_command_fractions"])
    other = report["stack_realtime_normal_scheduling"]  # --scheduling normal
    ideal = report["stack_realtime_ideal"]  # the energy limit on the other plant too
    for realtime in (normal, other, ideal):
        # a loaded machine can starve the recorder: the steps it missed are counted lost
        # (a realtime ground truth holds REALTIME_LOG_ROWS steps)
        assert 0 < realtime["steps"] <= 1001
        assert 1001 - realtime["steps"] <= REALTIME_LOG_ROWS * realtime["recorder_lost_messages"]
        assert 0 < realtime["realtime_factor"] and 0 <= realtime["fresh_command_fraction"] <= 1
        assert realtime["command_latency_ms_p50"] <= realtime["command_latency_ms_p99"]
        assert 0 <= realtime["commands_without_nominal"] <= realtime["steps"]
    for when in ("before", "after"):  # the bare loop, timed in the same bench
        floor = report["relay_floor"][when]
        assert floor["lockstep"]["missed_commands"] == 0
        assert floor["lockstep"]["realtime_factor"] > 0
        assert 0 < floor["realtime"]["answered"] <= 1
        assert 0 <= floor["realtime"]["fresh_command_fraction"] <= 1
        assert 0 < floor["realtime"]["command_latency_ms_p50"] \
            <= floor["realtime"]["command_latency_ms_p99"]
    ratios = report["versus_floor"]
    floor_x = np.mean([f["lockstep"]["realtime_factor"]
                       for f in report["relay_floor"].values()])
    for mode in ("processes", "composed"):
        assert ratios[f"lockstep_{mode}"] == pytest.approx(
            report["stack_lockstep"][mode]["realtime_factor"] / floor_x, abs=1e-3)
    assert ratios["realtime_fresh_command_fraction"] >= 0
    probe = report["filter_vs_relay"]
    for target in ("filter", "relay", "plain_relay"):
        # a timing figure: the share answered falls with the machine's load (0.2 seen under
        # the suite on a slow minute); here only that both answered and were timed
        assert 0 < probe[target]["answered"] <= 1
        assert 0 < probe[target]["p50_ms"] <= probe[target]["p99_ms"]
    assert probe["p50_ratio_filter_to_relay"] == pytest.approx(
        probe["filter"]["p50_ms"] / probe["relay"]["p50_ms"], abs=1e-3)
    # the lockstep loop at best: the floor's cycle plus the math on the cycle's path
    math, bound = report["cycle_math"], report["lockstep_bound"]
    assert math["cycle_us"] == pytest.approx(math["sim"]["min_us"] + math["filter_step"]["min_us"]
                                             + max(math["controller"]["min_us"],
                                                   math["filter_prepare"]["min_us"]), abs=0.2)
    assert bound["realtime_factor"] == pytest.approx(
        1 / (1 / floor_x + math["cycle_us"] * 1e-3), rel=2e-3)
    assert bound["of_the_floor"] < 1
    # the targets, judged on this run's figures
    judged = {t["what"]: t for t in report["targets"]}
    assert len(judged) == 16
    defaults = judged["filter step, node defaults: p50 [us]"]
    assert defaults["figure"] == pytest.approx(report["filter_step"]["node_defaults"]["p50_us"],
                                               abs=1e-3)
    assert defaults["met"] == (report["filter_step"]["node_defaults"]["p50_us"] <= 40)
    reference = report["compute_all_terms_us"]
    for figures in report["filter_step"].values():  # each over the same process's reference
        assert figures["over_compute_all_terms"] == pytest.approx(
            figures["p50_us"] / reference, abs=0.01)
    assert math["sim_over_mj_step"] == pytest.approx(
        math["sim"]["min_us"] / math["mj_step"]["min_us"], abs=0.01)
    assert 0 < math["controller_p50_us"]
    plain = judged["state -> command p50, the filter process over a plain rclpy relay"]
    assert plain["figure"] == pytest.approx(probe["p50_ratio_filter_to_plain_relay"], abs=1e-3)
    fresh = judged["realtime, default scheduling: share of states answered in time"]
    assert fresh["figure"] == pytest.approx(normal["fresh_command_fraction"], abs=1e-3)
    assert fresh["met"] == (normal["fresh_command_fraction"] >= 0.97)
    lockstep = judged["lockstep, three processes + recorder, over the relay floor"]
    assert lockstep["met"] == (ratios["lockstep_processes"] >= 0.75)
    energy = judged["realtime: peak energy over K_max, plant ideal"]
    assert energy["figure"] == pytest.approx(ideal["max_kinetic_energy"] / ideal["k_max"],
                                             abs=1e-3)
    assert "| target | this run | met |" in markdown(report)


def test_floor_fresh_fraction_counts_as_the_sim_does():
    """A state is fresh when, as the next one goes out, the newest command answers one of
    the two states before it."""
    from kecbf_ros.bringup.bench import floor_fresh_fraction

    sent = {k: k * 1e-3 for k in range(1, 11)}
    for delay, fresh in ((0.5e-3, 1.0), (1.5e-3, 1.0), (2.5e-3, 0.0)):
        got = {k: t + delay for k, t in sent.items()}
        assert floor_fresh_fraction(sent, got) == fresh, delay
    late = {k: t + (2.5e-3 if k == 4 else 0.5e-3) for k, t in sent.items()}
    # state 4's command comes after state 6 goes out, 5's before: every state is fresh
    assert floor_fresh_fraction(sent, late) == pytest.approx(1.0)
    late[5] = late[4]  # now neither 4's nor 5's is there when 6 goes out: 6 is stale
    assert floor_fresh_fraction(sent, late) == pytest.approx(7 / 8)
    unanswered = {k: t + 0.5e-3 for k, t in sent.items() if k != 5}
    assert floor_fresh_fraction(sent, unanswered) == pytest.approx(1.0)  # at 6: 4's
    assert floor_fresh_fraction(sent, {}) == 0.0


def test_floor_role_refuses_an_unknown_role():
    proc = subprocess.run([sys.executable, "-m", "kecbf_ros.bringup.bench", "floor", "sim"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1
    assert "role 'sim', expected one of ['controller', 'filter', 'recorder']" in proc.stderr


def test_quick_soak(tmp_path):
    """`kecbf bench --soak` for 3 s: memory samples of every process, the bag read back
    whole by rosbags (the 10-minute soak is a command of its own)."""
    proc = subprocess.run([sys.executable, "-m", "kecbf_ros.cli", "bench", "--soak", "3",
                           "--out", str(tmp_path)], capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    report = json.loads((tmp_path / "soak.json").read_text())
    assert set(report["memory"]) >= {"bringup", "franka_sim", "impedance_controller",
                                      "safety_filter"}
    assert all(m["max_mb"] > 10 for m in report["memory"].values())
    # the bag holds what the recorder got, and every step it missed is counted lost
    assert report["bag_intact"]
    assert report["ground_truth_rows"] == report["steps"]
    assert report["bag_messages"]["sim/ground_truth"] * REALTIME_LOG_ROWS >= report["steps"]
    assert 3001 - report["steps"] <= REALTIME_LOG_ROWS * report["recorder_lost_messages"]
