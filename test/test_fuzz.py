"""Hostile input: generated messages into every input of every node, and generated
parameter changes into the filter. Zero crashes, zero non-finite outputs, every rejection
counted. Each message goes through rclpy's serialization first (what DDS delivers) and then
into the callback the subscription runs; a last test sends a sample over real DDS.

``KECBF_FUZZ_EXAMPLES`` sets the examples per input (default 200 in the suite; the README's
counts come from a long run with 5000). The nodes live in the namespace ``fuzz``: they must
not look like a stack to the stack tests that run later in the same session."""

import math
import os
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from rclpy.parameter import Parameter
from rclpy.serialization import deserialize_message, serialize_message

from kecbf_ros.contract import PANDA_HOME, PANDA_JOINTS

EXAMPLES = int(os.environ.get("KECBF_FUZZ_EXAMPLES", "200"))
FUZZ = settings(max_examples=EXAMPLES, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.function_scoped_fixture,
                                       HealthCheck.too_slow])

floats = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=64),
                   st.sampled_from([0.0, -0.0, 1e300, -1e300, 5e-324, 1e6]),
                   st.floats(-3.0, 3.0))
arrays = st.one_of(st.lists(floats, min_size=0, max_size=9),
                   st.lists(st.floats(-2.0, 2.0), min_size=7, max_size=7))
names = st.one_of(st.just(list(PANDA_JOINTS)), st.just([]),
                  st.permutations(list(PANDA_JOINTS)).map(list),
                  st.lists(st.sampled_from([*PANDA_JOINTS, "", "panda_finger_joint1", "x"]),
                           max_size=9))
stamps = st.one_of(
    st.tuples(st.integers(-2**31, 2**31 - 1), st.integers(0, 999_999_999)),
    st.tuples(st.integers(int(time.time()) - 5, int(time.time()) + 40),  # about now
              st.integers(0, 999_999_999)))


def wire(msg):
    """The message as a subscriber gets it: serialized and deserialized by rclpy."""
    return deserialize_message(serialize_message(msg), type(msg))


def joint_state(draw_names, position, velocity, effort, stamp):
    from sensor_msgs.msg import JointState

    msg = JointState()
    msg.header.stamp.sec, msg.header.stamp.nanosec = stamp
    msg.name, msg.position, msg.velocity, msg.effort = draw_names, position, velocity, effort
    return wire(msg)


def cdr(msg) -> bytes:
    """The JointState's CDR bytes: what the nodes' raw JointState subscriptions get."""
    return serialize_message(msg)


def future(msg, timeout_s: float = 10.0) -> bool:
    """Stamped beyond the filter's state_timeout (10 s here) after its clock: refused."""
    stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
    return stamp - time.time() > timeout_s - 0.5  # the half second: the two clock reads


# The filter's plausibility bounds (its max_* parameters' defaults): finite values beyond
# them are refused at the door too
FILTER_BOUNDS = {"position": 100.0, "velocity": 20.0, "effort": 1e4}


def valid_field(msg, field: str, bound: float = math.inf) -> bool:
    """The contract: names empty and 7 values, or names each once, holding the Panda's, and a
    value per name (other joints are left out); the Panda's 7 values finite (and within
    ``bound``: the filter's plausibility bound of the field)."""
    values = list(getattr(msg, field))
    if not msg.name:
        return len(values) == 7 and all(math.isfinite(v) and abs(v) <= bound
                                        for v in values)
    names = list(msg.name)
    if len(names) != len(set(names)) or not set(PANDA_JOINTS) <= set(names) or \
            len(values) != len(names):
        return False
    return all(math.isfinite(values[names.index(j)]) and abs(values[names.index(j)]) <= bound
               for j in PANDA_JOINTS)


def filter_valid(msg, field: str) -> bool:
    return valid_field(msg, field, FILTER_BOUNDS[field])


class Tap:
    """Wraps a publisher: records what the node publishes, then publishes it."""

    def __init__(self, publisher):
        self.publisher, self.messages = publisher, []

    def publish(self, msg):
        # serialized bytes (the nodes' 1 kHz publications) are read as a subscriber would
        self.messages.append(deserialize_message(msg, self.publisher.msg_type)
                             if isinstance(msg, bytes) else msg)
        self.publisher.publish(msg)


