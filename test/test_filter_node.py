"""The kecbf_filter node with real rclpy and DDS on loopback."""

import os
import time

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import WrenchStamped
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray

from kecbf_ros.bringup.processes import stop_processes
from kecbf_ros.contract import PANDA_HOME, PANDA_JOINTS, STATUS_FIELDS
from kecbf_ros.core.energy_filter import EnergyFilter, FilterParams
from kecbf_ros.core.robot_model import ArmModel
from kecbf_ros.ros.filter_node import SafetyFilterNode
from kecbf_ros.ros.messages import joint_state
from kecbf_ros.ros.qos import CONTROL_QOS
from kecbf_ros.ros.spinning import make_executor

Q = np.array(PANDA_HOME)
DQ = np.array([0.8, -0.5, 0.6, 0.7, -0.9, 0.5, 0.4])  # K well above 0.1 J
U_NOM = np.array([5.0, -3.0, 4.0, 2.0, 1.0, -1.0, 0.5])


class Harness:
    """The filter under test plus a peer node that plays robot and controller."""

    def __init__(self, context, overrides=None, array_mode=False):
        # wall-clock stamps here, and a test spins between messages: generous timeouts
        overrides = {"state_timeout": 0.5, "nominal_timeout": 0.5, **(overrides or {})}
        params = [Parameter(k, value=v) for k, v in overrides.items()]
        self.filter = SafetyFilterNode(context=context, parameter_overrides=params)
        self.peer = Node("peer", context=context)
        self.array_mode = array_mode
        nominal_type = Float64MultiArray if array_mode else JointState
        self.state_pub = self.peer.create_publisher(JointState, "franka/joint_states",
                                                    CONTROL_QOS)
        self.nominal_pub = self.peer.create_publisher(nominal_type, "kecbf/nominal_torque",
                                                      CONTROL_QOS)
        self.wrench_pub = self.peer.create_publisher(WrenchStamped, "franka/external_wrench",
                                                     CONTROL_QOS)
        self.k_max_pub = self.peer.create_publisher(Float64, "kecbf/k_max", 10)
        self.commands, self.status, self.diagnostics = [], [], []
        self.peer.create_subscription(Float64MultiArray if array_mode else JointState,
                                      "franka/torque_command", self.commands.append,
                                      CONTROL_QOS)
        self.peer.create_subscription(Float64MultiArray, "kecbf/status", self.status.append,
                                      CONTROL_QOS)
        self.peer.create_subscription(DiagnosticArray, "/diagnostics", self.diagnostics.append,
                                      10)
        self.executor = make_executor(context)
        self.executor.add_node(self.filter)
        self.executor.add_node(self.peer)
        self.spin_until(lambda: self.peer.count_subscribers("franka/joint_states") >= 1
                        and self.filter.count_subscribers("franka/torque_command") >= 1)
        self.spin(0.3)

    def spin(self, seconds):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=0.01)

    def spin_until(self, condition, timeout=10.0):
        end = time.monotonic() + timeout
        while not condition():
            assert time.monotonic() < end, "timed out waiting"
            self.executor.spin_once(timeout_sec=0.01)

    def now(self):
        return self.peer.get_clock().now().to_msg()

    def send_state(self, q=Q, dq=DQ, names=PANDA_JOINTS, stamp=None):
        msg = joint_state(names, stamp or self.now(), q, dq, np.zeros(len(q)))
        self.state_pub.publish(msg)
        return msg.header.stamp

    def send_nominal(self, u=U_NOM, stamp=None):
        if self.array_mode:
            self.nominal_pub.publish(Float64MultiArray(data=[float(x) for x in u]))
        else:
            self.nominal_pub.publish(joint_state(PANDA_JOINTS, stamp, effort=u))

    def step(self, u=U_NOM, **state):
        """One state then its nominal; returns the command that answers them."""
        n = len(self.commands)
        n_status = len(self.status)
        stamp = self.send_state(**state)
        self.spin(0.02)
        self.send_nominal(u, stamp)
        self.spin_until(lambda: len(self.commands) > n and len(self.status) > n_status)
        return self.command(-1)

    def command(self, i):
        msg = self.commands[i]
        return np.array(msg.data if self.array_mode else msg.effort)

    def last_diagnostic(self) -> DiagnosticStatus:
        n = len(self.diagnostics)
        self.spin_until(lambda: len(self.diagnostics) > n + 1)
        return next(s for s in self.diagnostics[-1].status if s.name.startswith("kecbf_filter"))

    def close(self):
        self.executor.shutdown()
        self.filter.destroy_node()
        self.peer.destroy_node()


