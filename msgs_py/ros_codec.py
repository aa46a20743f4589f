"""The ROS wire form of msgs_py.messages: topics, QoS and encode/decode on standard types.

Details: docs/internals.md, "Module notes", `msgs_py/ros_codec.py`."""
from __future__ import annotations

import copy
import functools
import itertools
import math
import operator
from collections.abc import Sequence

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.duration import Duration
from rclpy.qos import DurabilityPolicy, HistoryPolicy, LivelinessPolicy, QoSProfile, ReliabilityPolicy

from msgs_py.messages import NetworkMetrics, DetectorFrame, GreenPlan, MessageError
from msgs_py.names import (detectors_topic, green_plan_topic, metrics_topic, plan_rejected_topic,  # noqa: F401
                           plan_taken_topic)  # (re-exported)
from msgs_py.plan_auth import AUTH_KEY
from msgs_py.ros_cdr import CdrError, cdr_key, read_diagnostic_array, read_single_status, write_diagnostic_array

# ---------------------------------------------------------------------------------------------
# Topics and QoS
# ---------------------------------------------------------------------------------------------

MESSAGE_TYPE = DiagnosticArray
"""The ROS type of every topic named here but /clock."""
MESSAGE_TYPE_NAME = "diagnostic_msgs/msg/DiagnosticArray"

METRICS_TOPIC = "/network/metrics"
NETWORK_FRAME_ID = "network"

# Reliable, because the sim node and the controllers run in lockstep: a lost detector frame is a
# decision request nobody answers and a lost plan is a missed decision (the executor falls back to
# the previous green), so a drop would change the metrics of a ROS run against the offline run.
# Keep-last 10 bounds the queue if a node stalls; at one frame per simulated second per
# intersection, 10 is ten seconds of slack. Volatile: a late joiner needs no history.
DETECTOR_QOS = QoSProfile(
    depth=10, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE)
# Plans carry a liveliness lease: DDS asserts a plan publisher alive on its own, so a controller
# that is killed, hangs in DDS or loses its host stops asserting, and after one lease the sim
# node's subscription gets a liveliness event (sim_node.node reports it on /diagnostics). A plan
# subscriber must ask for a lease at least this long (the default, infinite, matches).
PLAN_LIVELINESS_LEASE_S = 1.0
PLAN_QOS = QoSProfile(
    depth=10, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE, liveliness=LivelinessPolicy.AUTOMATIC,
    liveliness_lease_duration=Duration(seconds=PLAN_LIVELINESS_LEASE_S))
# The sim node's own plan subscriptions keep the last 100: a burst of plans it will refuse
# (unsigned, malformed) racing the real one must not push it out of the queue before it is read
# (it would cost a decision, safely: the executor's fallback). Depth is not part of QoS
# matching; the 1-s liveliness lease is: a publisher must offer a lease of at most 1 s, which a
# stock `ros2 topic pub` (an infinite lease, and no option to change it) does not.
PLAN_INBOX_QOS = QoSProfile(
    depth=100, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE, liveliness=LivelinessPolicy.AUTOMATIC,
    liveliness_lease_duration=Duration(seconds=PLAN_LIVELINESS_LEASE_S))
# The sim node of a field run publishes /clock reliably: a lost tick would cost a lockstep
# second its bridge's command. A best-effort reader (rclpy's time source) still matches it.
FIELD_CLOCK_QOS = QoSProfile(depth=10, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.VOLATILE)
# /diagnostics as ROS's diagnostic tools expect it: reliable, keep last, volatile.
DIAGNOSTICS_TOPIC = "/diagnostics"
# the recorder's status there, and its key listing the recorded topics it has no publisher
# matched on yet (comma-separated; empty: it hears every one)
RECORDER_HEALTH_NAME = "recorder"
RECORDER_UNMATCHED_KEY = "unmatched_topics"
DIAGNOSTICS_QOS = QoSProfile(
    depth=10, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE)
METRICS_QOS = QoSProfile(
    depth=10, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE)
