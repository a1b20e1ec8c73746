"""How the nodes spin. rclpy's EventsExecutor (C++ event queue) costs far less per callback
than the SingleThreadedExecutor, which rebuilds its wait set every time; at 1 kHz with
parameter services and timers that difference is most of a millisecond. Its ``spin()`` was
seen to deliver no callbacks in this rclpy, so a ``spin_once`` loop drives it."""

import os

import rclpy


def make_executor(context=None):
    """EventsExecutor unless KECBF_EXECUTOR=single (the SingleThreadedExecutor)."""
    if os.environ.get("KECBF_EXECUTOR", "events") == "single":
        from rclpy.executors import SingleThreadedExecutor

        return SingleThreadedExecutor(context=context)
    from rclpy.experimental import EventsExecutor

    return EventsExecutor(context=context)


def spin(node, executor=None) -> None:
    """Spin ``node`` until shutdown with a spin_once loop."""
    executor = executor or make_executor(node.context)
    executor.add_node(node)
    try:
        while rclpy.ok(context=node.context):
            executor.spin_once(timeout_sec=0.1)
    finally:
        executor.remove_node(node)