def all_finite(messages, field) -> bool:
    return all(np.all(np.isfinite(np.asarray(getattr(m, field), dtype=float)))
               for m in messages)


@pytest.fixture(scope="module")
def context():
    import rclpy

    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.try_shutdown(context=ctx)


@pytest.fixture(scope="module")
def filter_node(context):
    from kecbf_ros.ros.filter_node import SafetyFilterNode

    # live_tuning 'open': this fuzzes the rules of each value; what 'bounded' refuses of
    # valid ones is test_live_tuning's and test_protection's
    node = SafetyFilterNode(context=context, namespace="fuzz", parameter_overrides=[
        Parameter("live_tuning", value="open"),
        Parameter("k_max", value=0.05), Parameter("interaction_aware", value=True),
        Parameter("state_timeout", value=10.0), Parameter("nominal_timeout", value=10.0),
        Parameter("contact_frames", Parameter.Type.STRING_ARRAY, ["panda_hand_tcp"]),
        Parameter("contact_energy_limits", Parameter.Type.DOUBLE_ARRAY, [0.02])])
    node.cmd_pub, node.status_pub = Tap(node.cmd_pub), Tap(node.status_pub)
    yield node
    node.destroy_node()


def _outputs_finite(node, limits=None):
    """Every command finite (and inside ``limits`` [Nm] when given); every status value
    finite or NaN (a field without a value, kept as such)."""
    assert all_finite(node.cmd_pub.messages, "effort")
    if limits is not None:
        assert all(np.all(np.abs(np.asarray(m.effort)) <= limits)
                   for m in node.cmd_pub.messages)
    assert all(not np.any(np.isinf(np.asarray(m.data, dtype=float)))
               for m in node.status_pub.messages)
    node.cmd_pub.messages.clear()
    node.status_pub.messages.clear()


@FUZZ
@given(names=names, position=arrays, velocity=arrays, stamp=stamps)
def test_filter_joint_states(filter_node, names, position, velocity, stamp):
    msg = joint_state(names, position, velocity, [], stamp)
    if abs(msg.header.stamp.sec - time.time() - 10) < 2:
        return  # too close to the future limit to say which side of it the node saw
    before = filter_node.stats["rejected_state"]
    filter_node._on_state(cdr(msg))
    valid = filter_valid(msg, "position") and filter_valid(msg, "velocity") and \
        not future(msg)
    assert filter_node.stats["rejected_state"] == before + (0 if valid else 1)
    _outputs_finite(filter_node)


def damaged(good: bytes, data) -> bytes:
    """``good`` CDR bytes cut short, with bytes overwritten, or random bytes."""
    kind = data.draw(st.sampled_from(["cut", "overwritten", "random"]))
    if kind == "cut":
        return good[:data.draw(st.integers(0, len(good) - 1))]
    if kind == "random":
        return data.draw(st.binary(max_size=2 * len(good)))
    out = bytearray(good)
    for _ in range(data.draw(st.integers(1, 8))):
        out[data.draw(st.integers(0, len(out) - 1))] = data.draw(st.integers(0, 255))
    return bytes(out)


GOOD_STATE = cdr(joint_state(list(PANDA_JOINTS), list(PANDA_HOME), [0.1] * 7, [0.0] * 7,
                             (1, 0)))


@FUZZ
@given(data=st.data())
def test_damaged_joint_state_bytes_into_every_node(filter_node, controller_node, sim_node,
                                                    data):
    """What a raw subscription can get from a broken publisher: each JointState input of
    each node either reads it or refuses and counts it; nothing crashes or goes
    non-finite."""
    bad = damaged(GOOD_STATE, data)
    before = (filter_node.stats["rejected_state"], filter_node.stats["rejected_nominal"],
              controller_node.stats["rejected_state"], sim_node.stats["refused"])
    filter_node._on_state(bad)
    filter_node._on_nominal(bad)
    controller_node._on_state(bad)
    sim_node._on_command(bad)
    after = (filter_node.stats["rejected_state"], filter_node.stats["rejected_nominal"],
             controller_node.stats["rejected_state"], sim_node.stats["refused"])
    if len(bad) < 24:  # not even the names' count: refused by every one
        assert all(a == b + 1 for a, b in zip(after, before, strict=True))
    _outputs_finite(filter_node)
    assert all_finite(controller_node.pub.messages, "effort")
    controller_node.pub.messages.clear()
    assert sim_node._pending is None or np.all(np.isfinite(sim_node._pending))


