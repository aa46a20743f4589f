"""Runs as MCAP bags, laid out as rosbag2's MCAP storage plugin (Jazzy's default) writes them.

Details: docs/internals.md, "Module notes", `msgs_py/bag.py`."""
from __future__ import annotations

import functools
import json
import os
import re
import sys
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import yaml
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer
from rclpy.duration import Duration
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, LivelinessPolicy, QoSProfile,
                       ReliabilityPolicy)
from rclpy.serialization import serialize_message
from rosgraph_msgs.msg import Clock

from msgs_py import ros_codec

PROFILE = "ros2"
SCHEMA_ENCODING = "ros2msg"
MESSAGE_ENCODING = "cdr"
ROS_DISTRO = "jazzy"
LIBRARY = "tsc-ros msgs_py.bag"
RUN_METADATA = "tsc_ros"
_SEPARATOR = "=" * 80 + "\n"
_MAGIC = b"\x89MCAP0\r\n"
# rmw's RMW_DURATION_INFINITE, as DDS discovery reports an unset deadline, lifespan or lease
INFINITE_NS = 9223372036854775807


class BagError(ValueError):
    """A bag that cannot be read or written as asked (the message names file and value)."""


# ---------------------------------------------------------------------------------------------
# Message definitions (schema text) and type hashes, from the installed interface packages
# ---------------------------------------------------------------------------------------------

_PRIMITIVES = frozenset(("bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16",
                         "uint16", "int32", "uint32", "int64", "uint64", "string"))
# a field's type at the start of a line ("pkg/Type[] name", "Type name", "uint8 X=1")
_FIELD_TYPE = re.compile(r"(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+")
_TYPE_NAME = re.compile(r"([a-zA-Z][a-zA-Z0-9_]*)/(?:msg/)?([a-zA-Z][a-zA-Z0-9_]*)\Z")


def _share_dirs() -> list[Path]:
    prefixes = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    return [Path(p) / "share" for p in (*prefixes, sys.prefix)]


def _interface_file(type_name: str, suffix: str) -> Path:
    match = _TYPE_NAME.match(type_name)
    if match is None:
        raise BagError(f"message type {type_name!r} is not pkg/msg/Type")
    package, name = match.groups()
    for share in _share_dirs():
        path = share / package / "msg" / f"{name}{suffix}"
        if path.is_file():
            return path
    raise BagError(f"no {name}{suffix} of package {package} under {', '.join(map(str, _share_dirs()))}")


@functools.lru_cache(maxsize=None)
def message_definition(type_name: str) -> str:
    """The ``ros2msg`` schema text of `type_name` (``pkg/msg/Type``), as rosbag2 writes it."""
    seen: set[str] = set()

    def text_of(name: str) -> str:
        text = _interface_file(name, ".msg").read_text()
        package = _TYPE_NAME.match(name).group(1)
        deps = set()
        for match in _FIELD_TYPE.finditer(text):
            field_type = match.group(1)
            if field_type not in _PRIMITIVES:
                deps.add(field_type if "/" in field_type else f"{package}/{field_type}")
        for dep in sorted(deps):
            if dep not in seen:
                seen.add(dep)
                text += f"\n{_SEPARATOR}MSG: {dep}\n" + text_of(dep)
        return text

    return text_of(type_name)


@functools.lru_cache(maxsize=None)
def type_hash(type_name: str) -> str:
    """The ``RIHS01_...`` type description hash of `type_name`, from its installed .json."""
    data = json.loads(_interface_file(type_name, ".json").read_text())
    for entry in data["type_hashes"]:
        if entry["type_name"] == type_name:
            return entry["hash_string"]
    raise BagError(f"{type_name}: no type hash in its type description")


# ---------------------------------------------------------------------------------------------
# QoS as rosbag2 stores it
# ---------------------------------------------------------------------------------------------

def _duration(ns: int) -> dict[str, int]:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def qos_entry(profile: QoSProfile) -> dict:
    """One publisher's QoS as an entry of ``offered_qos_profiles`` (rosbag2's layout: policies as
    rmw's words, durations as sec/nsec)."""
    return {"history": profile.history.name.lower(), "depth": int(profile.depth),
            "reliability": profile.reliability.name.lower(), "durability": profile.durability.name.lower(),
            "deadline": _duration(profile.deadline.nanoseconds), "lifespan": _duration(profile.lifespan.nanoseconds),
            "liveliness": profile.liveliness.name.lower(),
            "liveliness_lease_duration": _duration(profile.liveliness_lease_duration.nanoseconds),
            "avoid_ros_namespace_conventions": bool(profile.avoid_ros_namespace_conventions)}


