"""The recorder: a ROS node that writes every topic of a run into an MCAP bag (msgs_py.bag).

Details: docs/internals.md, "Module notes", `sim_node/recorder.py`."""
from __future__ import annotations

import json
import os
import signal
import struct
import sys
import threading
import time

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.task import Future
from rosgraph_msgs.msg import Clock

from msgs_py.bag import BagError, BagWriter
from msgs_py.ros_cdr import CdrError, read_header
from msgs_py.ros_codec import (CLOCK_TOPIC, DIAGNOSTICS_QOS, DIAGNOSTICS_TOPIC, RECORDER_HEALTH_NAME,
                               RECORDER_UNMATCHED_KEY, encode_health, run_topics)
from sim_node.config import ConfigError, load_config
from tsc_ros.parameters import Param
from tsc_ros.ros_params import declare
from tsc_ros.ros_teardown import close_node

PARAMETERS = (
    Param("config", "corridor.yaml", "corridor YAML: which intersections' topics to record"),
    Param("output", "", "the MCAP bag to write"),
    Param("metrics", True, "record /network/metrics (the sim node publishes it when metrics_period_s > 0)"),
    Param("run_info", "", "JSON object stored in the bag's metadata record tsc_ros (config, scenario, ...)"),
    Param("drain_s", 0.5, "at the end: wall s without a message after which the bag is closed",
          lo=0.0, lo_open=True),
)
# deep enough that a recorder behind a lockstep run by seconds still gets every message
RECORD_DEPTH = 5000
RECORDER_NICE = 10
_STAMP = struct.Struct("<iI")
_POLL_S = 0.01
_SPIN_SLICE_S = 0.2
_HEALTH_PERIOD_S = 1.0


class RecorderError(RuntimeError):
    """A parameter the recorder cannot start with (the message names it)."""


def _stamp_ns(data: bytes, offset: int) -> int:
    sec, nanosec = _STAMP.unpack_from(data, offset)
    return sec * 1_000_000_000 + nanosec


