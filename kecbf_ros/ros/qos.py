"""The QoS of the stack's topics."""

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

# 1 kHz control topics: reliable (lockstep must not lose a command). Publishers keep ten
# samples for their reliable readers (the recorder); the control loop's own readers keep
# only the newest: a late reader computes from the newest state, not from a backlog of
# states that are already stale (in realtime, a backlog feeds on itself: every stale state
# answered costs the CPU the next one needed).
CONTROL_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                         history=HistoryPolicy.KEEP_LAST)
CONTROL_INPUT_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                               history=HistoryPolicy.KEEP_LAST)
# What is published once and kept for late subscribers (robot_description, as
# robot_state_publisher offers it): the newest sample, transient local.
LATCHED_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         history=HistoryPolicy.KEEP_LAST,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