@FUZZ
@given(names=names, effort=arrays, stamp=stamps, velocity=st.lists(st.floats(-2, 2),
                                                                   min_size=7, max_size=7))
def test_filter_nominal_torques(filter_node, names, effort, stamp, velocity):
    # a valid state with the same stamp first: the nominal is then filtered at once
    filter_node._on_state(cdr(joint_state(list(PANDA_JOINTS), list(PANDA_HOME), velocity, [],
                                          stamp)))
    msg = joint_state(names, [], [], effort, stamp)
    if abs(msg.header.stamp.sec - time.time() - 10) < 2:
        return  # too close to the future limit to say which side of it the node saw
    before = filter_node.stats["rejected_nominal"]
    filter_node._on_nominal(cdr(msg))
    assert filter_node.stats["rejected_nominal"] == before + (
        0 if filter_valid(msg, "effort") and not future(msg) else 1)
    _outputs_finite(filter_node)


@FUZZ
@given(values=st.lists(floats, min_size=6, max_size=6), stamp=stamps)
def test_filter_wrenches(filter_node, values, stamp):
    from geometry_msgs.msg import WrenchStamped

    msg = WrenchStamped()
    msg.header.stamp.sec, msg.header.stamp.nanosec = stamp
    w = msg.wrench
    w.force.x, w.force.y, w.force.z, w.torque.x, w.torque.y, w.torque.z = values
    before = filter_node.stats["rejected_wrench"]
    filter_node._on_wrench(wire(msg))
    assert filter_node.stats["rejected_wrench"] == before + (
        0 if all(math.isfinite(v) and abs(v) <= 1e4 for v in values) else 1)
    _outputs_finite(filter_node)


@FUZZ
@given(value=floats)
def test_filter_k_max_topic(filter_node, value):
    from std_msgs.msg import Float64

    before = (filter_node.stats["rejected_k_max"], filter_node.filter.params.k_max)
    filter_node._on_k_max(wire(Float64(data=value)))
    accepted = math.isfinite(value) and 0.0 <= value <= 1e3
    if accepted:
        assert filter_node.filter.params.k_max == value
    else:
        assert filter_node.stats["rejected_k_max"] == before[0] + 1
        assert filter_node.filter.params.k_max == before[1]
    filter_node.set_parameters([Parameter("k_max", value=0.05)])


@FUZZ
@given(values=st.lists(floats, min_size=3, max_size=3), stamp=stamps,
       frame=st.sampled_from(["panda_link0", "", "/panda_link0", "world", "camera"]))
def test_filter_human_points(filter_node, values, stamp, frame):
    from geometry_msgs.msg import PointStamped

    msg = PointStamped()
    msg.header.stamp.sec, msg.header.stamp.nanosec = stamp
    msg.header.frame_id = frame
    msg.point.x, msg.point.y, msg.point.z = values
    before = filter_node.stats["rejected_human_point"]
    filter_node._on_human_point(wire(msg))
    valid = all(math.isfinite(v) for v in values) and frame.lstrip("/") in ("", "panda_link0")
    assert filter_node.stats["rejected_human_point"] == before + (0 if valid else 1)
    # and a command computed with it stays finite
    filter_node._on_state(cdr(joint_state(list(PANDA_JOINTS), list(PANDA_HOME), [0.3] * 7,
                                          [], stamp)))
    filter_node._on_nominal(cdr(joint_state(list(PANDA_JOINTS), [], [], [1.0] * 7, stamp)))
    _outputs_finite(filter_node)


# every parameter of the filter: random values of every type, and the valid ones applied
PARAMETER_VALUES = st.one_of(floats, st.integers(-10, 10), st.booleans(),
                             st.sampled_from(["", "osqp", "closed_form", "joint_torques",
                                              "wrench", "hand", "JointState"]),
                             st.lists(floats, min_size=0, max_size=8),
                             st.lists(st.floats(0.0, 100.0), min_size=7, max_size=7),
                             st.lists(st.sampled_from(["panda_hand_tcp", "hand", "x"]),
                                      max_size=3))