@pytest.fixture
def harness(ros_context):
    # The rate limit's condition off: with it a command depends on the one before, and
    # these tests compare each command with a fresh core's (its own tests below).
    h = Harness(ros_context, {"k_max": 0.1, "rate_limit_condition": False})
    yield h
    h.close()


def expected_result(u_nom=U_NOM, **params):
    """What the core computes for the harness state, with the harness's parameters (the
    node's defaults but the rate limit's condition: the hold condition on; the velocity
    rate limiter of a first sample is off)."""
    from kecbf_ros.core.robot_model import ArmModel

    base = dict(k_max=0.1, hold_condition=True)
    base.update(params)
    return EnergyFilter(ArmModel(), FilterParams.paper(**base)).step(Q, DQ, u_nom, 0.0)


def expected(u_nom=U_NOM, **params):
    return expected_result(u_nom, **params).torque


def test_filters_and_reports_status(harness):
    u = harness.step()
    np.testing.assert_allclose(u, expected(), atol=1e-12)
    status = harness.status[-1]
    assert status.layout.dim[0].label == ",".join(STATUS_FIELDS)
    values = dict(zip(STATUS_FIELDS, status.data, strict=True))
    assert values["active"] == 1.0 and values["gamma"] == 10.0 and values["k_max"] == 0.1
    assert values["safety_power"] < 0
    assert values["safety_power"] == pytest.approx(expected_result().safety_power, abs=1e-9)
    assert values["command_delay"] == 0.0 and values["hold_energy"] > 0.0


def test_without_the_compiled_loops_the_node_says_so_and_filters_alike(ros_context,
                                                                       monkeypatch, capfd):
    """Where _loops.c is not built, the node warns once at start and runs the Python
    reference: the command is the compiled core's to rounding."""
    from kecbf_ros.core import compiled

    with_loops = expected()
    monkeypatch.setattr(compiled, "loops", None)
    h = Harness(ros_context, {"k_max": 0.1, "rate_limit_condition": False})
    try:
        np.testing.assert_allclose(h.step(), with_loops, rtol=1e-9, atol=1e-9)
    finally:
        h.close()
    assert "compiled loops (kecbf_ros/core/_loops.c) are not built" in capfd.readouterr().err


def test_with_every_compensation_off_the_node_is_the_papers_filter(ros_context):
    h = Harness(ros_context, {"k_max": 0.1, "hold_condition": False,
                              "rate_limit_condition": False, "live_tuning": "open"})
    try:
        u = h.step()
        np.testing.assert_allclose(u, expected(hold_condition=False), atol=1e-12)
        values = dict(zip(STATUS_FIELDS, h.status[-1].data, strict=True))
        assert values["safety_power"] == pytest.approx(DQ @ (u - U_NOM), abs=1e-9)
        assert values["hold_energy"] == 0.0
        result = h.filter.set_parameters([Parameter("command_delay", value=0.002)])[0]
        assert result.successful  # live
        h.step()
        assert h.status[-1].data[STATUS_FIELDS.index("command_delay")] == 0.002
    finally:
        h.close()


def test_live_gamma_change_takes_effect_on_the_next_command(harness):
    first = harness.step()
    result = harness.filter.set_parameters([Parameter("gamma", value=50.0)])[0]
    assert result.successful
    second = harness.step()
    assert harness.status[-1].data[STATUS_FIELDS.index("gamma")] == 50.0
    np.testing.assert_allclose(second, expected(gamma=50.0), atol=1e-12)
    assert not np.allclose(first, second)


def test_by_default_the_first_command_is_what_the_rate_limit_lets_the_robot_apply(
        ros_context):
    """The node's defaults (rate_limit_condition on): its first command is the core's with
    the FCI's rate limit, from zero torque, and its status says the condition held."""
    h = Harness(ros_context, {"k_max": 0.1})
    try:
        assert h.filter.filter.params.torque_rate_limit == 1000.0
        u = h.step()
        result = expected_result(torque_rate_limit=1000.0)
        np.testing.assert_allclose(u, result.torque, atol=1e-12)
        assert np.all(np.abs(u) <= 1.0 + 1e-9)  # 1 Nm a cycle from zero
        values = dict(zip(STATUS_FIELDS, h.status[-1].data, strict=True))
        assert values["safety_power"] == pytest.approx(result.safety_power, abs=1e-9)
        assert values["safety_power"] <= 1e-9
    finally:
        h.close()