# /clock as rclpy's TimeSource reads it: the latest time only, best effort.
CLOCK_TOPIC = "/clock"
CLOCK_TYPE = "rosgraph_msgs/msg/Clock"
CLOCK_QOS = QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.BEST_EFFORT)
# A recorded run: its publishers keep this many messages for a reader that has not acknowledged
# them (a reliable publisher's history is what a slow reader can still get; at depth 10 a
# recorder descheduled for a moment on a loaded machine lost a stretch of 60 seconds), and /clock
# is reliable, which every /clock subscriber (best effort) still matches.
RECORDED_HISTORY_DEPTH = 5000
RECORDED_CLOCK_QOS = QoSProfile(depth=RECORDED_HISTORY_DEPTH, history=HistoryPolicy.KEEP_LAST,
                                reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)


def with_deadline(qos: QoSProfile, deadline_s: float) -> QoSProfile:
    """`qos` with a deadline of `deadline_s` wall seconds between messages (0: `qos` as it is).
    A subscription requesting a deadline matches only a publisher offering one at most as long
    (ROS QoS); DDS then reports each missed period on both sides."""
    if deadline_s <= 0:
        return qos
    return _changed(qos, deadline=Duration(nanoseconds=int(round(deadline_s * 1e9))))


def recorded(qos: QoSProfile) -> QoSProfile:
    """`qos` as a recorded run's publisher offers it: the same policies, a deep history."""
    return _changed(qos, depth=max(qos.depth, RECORDED_HISTORY_DEPTH))


def recorded_if(recording: bool):
    """`recorded` when the run is recorded, else the QoS unchanged: what a node offering its
    topics to a possible recorder wraps every publisher's profile in."""
    return recorded if recording else _unchanged


def _unchanged(qos: QoSProfile) -> QoSProfile:
    return qos


def _changed(qos: QoSProfile, **policies) -> QoSProfile:
    """A copy of `qos` with `policies` (QoSProfile's keyword names) set, every other one kept."""
    out = copy.copy(qos)
    for name, value in policies.items():
        setattr(out, name, value)
    return out


# The plans the sim node took, republished: reliable like the plans, no liveliness lease (the
# sim node's own liveness is /clock's business).
PLAN_TAKEN_QOS = QoSProfile(
    depth=10, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE)


def run_topics(intersections: Sequence[str], metrics: bool = True,
               diagnostics: bool = False, taken: bool = False, namespace: str = "/") -> list[tuple[str, str, QoSProfile]]:
    """Every topic of a run of `intersections`, as (topic, type name, the publisher's QoS), in
    the order a recorder registers them: /clock, then per intersection detectors, green_plan and
    (when `taken`: a ROS run's sim node publishes them) plan_taken, then /network/metrics (when
    `metrics`) and /diagnostics (when `diagnostics`). The intersections' topics and the metrics
    are in the run's `namespace`; /clock and /diagnostics as the code names them (a namespaced
    run remaps them: msgs_py.names)."""
    topics = [(CLOCK_TOPIC, CLOCK_TYPE, RECORDED_CLOCK_QOS)]     # a recording's: what its sim node offers
    for ident in intersections:
        topics += [(detectors_topic(ident, namespace), MESSAGE_TYPE_NAME, DETECTOR_QOS),
                   (green_plan_topic(ident, namespace), MESSAGE_TYPE_NAME, PLAN_QOS)]
        if taken:
            topics += [(plan_taken_topic(ident, namespace), MESSAGE_TYPE_NAME, PLAN_TAKEN_QOS),
                       (plan_rejected_topic(ident, namespace), MESSAGE_TYPE_NAME, PLAN_TAKEN_QOS)]
    if metrics:
        topics.append((metrics_topic(namespace), MESSAGE_TYPE_NAME, METRICS_QOS))
    if diagnostics:
        topics.append((DIAGNOSTICS_TOPIC, MESSAGE_TYPE_NAME, DIAGNOSTICS_QOS))
    return topics


# ---------------------------------------------------------------------------------------------
# Time
# ---------------------------------------------------------------------------------------------

_MAX_STAMP_S = 2.0 ** 31  # builtin_interfaces/Time.sec is int32


def seconds_to_stamp(seconds: float) -> Time:
    """Simulated seconds as builtin_interfaces/Time, rounded to the nanosecond."""
    if not (math.isfinite(seconds) and 0.0 <= seconds < _MAX_STAMP_S):
        raise MessageError(f"time {seconds!r} s cannot be a ROS stamp (0 <= t < 2**31 s)")
    sec = math.floor(seconds)
    nanosec = round((seconds - sec) * 1e9)
    if nanosec >= 1_000_000_000:
        sec, nanosec = sec + 1, nanosec - 1_000_000_000
    return Time(sec=int(sec), nanosec=int(nanosec))