@FUZZ
@given(data=st.data())
def test_filter_parameters(filter_node, data):
    from kecbf_ros.ros.filter_node import PARAMETERS

    row = data.draw(st.sampled_from(PARAMETERS))
    value = data.draw(PARAMETER_VALUES)
    before = filter_node.get_parameter(row.name).value
    try:
        result = filter_node.set_parameters([Parameter(row.name, value=value)])[0]
    except Exception as err:  # rclpy refuses some values before the callback: say so
        pytest.fail(f"set_parameters({row.name}={value!r}) raised {err!r}")
    if result.successful:
        now = filter_node.get_parameter(row.name).value
        assert list(now) == list(value) if isinstance(value, list) else now == value
        assert row.live
        row.validate(value)  # what was applied meets the table's rule
        filter_node.set_parameters([Parameter(row.name, value=before)])
    else:
        assert result.reason, (row.name, value)
        current = filter_node.get_parameter(row.name).value
        assert list(current) == list(before) if isinstance(before, list) or \
            hasattr(before, "tolist") else current == before


@pytest.fixture(scope="module")
def controller_node(context):
    from kecbf_ros.ros.controller_node import ImpedanceControllerNode

    node = ImpedanceControllerNode(context=context, namespace="fuzz")
    node.pub = Tap(node.pub)
    yield node
    node.destroy_node()


def test_the_controllers_enabled_is_live(controller_node):
    """`enabled` set at runtime (the parameter service's path): false publishes a zero
    nominal for the next state, true the impedance torque again."""
    from rclpy.parameter import Parameter

    def nominal_for(stamp):
        controller_node._on_state(cdr(joint_state(list(PANDA_JOINTS), list(PANDA_HOME),
                                                  [0.0, 0.3, 0.0, -0.2, 0.0, 0.1, 0.0], [],
                                                  (stamp, 0))))
        return np.array(controller_node.pub.messages.pop().effort)

    controller_node.loop.newest = None
    assert np.abs(nominal_for(100)).max() > 0.1  # damping against the motion
    for enabled, moving in ((False, False), (True, True)):
        result = controller_node.set_parameters([Parameter("enabled", value=enabled)])[0]
        assert result.successful
        assert (np.abs(nominal_for(101 + enabled)).max() > 0.1) == moving
    controller_node.pub.messages.clear()
    controller_node.loop.newest = None


@FUZZ
@given(names=names, position=arrays, velocity=arrays, stamp=stamps)
def test_controller_joint_states(controller_node, names, position, velocity, stamp):
    msg = joint_state(names, position, velocity, [], stamp)
    before = controller_node.stats["rejected_state"]
    controller_node._on_state(cdr(msg))
    valid = valid_field(msg, "position") and valid_field(msg, "velocity")
    assert controller_node.stats["rejected_state"] == before + (0 if valid else 1)
    assert all_finite(controller_node.pub.messages, "effort")
    controller_node.pub.messages.clear()


@FUZZ
@given(values=st.lists(floats, min_size=7, max_size=7), stamp=stamps)
def test_controller_equilibrium_poses(controller_node, values, stamp):
    from geometry_msgs.msg import PoseStamped

    msg = PoseStamped()
    msg.header.stamp.sec, msg.header.stamp.nanosec = stamp
    p, o = msg.pose.position, msg.pose.orientation
    p.x, p.y, p.z, o.x, o.y, o.z, o.w = values
    before = controller_node.stats["rejected_pose"]
    controller_node._on_pose(wire(msg))
    arr = np.array(values)
    with np.errstate(over="ignore"):
        valid = bool(np.all(np.isfinite(arr))) and np.linalg.norm(arr[3:]) >= 1e-6 and \
            bool(np.all(np.abs(arr[:3]) <= 10.0))
    assert controller_node.stats["rejected_pose"] == before + (0 if valid else 1)
    # a nominal from the newest pose stays finite (a far pose gives a large, finite force)
    controller_node._on_state(cdr(joint_state(list(PANDA_JOINTS), list(PANDA_HOME),
                                              [0.0] * 7, [], (0, 0))))
    assert all_finite(controller_node.pub.messages, "effort")
    controller_node.pub.messages.clear()
    controller_node.loop.pose = None