def test_the_rate_limit_condition_is_switched_live_with_the_robots_rate(ros_context):
    """rate_limit_condition on, live: the core holds for robot_torque_rate_limit (set at
    start); a later live change of another parameter keeps it."""
    h = Harness(ros_context, {"robot_torque_rate_limit": 500.0,
                              "rate_limit_condition": False})
    try:
        assert h.filter.filter.params.torque_rate_limit == 0.0
        assert h.filter.set_parameters([Parameter("rate_limit_condition", value=True)])[0]\
            .successful
        assert h.filter.filter.params.torque_rate_limit == 500.0
        assert h.filter.set_parameters([Parameter("gamma", value=20.0)])[0].successful
        assert h.filter.filter.params.torque_rate_limit == 500.0
        assert h.filter.filter.params.gamma == 20.0
        assert np.all(np.isfinite(h.step()))
    finally:
        h.close()


@pytest.mark.parametrize("name, value, reason", [
    ("gamma", 0.0, "parameter 'gamma' = 0.0 rejected: must be in (0, 1000] [1/s]"),
    ("gamma", -3.0, "Parameter gamma out of range"),
    ("k_max", -1.0, "Parameter k_max out of range"),
    ("solver", "qp", "parameter 'solver' = 'qp' rejected: must be one of"),
    ("torque_limits", [1.0, 2.0], "parameter 'torque_limits' = [1.0, 2.0] rejected: must be 7"),
    ("state_timeout", 0.0, "parameter 'state_timeout' = 0.0 rejected: must be in (0, 10] [s]"),
    ("external_input", "force", "parameter 'external_input' = 'force' rejected: must be one of"),
    ("command_delay", 2.0, "Parameter command_delay out of range"),
    ("control_period", 0.0, "parameter 'control_period' = 0.0 rejected: must be in (0, 0.1] [s]"),
    ("urdf_path", "/x.urdf", "Trying to set a read-only parameter: urdf_path"),
])
def test_invalid_parameters_are_refused_with_a_reason(harness, name, value, reason):
    before = harness.filter.get_parameter(name).value
    result = harness.filter.set_parameters([Parameter(name, value=value)])[0]
    assert not result.successful
    assert reason in result.reason
    assert harness.filter.get_parameter(name).value == before
    assert harness.filter.filter.params.gamma == 10.0  # running snapshot unchanged


def test_k_max_topic_goes_through_the_same_validation(harness):
    """kecbf/k_max: a lower limit is taken; one above the start's (the ceiling, in the
    default live_tuning 'bounded') and an invalid one are refused and counted."""
    harness.k_max_pub.publish(Float64(data=0.05))
    harness.spin_until(lambda: harness.filter.get_parameter("k_max").value == 0.05)
    harness.k_max_pub.publish(Float64(data=0.5))
    harness.spin_until(lambda: harness.filter.stats["rejected_k_max"] == 1)
    harness.k_max_pub.publish(Float64(data=-2.0))
    harness.spin_until(lambda: harness.filter.stats["rejected_k_max"] == 2)
    assert harness.filter.get_parameter("k_max").value == 0.05


@pytest.mark.parametrize("state, why", [
    (dict(dq=np.array([np.nan] * 7)), "non-finite"),
    (dict(q=np.zeros(6), dq=np.zeros(6), names=()), "6 values; expected 7"),
    (dict(q=np.zeros(6), dq=np.zeros(6), names=PANDA_JOINTS[:6]), "missing: ['panda_joint7']"),
    (dict(names=PANDA_JOINTS[:6] + ("panda_joint1",)), "missing: ['panda_joint7']"),
    (dict(names=("a",) * 7), "duplicated: ['a']"),
])
def test_bad_joint_states_are_rejected_without_a_command(harness, state, why):
    harness.send_state(**state)
    harness.spin_until(lambda: harness.filter.stats["rejected_state"] == 1)
    harness.spin(0.05)
    assert harness.commands == []
    diag = harness.last_diagnostic()
    assert diag.level == DiagnosticStatus.ERROR and why in diag.message


