"""A node's parameter table (kecbf_ros.param_table) on a ROS node: declared with
descriptors (so ROS tools show each rule and refuse read-only changes), the start-up
values validated, every live change checked against its row."""

from collections.abc import Sequence

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor

from kecbf_ros.param_table import Param


def ros_descriptor(p: Param) -> ParameterDescriptor:
    """The ParameterDescriptor of a row: description, read-only, the rule as text, and the
    range of a number (rclpy enforces it itself)."""
    d = ParameterDescriptor(description=p.description, read_only=not p.live,
                            additional_constraints=p.rule_text)
    if p.ros_type in ("double", "integer") and p.low is not None and p.high is not None:
        if p.ros_type == "double":
            d.floating_point_range = [FloatingPointRange(
                from_value=float(p.low), to_value=float(p.high), step=0.0)]
        else:
            d.integer_range = [IntegerRange(from_value=int(p.low), to_value=int(p.high),
                                            step=1)]
    return d


def declare(node, table: Sequence[Param], defaults: dict | None = None) -> dict:
    """Declare every parameter of ``table`` on ``node`` (``defaults`` overrides the table's
    default, e.g. a preset's), validate the values it starts with, return them by name."""
    from rclpy.parameter import Parameter

    values = {}
    for p in table:
        default = (defaults or {}).get(p.name, p.default)
        if isinstance(default, list | tuple) and not default:
            # an empty list has no type of its own in ROS: declare the type, then set the
            # empty value (unless the start-up overrides gave one)
            kind = Parameter.Type.STRING_ARRAY if p.element == "string" else \
                Parameter.Type.DOUBLE_ARRAY
            descriptor = ros_descriptor(p)
            writable = ParameterDescriptor(description=descriptor.description,
                                           additional_constraints=descriptor.additional_constraints)
            declared = node.declare_parameter(p.name, kind, writable)
            if declared.type_ == Parameter.Type.NOT_SET:
                node.set_parameters([Parameter(p.name, kind, [])])
            descriptor.type = kind.value
            node.set_descriptor(p.name, descriptor)  # read-only from here if it is
        else:
            node.declare_parameter(p.name, default, ros_descriptor(p))
        values[p.name] = node.get_parameter(p.name).value
        p.validate(values[p.name])
    return values


def validate_changes(table: Sequence[Param], parameters) -> dict:
    """The changed values by name, each checked against its row; InvalidParameter for the
    first that breaks its rule (read-only ones ROS refuses before this is called)."""
    rows = {p.name: p for p in table}
    changed = {}
    for parameter in parameters:
        row = rows.get(parameter.name)
        if row is not None:
            row.validate(parameter.value)
        changed[parameter.name] = parameter.value
    return changed