@pytest.fixture(scope="module")
def sim_node(context):
    from sim_bridge.sim_node import FrankaSimNode

    node = FrankaSimNode(context=context, namespace="fuzz")
    yield node
    node.destroy_node()


@FUZZ
@given(names=names, effort=arrays, stamp=stamps)
def test_sim_torque_commands(sim_node, names, effort, stamp):
    msg = joint_state(names, [], [], effort, stamp)
    before = sim_node.stats["refused"]
    sim_node._on_command(cdr(msg))
    assert sim_node.stats["refused"] == before + (0 if valid_field(msg, "effort") else 1)
    assert sim_node._pending is None or np.all(np.isfinite(sim_node._pending))


@FUZZ
@given(values=st.lists(floats, min_size=6, max_size=6))
def test_sim_applied_wrenches(sim_node, values):
    from geometry_msgs.msg import WrenchStamped

    msg = WrenchStamped()
    w = msg.wrench
    w.force.x, w.force.y, w.force.z, w.torque.x, w.torque.y, w.torque.z = values
    before = sim_node.stats["refused_wrench"]
    sim_node._on_applied_wrench(wire(msg))
    arr = np.array(values)
    valid = bool(np.all(np.isfinite(arr))) and np.all(np.abs(arr[:3]) <= 1e4) and \
        np.all(np.abs(arr[3:]) <= 1e3)
    assert sim_node.stats["refused_wrench"] == before + (0 if valid else 1)
    sim_node.sim.step(np.zeros(7))  # the plant stays finite under any accepted wrench
    assert np.all(np.isfinite(sim_node.sim.q)) and np.all(np.isfinite(sim_node.sim.dq))
    sim_node.sim.reset()


def test_hostile_messages_over_dds_leave_the_filter_answering(context):
    """The same kinds of messages over real DDS into a fresh filter: it keeps running and
    its outputs stay finite; then a valid pair is answered."""
    from rclpy.node import Node
    from sensor_msgs.msg import JointState

    from kecbf_ros.ros.filter_node import SafetyFilterNode
    from kecbf_ros.ros.messages import joint_state as make_state
    from kecbf_ros.ros.qos import CONTROL_QOS
    from kecbf_ros.ros.spinning import make_executor

    node = SafetyFilterNode(context=context, namespace="fuzz_dds", parameter_overrides=[
        Parameter("k_max", value=0.05), Parameter("state_timeout", value=10.0),
        Parameter("nominal_timeout", value=10.0)])
    node.cmd_pub, node.status_pub = Tap(node.cmd_pub), Tap(node.status_pub)
    peer = Node("hostile", namespace="fuzz_dds", context=context)
    executor = make_executor(context)
    try:
        states = peer.create_publisher(JointState, "franka/joint_states", CONTROL_QOS)
        nominals = peer.create_publisher(JointState, "kecbf/nominal_torque", CONTROL_QOS)
        executor.add_node(node)
        executor.add_node(peer)
        deadline = time.monotonic() + 20
        while states.get_subscription_count() < 1:
            assert time.monotonic() < deadline
            executor.spin_once(timeout_sec=0.05)
        rng = np.random.default_rng(3)
        bad = [np.nan, np.inf, -np.inf, 1e300]
        for k in range(200):
            q = list(PANDA_HOME)
            q[rng.integers(7)] = bad[k % 4]
            stamp = peer.get_clock().now().to_msg()
            states.publish(make_state(PANDA_JOINTS, stamp, q, [0.1] * 7))
            nominals.publish(make_state(PANDA_JOINTS, stamp, effort=[bad[(k + 1) % 4]] * 7))
            executor.spin_once(timeout_sec=0.002)
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=0.01)
        assert node.stats["rejected_state"] > 0
        _outputs_finite(node)
        stamp = peer.get_clock().now().to_msg()
        states.publish(make_state(PANDA_JOINTS, stamp, list(PANDA_HOME), [0.1] * 7))
        nominals.publish(make_state(PANDA_JOINTS, stamp, effort=[1.0] * 7))
        deadline = time.monotonic() + 10
        while not any(m.header.stamp == stamp for m in node.cmd_pub.messages):
            assert time.monotonic() < deadline, "the filter no longer answers"
            executor.spin_once(timeout_sec=0.01)
        _outputs_finite(node)
    finally:
        executor.shutdown()
        node.destroy_node()
        peer.destroy_node()


