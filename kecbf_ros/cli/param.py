"""``kecbf param get|set|list|dump NODE [NAME] [VALUE]``: a node's parameters without ros2cli,
as ``ros2 param`` does it; ``dump`` prints YAML that ``--params-file`` loads."""

import argparse

from kecbf_ros.errors import KecbfError


def add_parser(sub) -> None:
    p = sub.add_parser("param", help="get, set, list or dump a node's parameters "
                                     "(as ros2 param; no ros2cli needed)")
    verbs = p.add_subparsers(dest="verb", required=True, metavar="{get,set,list,dump}")
    for verb, text in (("get", "print one parameter's value"),
                       ("set", "set a parameter (the node may refuse: its reason is printed)"),
                       ("list", "the node's parameter names"),
                       ("dump", "every parameter as YAML that --params-file loads")):
        v = verbs.add_parser(verb, help=text)
        v.add_argument("node", help="node name, e.g. /kecbf_filter")
        if verb in ("get", "set"):
            v.add_argument("name")
        if verb == "set":
            v.add_argument("value", help="the value in YAML (a whole number for a double "
                                         "parameter is taken as a double)")
            v.add_argument("--and", dest="also", nargs=2, action="append", default=[],
                           metavar=("NAME", "VALUE"),
                           help="set this one too, in the same atomic change (repeatable)")
        v.add_argument("--timeout", type=float, default=5.0, help="[s] (default 5)")
        v.set_defaults(func=run)


def _typed_parameter(name: str, value, declared):
    """A Parameter of the declared type: ``gamma 20`` means 20.0 for a double (ros2 param
    set would refuse it), ``[]`` an empty list of the declared element type."""
    from rcl_interfaces.msg import ParameterType
    from rclpy.parameter import Parameter

    if declared == ParameterType.PARAMETER_DOUBLE and isinstance(value, int) \
            and not isinstance(value, bool):
        value = float(value)
    if declared == ParameterType.PARAMETER_DOUBLE_ARRAY and isinstance(value, list):
        value = [float(v) if isinstance(v, int) and not isinstance(v, bool) else v
                 for v in value]
    arrays = {ParameterType.PARAMETER_DOUBLE_ARRAY: Parameter.Type.DOUBLE_ARRAY,
              ParameterType.PARAMETER_STRING_ARRAY: Parameter.Type.STRING_ARRAY,
              ParameterType.PARAMETER_INTEGER_ARRAY: Parameter.Type.INTEGER_ARRAY,
              ParameterType.PARAMETER_BOOL_ARRAY: Parameter.Type.BOOL_ARRAY}
    if value == [] and declared in arrays:
        return Parameter(name, arrays[declared], [])
    return Parameter(name, value=value)


def _plain(value):
    """A parameter value as YAML-able Python data (arrays as lists)."""
    if isinstance(value, str | bool | int | float) or value is None:
        return value
    return [_plain(v) for v in value]


class _Session:
    """A parameter client of ``node`` on its own rclpy context, waiting ``timeout`` [s]."""

    def __init__(self, node: str, timeout: float):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        from rclpy.parameter_client import AsyncParameterClient

        from kecbf_ros.ros.spinning import init

        self.target, self.timeout = node, timeout
        self.context = rclpy.Context()
        init(context=self.context)
        self.node = Node("kecbf_param_client", context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.client = AsyncParameterClient(self.node, node)
        if not self.client.wait_for_services(timeout_sec=timeout):
            self.close()
            raise KecbfError(f"node {node!r} not found (is it running, same "
                             "ROS_DOMAIN_ID?)")

    def wait(self, future):
        self.executor.spin_until_future_complete(future, timeout_sec=self.timeout)
        if future.result() is None:
            raise KecbfError(f"{self.target} did not answer within {self.timeout:g} s")
        return future.result()

    def values(self, names: list[str]) -> dict:
        from rcl_interfaces.msg import Parameter as ParameterMsg
        from rclpy.parameter import Parameter

        answer = self.wait(self.client.get_parameters(names))
        return {n: _plain(Parameter.from_parameter_msg(ParameterMsg(name=n, value=v)).value)
                for n, v in zip(names, answer.values, strict=True)}

    def names(self) -> list[str]:
        return sorted(self.wait(self.client.list_parameters()).result.names)

    def close(self) -> None:
        from kecbf_ros.ros.spinning import shut_down

        shut_down(self.executor, [self.node], self.context)


def run(a: argparse.Namespace) -> int:
    import yaml

    session = _Session(a.node, a.timeout)
    try:
        if a.verb == "list":
            print("\n".join(session.names()))
        elif a.verb == "dump":
            values = session.values(session.names())
            print(yaml.safe_dump({_full_name(a.node): {"ros__parameters": values}},
                                 default_flow_style=None, sort_keys=True), end="")
        elif a.verb == "get":
            if a.name not in session.names():
                raise KecbfError(f"{a.node} has no parameter {a.name!r}")
            print(f"{a.node} {a.name} = {session.values([a.name])[a.name]!r}")
        else:
            _set(session, a)
        return 0
    finally:
        session.close()


def _set(session: _Session, a: argparse.Namespace) -> None:
    import yaml

    pairs = [(a.name, a.value), *[tuple(x) for x in a.also]]
    names = [name for name, _ in pairs]
    types = session.wait(session.client.get_parameter_types(names)).types
    params = [_typed_parameter(name, yaml.safe_load(text), kind)  # as ros2 param set
              for (name, text), kind in zip(pairs, types, strict=True)]
    client = session.client
    # several: one atomic change (contact_frames with their limits, say)
    answer = session.wait(client.set_parameters_atomically(params) if len(params) > 1 else
                          client.set_parameters(params))
    result = answer.results[0] if len(params) == 1 else answer.result
    shown = ", ".join(f"{p.name} = {p.value!r}" for p in params)
    if not result.successful:
        raise KecbfError(f"{a.node} refused {shown}: {result.reason}")
    print(f"{a.node} {shown}: set")


def _full_name(node: str) -> str:
    """The node's name as a params file names it: with its leading slash."""
    return node if node.startswith("/") else "/" + node
