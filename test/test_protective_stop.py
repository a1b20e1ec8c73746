"""The protective stop: its state machine (no rclpy), the filter's cycle stopped, the
scenario in process on the realistic plant, and the service, the latched state and the
heartbeat on a running node over DDS."""

import json
import math
import subprocess
import sys
import time

import numpy as np
import pytest

from kecbf_ros.contract import PANDA_HOME, STATUS_FIELDS
from kecbf_ros.ros.protective_stop import REST_ENERGY, ProtectiveStop

MS = 1_000_000


def test_a_stop_is_always_accepted_and_a_release_only_after_one():
    stop = ProtectiveStop()
    assert not stop.stopped
    assert stop.request(False, 5 * MS) == (False, "release refused: the filter is not stopped")
    assert stop.request(True, 6 * MS)[0] and stop.stopped and stop.cause == "service"
    assert stop.request(True, 7 * MS) == (True, "already stopped (by service)")
    assert stop.request(False, 8 * MS)[0] and not stop.stopped


def test_a_supervised_node_starts_stopped_and_a_silent_supervisor_stops_it():
    stop = ProtectiveStop(supervisor_timeout_ns=100 * MS)
    assert stop.stopped and stop.cause == "start"
    accepted, why = stop.request(False, 10 * MS)  # no heartbeat yet: silent
    assert not accepted and "supervisor is silent" in why
    assert stop.on_heartbeat(20 * MS, 20 * MS, 10 * MS)[0]
    assert stop.request(False, 30 * MS)[0] and not stop.stopped
    assert not stop.check_heartbeat(110 * MS)  # 90 ms since the beat: within the timeout
    assert stop.check_heartbeat(121 * MS) and stop.stopped and stop.cause == "heartbeat"
    assert not stop.request(False, 130 * MS)[0]  # still silent: refused
    stop.on_heartbeat(140 * MS, 140 * MS, 10 * MS)
    assert stop.request(False, 150 * MS)[0]


def test_a_heartbeat_from_the_future_is_refused_and_changes_nothing():
    stop = ProtectiveStop(supervisor_timeout_ns=100 * MS)
    accepted, why = stop.on_heartbeat(500 * MS, 100 * MS, 10 * MS)
    assert not accepted and "in the future" in why and stop.last_heartbeat_ns is None


def test_the_standstill_watch_flags_an_arm_not_at_rest_in_time_or_moving_again():
    stop = ProtectiveStop(margin_s=0.2)
    stop.request(True, 0)
    bound = stop.rest_deadline_s(1.0, 10.0)
    assert bound == pytest.approx(math.log(1.0 / REST_ENERGY) / 10.0 + 0.2)
    assert stop.watch(0, 1.0, 10.0) == ""
    assert stop.watch(int(0.9 * bound * 1e9), 0.5, 10.0) == ""
    assert "not at rest" in stop.watch(int(1.1 * bound * 1e9), 0.5, 10.0)
    stop = ProtectiveStop()
    stop.request(True, 0)
    stop.watch(0, 1.0, 10.0)
    assert stop.watch(10 * MS, REST_ENERGY / 2, 10.0) == ""  # at rest
    assert "moving during the stop" in stop.watch(20 * MS, 0.01, 10.0)


def _cycle(arm_model, **values):
    from kecbf_ros.core.params import FILTER_PARAMETERS
    from kecbf_ros.param_table import defaults
    from kecbf_ros.ros.filter_cycle import FilterCycle

    now = [0]
    cycle = FilterCycle(arm_model, {**defaults(FILTER_PARAMETERS), **values}, lambda: now[0])
    return cycle, now


def test_stopped_the_filter_runs_with_a_zero_limit_and_a_k_max_change_waits_for_the_release(
        arm_model):
    cycle, now = _cycle(arm_model, k_max=1.0, live_tuning="open")
    q, dq = np.array(PANDA_HOME), np.full(7, 0.2)
    stop_field, k_max_field = (STATUS_FIELDS.index(n) for n in ("protective_stop", "k_max"))
    now[0] = MS
    cycle.on_state(MS, q, dq)
    (free,) = cycle.on_nominal(MS, np.full(7, 2.0))
    assert free.status[stop_field] == 0.0 and free.status[k_max_field] == 1.0
    assert cycle.request_stop(True)[0]
    # a parameter change (k_max) cannot clear it: it waits for the release
    from kecbf_ros.core.params import FILTER_PARAMETERS
    from kecbf_ros.param_table import defaults
    cycle.configure({**defaults(FILTER_PARAMETERS), "k_max": 0.7})
    now[0] = 2 * MS
    cycle.on_state(2 * MS, q, dq)
    (stopped,) = cycle.on_nominal(2 * MS, np.full(7, 2.0))
    assert stopped.status[stop_field] == 1.0 and stopped.status[k_max_field] == 0.0
    assert float(dq @ stopped.torque) < 0.0  # braking: the energy must fall
    assert cycle.request_stop(False)[0]
    now[0] = 3 * MS
    cycle.on_state(3 * MS, q, dq)
    (released,) = cycle.on_nominal(3 * MS, np.full(7, 2.0))
    assert released.status[stop_field] == 0.0 and released.status[k_max_field] == 0.7


