"""What a live change may do (kecbf_ros/ros/live_tuning.py, no ROS): the start-up envelope
of live_tuning 'bounded', nothing in 'locked', any valid value in 'open'."""

import re

import pytest

from kecbf_ros.core.params import FILTER_PARAMETERS
from kecbf_ros.errors import InvalidParameter
from kecbf_ros.param_table import defaults
from kecbf_ros.ros.live_tuning import BOUNDED, LiveTuning, bounded_rule

START = defaults(FILTER_PARAMETERS)


def tuning(**start):
    return LiveTuning({**START, **start})


def check(t: LiveTuning, **changes):
    """Raise as the node would for ``changes`` on top of the start."""
    t.check(changes, {**t.start, **changes})


def refused(t, **changes) -> str:
    with pytest.raises(InvalidParameter) as err:
        check(t, **changes)
    return str(err.value)


def test_bounded_k_max_up_to_its_ceiling_the_start_value_by_default():
    t = tuning(k_max=1.0)
    check(t, k_max=0.3)  # lowering
    check(t, k_max=1.0)  # and back up to the start's
    assert refused(t, k_max=1000.0) == ("parameter 'k_max' = 1000.0 rejected: must be <= 1 "
                                        "[J], the k_max_ceiling (live_tuning 'bounded')")
    ceiling = tuning(k_max=1.0, k_max_ceiling=2.0)
    check(ceiling, k_max=2.0)
    assert "<= 2 [J]" in refused(ceiling, k_max=2.5)


def test_bounded_gamma_within_its_range_and_disabling_only_when_allowed():
    t = tuning()
    check(t, gamma=0.5)
    check(t, gamma=200.0)
    assert "must be in [0.5, 200] [1/s], the gamma_range" in refused(t, gamma=10000.0)
    assert "gamma_range" in refused(t, gamma=0.1)
    assert "allow_disable is false" in refused(t, enabled=False)
    check(t, enabled=True)
    check(tuning(allow_disable=True), enabled=False)


def test_bounded_refuses_what_could_weaken_the_guarantee():
    t = tuning()
    for changes in (dict(hold_condition=False), dict(rate_limit_condition=False),
                    dict(command_delay=0.002), dict(torque_limits=[100.0] * 7),
                    dict(velocity_rate_limit=[0.0] * 7), dict(state_timeout=5.0),
                    dict(nominal_timeout=0.001), dict(interaction_aware=True),
                    dict(contact_torque_uncertainty=[0.0] * 7), dict(control_period=0.002)):
        assert "live_tuning 'bounded'" in refused(t, **changes), changes
    off = tuning(hold_condition=False)
    check(off, hold_condition=True)  # switching a compensation on strengthens
    check(t, solver="osqp")
    check(t, contact_torque_uncertainty=[2.0] * 7)


def test_bounded_contact_limits_only_lowered_points_only_added():
    start = dict(contact_frames=["panda_hand_tcp"], contact_energy_limits=[0.5],
                 contact_body_regions=[])
    t = tuning(**start)
    check(t, contact_energy_limits=[0.2])  # lowered
    assert "each limit no higher" in refused(t, contact_energy_limits=[0.9])
    added = dict(contact_frames=["panda_hand_tcp", "panda_link4"],
                 contact_energy_limits=[0.5, 1.0])
    check(t, **added)
    assert "kept" in refused(t, contact_frames=[], contact_energy_limits=[])
    regions = tuning(contact_frames=["panda_hand_tcp"], contact_energy_limits=[],
                     contact_body_regions=["hand"])
    assert "kept" in refused(regions, contact_body_regions=["back_shoulders"])  # 2.5 > 0.49 J
    assert "lowers the energy" in refused(regions, contact_reduced_mass=True)


def test_locked_refuses_every_change_and_open_takes_any():
    locked = tuning(live_tuning="locked")
    for changes in (dict(k_max=0.5), dict(gamma=11.0), dict(solver="osqp")):
        assert "live_tuning is 'locked'" in refused(locked, **changes)
    opened = tuning(live_tuning="open")
    check(opened, k_max=1000.0, gamma=10000.0, enabled=False, hold_condition=False)


@pytest.mark.parametrize("start, text", [
    (dict(k_max=1.0, k_max_ceiling=0.5), "parameter 'k_max_ceiling' = 0.5 rejected: must be 0 "
                                         "or >= the start k_max (1 [J])"),
    (dict(gamma=300.0), "a range holding the start gamma (300 [1/s])"),
    (dict(gamma_range=[5.0, 1.0]), "0 < low <= high"),
])
def test_a_start_outside_its_own_envelope_is_refused(start, text):
    with pytest.raises(InvalidParameter, match=re.escape(text)):
        tuning(**start)


def test_every_live_parameter_has_its_bounded_rule_in_the_docs():
    live = [p.name for p in FILTER_PARAMETERS if p.live]
    assert set(BOUNDED) <= set(live)
    assert all(bounded_rule(name, True) for name in live)
    assert bounded_rule("urdf_path", False) == "-"
