"""A node's parameters as one table: name, default (its type is the ROS type), meaning
with its unit, the rule, and whether it is live or read only at start. No rclpy here: the
ROS side (``kecbf_ros.ros.parameters``) declares a table on a node; the core reads its
defaults; ``docs/nodes.md`` is rendered from it; a test checks ``config/*.yaml`` against it.
"""

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from kecbf_ros.errors import InvalidParameter


@dataclass(frozen=True)
class Param:
    """One parameter. ``low``/``high``: inclusive bounds of a number, or of each element of
    a number list; ``above_low``: ``low`` itself is refused; ``choices``: the allowed
    strings; ``size``: the length of a list; ``check``: a further rule, its text in
    ``rule``."""

    name: str
    default: object
    description: str
    live: bool = False
    low: float | None = None
    high: float | None = None
    above_low: bool = False
    choices: tuple[str, ...] | None = None
    size: int | None = None
    check: Callable[[object], bool] | None = None
    rule: str = ""
    default_note: str = ""  # shown after the default in the docs (e.g. "the plant's")
    element: str = ""  # 'string' or 'double': the type of a list whose default is empty

    @property
    def ros_type(self) -> str:
        d = self.default
        if isinstance(d, bool):
            return "bool"
        if isinstance(d, int):
            return "integer"
        if isinstance(d, float):
            return "double"
        if isinstance(d, str):
            return "string"
        if len(d):
            kind = "string" if isinstance(d[0], str) else "double"
        else:
            kind = self.element or "double"
        return f"{kind}[{self.size}]" if self.size else f"{kind}[]"

    @property
    def rule_text(self) -> str:
        """What a value must be, with its unit, for error messages."""
        rule = self.bare_rule
        return f"{rule} {self.unit}" if rule and self.unit else rule or "any value of its type"

    @property
    def bare_rule(self) -> str:
        """The rule without the unit ('' = any value of its type)."""
        parts = []
        if self.choices:
            parts.append(f"one of {list(self.choices)}")
        low, high = self.low, self.high
        if low is not None and high is not None:
            parts.append(f"in {'(' if self.above_low else '['}{_num(low)}, {_num(high)}]")
        elif low is not None:
            parts.append(f"{'>' if self.above_low else '>='} {_num(low)}")
        elif high is not None:
            parts.append(f"<= {_num(high)}")
        if parts and self.ros_type.startswith("double[") and not self.choices:
            parts[-1] += " each"
        if self.size:
            parts.append(f"{self.size} values")
        if self.rule:
            parts.append(self.rule)
        return ", ".join(parts)

    @property
    def unit(self) -> str:
        """The unit, from the description's trailing ``[...]`` ('' if none)."""
        text = self.description.rstrip()
        return text[text.rindex("["):] if text.endswith("]") and "[" in text else ""

    def validate(self, value) -> None:
        """InvalidParameter naming the parameter, the value and the rule, if it breaks it."""
        if not self._ok(value):
            raise InvalidParameter(self.name, plain(value), self.rule_text)

    def _ok(self, value) -> bool:
        if self.choices is not None and value not in self.choices:
            return False
        is_list = self.ros_type.endswith("]")
        if self.size is not None and (not is_list or len(value) != self.size):
            return False
        if self.low is not None or self.high is not None:
            numbers = list(value) if is_list else [value]
            for x in numbers:
                if not isinstance(x, int | float) or isinstance(x, bool) or \
                        not math.isfinite(x):
                    return False
                if self.low is not None and (x < self.low or (self.above_low and x == self.low)):
                    return False
                if self.high is not None and x > self.high:
                    return False
        return self.check is None or bool(self.check(value))


def defaults(table: Sequence[Param]) -> dict:
    """Each parameter's default by name (lists as lists)."""
    return {p.name: plain(p.default) for p in table}


def row(table: Sequence[Param], name: str) -> Param:
    """The row of ``name`` (KeyError naming the known ones)."""
    for p in table:
        if p.name == name:
            return p
    raise KeyError(f"no parameter {name!r}; the table has {[p.name for p in table]}")


def markdown_table(table: Sequence[Param],
                   column: tuple[str, Callable[[Param], str]] | None = None) -> str:
    """The docs' table of these parameters; ``column``: (title, text of a row) of one more."""
    head, rule = "| name | type | default | meaning [unit]; rule | live |", "|---|---|---|---|---|"
    if column:
        head, rule = f"{head} {column[0]} |", rule + "---|"
    rows = [head, rule]
    for p in table:
        default = format_value(p.default) + (f" ({p.default_note})" if p.default_note else "")
        meaning = f"{p.description}; {p.bare_rule}" if p.bare_rule else p.description
        line = f"| `{p.name}` | {p.ros_type} | {default} | {meaning} | " \
               f"{'yes' if p.live else 'read-only'} |"
        rows.append(f"{line} {column[1](p)} |" if column else line)
    return "\n".join(rows)


def format_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f"`{value}`" if value else '""'
    if isinstance(value, int | float):
        return _num(value)
    return "[" + ", ".join(format_value(v) for v in value) + "]"


def _num(x) -> str:
    return f"{x:g}" if isinstance(x, float) else str(x)


def plain(value):
    """A parameter value as Python data (rclpy gives array('d') for double arrays)."""
    if value is None or isinstance(value, str | bool | int | float):
        return value
    return list(value)