def test_stopped_at_rest_the_filter_allows_no_torque_with_or_without_gravity_compensation(
        arm_model):
    """At rest, under the stop, the nominal is cut to (almost) nothing: the hold
    condition's quadratic term with a zero limit; without the robot's gravity
    compensation the command is the gravity torque. (The robot's rate limit is not
    modelled here: from the zero torque it starts with, it would take 22 ms to reach the
    Panda's gravity torque.)"""
    for compensated in (True, False):
        cycle, now = _cycle(arm_model, gravity_compensated=compensated,
                            rate_limit_condition=False)
        cycle.request_stop(True)
        q = np.array(PANDA_HOME)
        gravity = np.zeros(7) if compensated else arm_model.gravity(q)
        now[0] = MS
        cycle.on_state(MS, q, np.zeros(7))
        (command,) = cycle.on_nominal(MS, gravity + 8.0)
        assert np.abs(command.torque - gravity).max() < 0.05, compensated


def _inprocess_stop(tmp_path, name, *extra):
    out = tmp_path / name
    proc = subprocess.run([sys.executable, "-m", "kecbf_ros.cli", "run", "--scenario",
                           "protective_stop", "--transport", "inprocess", "--no-plots",
                           "--out", str(out), *extra], capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return json.loads((out / "summary.json").read_text())


def test_the_scenario_stops_the_arm_holds_it_and_resumes_on_the_panda_plant(tmp_path):
    """The step, a stop near its peak speed, the hold with the controller pushing 40 cm
    away, the release: the energy under its exponential bound from the request (after the
    rate limit's ramp), at rest within the bound, still within a millimetre over the hold,
    moving again after the release."""
    s = _inprocess_stop(tmp_path, "stop")
    assert s["plant"] == "panda"
    for key in ("stop_requested_s", "stop_time_s", "stop_distance_m", "hold_drift_m",
                "released_s"):
        assert s[key] is not None, key
    assert s["stop_requested_s"] == pytest.approx(1.0, abs=2e-3)
    assert s["stop_energy_J"] > 0.2  # near the step's peak speed
    # 1 % of the energy at the rate gamma (10 1/s) takes ln(100) / 10 = 0.46 s
    assert s["stop_time_s"] < math.log(100) / 10.0 + 0.1
    assert s["stop_distance_m"] < 0.2 and s["rest_time_s"] < s["stop_time_s"] + 0.5
    assert s["hold_drift_m"] < 1e-3  # at rest for 5 s, the controller pushing 40 cm away
    assert s["released_s"] == pytest.approx(7.0, abs=2e-3)
    from kecbf_ros.offline.analysis import load_run

    run = load_run(s["bag"])
    t, energy = run.status_field("stamp_s"), run.status_field("kinetic_energy")
    t0, k0 = s["stop_requested_s"], s["stop_energy_J"]
    ramp = 0.05  # the robot's 1000 Nm/s rate limit: the torque it applies turns in tens of ms
    during = (t >= t0 + ramp) & (t < s["released_s"])
    assert np.all(energy[during] <= k0 * np.exp(-10.0 * (t[during] - t0 - ramp)) + 1e-6)
    resumed = t > s["released_s"] + 0.3
    assert energy[resumed].max() > 100 * REST_ENERGY  # the arm moves again
    # the summary's keys, reduced as the bag streams (in windows of 16384 messages, and of
    # 500), are the whole run's in memory, digit for digit
    from kecbf_ros.offline.analysis import arm_model_of
    from kecbf_ros.offline.run_summary import reduce_bag
    from kecbf_ros.offline.stop_analysis import StopWatch, stop_figures

    whole = stop_figures(run)
    assert json.dumps({k: s[k] for k in whole}) == json.dumps(whole)
    watch = StopWatch(arm_model_of(run.metadata))
    reduce_bag(s["bag"], [watch], messages=500)
    assert json.dumps(watch.result()) == json.dumps(whole)
    assert watch.held() < 3000  # 2 s of states, not the run's


SUPERVISOR = """
import time, rclpy
from std_msgs.msg import Header
rclpy.init(); node = rclpy.create_node('kecbf_test_supervisor')
pub = node.create_publisher(Header, 'kecbf/heartbeat', 10)
print('beating', flush=True)
while True:
    pub.publish(Header(stamp=node.get_clock().now().to_msg()))
    time.sleep(0.02)
"""


def test_the_stop_over_dds_service_state_and_a_killed_supervisor(ros_context):
    """The filter node over DDS with a supervisor process: it starts stopped (the latched
    state says so), a release is refused until the heartbeats come, then accepted; the
    supervisor SIGKILLed, the filter stops by itself, and refuses a release while the
    heartbeats are gone; a stop is always accepted; neither a k_max parameter change nor
    kecbf/k_max clears it; a heartbeat from the future is refused."""
    import os
    import signal

    import rclpy
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from std_msgs.msg import Bool, Header
    from std_srvs.srv import SetBool

    from kecbf_ros.ros.filter_node import SafetyFilterNode
    from kecbf_ros.ros.qos import LATCHED_QOS
    from kecbf_ros.ros.spinning import make_executor

    node = SafetyFilterNode(context=ros_context, parameter_overrides=[
        Parameter("supervisor_timeout", value=0.3)])
    peer = Node("operator", context=ros_context)
    states = []
    peer.create_subscription(Bool, "kecbf/protective_stop_state",
                             lambda m: states.append(m.data), LATCHED_QOS)
    client = peer.create_client(SetBool, "kecbf/protective_stop")
    executor = make_executor(ros_context)
    executor.add_node(node)
    executor.add_node(peer)

    def spin(seconds):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=0.02)

    def spin_until(condition, timeout=30.0):
        end = time.monotonic() + timeout
        while not condition() and time.monotonic() < end:
            executor.spin_once(timeout_sec=0.02)
        return condition()

    def call(stop: bool):
        assert client.wait_for_service(timeout_sec=10.0)
        future = client.call_async(SetBool.Request(data=stop))
        assert spin_until(future.done, 10.0)
        return future.result()

    supervisor = None
    try:
        assert spin_until(lambda: states and states[-1] is True)  # supervised: stopped
        refused = call(False)
        assert not refused.success and "supervisor is silent" in refused.message
        supervisor = subprocess.Popen([sys.executable, "-c", SUPERVISOR],
                                      stdout=subprocess.PIPE, text=True,
                                      env=dict(os.environ))
        assert supervisor.stdout.readline().startswith("beating")
        assert spin_until(lambda: not node.cycle.stop.supervisor_silent(node._now_ns()))
        released = call(False)
        assert released.success, released.message
        assert spin_until(lambda: states[-1] is False)
        supervisor.send_signal(signal.SIGKILL)
        supervisor.wait(timeout=10)
        assert spin_until(lambda: states[-1] is True, 5.0)  # stopped by the silence
        assert node.cycle.stop.cause == "heartbeat"
        assert not call(False).success  # still silent: refused
        # a stop is always accepted (here: already stopped), and no parameter change, nor
        # kecbf/k_max, clears it
        stopped_again = call(True)
        assert stopped_again.success and "already stopped" in stopped_again.message
        node.set_parameters([Parameter("k_max", value=0.5)])
        from std_msgs.msg import Float64

        k_max = peer.create_publisher(Float64, "kecbf/k_max", 10)
        spin_until(lambda: k_max.get_subscription_count() > 0, 10.0)
        k_max.publish(Float64(data=0.4))
        assert spin_until(lambda: node.filter.params.k_max == 0.4, 10.0)
        assert node.cycle.stop.stopped and states[-1] is True
        before = node.stats["rejected_heartbeat"]
        beat = peer.create_publisher(Header, "kecbf/heartbeat", 10)
        spin_until(lambda: beat.get_subscription_count() > 0, 10.0)
        beat.publish(Header(stamp=rclpy.time.Time(seconds=time.time() + 30).to_msg()))
        assert spin_until(lambda: node.stats["rejected_heartbeat"] == before + 1, 10.0)
    finally:
        if supervisor is not None and supervisor.poll() is None:
            supervisor.kill()
        executor.shutdown()
        node.destroy_node()
        peer.destroy_node()


def test_the_scenario_over_dds_calls_the_running_filters_service(tmp_path):
    """The three processes in lockstep: the run's own process calls the filter's
    kecbf/protective_stop at 1.0 s and releases at 2.0 s; the bag's status says when the
    stop was in force, and the arm came to rest in between."""
    out = tmp_path / "dds"
    proc = subprocess.run([sys.executable, "-m", "kecbf_ros.cli", "run", "--scenario",
                           "protective_stop", "--duration", "2.5", "--fault",
                           "stop:filter@1.0", "--fault", "release:filter@2.0", "--no-plots",
                           "--out", str(out)], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    s = json.loads((out / "summary.json").read_text())
    # the call is answered between two steps, within a few of the request: the run counts
    # sim time from the ground truths it has recorded, so the filter may take it while it
    # answers the state one step before (seen: 0.999 s under load)
    assert 0.99 <= s["stop_requested_s"] <= 1.05 and 1.99 <= s["released_s"] <= 2.05
    assert s["stop_time_s"] < 0.5 and s["rest_time_s"] is not None
    assert s["hold_drift_m"] < 1e-3
    assert [f["kind"] for f in s["faults"]] == ["stop", "release"]