def stamp_to_seconds(stamp: Time) -> float:
    """builtin_interfaces/Time as seconds."""
    return stamp.sec + stamp.nanosec / 1e9


def _header_stamp(seconds: float) -> Time:
    # A rogue plan (NaN or negative stamp) must still reach the executor; its exact stamp travels
    # in stamp_s, so the header just shows zero.
    if math.isfinite(seconds) and 0.0 <= seconds < _MAX_STAMP_S:
        return seconds_to_stamp(seconds)
    return Time()


# ---------------------------------------------------------------------------------------------
# Value formatting (encode) and parsing (decode)
# ---------------------------------------------------------------------------------------------

def _float_text(value: float, key: str) -> str:
    if isinstance(value, (bool, str, bytes)):
        raise MessageError(f"{key}={value!r} is not a number")
    try:
        return repr(float(value))
    except (TypeError, ValueError):
        raise MessageError(f"{key}={value!r} is not a number") from None


def _int_text(value: int, key: str) -> str:
    if isinstance(value, bool) or not isinstance(value, int):
        raise MessageError(f"{key}={value!r} is not an integer")
    return str(value)


def _parse_float(text: str, key: str, what: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise MessageError(f"{what}: {key}={text!r} is not a number") from None


def _parse_int(text: str, key: str, what: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise MessageError(f"{what}: {key}={text!r} is not an integer") from None


def _parse_bool(text: str, key: str, what: str) -> bool:
    if text == "true":
        return True
    if text == "false":
        return False
    raise MessageError(f"{what}: {key}={text!r} is not true/false")


def _array(frame_id: str, stamp_s: float, status_name: str, summary: str,
           values: list[KeyValue]) -> DiagnosticArray:
    msg = DiagnosticArray()
    msg.header.stamp = _header_stamp(stamp_s)
    msg.header.frame_id = frame_id
    msg.status = [DiagnosticStatus(level=DiagnosticStatus.OK, name=status_name, message=summary,
                                   hardware_id=frame_id, values=values)]
    return msg


def _single_status(msg: DiagnosticArray, status_name: str) -> Sequence[KeyValue]:
    statuses = msg.status
    if len(statuses) != 1:
        raise MessageError(
            f"{status_name} message for {msg.header.frame_id!r}: expected 1 status, "
            f"got {len(statuses)}")
    status = statuses[0]
    if status.name != status_name:
        raise MessageError(
            f"expected a {status_name!r} status, got {status.name!r} "
            f"(frame {msg.header.frame_id!r})")
    return status.values


def _fixed_values(values: Sequence[KeyValue], keys: tuple[str, ...], what: str,
                  optional: tuple[str, ...] = ()) -> dict[str, str]:
    found: dict[str, str] = {}
    for pair in values:
        key = pair.key
        if key not in keys and key not in optional:
            raise MessageError(f"{what}: unknown key {key!r}")
        if key in found:
            raise MessageError(f"{what}: key {key!r} appears twice")
        found[key] = pair.value
    if len(found) - sum(key in found for key in optional) != len(keys):
        missing = [key for key in keys if key not in found]
        raise MessageError(f"{what}: missing key(s) {', '.join(missing)}")
    return found


# ---------------------------------------------------------------------------------------------
# DetectorFrame
# ---------------------------------------------------------------------------------------------

DETECTORS_STATUS = "detectors"
_DETECTOR_KEYS = ("stamp_s", "phase", "interval", "elapsed_s", "decision_due", "decision_id",
                  "next_phase")
_GREEN_PREFIX = "green_s["
_IN_PREFIX = "in/"
_OUT_PREFIX = "out/"
_LANE_QUANTITIES = ("count", "halting", "speed_mps", "departures")
_LANE_SLOT = {quantity: slot for slot, quantity in enumerate(_LANE_QUANTITIES)}


def _detector_summary(frame: DetectorFrame) -> str:
    summary = (f"phase {frame.phase_index} {frame.interval.replace('_', '-')}, "
               f"{frame.elapsed_s:g} s since its green began; {sum(frame.counts)} vehicles on "
               f"{len(frame.lane_ids)} incoming lanes, {sum(frame.halting)} halting")
    if frame.decision_due:
        summary += (f"; decision {frame.decision_id} due: green for phase "
                    f"{frame.next_phase_index}")
    return summary


def _lane_key(prefix: str, lane_id: str, quantity: str, intersection: str) -> str:
    if not lane_id:
        raise MessageError(f"DetectorFrame {intersection}: empty lane id")
    return f"{prefix}{lane_id}/{quantity}"


@functools.lru_cache(maxsize=1024)
def _detector_keys(intersection: str, n_greens: int, lane_ids: tuple[str, ...],
                   out_lane_ids: tuple[str, ...]) -> tuple[tuple[str, ...], tuple[bytes, ...]]:
    """The keys of a frame with this layout, in order (module docstring), as text and as the
    CDR strings msgs_py.ros_cdr writes; a layout is the same every second, so this is cached."""
    keys = [*_DETECTOR_KEYS, *(f"{_GREEN_PREFIX}{phase}]" for phase in range(n_greens))]
    for lane_id in lane_ids:
        keys += [_lane_key(_IN_PREFIX, lane_id, quantity, intersection) for quantity in _LANE_QUANTITIES]
    keys += [_lane_key(_OUT_PREFIX, lane_id, "count", intersection) for lane_id in out_lane_ids]
    return tuple(keys), tuple(cdr_key(key) for key in keys)


_INT_TYPE, _FLOAT_TYPE = frozenset((int,)), frozenset((float,))


def _int_texts(values: Sequence[int], name) -> list[str]:
    # the common case in one pass; anything else goes value by value for the precise error
    # (`name` is the key, or a function of the position giving it)
    if set(map(type, values)) <= _INT_TYPE:     # (in C: no Python frame per value)
        return list(map(str, values))
    return [_int_text(value, name(k) if callable(name) else name) for k, value in enumerate(values)]


def _float_texts(values: Sequence[float], name) -> list[str]:
    if set(map(type, values)) <= _FLOAT_TYPE:
        return list(map(repr, values))
    return [_float_text(value, name(k) if callable(name) else name) for k, value in enumerate(values)]


def _detector_texts(frame: DetectorFrame) -> list[str]:
    """The value texts of a DetectorFrame, in the order of `_detector_keys`."""
    texts = [_float_text(frame.stamp_s, "stamp_s"), _int_text(frame.phase_index, "phase"), frame.interval,
             _float_text(frame.elapsed_s, "elapsed_s"), "true" if frame.decision_due else "false",
             _int_text(frame.decision_id, "decision_id"), _int_text(frame.next_phase_index, "next_phase")]
    texts += _float_texts(frame.green_s, lambda phase: f"{_GREEN_PREFIX}{phase}]")
    texts += itertools.chain.from_iterable(zip(
        _int_texts(frame.counts, "count"), _int_texts(frame.halting, "halting"),
        _float_texts(frame.speeds_mps, "speed_mps"), _int_texts(frame.departures, "departures")))
    texts += _int_texts(frame.out_counts, lambda k: _lane_key(_OUT_PREFIX, frame.out_lane_ids[k], "count",
                                                             frame.intersection))
    return texts


def _frame_keys(frame: DetectorFrame) -> tuple[tuple[str, ...], tuple[bytes, ...]]:
    return _detector_keys(frame.intersection, len(frame.green_s), frame.lane_ids, frame.out_lane_ids)


def _detector_values(frame: DetectorFrame) -> list[tuple[str, str]]:
    """The (key, value) texts of a DetectorFrame, in order (layout in the module docstring)."""
    return list(zip(_frame_keys(frame)[0], _detector_texts(frame)))


def encode_detector_frame(frame: DetectorFrame) -> DiagnosticArray:
    """A DetectorFrame as a DiagnosticArray (layout in the module docstring)."""
    values = [KeyValue(key=key, value=text) for key, text in _detector_values(frame)]
    return _array(frame.intersection, frame.stamp_s, DETECTORS_STATUS,
                  _detector_summary(frame), values)


def serialize_detector_frame(frame: DetectorFrame) -> bytes:
    """``serialize_message(encode_detector_frame(frame))`` without building the message.

    The same content, written straight to CDR by msgs_py.ros_cdr (several times faster); the sim
    node publishes these bytes. Padding bytes may differ from rclpy's (see ros_cdr).
    """
    stamp = _header_stamp(frame.stamp_s)
    return write_diagnostic_array(stamp.sec, stamp.nanosec, frame.intersection, [
        (DiagnosticStatus.OK[0], DETECTORS_STATUS, _detector_summary(frame), frame.intersection,
         _frame_keys(frame)[1], _detector_texts(frame))])


# a key sequence, as its UTF-8 bytes joined by zero bytes (`ros_cdr.read_single_status` gives
# them so), -> (number of greens, lane ids, outgoing lane ids), for keys exactly as
# `_detector_keys` lays them out; filled by `deserialize_detector_frame` as layouts are met
_KNOWN_LAYOUTS: dict[bytes, tuple[int, tuple[str, ...], tuple[str, ...]]] = {}


_KEY, _VALUE = operator.itemgetter(0), operator.itemgetter(1)     # of a KeyValue view


def deserialize_detector_frame(data: bytes) -> DetectorFrame:
    """``decode_detector_frame(deserialize_message(data, DiagnosticArray))`` without building
    the message: for the serialized bytes a raw subscription delivers. MessageError if malformed.

    A frame whose keys are exactly those the encoder writes for its layout (every frame after
    the first of an intersection) is read by position, and, in the bytes our writer lays out,
    without decoding its keys (`ros_cdr.read_single_status`); anything else, and any value that
    does not convert, goes through `decode_detector_frame`, which gives the same frame or names
    the problem.
    """
    single = read_single_status(data)
    if single is not None and single[1] == DETECTORS_STATUS:
        layout = _KNOWN_LAYOUTS.get(single[2])
        if layout is not None:
            try:
                return _frame_by_position(single[0], single[3], layout)
            except ValueError:
                pass     # the full decoder says what is wrong
    try:
        view = read_diagnostic_array(data)
    except CdrError as error:
        raise MessageError(f"detectors: {error}") from None
    statuses = view.status
    if len(statuses) == 1 and statuses[0].name == DETECTORS_STATUS:
        pairs = statuses[0].values
        keys = tuple(map(_KEY, pairs))
        # a key with a zero byte in it would make the joined bytes ambiguous: never learnt
        blob = "\x00".join(keys).encode() if not any("\x00" in key for key in keys) else None
        layout = _KNOWN_LAYOUTS.get(blob)
        if layout is not None:
            try:
                return _frame_by_position(view.header.frame_id, list(map(_VALUE, pairs)), layout)
            except ValueError:
                pass
        frame = decode_detector_frame(view)
        if blob is not None and len(_KNOWN_LAYOUTS) < 4096 and _frame_keys(frame)[0] == keys:
            _KNOWN_LAYOUTS[blob] = (len(frame.green_s), frame.lane_ids, frame.out_lane_ids)
        return frame
    return decode_detector_frame(view)


def _frame_by_position(intersection: str, texts: list[str],
                       layout: tuple[int, tuple[str, ...], tuple[str, ...]]) -> DetectorFrame:
    n_greens, lane_ids, out_lane_ids = layout
    lanes_end = 7 + n_greens + 4 * len(lane_ids)
    lanes = texts[7 + n_greens:lanes_end]
    due = texts[4]
    if due not in ("true", "false"):
        raise ValueError(due)
    return DetectorFrame(
        intersection=intersection, stamp_s=float(texts[0]), phase_index=int(texts[1]),
        interval=texts[2], elapsed_s=float(texts[3]), decision_due=due == "true",
        decision_id=int(texts[5]), next_phase_index=int(texts[6]),
        green_s=tuple(map(float, texts[7:7 + n_greens])), lane_ids=lane_ids,
        counts=tuple(map(int, lanes[0::4])), halting=tuple(map(int, lanes[1::4])),
        speeds_mps=tuple(map(float, lanes[2::4])), departures=tuple(map(int, lanes[3::4])),
        out_lane_ids=out_lane_ids, out_counts=tuple(map(int, texts[lanes_end:])))


def decode_detector_frame(msg: DiagnosticArray) -> DetectorFrame:
    """The DetectorFrame `encode_detector_frame` made `msg` from; MessageError if malformed."""
    intersection = msg.header.frame_id
    what = f"detectors of {intersection!r}"
    fixed: dict[str, str] = {}
    green_texts: list[str] = []
    # lane id -> texts of [count, halting, speed_mps, departures], in order of first appearance
    lanes: dict[str, list] = {}
    out_texts: dict[str, str] = {}
    lane_slot = _LANE_SLOT
    for pair in _single_status(msg, DETECTORS_STATUS):
        key = pair.key
        if key.startswith(_IN_PREFIX):
            lane_id, _, quantity = key[3:].rpartition("/")
            slot = lane_slot.get(quantity)
            if slot is None or not lane_id:
                raise MessageError(
                    f"{what}: lane key {key!r} is not in/<lane id>/<quantity> with quantity one "
                    f"of {', '.join(_LANE_QUANTITIES)}")
            texts = lanes.get(lane_id)
            if texts is None:
                texts = lanes[lane_id] = [None, None, None, None]
            elif texts[slot] is not None:
                raise MessageError(f"{what}: key {key!r} appears twice")
            texts[slot] = pair.value
        elif key.startswith(_OUT_PREFIX):
            lane_id, _, quantity = key[4:].rpartition("/")
            if quantity != "count" or not lane_id:
                raise MessageError(f"{what}: lane key {key!r} is not out/<lane id>/count")
            if lane_id in out_texts:
                raise MessageError(f"{what}: key {key!r} appears twice")
            out_texts[lane_id] = pair.value
        elif key.startswith(_GREEN_PREFIX):
            if key != f"{_GREEN_PREFIX}{len(green_texts)}]":
                raise MessageError(
                    f"{what}: {key!r} where green_s[{len(green_texts)}] was expected "
                    "(greens must be numbered 0..P-1 in order)")
            green_texts.append(pair.value)
        elif key in _DETECTOR_KEYS:
            if key in fixed:
                raise MessageError(f"{what}: key {key!r} appears twice")
            fixed[key] = pair.value
        else:
            raise MessageError(f"{what}: unknown key {key!r}")
    if len(fixed) != len(_DETECTOR_KEYS):
        missing = [key for key in _DETECTOR_KEYS if key not in fixed]
        raise MessageError(f"{what}: missing key(s) {', '.join(missing)}")
    counts, halting, speeds_mps, departures = (
        tuple(zip(*lanes.values())) if lanes else ((), (), (), ()))
    if None in counts or None in halting or None in speeds_mps or None in departures:
        missing = [f"{_IN_PREFIX}{lane_id}/{quantity}" for lane_id, texts in lanes.items()
                   for quantity, text in zip(_LANE_QUANTITIES, texts) if text is None]
        raise MessageError(f"{what}: missing key(s) {', '.join(missing)}")
    try:
        return DetectorFrame(
            intersection=intersection,
            stamp_s=float(fixed["stamp_s"]),
            phase_index=int(fixed["phase"]),
            interval=fixed["interval"],
            elapsed_s=float(fixed["elapsed_s"]),
            decision_due=_parse_bool(fixed["decision_due"], "decision_due", what),
            decision_id=int(fixed["decision_id"]),
            next_phase_index=int(fixed["next_phase"]),
            green_s=tuple(map(float, green_texts)),
            lane_ids=tuple(lanes),
            counts=tuple(map(int, counts)),
            halting=tuple(map(int, halting)),
            speeds_mps=tuple(map(float, speeds_mps)),
            departures=tuple(map(int, departures)),
            out_lane_ids=tuple(out_texts),
            out_counts=tuple(map(int, out_texts.values())),
        )
    except ValueError as error:
        if isinstance(error, MessageError):
            raise
        # Bulk conversion failed somewhere: find the key, for a message that names it.
        raise _first_bad_number(msg, what) from None


def _first_bad_number(msg: DiagnosticArray, what: str) -> MessageError:
    for pair in msg.status[0].values:
        key, text = pair.key, pair.value
        if key in ("interval", "decision_due"):
            continue
        is_float = (key in ("stamp_s", "elapsed_s") or key.startswith(_GREEN_PREFIX)
                    or key.endswith("/speed_mps"))
        try:
            float(text) if is_float else int(text)
        except ValueError:
            kind = "a number" if is_float else "an integer"
            return MessageError(f"{what}: {key}={text!r} is not {kind}")
    return MessageError(f"{what}: a value is not a number")


# ---------------------------------------------------------------------------------------------
# GreenPlan
# ---------------------------------------------------------------------------------------------

GREEN_PLAN_STATUS = "green_plan"
_PLAN_KEYS = ("stamp_s", "decision_id", "phase", "green_s", "delta_s", "controller")


def _plan_summary(plan: GreenPlan) -> str:
    summary = (f"decision {plan.decision_id}: phase {plan.phase_index} green {plan.green_s:g} s "
               f"(delta {plan.delta_s:+g} s)")
    if plan.controller:
        summary += f" by {plan.controller}"
    return summary


def _plan_keys(plan: GreenPlan) -> tuple[str, ...]:
    return _SIGNED_PLAN_KEYS if plan.auth else _PLAN_KEYS


def _plan_texts(plan: GreenPlan) -> list[str]:
    """The value texts of a GreenPlan, in the order of `_plan_keys(plan)`."""
    texts = [_float_text(plan.stamp_s, "stamp_s"), _int_text(plan.decision_id, "decision_id"),
             _int_text(plan.phase_index, "phase"), _float_text(plan.green_s, "green_s"),
             _float_text(plan.delta_s, "delta_s"), plan.controller]
    if plan.auth:
        texts.append(plan.auth)
    return texts


_SIGNED_PLAN_KEYS = (*_PLAN_KEYS, AUTH_KEY)
_PLAN_KEYS_CDR = {_PLAN_KEYS: tuple(map(cdr_key, _PLAN_KEYS)),
                  _SIGNED_PLAN_KEYS: tuple(map(cdr_key, _SIGNED_PLAN_KEYS))}


def encode_green_plan(plan: GreenPlan) -> DiagnosticArray:
    """A GreenPlan as a DiagnosticArray (layout in the module docstring).

    Values the executor will reject (NaN, negative, wrong phase) are encoded as they are: a rogue
    plan must reach the executor, whose job is to survive it.
    """
    values = [KeyValue(key=key, value=text) for key, text in zip(_plan_keys(plan), _plan_texts(plan))]
    return _array(plan.intersection, float(plan.stamp_s), GREEN_PLAN_STATUS,
                  _plan_summary(plan), values)


def serialize_green_plan(plan: GreenPlan) -> bytes:
    """``serialize_message(encode_green_plan(plan))`` without building the message: the bytes
    the controllers publish (msgs_py.ros_cdr; padding bytes may differ from rclpy's)."""
    stamp = _header_stamp(float(plan.stamp_s))
    return write_diagnostic_array(stamp.sec, stamp.nanosec, plan.intersection, [
        (DiagnosticStatus.OK[0], GREEN_PLAN_STATUS, _plan_summary(plan), plan.intersection,
         _PLAN_KEYS_CDR[_plan_keys(plan)], _plan_texts(plan))])


def deserialize_green_plan(data: bytes) -> GreenPlan:
    """``decode_green_plan(deserialize_message(data, DiagnosticArray))`` without building the
    message: for the serialized bytes of a raw subscription (the sim node's plan inbox), from
    this codec or any other publisher. MessageError if malformed."""
    try:
        view = read_diagnostic_array(data)
    except CdrError as error:
        raise MessageError(f"green_plan: {error}") from None
    return decode_green_plan(view)


def decode_green_plan(msg: DiagnosticArray) -> GreenPlan:
    """The GreenPlan `encode_green_plan` made `msg` from (or a `ros_cdr` view of one); MessageError
    if malformed."""
    what = f"green_plan of {msg.header.frame_id!r}"
    fixed = _fixed_values(_single_status(msg, GREEN_PLAN_STATUS), _PLAN_KEYS, what, optional=(AUTH_KEY,))
    return GreenPlan(
        intersection=msg.header.frame_id,
        stamp_s=_parse_float(fixed["stamp_s"], "stamp_s", what),
        decision_id=_parse_int(fixed["decision_id"], "decision_id", what),
        phase_index=_parse_int(fixed["phase"], "phase", what),
        green_s=_parse_float(fixed["green_s"], "green_s", what),
        delta_s=_parse_float(fixed["delta_s"], "delta_s", what),
        controller=fixed["controller"],
        auth=fixed.get(AUTH_KEY, ""),
    )


# ---------------------------------------------------------------------------------------------
# NetworkMetrics
# ---------------------------------------------------------------------------------------------

METRICS_STATUS = "network_metrics"


def encode_network_metrics(metrics: NetworkMetrics) -> DiagnosticArray:
    """NetworkMetrics as a DiagnosticArray: stamp_s, then one key per metric name."""
    values = [KeyValue(key="stamp_s", value=_float_text(metrics.stamp_s, "stamp_s"))]
    for name, value in metrics.values.items():
        if not name or name == "stamp_s":
            raise MessageError(f"NetworkMetrics: metric name {name!r} is empty or reserved")
        values.append(KeyValue(key=name, value=_float_text(value, name)))
    summary = f"{len(metrics.values)} network figures at {metrics.stamp_s:g} s"
    return _array(NETWORK_FRAME_ID, float(metrics.stamp_s), METRICS_STATUS, summary, values)


def decode_network_metrics(msg: DiagnosticArray) -> NetworkMetrics:
    """The NetworkMetrics `encode_network_metrics` made `msg` from; MessageError if malformed."""
    what = "network_metrics"
    stamp_text: str | None = None
    figures: dict[str, float] = {}
    for pair in _single_status(msg, METRICS_STATUS):
        key = pair.key
        if key == "stamp_s":
            if stamp_text is not None:
                raise MessageError(f"{what}: key 'stamp_s' appears twice")
            stamp_text = pair.value
        elif not key:
            raise MessageError(f"{what}: empty metric name")
        elif key in figures:
            raise MessageError(f"{what}: metric {key!r} appears twice")
        else:
            figures[key] = _parse_float(pair.value, key, what)
    if stamp_text is None:
        raise MessageError(f"{what}: missing key(s) stamp_s")
    return NetworkMetrics(stamp_s=_parse_float(stamp_text, "stamp_s", what), values=figures)


# ---------------------------------------------------------------------------------------------
# Health on /diagnostics
# ---------------------------------------------------------------------------------------------

HEALTH_LEVELS = {"OK": DiagnosticStatus.OK, "WARN": DiagnosticStatus.WARN, "ERROR": DiagnosticStatus.ERROR}


def encode_health(stamp: Time, statuses: Sequence[tuple[str, str, str, str, Sequence[tuple[str, object]]]]) -> DiagnosticArray:
    """A /diagnostics message: one DiagnosticStatus per (level OK|WARN|ERROR, name, hardware_id,
    message, key/value pairs); values are written as text (floats by repr, booleans true/false)."""
    def text(value) -> str:
        if isinstance(value, bool):
            return "true" if value else "false"
        return repr(value) if isinstance(value, float) else str(value)

    msg = DiagnosticArray()
    msg.header.stamp = stamp
    msg.status = [DiagnosticStatus(level=HEALTH_LEVELS[level], name=name, hardware_id=hardware_id, message=message,
                                   values=[KeyValue(key=k, value=text(v)) for k, v in values])
                  for level, name, hardware_id, message, values in statuses]
    return msg


def encode_plan_rejection(stamp: Time, intersection: str, kind: str, detail: str,
                          plan: GreenPlan | None = None) -> DiagnosticArray:
    """A ``/<id>/plan_rejected`` message: the executor of `intersection` refused a plan, of
    `kind` (malformed, unauthenticated, wrong_topic, duplicate, late, out_of_order, ...) for
    `detail` (words), with what the plan claimed (decision, phase, green, label, stamp) when it
    could be read: one WARN status named after the intersection."""
    values: list[tuple[str, object]] = [("kind", kind)]
    if plan is not None:
        values += [("decision_id", plan.decision_id), ("phase_index", plan.phase_index),
                   ("green_s", float(plan.green_s)), ("controller", plan.controller),
                   ("plan_stamp_s", float(plan.stamp_s))]
    return encode_health(stamp, [("WARN", intersection, "", detail, values)])


def recorder_unmatched(msg: DiagnosticArray) -> tuple[str, ...] | None:
    """From a /diagnostics message: the topics the recorder says it has no publisher matched on
    (empty: it hears every one), or None when the message holds no recorder status."""
    for status in msg.status:
        if status.name == RECORDER_HEALTH_NAME:
            for kv in status.values:
                if kv.key == RECORDER_UNMATCHED_KEY:
                    return tuple(t for t in kv.value.split(",") if t)
    return None
