"""The generated parts of ``docs/nodes.md``: each node's parameter table and the fields of
``kecbf/status`` and ``sim/ground_truth``, rendered from the code's own tables.

In the file, a generated part sits between ``<!-- generated: NAME -->`` and
``<!-- end: NAME -->``; ``tools/update_docs.py`` rewrites them, and a test fails when one
differs from the code.
"""

import re
from pathlib import Path

from kecbf_ros.contract import (
    GROUND_TRUTH_FIELD_DOCS,
    GROUND_TRUTH_FIELDS,
    STATUS_FIELD_DOCS,
    STATUS_FIELDS,
)
from kecbf_ros.param_table import markdown_table

NODES_DOC = Path(__file__).resolve().parents[1] / "docs" / "nodes.md"


def _fields(fields, docs) -> str:
    rows = ["| # | field | unit | meaning |", "|---|---|---|---|"]
    for i, name in enumerate(fields):
        unit, meaning = docs[name]
        rows.append(f"| {i} | `{name}` | {unit or '-'} | {meaning} |")
    return "\n".join(rows)


def generated() -> dict[str, str]:
    """Each generated part by name."""
    from kecbf_ros.core.impedance import CONTROLLER_PARAMETERS
    from kecbf_ros.core.params import FILTER_PARAMETERS
    from kecbf_ros.ros.live_tuning import bounded_rule
    from sim_bridge.parameters import PARAMETERS as SIM_PARAMETERS

    return {
        "kecbf_filter": markdown_table(FILTER_PARAMETERS, (
            "`bounded` allows", lambda p: bounded_rule(p.name, p.live))),
        "franka_sim": markdown_table(SIM_PARAMETERS),
        "impedance_controller": markdown_table(CONTROLLER_PARAMETERS),
        "status_fields": _fields(STATUS_FIELDS, STATUS_FIELD_DOCS),
        "ground_truth_fields": _fields(GROUND_TRUTH_FIELDS, GROUND_TRUTH_FIELD_DOCS),
        "status_codes": _status_codes(),
    }


def _status_codes() -> str:
    from kecbf_ros.core.result import STATUS_MEANINGS, FilterStatus

    rows = ["| code | status | the command |", "|---|---|---|"]
    rows += [f"| {s.code} | `{s.value}` | {STATUS_MEANINGS[s]} |" for s in FilterStatus]
    return "\n".join(rows)


_PART = re.compile(r"(<!-- generated: (?P<name>\w+) -->\n)(?P<body>.*?)(\n<!-- end: (?P=name) -->)",
                   re.S)


def updated(text: str) -> str:
    """``text`` with every generated part rendered anew (KeyError for an unknown name)."""
    parts = generated()
    return _PART.sub(lambda m: m.group(1) + parts[m["name"]] + m.group(4), text)


def part_names(text: str) -> list[str]:
    """The names of the generated parts in ``text``."""
    return [m["name"] for m in _PART.finditer(text)]
