"""How the nodes spin. rclpy's EventsExecutor (C++ event queue) costs far less per callback
than the SingleThreadedExecutor, which rebuilds its wait set every time; at 1 kHz with
parameter services and timers that difference is most of a millisecond. Its ``spin()`` was
seen to deliver no callbacks in this rclpy, so a ``spin_once`` loop drives it."""

import os

import rclpy


def init(context=None, args=None, **options) -> None:
    """``rclpy.init`` as every kecbf process does it: the environment's defaults filled in
    first (DDS on loopback, the package's profile), and the discovery range rcl reads as
    ``environment.rcl_init_environment`` says (no shared memory with the loopback profile)."""
    from kecbf_ros.environment import rcl_init_environment, set_defaults

    set_defaults()
    with rcl_init_environment():
        rclpy.init(args=args, context=context, **options)


def make_executor(context=None):
    """EventsExecutor unless KECBF_EXECUTOR=single (the SingleThreadedExecutor)."""
    if os.environ.get("KECBF_EXECUTOR", "events") == "single":
        from rclpy.executors import SingleThreadedExecutor

        return SingleThreadedExecutor(context=context)
    from rclpy.experimental import EventsExecutor

    return EventsExecutor(context=context)


def spin(node, executor) -> None:
    """Spin ``node`` on ``executor`` until shutdown with a spin_once loop."""
    executor.add_node(node)
    while rclpy.ok(context=node.context):
        executor.spin_once(timeout_sec=0.1)


def shut_down(executor, nodes=(), context=None) -> None:
    """The end of a process's (or a probe's) ROS side, in the one safe order: the executor
    first, then the nodes, then the context. The EventsExecutor holds every entity of its
    nodes "in use" and lets go of them (``__exit__``) only in its own shutdown: run after
    ``destroy_node``, when its object is collected, that finalises publisher events whose
    publisher is already gone: the likely cause of a sim's SIGSEGV at exit on the CI."""
    if executor is not None:
        executor.shutdown()
    for node in nodes:
        node.destroy_node()
    rclpy.try_shutdown(context=context)


def print_help_if_asked(argv, executable: str, node_name: str, doc: str, config: str) -> bool:
    """``EXECUTABLE --help``: what the node does, where its parameters are; True if printed."""
    import sys

    argv = list(sys.argv[1:] if argv is None else argv)
    ros_args = argv.index("--ros-args") if "--ros-args" in argv else len(argv)
    if not ({"-h", "--help"} & set(argv[:ros_args])):
        return False
    print(f"usage: {executable} [--ros-args -p NAME:=VALUE --params-file FILE -r FROM:=TO ...]"
          f"\n\nnode '{node_name}'. {doc.strip()}\n\nParameters (defaults, units, rules): "
          f"config/{config} of kecbf_ros and its docs/nodes.md.")
    return True


def run_node(make_node, executable: str, args=None, run=None) -> int:
    """The body of a node's ``main``: init, build, spin (or ``run(node, executor)``, whose
    integer result is the exit code), and always shut down. A bad parameter or model path
    is one clear line and exit code 2."""
    import sys

    from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
    from rclpy.executors import ExternalShutdownException

    from kecbf_ros.errors import InvalidParameter

    init(args=args)
    node = executor = None
    try:
        node = make_node()
        executor = make_executor(node.context)
        if run is None:
            spin(node, executor)
        else:
            executor.add_node(node)
            code = run(node, executor)  # its exit code, if it says one
            if code:
                return code
    except (InvalidParameter, InvalidParameterTypeException, InvalidParameterValueException,
            FileNotFoundError) as err:
        print(f"{executable}: {err}", file=sys.stderr)
        return 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        shut_down(executor, [node] if node is not None else [])
    return 0
