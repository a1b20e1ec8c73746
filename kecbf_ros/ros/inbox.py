"""Subscriptions nobody spins, read in batches: how a process avoids a thread wake-up per
message (the recorder, the realtime sim's commands, the state-triggered filter's nominals)."""

def take_all(subscription, raw: bool = True) -> list[tuple[object, dict]]:
    """Every message queued on a subscription nobody spins: (message, or its CDR bytes when
    ``raw``; message info with ``source_timestamp`` and ``received_timestamp`` [ns, wall
    clock]). Taking in batches is how a process avoids a thread wake-up per message.
    rclpy has no public call for it: this is what its executors do
    (``Executor._take_subscription``); test_ros_io checks the call and its fields, so a
    change in rclpy fails there first."""
    taken = []
    with subscription.handle:
        while (item := subscription.handle.take_message(subscription.msg_type, raw)) \
                is not None:
            taken.append(item)
    return taken


def inbox_node(node, name: str):
    """A node for subscriptions that only ``take_all`` reads: no executor spins it."""
    from rclpy.node import Node

    return Node(f"{node.get_name()}_{name}", namespace=node.get_namespace(),
                context=node.context, start_parameter_services=False)