def test_with_the_delay_estimate_on_a_bad_effort_costs_only_the_estimate(ros_context):
    """estimate_command_delay reads the joint states' effort: a non-finite or short effort
    still gives the state's command (the estimate skips that sample), and the
    diagnostics say an estimate is not ready yet."""
    h = Harness(ros_context, {"k_max": 0.1, "estimate_command_delay": True,
                              "rate_limit_condition": False})
    try:
        for effort in ([np.nan] * 7, [1.0] * 3):
            n = len(h.commands)
            msg = joint_state(PANDA_JOINTS, h.now(), Q, DQ, np.zeros(7))
            msg.effort = effort
            h.state_pub.publish(msg)
            h.spin(0.02)
            h.send_nominal(U_NOM, msg.header.stamp)
            h.spin_until(lambda n=n: len(h.commands) > n)
            np.testing.assert_allclose(h.command(-1), expected(), atol=1e-12)
        assert h.filter.stats["rejected_state"] == 0 and h.filter.stats["commands"] == 2
        diag = {kv.key: kv.value for kv in h.last_diagnostic().values}
        assert diag["estimated_command_delay_s"].startswith("none yet")
    finally:
        h.close()


def test_joint_names_in_another_order_are_mapped(harness):
    order = [6, 0, 5, 1, 4, 2, 3]
    u = harness.step(q=Q[order], dq=DQ[order], names=tuple(PANDA_JOINTS[i] for i in order))
    np.testing.assert_allclose(u, expected(), atol=1e-12)


def test_stale_state_gives_zero_torque_and_error(harness):
    old = harness.peer.get_clock().now() - rclpy_duration(1.0)
    harness.send_state(stamp=old.to_msg())
    harness.spin(0.02)
    harness.send_nominal(U_NOM, old.to_msg())
    harness.spin_until(lambda: len(harness.commands) > 0)
    np.testing.assert_array_equal(harness.command(-1), np.zeros(7))
    harness.spin_until(lambda: len(harness.status) > 0)  # one status per command, still
    assert harness.status[-1].data[STATUS_FIELDS.index("active")] == 0.0
    diag = harness.last_diagnostic()
    assert diag.level == DiagnosticStatus.ERROR and "stale joint state" in diag.message


def test_stale_nominal_means_braking_only(ros_context):
    # the state itself stays fresh however late a loaded machine handles it (state_timeout
    # 5 s: a zero torque for a stale state was seen beside busy loops with 0.5 s)
    harness = Harness(ros_context, {"k_max": 0.1, "rate_limit_condition": False,
                                    "state_timeout": 5.0})
    try:
        harness.step()  # one good nominal, then only joint states
        n = len(harness.commands)
        time.sleep(0.6)  # the nominal is now older than nominal_timeout (0.5 s here)
        harness.send_state()
        harness.spin_until(lambda: len(harness.commands) > n)
        np.testing.assert_allclose(harness.command(-1), expected(u_nom=np.zeros(7)),
                                   atol=1e-12)
        assert harness.filter.stats["stale_nominal"] >= 1
    finally:
        harness.close()


def test_trigger_state_answers_each_state_at_once_with_the_newest_nominal(ros_context):
    """command_trigger 'state': a state alone makes the command, from the nominal held (its
    age in the status); a nominal alone makes none, a bad one neither: the next state
    brakes."""
    h = Harness(ros_context, {"k_max": 0.1, "rate_limit_condition": False,
                              "command_trigger": "state"})
    try:
        first = h.send_state()
        h.spin(0.05)
        assert h.commands == []  # no nominal yet (within nominal_timeout): nothing
        h.send_nominal(U_NOM, first)
        h.spin(0.1)
        assert h.commands == []
        second = h.send_state()
        h.spin_until(lambda: len(h.commands) == 1 and len(h.status) == 1)
        assert h.commands[0].header.stamp == second
        np.testing.assert_allclose(h.command(0), expected(), atol=1e-12)
        values = dict(zip(STATUS_FIELDS, h.status[0].data, strict=True))
        age = (second.sec - first.sec) + (second.nanosec - first.nanosec) * 1e-9
        assert values["nominal_age"] == pytest.approx(age, abs=1e-6) and age > 0.05
        h.nominal_pub.publish(joint_state(PANDA_JOINTS, second, effort=[np.nan] * 7))
        h.spin(0.05)
        assert len(h.commands) == 1  # taken with the next state, which brakes
        for k in (1, 2):  # and every state after it until a valid nominal
            h.send_state()
            h.spin_until(lambda k=k: len(h.commands) == k + 1 and len(h.status) == k + 1)
            np.testing.assert_allclose(h.command(k), expected(u_nom=np.zeros(7)),
                                       atol=1e-12)
            assert h.status[k].data[STATUS_FIELDS.index("nominal_age")] == -1.0
        assert h.filter.stats["rejected_nominal"] == 1
    finally:
        h.close()


