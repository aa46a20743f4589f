"""Watch one topic of a running tsc-ros system, printed the way ``ros2 topic echo`` prints it.

Details: docs/internals.md, "Module notes", `tsc_ros/echo.py`."""
from __future__ import annotations

import argparse
import importlib
import os
import sys
import time
from typing import Any

import yaml

from msgs_py.ros_codec import METRICS_TOPIC

from .ros_environment import RosEnvironmentError, apply_ros_environment, caller_domain_id

CLOCK_TOPIC = "/clock"
_GRAPH_POLL_S = 0.1
_SPIN_SLICE_S = 0.1


# ---------------------------------------------------------------------------------------------
# Message -> YAML, as ros2 topic echo (rosidl_runtime_py.message_to_yaml) renders it
# ---------------------------------------------------------------------------------------------

def message_to_plain(value: Any) -> Any:
    """A ROS message (or field value) as plain dicts, lists, str and numbers, in field order."""
    if isinstance(value, bytes):
        # byte and octet fields: one character per byte, as rosidl_runtime_py does
        return "".join(chr(byte) for byte in value)
    if isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, (list, tuple)):
        return [message_to_plain(item) for item in value]
    if hasattr(value, "get_fields_and_field_types"):
        return {name: message_to_plain(getattr(value, name))
                for name in value.get_fields_and_field_types()}
    if hasattr(value, "tolist"):  # numpy arrays and scalars, array.array
        return message_to_plain(value.tolist())
    raise TypeError(f"cannot render {type(value).__name__} as YAML")


def message_to_yaml(msg: Any) -> str:
    """`msg` as the block-style YAML that ``ros2 topic echo`` prints."""
    return yaml.safe_dump(message_to_plain(msg), allow_unicode=True, width=sys.maxsize,
                          default_flow_style=False, sort_keys=False)


# ---------------------------------------------------------------------------------------------
# Topic type
# ---------------------------------------------------------------------------------------------

def import_message_type(type_name: str) -> type:
    """``pkg/msg/Type`` as the Python message class."""
    package, _, rest = type_name.partition("/")
    interface, _, name = rest.partition("/")
    if not (package and interface == "msg" and name):
        raise ValueError(f"message type {type_name!r} is not of the form pkg/msg/Type")
    try:
        module = importlib.import_module(f"{package}.msg")
        return getattr(module, name)
    except (ImportError, AttributeError):
        raise ValueError(f"message type {type_name!r} is not installed") from None


def known_message_type(topic: str) -> type | None:
    """The type of a topic this project names, or None."""
    # a namespaced run's (bringup --namespace): /<namespace>/clock, /<namespace>/network/metrics
    if topic == CLOCK_TOPIC or topic.endswith("/clock"):
        from rosgraph_msgs.msg import Clock
        return Clock
    if topic.endswith((METRICS_TOPIC, "/detectors", "/green_plan", "/plan_taken")):
        from diagnostic_msgs.msg import DiagnosticArray
        return DiagnosticArray
    return None


def _type_from_graph(node, topic: str, deadline: float | None) -> type | None:
    announced = False
    while deadline is None or time.monotonic() < deadline:
        types = dict(node.get_topic_names_and_types()).get(topic)
        if types:
            if len(types) > 1:
                raise ValueError(f"{topic} carries several types {types}: pass --type")
            return import_message_type(types[0])
        if not announced:
            print(f"waiting for a publisher of {topic} to learn its type", file=sys.stderr)
            announced = True
        time.sleep(_GRAPH_POLL_S)
    return None


# ---------------------------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------------------------

def _positive_seconds(text: str) -> float:
    seconds = float(text)
    if not seconds > 0.0:
        raise argparse.ArgumentTypeError(f"{text!r} is not a positive number of seconds")
    return seconds


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m tsc_ros.echo",
        description="Print the messages of one topic of a running tsc-ros system as YAML.")
    parser.add_argument("topic", help="absolute topic name, e.g. /int3/green_plan")
    parser.add_argument("--once", action="store_true", help="exit after the first message")
    parser.add_argument("--timeout", type=_positive_seconds, metavar="S",
                        help="give up after S seconds (exit 1 if nothing arrived)")
    parser.add_argument("--domain", type=int, metavar="N",
                        help="ROS domain id (default: TSC_ROS_DOMAIN_ID, else ROS_DOMAIN_ID)")
    parser.add_argument("--type", dest="type_name", metavar="pkg/msg/Type",
                        help="message type, when the topic name does not imply it")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    if not args.topic.startswith("/"):
        parser.error(f"topic {args.topic!r} must be absolute (start with /)")
    try:
        domain_id = args.domain if args.domain is not None else caller_domain_id()
        if domain_id is None:
            parser.error("no domain to watch: pass --domain or set TSC_ROS_DOMAIN_ID (bringup "
                         "prints the domain it runs on)")
        apply_ros_environment(domain_id)
        message_type = (import_message_type(args.type_name) if args.type_name
                        else known_message_type(args.topic))
    except (RosEnvironmentError, ValueError) as error:
        parser.error(str(error))

    # Imported after the environment is in place; rclpy reads it at init.
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

    deadline = None if args.timeout is None else time.monotonic() + args.timeout
    received = 0
    rclpy.init()
    node = None
    try:
        node = rclpy.create_node(f"tsc_ros_echo_{os.getpid()}")
        if message_type is None:
            message_type = _type_from_graph(node, args.topic, deadline)
            if message_type is None:
                print(f"no publisher of {args.topic} appeared within {args.timeout:g} s; "
                      "pass --type to subscribe anyway", file=sys.stderr)
                return 1

        def print_message(msg) -> None:
            nonlocal received
            if args.once and received:
                return
            received += 1
            sys.stdout.write(message_to_yaml(msg) + "---\n")
            sys.stdout.flush()

        qos = QoSProfile(depth=10, history=HistoryPolicy.KEEP_LAST,
                         reliability=ReliabilityPolicy.BEST_EFFORT)
        node.create_subscription(message_type, args.topic, print_message, qos)
        while not (args.once and received):
            if deadline is None:
                rclpy.spin_once(node, timeout_sec=_SPIN_SLICE_S)
                continue
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                break
            rclpy.spin_once(node, timeout_sec=min(_SPIN_SLICE_S, remaining))
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    if received == 0 and (args.once or args.timeout is not None):
        if args.timeout is not None:
            print(f"nothing received on {args.topic} within {args.timeout:g} s", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
