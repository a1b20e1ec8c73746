"""The filter node's input matching, on made-up stamps (no rclpy, no DDS, no sleeps)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from kecbf_ros.ros.input_matching import InputMatcher

MS = 1_000_000  # [ns]
Q, DQ = np.zeros(7), np.ones(7)


def u(value: float) -> np.ndarray:
    return np.full(7, value)


def matcher(aware: bool = False, source: str = "wrench") -> InputMatcher:
    return InputMatcher(10 * MS, 10 * MS, interaction_aware=aware, external_source=source)


def summary(actions) -> list[tuple[int, float | None, str]]:
    """(state stamp [ms], nominal value or None, reason) of each action."""
    return [(a.state.stamp_ns // MS, None if a.nominal is None else float(a.nominal[0]),
             a.reason) for a in actions]


def test_a_nominal_after_its_state_is_computed_at_once_from_that_state():
    m = matcher()
    assert m.on_state(1 * MS, Q, DQ) == []
    assert summary(m.on_nominal(1 * MS, u(2.0))) == [(1, 2.0, "nominal")]


def test_a_nominal_before_its_state_waits_for_it():
    m = matcher()
    m.on_state(1 * MS, Q, DQ)
    assert m.on_nominal(2 * MS, u(3.0)) == []  # answers state 2, not yet in
    assert summary(m.on_state(2 * MS, Q, DQ)) == [(2, 3.0, "nominal")]


def test_one_command_per_nominal():
    m = matcher()
    m.on_state(1 * MS, Q, DQ)
    m.on_nominal(1 * MS, u(1.0))
    assert m.on_state(2 * MS, Q, DQ) == []  # the nominal is fresh: wait for the next one
    assert m.flush() == []


def test_without_a_nominal_the_filter_brakes_once_the_nominal_timeout_passes():
    m = matcher()
    assert m.on_state(0, Q, DQ) == []
    assert m.on_state(10 * MS, Q, DQ) == []  # exactly the timeout: not yet stale
    assert summary(m.on_state(11 * MS, Q, DQ)) == [(11, None, "stale_nominal")]


def test_a_nominal_that_stops_means_braking_on_each_state_after_the_timeout():
    m = matcher()
    m.on_state(1 * MS, Q, DQ)
    m.on_nominal(1 * MS, u(1.0))
    assert m.on_state(5 * MS, Q, DQ) == []
    assert summary(m.on_state(12 * MS, Q, DQ)) == [(12, None, "stale_nominal")]
    assert summary(m.on_state(13 * MS, Q, DQ)) == [(13, None, "stale_nominal")]
    assert summary(m.on_nominal(13 * MS, u(4.0))) == [(13, 4.0, "nominal")]  # back


def test_a_rejected_nominal_brakes_at_once_from_the_newest_state():
    m = matcher()
    assert m.on_rejected_nominal() == []  # no state: nothing to compute from
    m.on_state(3 * MS, Q, DQ)
    assert summary(m.on_rejected_nominal()) == [(3, None, "rejected_nominal")]


def test_aware_mode_waits_for_the_wrench_of_the_state_while_the_stream_is_live():
    m = matcher(aware=True)
    m.on_state(1 * MS, Q, DQ)
    m.on_external("wrench", 1 * MS, np.ones(6))
    m.on_nominal(1 * MS, u(1.0))
    m.on_state(2 * MS, Q, DQ)
    assert m.on_nominal(2 * MS, u(2.0)) == []  # the wrench of state 2 is not in
    assert summary(m.on_external("wrench", 2 * MS, np.ones(6))) == [(2, 2.0, "nominal")]


def test_aware_mode_the_next_state_ends_the_wait_with_the_old_state():
    m = matcher(aware=True)
    m.on_state(1 * MS, Q, DQ)
    m.on_external("wrench", 1 * MS, np.ones(6))
    m.on_state(2 * MS, Q, DQ)
    assert m.on_nominal(2 * MS, u(2.0)) == []
    flushed = m.flush()  # what the node runs before it prepares state 3
    assert summary(flushed) == [(2, 2.0, "nominal")]
    assert m.on_state(3 * MS, Q, DQ) == []


def test_aware_mode_does_not_wait_for_a_stale_or_absent_stream():
    m = matcher(aware=True)
    m.on_state(1 * MS, Q, DQ)
    assert summary(m.on_nominal(1 * MS, u(1.0))) == [(1, 1.0, "nominal")]  # none yet
    m.on_external("wrench", 1 * MS, np.ones(6))
    m.on_state(20 * MS, Q, DQ)  # the wrench is 19 ms old: the stream is not live
    assert summary(m.on_nominal(20 * MS, u(2.0))) == [(20, 2.0, "nominal")]


def test_the_external_sample_is_used_only_within_the_state_timeout_and_of_its_source():
    m = matcher(aware=True, source="joint_torques")
    m.on_state(1 * MS, Q, DQ)
    m.on_external("wrench", 1 * MS, np.ones(6))
    assert m.external_for(m.state) is None  # the other source
    m.on_external("joint_torques", 1 * MS, np.full(7, 0.5))
    np.testing.assert_array_equal(m.external_for(m.state), np.full(7, 0.5))
    stamp, _ = m.external_sample_for(m.state)  # with its stamp, for the status
    assert stamp == 1 * MS
    m.on_state(12 * MS, Q, DQ)
    assert m.external_for(m.state) is None  # 11 ms apart
    assert m.external_sample_for(m.state) is None


def test_state_staleness_by_the_clock():
    m = matcher()
    assert not m.state_is_stale(100 * MS)  # no state yet
    m.on_state(1 * MS, Q, DQ)
    assert not m.state_is_stale(0)  # a clock at zero has not started
    assert not m.state_is_stale(11 * MS)
    assert m.state_is_stale(12 * MS)


def test_configure_changes_the_timeouts_and_keeps_what_is_held():
    m = matcher()
    m.on_state(1 * MS, Q, DQ)
    m.on_nominal(1 * MS, u(1.0))
    m.configure(2 * MS, 2 * MS, False, "wrench")
    assert summary(m.on_state(4 * MS, Q, DQ)) == [(4, None, "stale_nominal")]


def test_unknown_sources_are_refused():
    with pytest.raises(ValueError, match="external_source 'force'"):
        InputMatcher(MS, MS, external_source="force")
    with pytest.raises(ValueError, match="source 'force'"):
        matcher().on_external("force", 0, np.zeros(6))


def test_duplicate_and_out_of_order_states_are_dropped_and_gaps_counted():
    m = matcher()
    assert m.accepts_state(5 * MS)
    m.on_state(5 * MS, Q, DQ)
    assert not m.accepts_state(5 * MS) and not m.accepts_state(4 * MS)
    assert m.accepts_state(6 * MS)
    m.on_state(6 * MS, Q, DQ)
    assert m.accepts_state(30 * MS)  # 24 ms later: a gap, accepted
    assert m.counts == dict(duplicate_state=1, out_of_order_state=1, state_gap=1,
                            out_of_order_nominal=0, late_nominal=0, superseded_nominal=0)


def test_duplicate_or_older_nominals_are_dropped_unless_their_stamp_is_borrowed():
    m = matcher()
    m.on_state(1 * MS, Q, DQ)
    assert summary(m.on_nominal(1 * MS, u(1.0))) == [(1, 1.0, "nominal")]
    assert m.on_nominal(1 * MS, u(2.0)) == [] and m.on_nominal(0, u(2.0)) == []
    assert m.counts["out_of_order_nominal"] == 2
    assert summary(m.on_nominal(1 * MS, u(3.0), ordered=False)) == [(1, 3.0, "nominal")]


# --- command_trigger 'state': one command per state at once, with the newest nominal ---
def state_matcher(aware: bool = False) -> InputMatcher:
    return InputMatcher(10 * MS, 10 * MS, interaction_aware=aware, command_trigger="state")


def test_trigger_state_answers_each_state_at_once_with_the_newest_nominal():
    m = state_matcher()
    assert m.on_state(1 * MS, Q, DQ) == []  # no nominal yet, within nominal_timeout: wait
    assert m.on_nominal(1 * MS, u(2.0)) == []  # a nominal makes no command
    actions = m.on_state(2 * MS, Q, DQ)
    assert summary(actions) == [(2, 2.0, "nominal")]
    assert actions[0].nominal_age == pytest.approx(1e-3)  # a cycle older than the state
    m.on_nominal(2 * MS, u(3.0))
    m.on_nominal(4 * MS, u(4.0))  # of a state the filter has not had yet: waits for it
    actions = m.on_state(3 * MS, Q, DQ)
    assert summary(actions) == [(3, 3.0, "nominal")] and actions[0].nominal_age > 0
    actions = m.on_state(4 * MS, Q, DQ)
    assert summary(actions) == [(4, 4.0, "nominal")] and actions[0].nominal_age == 0.0
    fresh = state_matcher()  # only nominals newer than the state: none yet, as at start
    fresh.on_state(1 * MS, Q, DQ)
    fresh.on_nominal(3 * MS, u(5.0))
    assert fresh.on_state(2 * MS, Q, DQ) == []
    assert summary(fresh.on_state(3 * MS, Q, DQ)) == [(3, 5.0, "nominal")]


def test_trigger_state_a_nominal_older_than_the_timeout_brakes_on_each_state():
    m = state_matcher()
    m.on_state(1 * MS, Q, DQ)
    m.on_nominal(1 * MS, u(2.0))
    assert summary(m.on_state(11 * MS, Q, DQ)) == [(11, 2.0, "nominal")]  # 10 ms: still fresh
    actions = m.on_state(12 * MS, Q, DQ)
    assert summary(actions) == [(12, None, "stale_nominal")]
    assert actions[0].nominal_age == -1.0
    assert summary(m.on_state(30 * MS, Q, DQ)) == [(30, None, "stale_nominal")]
    m.on_nominal(30 * MS, u(5.0))
    assert summary(m.on_state(31 * MS, Q, DQ)) == [(31, 5.0, "nominal")]


def test_trigger_state_never_applies_a_nominal_older_than_the_timeout():
    """A restarted controller's first nominal can come before a state older than it (DDS
    does not order topics): the newest nominal not newer than that state is then the dead
    controller's last one, stale for it. That state brakes, as the ones before it did; it
    never gets that nominal (a realtime run beside killed controllers applied one 1.003 s
    old)."""
    m = state_matcher()
    m.on_state(1 * MS, Q, DQ)
    m.on_nominal(1 * MS, u(2.0))  # the controller's last nominal before it died
    for ms in range(2, 1000):
        m.on_state(ms * MS, Q, DQ)
    assert summary(m.on_state(1000 * MS, Q, DQ)) == [(1000, None, "stale_nominal")]
    m.on_nominal(1002 * MS, u(5.0))  # the new controller's first: for a later state
    actions = m.on_state(1001 * MS, Q, DQ)
    assert summary(actions) == [(1001, None, "stale_nominal")]
    assert actions[0].nominal_age == -1.0
    assert summary(m.on_state(1002 * MS, Q, DQ)) == [(1002, 5.0, "nominal")]


def test_trigger_state_without_any_nominal_brakes_after_the_timeout():
    m = state_matcher()
    assert m.on_state(1 * MS, Q, DQ) == []
    assert summary(m.on_state(12 * MS, Q, DQ)) == [(12, None, "stale_nominal")]


def test_trigger_state_a_rejected_nominal_brakes_until_a_valid_one():
    m = state_matcher()
    m.on_state(1 * MS, Q, DQ)
    m.on_nominal(1 * MS, u(2.0))
    assert summary(m.on_rejected_nominal()) == [(1, None, "rejected_nominal")]  # at once
    # the held nominal is older than the rejected one: not used again
    assert summary(m.on_state(2 * MS, Q, DQ)) == [(2, None, "rejected_nominal")]
    assert summary(m.on_state(3 * MS, Q, DQ)) == [(3, None, "rejected_nominal")]
    m.on_nominal(4 * MS, u(6.0))
    assert m.on_state(3 * MS + 1, Q, DQ) == []  # nor for a state before the valid one
    assert summary(m.on_state(4 * MS, Q, DQ)) == [(4, 6.0, "nominal")]


def test_trigger_state_drops_old_nominals_and_does_not_wait_for_the_wrench():
    m = state_matcher(aware=True)
    m.on_state(1 * MS, Q, DQ)
    m.on_nominal(1 * MS, u(2.0))
    m.on_external("wrench", 1 * MS, np.zeros(6))
    assert m.on_nominal(1 * MS, u(9.0)) == [] and m.counts["out_of_order_nominal"] == 1
    # the wrench of state 2 is not in yet: nothing waits, the newest live one is used
    actions = m.on_state(2 * MS, Q, DQ)
    assert summary(actions) == [(2, 2.0, "nominal")]
    assert m.external_for(actions[0].state) is not None


def test_trigger_nominal_reports_the_age_of_its_nominal():
    m = matcher()
    m.on_state(1 * MS, Q, DQ)
    assert m.on_nominal(1 * MS, u(2.0))[0].nominal_age == 0.0
    m.on_state(3 * MS, Q, DQ)
    late = m.on_nominal(2 * MS, u(2.0))  # its state was overtaken: filtered with the newest
    assert summary(late) == [(3, 2.0, "nominal")] and late[0].nominal_age == pytest.approx(1e-3)


def test_a_nominal_older_than_nominal_timeout_is_dropped_not_applied():
    """A controller that stalled: its nominal of a state 12 ms older than the newest is not
    applied to the newest (nominal_timeout 10 ms), and is counted."""
    m = matcher()
    m.on_state(1 * MS, Q, DQ)
    m.on_state(13 * MS, Q, DQ)
    assert m.on_nominal(1 * MS, u(2.0)) == []
    assert m.counts["late_nominal"] == 1


def test_a_burst_of_late_nominals_makes_no_burst_of_commands_for_one_state():
    """After a stall, the nominals of states 2..6 arrive at once while the newest state is
    7: one command for state 7 (the first late nominal), the rest superseded; the nominal
    of state 7 itself still makes its own."""
    m = matcher()
    for k in range(1, 8):
        m.on_state(k * MS, Q, DQ)  # the controller stalled: no nominal for 7 ms
    commands = [a for k in range(2, 7) for a in m.on_nominal(k * MS, u(float(k)))]
    assert summary(commands) == [(7, 2.0, "nominal")]
    assert m.counts["superseded_nominal"] == 4
    assert summary(m.on_nominal(7 * MS, u(7.0))) == [(7, 7.0, "nominal")]
    m.on_state(8 * MS, Q, DQ)
    assert summary(m.on_nominal(8 * MS, u(8.0))) == [(8, 8.0, "nominal")]


def test_an_unknown_trigger_is_refused():
    with pytest.raises(ValueError, match="command_trigger 'robot': one of"):
        InputMatcher(10 * MS, 10 * MS, command_trigger="robot")


def test_the_persons_point_is_the_newest_received_within_its_timeout_with_its_stamp():
    m = InputMatcher(10 * MS, 10 * MS, human_point_timeout_ns=500 * MS)
    m.on_state(1000 * MS, Q, DQ)
    assert m.human_point_sample_for(m.state) is None  # none yet
    m.on_human_point(990 * MS, np.array([0.5, 0.0, 0.3]))
    m.on_human_point(700 * MS, np.array([0.1, 0.0, 0.3]))  # the newest received, older
    stamp, point = m.human_point_sample_for(m.state)
    assert stamp == 700 * MS and point[0] == 0.1  # (its age goes into the status)
    m.on_state(1201 * MS, Q, DQ)
    assert m.human_point_for(m.state) is None  # 501 ms apart: stale


@settings(max_examples=300, deadline=None, derandomize=True)
@given(trigger=st.sampled_from(["nominal", "state"]),
       events=st.lists(st.tuples(st.sampled_from(["state", "nominal", "rejected"]),
                                 st.integers(0, 40)), max_size=60))
def test_no_command_applies_a_nominal_older_than_the_timeout_or_newer_than_its_state(
        trigger, events):
    """Any arrival order of states, nominals and rejected nominals, stamps in ms within
    40 ms and repeated or out of order: every command that applies a nominal applies one
    of its state or at most nominal_timeout (10 ms) before it, and the nominal was given."""
    m = InputMatcher(10 * MS, 10 * MS, command_trigger=trigger)
    given_nominals = set()
    for kind, ms in events:
        if kind == "state":  # as the filter cycle calls it
            actions = m.flush() + m.on_state(ms * MS, Q, DQ) if m.accepts_state(ms * MS) \
                else []
        elif kind == "nominal":
            given_nominals.add(ms * MS)
            actions = m.on_nominal(ms * MS, u(float(ms)))
        else:
            actions = m.on_rejected_nominal()
        for a in actions:
            if a.nominal is not None:
                assert a.nominal_stamp_ns in given_nominals
                assert 0 <= a.state.stamp_ns - a.nominal_stamp_ns <= 10 * MS, (kind, ms)
                assert a.nominal[0] == a.nominal_stamp_ns // MS  # that nominal's own value