def test_invalid_nominal_is_treated_as_zero_and_output_stays_finite(harness):
    stamp = harness.send_state()
    harness.spin(0.02)
    harness.nominal_pub.publish(joint_state(PANDA_JOINTS, stamp, effort=[np.nan] * 7))
    harness.spin_until(lambda: len(harness.commands) > 0)
    u = harness.command(-1)
    assert np.all(np.isfinite(u))
    np.testing.assert_allclose(u, expected(u_nom=np.zeros(7)), atol=1e-12)


def test_aware_mode_uses_the_wrench_and_falls_back_when_stale(ros_context):
    h = Harness(ros_context, {"k_max": 0.1, "interaction_aware": True,
                              "rate_limit_condition": False})
    try:
        # no wrench yet: agnostic, and it says so
        u = h.step()
        np.testing.assert_allclose(u, expected(), atol=1e-12)
        assert "external wrench stale" in h.last_diagnostic().message
        stamp = h.send_state()
        w = WrenchStamped()
        w.header.stamp = stamp
        w.wrench.force.y = 20.0
        h.wrench_pub.publish(w)
        h.spin(0.03)
        n, n_status = len(h.commands), len(h.status)
        h.send_nominal(U_NOM, stamp)
        h.spin_until(lambda: len(h.commands) > n and len(h.status) > n_status)
        from kecbf_ros.core.robot_model import ArmModel

        model = ArmModel()
        tau_ext = model.ee_jacobian(Q).T @ np.array([0, 20.0, 0, 0, 0, 0])
        ref = EnergyFilter(model, FilterParams.paper(k_max=0.1, interaction_aware=True,
                                               hold_condition=True)).step(
            Q, DQ, U_NOM, 0.0, tau_ext_hat=tau_ext).torque
        np.testing.assert_allclose(h.command(-1), ref, atol=1e-9)
        assert h.status[-1].data[STATUS_FIELDS.index("external_power")] == pytest.approx(
            DQ @ tau_ext)
        # which estimate: the state's own (age 0), and none (-1) while agnostic
        assert h.status[-1].data[STATUS_FIELDS.index("external_age")] == 0.0
        assert h.status[0].data[STATUS_FIELDS.index("external_age")] == -1.0
    finally:
        h.close()


def test_float64multiarray_drop_in_mode(ros_context):
    h = Harness(ros_context, {"k_max": 0.1, "rate_limit_condition": False,
                              "nominal_msg_type": "Float64MultiArray",
                              "command_msg_type": "Float64MultiArray"}, array_mode=True)
    try:
        u = h.step()
        np.testing.assert_allclose(u, expected(), atol=1e-12)
    finally:
        h.close()


def rclpy_duration(seconds):
    from rclpy.duration import Duration

    return Duration(seconds=seconds)