def as_discovered(profile: QoSProfile) -> QoSProfile:
    """`profile` as a subscriber learns it from DDS discovery (what rosbag2 records): history
    unknown and depth 0 (DDS does not announce them), unset durations infinite, system-default
    policies as Fast DDS resolves them (reliable, volatile, automatic liveliness)."""
    def ns(d: Duration) -> Duration:
        return Duration(nanoseconds=d.nanoseconds or INFINITE_NS)
    def policy(value, default):
        return default if value.name == "SYSTEM_DEFAULT" else value
    return QoSProfile(history=HistoryPolicy.UNKNOWN, depth=0,
                      reliability=policy(profile.reliability, ReliabilityPolicy.RELIABLE),
                      durability=policy(profile.durability, DurabilityPolicy.VOLATILE),
                      deadline=ns(profile.deadline), lifespan=ns(profile.lifespan),
                      liveliness=policy(profile.liveliness, LivelinessPolicy.AUTOMATIC),
                      liveliness_lease_duration=ns(profile.liveliness_lease_duration),
                      avoid_ros_namespace_conventions=profile.avoid_ros_namespace_conventions)


def qos_yaml(profiles: Sequence[QoSProfile]) -> str:
    """The ``offered_qos_profiles`` text of a topic whose publishers offer `profiles`."""
    return yaml.safe_dump([qos_entry(p) for p in profiles], sort_keys=False, default_flow_style=False)


_POLICIES = {"reliability": ReliabilityPolicy, "durability": DurabilityPolicy, "liveliness": LivelinessPolicy}


def replay_qos(text: str, depth: int = 10) -> QoSProfile:
    """A publisher QoS for replaying a topic recorded with ``offered_qos_profiles`` `text`: the
    first recorded offer with keep-last `depth` history (as ``ros2 bag play`` does); infinite
    durations are left unset."""
    entries = yaml.safe_load(text) if text else None
    if not entries:
        return QoSProfile(depth=depth)
    entry = entries[0]
    kwargs = {name: policy[entry[name].upper()] for name, policy in _POLICIES.items()}
    for name in ("deadline", "lifespan", "liveliness_lease_duration"):
        ns = entry[name]["sec"] * 1_000_000_000 + entry[name]["nsec"]
        if ns < INFINITE_NS:
            kwargs[name] = Duration(nanoseconds=ns)
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, **kwargs)


# ---------------------------------------------------------------------------------------------
# Writing
# ---------------------------------------------------------------------------------------------

class BagWriter:
    """An MCAP bag being written: `add_topic` each topic, then `write` its serialized messages."""

    def __init__(self, path: str | Path, chunk_size: int = 1024 * 1024):
        self.path = Path(path)
        try:
            self._file = open(self.path, "wb")
        except OSError as error:
            raise BagError(f"cannot write the bag {self.path}: {error.strerror}") from None
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile=PROFILE, library=LIBRARY)
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._closed = False

    def add_topic(self, topic: str, type_name: str, offered: Sequence[QoSProfile]) -> None:
        """Register `topic` of `type_name` whose publishers offer `offered` (as discovered)."""
        if topic in self._channels:
            return
        schema = self._schemas.get(type_name)
        if schema is None:
            schema = self._schemas[type_name] = self._writer.register_schema(
                type_name, SCHEMA_ENCODING, message_definition(type_name).encode())
        self._channels[topic] = self._writer.register_channel(
            topic, MESSAGE_ENCODING, schema,
            {"offered_qos_profiles": qos_yaml(offered), "topic_type_hash": type_hash(type_name)})

    def write(self, topic: str, data: bytes, publish_time_ns: int, log_time_ns: int | None = None) -> None:
        """One message: `publish_time_ns` the simulated time it is about (its header stamp),
        `log_time_ns` the wall time it was received (None: now), as rosbag2 logs receive time."""
        self._writer.add_message(self._channels[topic], time.time_ns() if log_time_ns is None else log_time_ns,
                                 bytes(data), publish_time_ns, 0)

    @property
    def topics(self) -> tuple[str, ...]:
        return tuple(self._channels)

    def close(self, run_info: dict[str, str] | None = None) -> None:
        """Finish the bag; `run_info` (config, scenario, controller, seed, ...) goes into a
        metadata record ``tsc_ros`` that replay and plot read."""
        if not self._closed:
            self._closed = True
            self._writer.add_metadata("rosbag2", {"ROS_DISTRO": ROS_DISTRO})
            if run_info:
                self._writer.add_metadata(RUN_METADATA, {k: str(v) for k, v in run_info.items()})
            self._writer.finish()
            self._file.close()

    def __enter__(self) -> "BagWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class RunWriter:
    """A bag of a run written from the simulation core itself (the offline evaluator): the
    topics, types and QoS metadata of the ROS run (msgs_py.ros_codec.run_topics, as a recorder
    discovers them) and the bytes the ROS nodes would publish, each with its simulated time as
    publish time and the wall time it was written as log time (a recorder's receive time)."""

    def __init__(self, path: str | Path, intersections: Sequence[str], metrics: bool = True,
                 run_info: dict[str, str] | None = None):
        self._codec = ros_codec
        self.run_info = run_info
        self.bag = BagWriter(path)
        for topic, type_name, qos in ros_codec.run_topics(intersections, metrics=metrics):
            self.bag.add_topic(topic, type_name, [as_discovered(qos)])

    @staticmethod
    def _ns(stamp_s: float) -> int:
        return round(stamp_s * 1e9)

    def clock(self, stamp_s: float) -> None:
        data = serialize_message(Clock(clock=self._codec.seconds_to_stamp(stamp_s)))
        self.bag.write(self._codec.CLOCK_TOPIC, data, self._ns(stamp_s))

    def frames(self, frames) -> None:
        """One second's DetectorFrames, the ones without a decision due first (as the sim node)."""
        for frame in sorted(frames.values(), key=lambda f: f.decision_due):
            self.bag.write(self._codec.detectors_topic(frame.intersection),
                           self._codec.serialize_detector_frame(frame), self._ns(frame.stamp_s))

    def plan(self, plan) -> None:
        self.bag.write(self._codec.green_plan_topic(plan.intersection),
                       self._codec.serialize_green_plan(plan), self._ns(plan.stamp_s))

    def metrics(self, metrics) -> None:
        self.bag.write(self._codec.METRICS_TOPIC, serialize_message(self._codec.encode_network_metrics(metrics)),
                       self._ns(metrics.stamp_s))

    def close(self) -> None:
        self.bag.close(self.run_info)