EXTREMES = (1.7e308, -1.7e308, 1e300, 1e6, -1e5, 5e-324)
MODES = {  # the filter's configurations, each fed the extremes on every input topic
    "hold": [Parameter("rate_limit_condition", value=False)],
    "rate_limit": [],
    "contact_rows": [Parameter("contact_frames", Parameter.Type.STRING_ARRAY,
                               ["panda_hand_tcp", "panda_link4"]),
                     Parameter("contact_energy_limits", Parameter.Type.DOUBLE_ARRAY,
                               [0.02, 0.05])],
    "aware": [Parameter("interaction_aware", value=True)],
    "aware_joint_torques": [Parameter("interaction_aware", value=True),
                            Parameter("external_input", value="joint_torques")],
}


@pytest.mark.parametrize("mode", list(MODES))
def test_extreme_finite_inputs_on_every_topic_leave_the_filter_answering(context, mode):
    """Absurd but finite values (up to 1.7e308) on every input of the filter, in each mode:
    each is refused or used, nothing raises, and after each the filter still answers a
    valid state with a finite command inside the box."""
    from geometry_msgs.msg import PointStamped
    from std_msgs.msg import Float64

    from kecbf_ros.ros.filter_node import SafetyFilterNode

    node = SafetyFilterNode(context=context, namespace=f"extreme_{mode}", parameter_overrides=[
        Parameter("live_tuning", value="open"), Parameter("k_max", value=0.05),
        Parameter("state_timeout", value=10.0), Parameter("nominal_timeout", value=10.0),
        *MODES[mode]])
    node.cmd_pub, node.status_pub = Tap(node.cmd_pub), Tap(node.status_pub)
    limits = np.array(node.filter.params.torque_limits)
    t0 = int(time.time())
    step = [0]

    def stamp():
        step[0] += 1
        return t0, step[0] * 1_000_000

    def answers_a_valid_state():
        s = stamp()
        node._on_state(cdr(joint_state(list(PANDA_JOINTS), list(PANDA_HOME), [0.3] * 7,
                                       [], s)))
        node._on_wrench(_wrench([1.0] * 6, s))
        node._on_ext_torque(cdr(joint_state(list(PANDA_JOINTS), [], [], [0.5] * 7, s)))
        node.cmd_pub.messages.clear()
        node._on_nominal(cdr(joint_state(list(PANDA_JOINTS), [], [], [40.0] * 7, s)))
        commands = node.cmd_pub.messages
        assert commands, "no command for a valid state and nominal"
        u = np.array(commands[-1].effort)
        assert np.all(np.isfinite(u)) and np.all(np.abs(u) <= limits), u
        node.cmd_pub.messages.clear()
        node.status_pub.messages.clear()

    try:
        answers_a_valid_state()
        for x in EXTREMES:
            s = stamp()
            node._on_state(cdr(joint_state(list(PANDA_JOINTS), [x] * 7, [0.1] * 7, [], s)))
            node._on_state(cdr(joint_state(list(PANDA_JOINTS), list(PANDA_HOME), [x] * 7,
                                           [], stamp())))
            node._on_nominal(cdr(joint_state(list(PANDA_JOINTS), [], [], [x] * 7, s)))
            node._on_wrench(_wrench([x] * 6, s))
            node._on_ext_torque(cdr(joint_state(list(PANDA_JOINTS), [], [], [x] * 7, s)))
            point = PointStamped()
            point.header.stamp.sec, point.header.stamp.nanosec = s
            point.point.x = point.point.y = point.point.z = x
            node._on_human_point(wire(point))
            node._on_k_max(Float64(data=x))
            _outputs_finite(node, limits)
            answers_a_valid_state()
        assert node.stats["faults"] == 0  # refused at the door, not caught in the step
    finally:
        node.destroy_node()


def _wrench(values, stamp):
    from geometry_msgs.msg import WrenchStamped

    msg = WrenchStamped()
    msg.header.stamp.sec, msg.header.stamp.nanosec = stamp
    w = msg.wrench
    w.force.x, w.force.y, w.force.z, w.torque.x, w.torque.y, w.torque.z = values
    return wire(msg)
