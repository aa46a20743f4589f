"""How every ROS process of this project ends: executor first, then the node, then the context.

An executor holds every entity of the nodes it was given (rclpy's EventsExecutor keeps each
subscription, timer and service handle "in use" until it is shut down). `node.destroy_node()`
on a node whose executor still runs only marks the handles for destruction, and
`rclpy.try_shutdown()` then leaves the DDS participant alive as well: the real teardown happens
later, whenever the executor object is garbage collected (at the return of `main`, or during
interpreter finalization), inside the executor's C++ destructor, after a process's own hang
report has been disarmed. That is where controllers stopping at shutdown got stuck on a loaded
machine, with nothing to say where. `close_node` does the three steps in order, so each one
really happens when it is called.

Imports rclpy only: the controller node uses it where SUMO is not installed.
"""
from __future__ import annotations

import rclpy


def close_node(executor, node, context=None) -> None:
    """Shut `executor` down (it lets go of the node's entities), destroy `node` (a node or a
    list of them), shut the context down; each of them may be None (not created yet)."""
    if executor is not None:
        executor.shutdown()
    for one in node if isinstance(node, list) else [node]:
        if one is not None:
            one.destroy_node()
    rclpy.try_shutdown(context=context)
