"""``kecbf view`` (the running stack in Foxglove) and ``kecbf render`` (a run's video)."""

import sys
import time

from kecbf_ros.errors import KecbfError


def add_parsers(sub) -> None:
    p = sub.add_parser("view", help="the running stack in Foxglove (a WebSocket server)")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to serve on (default loopback; 0.0.0.0 for other machines)")
    p.add_argument("--port", type=int, default=8765)
    p.add_argument("--rate", type=float, default=100.0,
                   help="messages a second relayed per topic, the newest of each period "
                        "(0 = every message)")
    p.add_argument("--duration", type=float, default=0.0,
                   help="[s] stop after this long (0 = until Ctrl-C)")
    p.set_defaults(func=cmd_view)

    p = sub.add_parser("render", help="a video of a recorded run (MuJoCo, offscreen)")
    p.add_argument("bag")
    p.add_argument("-o", "--output", required=True, help="FILE.mp4 or FILE.gif")
    p.add_argument("--fps", type=float, default=30.0)
    p.add_argument("--size", default="640x480", metavar="WxH", help="of the arm's view")
    p.add_argument("--speed", type=float, default=1.0,
                   help="bag seconds per video second (default 1: the bag's speed)")
    p.set_defaults(func=cmd_render)


def cmd_view(a) -> int:
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.node import Node

    from kecbf_ros.ros.spinning import init, make_executor, shut_down
    from kecbf_ros.viz.view import RELAYED, LiveView

    if not 0 < a.port < 65536:
        raise KecbfError(f"--port {a.port}: 1 to 65535")
    init()
    node = Node("kecbf_view")
    executor = make_executor(node.context)
    try:
        view = LiveView(node, a.host, a.port, a.rate)
    except KecbfError:
        shut_down(executor, [node])
        raise
    executor.add_node(node)
    print(f"kecbf view: Foxglove WebSocket on {view.url} (in Foxglove: Open connection -> "
          f"Foxglove WebSocket -> {view.url}; layout: config/foxglove_layout.json); relaying "
          f"{', '.join(RELAYED)}, /tf, /tf_static, /robot_description; Ctrl-C to stop",
          flush=True)
    end = time.monotonic() + a.duration if a.duration > 0 else float("inf")
    said_missing = False
    try:
        while rclpy.ok() and time.monotonic() < end:
            executor.spin_once(timeout_sec=0.1)
            if not said_missing and time.monotonic() - view._started > 5.0:
                said_missing = True
                if view.missing():
                    print(f"kecbf view: nothing yet on {view.missing()} (is the stack running "
                          "on this ROS_DOMAIN_ID?)", file=sys.stderr, flush=True)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        counts = {t: n for t, n in view.counts.items() if n}
        view.close()
        shut_down(executor, [node])
        print(f"kecbf view: stopped; relayed {counts}", flush=True)
    return 0


def cmd_render(a) -> int:
    from kecbf_ros.viz.render import render

    try:
        width, height = (int(x) for x in a.size.lower().split("x"))
    except ValueError:
        raise KecbfError(f"--size {a.size!r}: WIDTHxHEIGHT in pixels, e.g. 640x480") from None
    summary = render(a.bag, a.output, fps=a.fps, size=(width, height), speed=a.speed)
    for note in summary["notes"]:
        print(f"kecbf render: {note}", file=sys.stderr)
    print(f"kecbf render: wrote {summary['output']} ({summary['frames']} frames, "
          f"{summary['duration_s']:.2f} s at {a.fps:g} fps)")
    return 0