def test_runtime_tuning_from_the_command_line(tmp_path):
    """The README's tuning walkthrough: a running filter process, `kecbf param get|set|list|
    dump` as the user types it (what `ros2 param` does in a full ROS install), and a dump
    that --params-file loads back."""
    import subprocess
    import sys

    import yaml

    node = subprocess.Popen([sys.executable, "-m", "kecbf_ros.ros.filter_node"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    kecbf = [sys.executable, "-m", "kecbf_ros.cli", "param"]

    def run(verb, *a):
        return subprocess.run([*kecbf, verb, "/kecbf_filter", *a, "--timeout", "20"],
                              capture_output=True, text=True)

    try:
        assert "gamma = 10.0" in run("get", "gamma").stdout
        assert run("set", "gamma", "25").returncode == 0
        assert "gamma = 25.0" in run("get", "gamma").stdout
        refused = run("set", "k_max", "-1")
        assert refused.returncode == 2 and "Parameter k_max out of range" in refused.stderr
        assert "k_max = 1.0" in run("get", "k_max").stdout
        missing = run("get", "no_such_parameter")
        assert missing.returncode == 2 and "no parameter 'no_such_parameter'" in missing.stderr
        # contact limits: frames and regions in one atomic change; one alone is refused
        alone = run("set", "contact_frames", "[panda_hand_tcp]")
        assert alone.returncode == 2 and "exactly one of" in alone.stderr
        both = run("set", "contact_frames", "[panda_hand_tcp]", "--and",
                   "contact_body_regions", "[hand]")
        assert both.returncode == 0, both.stderr
        assert "['panda_hand_tcp']" in run("get", "contact_frames").stdout
        # back to the start's (none): within live_tuning 'bounded' (the default)
        cleared = run("set", "contact_frames", "[]", "--and", "contact_body_regions", "[]")
        assert cleared.returncode == 0, cleared.stderr
        assert "contact_frames = []" in run("get", "contact_frames").stdout
        above = run("set", "k_max", "5")  # above the start's: the default ceiling
        assert above.returncode == 2 and "k_max_ceiling" in above.stderr
        names = run("list").stdout.split()
        assert {"gamma", "k_max", "hold_condition", "use_sim_time"} <= set(names)
        dump = run("dump")
        assert dump.returncode == 0, dump.stderr
        dumped = yaml.safe_load(dump.stdout)["/kecbf_filter"]["ros__parameters"]
        assert dumped["gamma"] == 25.0 and sorted(dumped) == sorted(names)
    finally:
        stop_processes([node])
    # the dump is a parameters file: a filter started from it runs with those values
    params_file = tmp_path / "filter_dump.yaml"
    params_file.write_text(dump.stdout)
    node = subprocess.Popen([sys.executable, "-m", "kecbf_ros.ros.filter_node", "--ros-args",
                             "--params-file", str(params_file)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        assert "gamma = 25.0" in run("get", "gamma").stdout
    finally:
        stop_processes([node])


def _contact_expected(params, human_point=None):
    from kecbf_ros.core.robot_model import ArmModel

    return EnergyFilter(ArmModel(), params).step(Q, DQ, U_NOM, 0.0, human_point=human_point)


def test_contact_rows_over_ros_status_diagnostics_and_the_human_point(ros_context):
    """Contact limits set live as one atomic change; the status carries the binding point;
    a fresh kecbf/human_point aims the rows at it; a non-finite one is refused."""
    from geometry_msgs.msg import PointStamped

    from kecbf_ros.core.contact_energy import contact_points

    # a long state timeout: the diagnostics read at the end must not see a stale state
    # (the rate limit's condition off: its applied torque would carry over between this
    # test's steps, which the fresh reference filter does not have)
    h = Harness(ros_context, {"k_max": 1000.0, "state_timeout": 5.0,
                              "rate_limit_condition": False})
    try:
        # the QP workspaces are built on the change (EnergyFilter.warm_up), so that no
        # first constrained command builds one; without contact points none is needed
        assert {rows for rows, _ in h.filter.filter.qp._projections} == set()
        result = h.filter.set_parameters_atomically([
            Parameter("contact_frames", Parameter.Type.STRING_ARRAY,
                      ["panda_hand_tcp", "panda_link4"]),
            Parameter("contact_energy_limits", Parameter.Type.DOUBLE_ARRAY, [0.02, 0.01])])
        assert result.successful, result.reason
        assert {rows for rows, _ in h.filter.filter.qp._projections} == {2, 3}
        points = contact_points(["panda_hand_tcp", "panda_link4"], [0.02, 0.01])
        params = FilterParams.paper(k_max=1000.0, hold_condition=True, contact_points=points)
        want = _contact_expected(params)
        assert want.status == "active"
        np.testing.assert_allclose(h.step(), want.torque, atol=1e-9)
        values = dict(zip(STATUS_FIELDS, h.status[-1].data, strict=True))
        assert values["contact_point"] == want.contact_point
        assert values["contact_energy"] == pytest.approx(want.contact_energy)
        assert values["contact_energy_limit"] == pytest.approx(want.contact_energy_limit)
        diag = h.last_diagnostic()
        keys = {kv.key: kv.value for kv in diag.values}
        assert keys["binding_contact_point"] == want.contact_frame
        assert keys["contact_points"] == "panda_hand_tcp,panda_link4"

        # a person: fresh, the rows aim at them
        person = PointStamped()
        person.header.frame_id = "panda_link0"
        person.point.x, person.point.y, person.point.z = 0.5, 0.5, 0.5
        stamp = h.now()
        person.header.stamp = stamp
        pub = h.peer.create_publisher(PointStamped, "kecbf/human_point", 10)
        h.spin_until(lambda: pub.get_subscription_count() >= 1)
        pub.publish(person)
        h.spin(0.1)
        aimed = _contact_expected(params, human_point=np.array([0.5, 0.5, 0.5]))
        np.testing.assert_allclose(h.step(stamp=stamp), aimed.torque, atol=1e-9)
        ages = [row.data[STATUS_FIELDS.index("human_point_age")] for row in h.status]
        assert ages[0] == -1.0 and ages[-1] == 0.0  # none, then the point of the state's stamp

        # non-finite: refused and counted, the previous point stays
        person.point.x = float("nan")
        pub.publish(person)
        h.spin_until(lambda: h.filter.stats["rejected_human_point"] == 1)
        # stale (a point 1 s older than the state): the motion direction again, and it
        # says so
        from kecbf_ros.ros.messages import ns_to_stamp

        person.point.x = 0.5
        person.header.stamp = ns_to_stamp(h.peer.get_clock().now().nanoseconds - 10**9)
        pub.publish(person)
        h.spin(0.1)
        np.testing.assert_allclose(h.step(), want.torque, atol=1e-9)
        assert h.filter.stats["stale_human_point"] >= 1
        assert "human point stale" in h.last_diagnostic().message
    finally:
        h.close()


@pytest.mark.parametrize("changes, reason", [
    ([("contact_frames", ["panda_nose"]), ("contact_energy_limits", [0.5])],
     "known:"),
    ([("contact_frames", ["panda_hand_tcp"]), ("contact_body_regions", ["elbow"])],
     "each one of"),
    ([("contact_frames", ["panda_hand_tcp", "panda_link4"]),
      ("contact_energy_limits", [0.5])], "2 values, one per contact_frames"),
    ([("contact_frames", ["panda_hand_tcp"])], "exactly one of"),
])
def test_bad_contact_parameters_are_refused_and_the_running_ones_stay(harness, changes,
                                                                      reason):
    kinds = {list: Parameter.Type.STRING_ARRAY}
    params = []
    for name, value in changes:
        kind = Parameter.Type.DOUBLE_ARRAY if isinstance(value[0], float) else kinds[list]
        params.append(Parameter(name, kind, value))
    result = harness.filter.set_parameters_atomically(params)
    assert not result.successful and reason in result.reason, result.reason
    assert harness.filter.filter.params.contact_points == ()
    assert harness.filter.get_parameter("contact_frames").value == []


def test_when_the_sim_stops_the_filter_sends_zero_torque_says_error_and_idles(ros_context):
    """A filter process fed joint states and nominals (a robot), then nothing (the sim
    died): within state_timeout its commands are zero torque, /diagnostics says ERROR,
    and it does not spin a core while it waits (CPU time over 2 s)."""
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-m", "kecbf_ros.ros.filter_node"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    peer = Node("robot", context=ros_context)
    executor = make_executor(ros_context)
    try:
        state_pub = peer.create_publisher(JointState, "franka/joint_states", CONTROL_QOS)
        nominal_pub = peer.create_publisher(JointState, "kecbf/nominal_torque", CONTROL_QOS)
        commands, diagnostics = [], []
        peer.create_subscription(JointState, "franka/torque_command",
                                 lambda m: commands.append((time.monotonic(), m)), CONTROL_QOS)
        peer.create_subscription(DiagnosticArray, "/diagnostics", diagnostics.append, 10)
        executor.add_node(peer)
        deadline = time.monotonic() + 30
        while state_pub.get_subscription_count() < 1 or nominal_pub.get_subscription_count() < 1:
            assert time.monotonic() < deadline, "the filter never subscribed"
            executor.spin_once(timeout_sec=0.05)
        end = time.monotonic() + 1.0
        while time.monotonic() < end:  # 1 s of a robot at ~200 Hz
            stamp = peer.get_clock().now().to_msg()
            state_pub.publish(joint_state(PANDA_JOINTS, stamp, Q, DQ, np.zeros(7)))
            nominal_pub.publish(joint_state(PANDA_JOINTS, stamp, effort=U_NOM))
            executor.spin_once(timeout_sec=0.005)
        stopped = time.monotonic()
        assert any(np.any(np.array(m.effort) != 0) for _, m in commands)  # it was filtering

        def cpu_seconds() -> float:
            fields = open(f"/proc/{proc.pid}/stat").read().rsplit(")", 1)[1].split()
            return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")

        while time.monotonic() < stopped + 0.5:
            executor.spin_once(timeout_sec=0.01)
        cpu0, wall0 = cpu_seconds(), time.monotonic()
        while time.monotonic() < wall0 + 2.0:
            executor.spin_once(timeout_sec=0.01)
        cpu_share = (cpu_seconds() - cpu0) / (time.monotonic() - wall0)
        late = [m for t, m in commands if t > stopped + 0.2]
        assert late and all(np.all(np.array(m.effort) == 0.0) for m in late)
        status = [s for d in diagnostics for s in d.status if s.name.startswith("kecbf_filter")]
        assert status[-1].level == DiagnosticStatus.ERROR
        assert "stale joint state" in status[-1].message
        assert cpu_share < 0.3, f"the waiting filter used {cpu_share:.0%} of a core"
    finally:
        executor.shutdown()
        peer.destroy_node()
        stop_processes([proc])


def test_a_state_from_the_future_is_refused_and_does_not_block_the_real_ones(harness):
    """One state stamped an hour ahead would make every real state after it look out of
    order: it is refused and counted, and the next real pair is answered."""
    from kecbf_ros.ros.messages import ns_to_stamp

    ahead = ns_to_stamp(harness.peer.get_clock().now().nanoseconds + 3600 * 10**9)
    harness.send_state(stamp=ahead)
    harness.spin_until(lambda: harness.filter.stats["rejected_state"] == 1)
    np.testing.assert_allclose(harness.step(), expected(), atol=1e-12)
    # and a duplicate of a real state is dropped, counted, and answers nothing new
    stamp = harness.send_state()
    harness.spin(0.05)
    harness.send_state(stamp=stamp)
    harness.spin_until(lambda: harness.filter.inputs.counts["duplicate_state"] == 1)


def test_the_drop_in_recipe_for_a_ros2_control_effort_controller(ros_context):
    """The README's recipe, as the user types it: a safety_filter process with
    Float64MultiArray in and out, remapped onto the topics of a joint_state_broadcaster
    (/joint_states, with the gripper's joints beside the arm's, in its own order), of a
    user's controller and of an effort controller's commands. Stand-ins play those three;
    every state is answered with the filter's torque for it, in joint_names order."""
    import subprocess
    import sys

    recipe = ["-p", "nominal_msg_type:=Float64MultiArray",
              "-p", "command_msg_type:=Float64MultiArray",
              "-r", "franka/joint_states:=/joint_states",
              "-r", "kecbf/nominal_torque:=/my_controller/torque",
              "-r", "franka/torque_command:=/effort_controller/commands",
              "-p", "k_max:=0.1", "-p", "state_timeout:=5.0", "-p", "nominal_timeout:=5.0"]
    proc = subprocess.Popen([sys.executable, "-m", "kecbf_ros.ros.filter_node", "--ros-args",
                             *recipe], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    peer = Node("stand_ins", context=ros_context)
    executor = make_executor(ros_context)
    try:
        states = peer.create_publisher(JointState, "/joint_states", CONTROL_QOS)
        nominals = peer.create_publisher(Float64MultiArray, "/my_controller/torque",
                                         CONTROL_QOS)
        commands = []
        peer.create_subscription(Float64MultiArray, "/effort_controller/commands",
                                 commands.append, CONTROL_QOS)
        executor.add_node(peer)
        deadline = time.monotonic() + 60
        while states.get_subscription_count() < 1 or nominals.get_subscription_count() < 1 \
                or peer.count_publishers("/effort_controller/commands") < 1:
            assert time.monotonic() < deadline, "the filter never came up on the remaps"
            executor.spin_once(timeout_sec=0.05)
        names = ["panda_finger_joint1", *reversed(PANDA_JOINTS), "panda_finger_joint2"]
        reorder = [names.index(j) for j in PANDA_JOINTS]
        q_msg, dq_msg = np.zeros(9), np.zeros(9)
        q_msg[reorder], dq_msg[reorder] = Q, DQ

        def send_pair():
            states.publish(joint_state(names, peer.get_clock().now().to_msg(), q_msg, dq_msg,
                                       np.zeros(9)))
            executor.spin_once(timeout_sec=0.02)
            nominals.publish(Float64MultiArray(data=[float(x) for x in U_NOM]))

        # our writers see the filter's readers before its readers see them (discovery runs
        # both ways): a parameter service answering means the filter knows this process
        from rclpy.parameter_client import AsyncParameterClient

        assert AsyncParameterClient(peer, "kecbf_filter").wait_for_services(timeout_sec=30)
        end = time.monotonic() + 0.5
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=0.05)
        for k in range(5):
            n = len(commands)
            send_pair()
            deadline = time.monotonic() + 10
            while len(commands) == n:
                assert time.monotonic() < deadline, f"no command for state {k}"
                executor.spin_once(timeout_sec=0.05)
        reference = EnergyFilter(ArmModel(), FilterParams(k_max=0.1)).step(Q, DQ, U_NOM, 0.0)
        assert reference.active  # the recipe's filter acts on these states
        np.testing.assert_allclose(commands[0].data, reference.torque, atol=1e-9)
        assert all(len(c.data) == 7 and np.all(np.isfinite(c.data)) for c in commands)
    finally:
        executor.shutdown()
        peer.destroy_node()
        stop_processes([proc])