class RecorderNode(Node):
    def __init__(self, **node_options):
        super().__init__("recorder", **node_options)
        self.params = declare(self, PARAMETERS)
        if not self.params["output"]:
            raise RecorderError("parameter output is empty: name the bag to write")
        ids = load_config(self.params["config"]).ids
        self.topics = {topic: (type_name, qos) for topic, type_name, qos in
                       run_topics(ids, metrics=self.params["metrics"], diagnostics=True, taken=True,
                                  namespace=self.get_namespace())}
        # the names on the wire (a namespaced run remaps /clock and /diagnostics): the bag's
        self._wire = {topic: self.resolve_topic_name(topic) for topic in self.topics}
        self.bag = BagWriter(self.params["output"])
        self.count = 0
        self.last_message_at = time.monotonic()
        self._clock_ns = 0
        self._first_subs = [t for t in self.topics if t.endswith("/green_plan")]
        self._subs = {}
        for topic in (*self._first_subs, DIAGNOSTICS_TOPIC):
            self._subscribe(topic)
        self._rest_timer = self.create_timer(_POLL_S, self._subscribe_rest)
        # what this node has matched, on /diagnostics: a publisher that sees this subscription
        # may not be seen by it yet (DDS matches each side on its own), and what it sends until
        # then is lost here; the sim node starts stepping once the recorder says it sees it
        self._health_pub = self.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, DIAGNOSTICS_QOS)
        self._reported: tuple[str, ...] | None = None
        self._reported_at = 0.0
        self._health_timer = self.create_timer(_POLL_S, self._publish_health)

    def _subscribe(self, topic: str) -> None:
        type_name, qos = self.topics[topic]
        reliability = (ReliabilityPolicy.BEST_EFFORT if qos.reliability == ReliabilityPolicy.BEST_EFFORT
                       else ReliabilityPolicy.RELIABLE)
        request = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=RECORD_DEPTH, reliability=reliability)
        msg_type = Clock if topic == CLOCK_TOPIC else DiagnosticArray
        self._subs[topic] = self.create_subscription(
            msg_type, topic, lambda raw, topic=topic: self._on_message(topic, raw), request, raw=True)

    def _subscribe_rest(self) -> None:
        """Once every controller's plan publisher has matched: the sim node's topics."""
        if any(self._subs[t].get_publisher_count() < 1 for t in self._first_subs):
            return
        self._rest_timer.cancel()
        for topic in self.topics:
            if topic not in self._subs:
                self._subscribe(topic)
        self.get_logger().info(f"recording {len(self.topics)} topics to {self.bag.path}")

    def unmatched(self) -> tuple[str, ...]:
        """The recorded topics this node has no matched publisher on yet."""
        return tuple(t for t in self.topics if t not in self._subs or self._subs[t].get_publisher_count() < 1)

    def _publish_health(self) -> None:
        """At once when what is matched changes, else once per second. A topic is registered in
        the bag once a publisher has matched it, so its QoS metadata is the publishers' even when
        nothing comes on it (a run that refuses no plan)."""
        for topic, sub in self._subs.items():
            if self._wire[topic] not in self.bag.topics and sub.get_publisher_count() > 0:
                self._register(topic)
        unmatched = self.unmatched()
        now = time.monotonic()
        if unmatched == self._reported and now - self._reported_at < _HEALTH_PERIOD_S:
            return
        self._reported, self._reported_at = unmatched, now
        text = (f"recording {len(self.topics)} topics" if not unmatched
                else f"no publisher matched on {len(unmatched)} of {len(self.topics)} topics")
        self._health_pub.publish(encode_health(self.get_clock().now().to_msg(), [(
            "OK", RECORDER_HEALTH_NAME, "", text, (
                (RECORDER_UNMATCHED_KEY, ",".join(unmatched)), ("messages", self.count),
                ("bag", str(self.bag.path))))]))

    def _register(self, topic: str) -> None:
        type_name, _ = self.topics[topic]
        offered = [info.qos_profile for info in self.get_publishers_info_by_topic(self._wire[topic])]
        self.bag.add_topic(self._wire[topic], type_name, offered)

    def _on_message(self, topic: str, data: bytes) -> None:
        """Logged at the wall time it arrived, published at the simulated time it is about (its
        header stamp; /diagnostics, whose stamps are the publishers' own clocks, at the latest
        /clock)."""
        received_ns = time.time_ns()
        self.last_message_at = time.monotonic()
        try:
            if topic == CLOCK_TOPIC:
                sim_ns = self._clock_ns = max(self._clock_ns, _stamp_ns(data, 4))
            elif topic == DIAGNOSTICS_TOPIC:
                sim_ns = self._clock_ns
            else:
                stamp = read_header(data).stamp
                sim_ns = stamp.sec * 1_000_000_000 + stamp.nanosec
        except (CdrError, struct.error):
            sim_ns = self._clock_ns      # recorded as it came: a bag keeps what was on the wire
        if self._wire[topic] not in self.bag.topics:
            self._register(topic)
        self.bag.write(self._wire[topic], data, sim_ns, received_ns)
        self.count += 1

    def close(self) -> None:
        for topic in self.topics:
            if self._wire[topic] not in self.bag.topics:
                self._register(topic)
        self.bag.close(json.loads(self.params["run_info"]) if self.params["run_info"] else None)
        self.get_logger().info(f"recorded {self.count} messages on {len(self.topics)} topics: {self.bag.path}")


def main(argv: list[str] | None = None) -> int:
    from rclpy.experimental import EventsExecutor
    from rclpy.signals import SignalHandlerOptions

    # below the controllers: on a shared CPU a controller's answer (which a lockstep run waits
    # for) goes first, and the recorder reads its deep queues while they idle. Set before any
    # thread starts, so DDS's threads inherit it.
    try:
        os.nice(RECORDER_NICE)
    except OSError:
        pass
    stop = threading.Event()
    rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: stop.set())
    node = executor = None
    never = Future()
    try:
        try:
            node = RecorderNode()
        except (RecorderError, ConfigError, BagError, ValueError) as error:
            rclpy.logging.get_logger("recorder").error(str(error))
            return 2
        executor = EventsExecutor()
        executor.add_node(node)
        while rclpy.ok() and not stop.is_set():
            executor.spin_until_future_complete(never, timeout_sec=_SPIN_SLICE_S)
        # the run is over: read what is still on its way, then close the bag
        drain_s = node.params["drain_s"]
        for _ in range(10):
            executor.spin_until_future_complete(never, timeout_sec=drain_s)
            if time.monotonic() - node.last_message_at >= drain_s:
                break
        node.close()
    except ExternalShutdownException:
        pass
    finally:
        close_node(executor, node)
    return 0


if __name__ == "__main__":
    sys.exit(main())