# ---------------------------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class TopicInfo:
    name: str
    type: str
    count: int
    offered_qos_profiles: str
    type_hash: str
    schema_encoding: str
    message_encoding: str
    schema: str


class Bag:
    """A recorded bag, read back: `topics` (name -> TopicInfo), `messages()`."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.is_file():
            raise BagError(f"{self.path}: no such file")
        with open(self.path, "rb") as stream:
            if stream.read(len(_MAGIC)) != _MAGIC:
                raise BagError(f"{self.path}: not an MCAP file")
        try:
            with open(self.path, "rb") as stream:
                reader = make_reader(stream)
                self.profile = reader.get_header().profile
                summary = reader.get_summary()
                self.metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        except (McapError, ValueError, EOFError) as error:
            raise BagError(f"{self.path}: unreadable MCAP file ({error})") from None
        if summary is None or summary.statistics is None:
            raise BagError(f"{self.path}: MCAP file without a summary (was its recording cut off?)")
        if self.profile != PROFILE:
            raise BagError(f"{self.path}: MCAP profile {self.profile!r}, not a ROS 2 bag ({PROFILE!r})")
        stats = summary.statistics
        self.message_count = stats.message_count
        self.start_ns, self.end_ns = stats.message_start_time, stats.message_end_time
        topics = {}
        for channel_id, channel in summary.channels.items():
            schema = summary.schemas[channel.schema_id]
            topics[channel.topic] = TopicInfo(
                channel.topic, schema.name, stats.channel_message_counts.get(channel_id, 0),
                channel.metadata.get("offered_qos_profiles", ""), channel.metadata.get("topic_type_hash", ""),
                schema.encoding, channel.message_encoding, schema.data.decode())
        self.topics: dict[str, TopicInfo] = topics
        self.run_info: dict[str, str] = self.metadata.get(RUN_METADATA, {})

    def check_topics(self, topics: Iterable[str]) -> list[str]:
        """`topics` if every one is in the bag; BagError naming the first that is not."""
        topics = list(topics)
        for topic in topics:
            if topic not in self.topics:
                raise BagError(f"{self.path}: no topic {topic!r} (has {', '.join(sorted(self.topics))})")
        return topics

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[tuple[str, int, bytes]]:
        """(topic, publish_time_ns: the simulated time the message is about, serialized data), in
        the order they were logged (received)."""
        wanted = self.check_topics(topics) if topics is not None else None
        with open(self.path, "rb") as stream:
            reader = make_reader(stream)
            for _, channel, message in reader.iter_messages(topics=wanted, log_time_order=True):
                yield channel.topic, message.publish_time, message.data

    def info(self) -> str:
        """What ``ros2 bag info`` prints of this bag."""
        width = max((len(t) for t in self.topics), default=0)
        lines = [f"Files:             {self.path.name}",
                 f"Bag size:          {self.path.stat().st_size / 1024:.1f} KiB",
                 "Storage id:        mcap",
                 f"ROS Distro:        {self.metadata.get('rosbag2', {}).get('ROS_DISTRO', 'unknown')}",
                 f"Duration:          {(self.end_ns - self.start_ns) / 1e9:.9f}s",
                 f"Start:             {self.start_ns / 1e9:.9f}",
                 f"End:               {self.end_ns / 1e9:.9f}",
                 f"Messages:          {self.message_count}",
                 "Topic information:"]
        for name in sorted(self.topics):
            t = self.topics[name]
            lines.append(f"  Topic: {name:<{width}} | Type: {t.type} | Count: {t.count} | "
                         f"Serialization Format: {t.message_encoding}")
        return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1 or args[0] in ("-h", "--help"):
        print("usage: python -m msgs_py.bag RUN.mcap   (prints what ros2 bag info prints)",
              file=sys.stderr if len(args) != 1 else sys.stdout)
        return 0 if args[:1] in (["-h"], ["--help"]) else 2
    try:
        print(Bag(args[0]).info())
    except BagError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
