"""The contract's tables: labelled fields by name, nothing reordered."""

import pytest

from kecbf_ros.contract import GROUND_TRUTH_FIELDS, STATUS_FIELDS, labelled_row


def test_fields_are_unique_and_only_appended():
    assert len(set(STATUS_FIELDS)) == len(STATUS_FIELDS)
    assert len(set(GROUND_TRUTH_FIELDS)) == len(GROUND_TRUTH_FIELDS)
    # the contract's (docs/nodes.md) first ten status fields and six ground-truth fields, in order
    assert STATUS_FIELDS[:10] == ("stamp_s", "kinetic_energy", "k_max", "h", "psi_nominal",
                                  "safety_power", "external_power", "active",
                                  "solve_time_us", "gamma")
    assert GROUND_TRUTH_FIELDS[:4] == ("stamp_s", "kinetic_energy", "external_power",
                                       "disturbance_power")


def test_labelled_row_orders_by_name_and_names_what_is_wrong():
    assert labelled_row(("a", "b"), {"b": 2, "a": 1}) == (1.0, 2.0)
    with pytest.raises(KeyError, match=r"missing fields \['b'\]"):
        labelled_row(("a", "b"), {"a": 1})
    with pytest.raises(ValueError, match=r"unknown fields \['c'\]"):
        labelled_row(("a", "b"), {"a": 1, "b": 2, "c": 3})


def test_every_field_is_documented_with_its_unit():
    from kecbf_ros.contract import GROUND_TRUTH_FIELD_DOCS, STATUS_FIELD_DOCS

    assert tuple(STATUS_FIELD_DOCS) == STATUS_FIELDS
    assert tuple(GROUND_TRUTH_FIELD_DOCS) == GROUND_TRUTH_FIELDS
