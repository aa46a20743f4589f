"""msgs_py.ros_codec: exact round trips, readable keys, and one clear error for malformed input."""
import math
import re

import pytest
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.qos import DurabilityPolicy, HistoryPolicy, ReliabilityPolicy
from rclpy.serialization import deserialize_message, serialize_message

from msgs_py.messages import NetworkMetrics, DetectorFrame, GreenPlan, MessageError
from msgs_py.ros_codec import (DETECTOR_QOS, METRICS_QOS, METRICS_TOPIC, PLAN_QOS,
                               decode_network_metrics, decode_detector_frame, decode_green_plan,
                               detectors_topic, encode_network_metrics, encode_detector_frame,
                               encode_green_plan, green_plan_topic, recorded_if, seconds_to_stamp,
                               stamp_to_seconds, with_deadline, RECORDED_HISTORY_DEPTH)


def detector_frame(**changes) -> DetectorFrame:
    fields = dict(
        intersection="int3", stamp_s=3600.0, phase_index=1, interval="yellow", elapsed_s=31.0,
        decision_due=True, decision_id=42, next_phase_index=2,
        green_s=(27.0, 31.5, 0.1 + 0.2),
        lane_ids=("e_w_in_0", "e_w_in_1", ":J3_0_0", "a/b_0"),
        counts=(4, 0, 1, 12), halting=(3, 0, 0, 12),
        speeds_mps=(1.0 / 3.0, 0.0, 13.89, 1e-300), departures=(1, 0, 1, 0),
        out_lane_ids=("w_e_out_0", "n_s_out_0"), out_counts=(2, 7))
    fields.update(changes)
    return DetectorFrame(**fields)


def green_plan(**changes) -> GreenPlan:
    fields = dict(intersection="int3", stamp_s=3600.0, decision_id=42, phase_index=2,
                  green_s=29.0, delta_s=2.0, controller="mappo")
    fields.update(changes)
    return GreenPlan(**fields)


def values_of(msg: DiagnosticArray) -> dict[str, str]:
    return {pair.key: pair.value for pair in msg.status[0].values}


def without_key(msg: DiagnosticArray, key: str) -> DiagnosticArray:
    msg.status[0].values = [pair for pair in msg.status[0].values if pair.key != key]
    return msg


def with_value(msg: DiagnosticArray, key: str, value: str) -> DiagnosticArray:
    for pair in msg.status[0].values:
        if pair.key == key:
            pair.value = value
            return msg
    raise AssertionError(f"test message has no key {key}")


# ---------------------------------------------------------------------------------------------
# Round trips
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("frame", [
    detector_frame(),
    detector_frame(interval="green", decision_due=False, elapsed_s=0.1, stamp_s=0.7),
    detector_frame(lane_ids=(), counts=(), halting=(), speeds_mps=(), departures=(),
                   out_lane_ids=(), out_counts=()),
    detector_frame(green_s=(), phase_index=0, next_phase_index=0),
    detector_frame(stamp_s=123456.78901234567, elapsed_s=2.0 ** -40),
])
def test_detector_frame_round_trip_is_exact(frame):
    assert decode_detector_frame(encode_detector_frame(frame)) == frame


def test_detector_frame_survives_cdr_serialization():
    frame = detector_frame()
    wire = serialize_message(encode_detector_frame(frame))
    assert decode_detector_frame(deserialize_message(wire, DiagnosticArray)) == frame


@pytest.mark.parametrize("plan", [
    green_plan(),
    green_plan(controller="", delta_s=-0.30000000000000004, green_s=1e-9),
    # Rogue plans travel unchanged: the executor, not the codec, survives them.
    green_plan(green_s=-5.0, phase_index=7, decision_id=-1, intersection=""),
    green_plan(green_s=math.inf, delta_s=-math.inf),
])
def test_green_plan_round_trip_is_exact(plan):
    assert decode_green_plan(encode_green_plan(plan)) == plan


def test_green_plan_with_nan_green_reaches_the_decoder_as_nan():
    plan = decode_green_plan(encode_green_plan(green_plan(green_s=math.nan, stamp_s=math.nan)))
    assert math.isnan(plan.green_s) and math.isnan(plan.stamp_s)
    assert plan.decision_id == 42


def test_green_plan_with_unrepresentable_stamp_gets_zero_header_stamp():
    msg = encode_green_plan(green_plan(stamp_s=-3.0))
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (0, 0)
    assert decode_green_plan(msg).stamp_s == -3.0


def test_green_plan_survives_cdr_serialization():
    plan = green_plan(delta_s=0.1)
    wire = serialize_message(encode_green_plan(plan))
    assert decode_green_plan(deserialize_message(wire, DiagnosticArray)) == plan


def test_network_metrics_round_trip_is_exact():
    metrics = NetworkMetrics(stamp_s=1800.5, values={
        "att_s": 112.33333333333333, "awt_s": 41.0, "vehicles_completed": 812.0,
        "backlog_veh": 0.0})
    assert decode_network_metrics(encode_network_metrics(metrics)) == metrics
    assert decode_network_metrics(encode_network_metrics(NetworkMetrics(0.0))) == \
        NetworkMetrics(0.0)


# ---------------------------------------------------------------------------------------------
# What a traffic engineer reads in `ros2 topic echo`
# ---------------------------------------------------------------------------------------------

def test_green_plan_reads_as_named_figures():
    msg = encode_green_plan(green_plan())
    assert msg.header.frame_id == "int3"
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (3600, 0)
    [status] = msg.status
    assert status.name == "green_plan"
    assert status.hardware_id == "int3"
    assert status.level == DiagnosticStatus.OK
    assert "phase 2" in status.message and "29 s" in status.message
    assert [(pair.key, pair.value) for pair in status.values] == [
        ("stamp_s", "3600.0"), ("decision_id", "42"), ("phase", "2"), ("green_s", "29.0"),
        ("delta_s", "2.0"), ("controller", "mappo")]


def test_detector_frame_reads_as_named_figures_per_lane():
    frame = detector_frame(lane_ids=("e_w_in_0",), counts=(4,), halting=(3,),
                           speeds_mps=(1.25,), departures=(1,),
                           out_lane_ids=("w_e_out_0",), out_counts=(2,))
    msg = encode_detector_frame(frame)
    assert msg.header.frame_id == "int3"
    [status] = msg.status
    assert status.name == "detectors"
    assert "decision 42 due" in status.message
    assert [(pair.key, pair.value) for pair in status.values] == [
        ("stamp_s", "3600.0"), ("phase", "1"), ("interval", "yellow"), ("elapsed_s", "31.0"),
        ("decision_due", "true"), ("decision_id", "42"), ("next_phase", "2"),
        ("green_s[0]", "27.0"), ("green_s[1]", "31.5"), ("green_s[2]", "0.30000000000000004"),
        ("in/e_w_in_0/count", "4"), ("in/e_w_in_0/halting", "3"),
        ("in/e_w_in_0/speed_mps", "1.25"), ("in/e_w_in_0/departures", "1"),
        ("out/w_e_out_0/count", "2")]


def test_network_metrics_read_as_named_figures():
    msg = encode_network_metrics(NetworkMetrics(60.0, {"att_s": 80.5}))
    assert msg.header.frame_id == "network"
    assert msg.status[0].name == "network_metrics"
    assert values_of(msg) == {"stamp_s": "60.0", "att_s": "80.5"}


def test_topic_names_put_each_intersection_in_its_namespace():
    assert detectors_topic("int3") == "/int3/detectors"
    assert green_plan_topic("int3") == "/int3/green_plan"
    assert METRICS_TOPIC == "/network/metrics"


@pytest.mark.parametrize("ident, name", [("3int", "tl_3int"), ("25663423", "tl_25663423"),
                                         ("int-3", "tl_int_3"), ("cluster_1#2", "tl_cluster_1_2"),
                                         ("/int3", "tl__int3")])
def test_ids_that_are_not_ros_names_map_to_one_that_is(ident, name):
    from rclpy.validate_namespace import validate_namespace
    assert detectors_topic(ident) == f"/{name}/detectors" and green_plan_topic(ident) == f"/{name}/green_plan"
    validate_namespace(f"/{name}")      # raises if ROS refuses it


def test_an_empty_id_has_no_topic():
    with pytest.raises(ValueError, match="non-empty"):
        detectors_topic("")


@pytest.mark.parametrize("qos", [DETECTOR_QOS, PLAN_QOS, METRICS_QOS])
def test_qos_is_reliable_keep_last_10_volatile(qos):
    assert qos.reliability == ReliabilityPolicy.RELIABLE
    assert qos.history == HistoryPolicy.KEEP_LAST
    assert qos.depth == 10
    assert qos.durability == DurabilityPolicy.VOLATILE


def test_a_recorded_run_deepens_the_history_and_keeps_every_other_policy():
    offered = with_deadline(DETECTOR_QOS, 2.0)
    deep = recorded_if(True)(offered)
    assert deep.depth == RECORDED_HISTORY_DEPTH > DETECTOR_QOS.depth
    assert (deep.reliability, deep.durability, deep.deadline) == (offered.reliability, offered.durability,
                                                                  offered.deadline)
    assert recorded_if(False)(offered) is offered
    assert offered.depth == DETECTOR_QOS.depth          # the shared profile is never changed in place


# ---------------------------------------------------------------------------------------------
# Stamps
# ---------------------------------------------------------------------------------------------

def test_seconds_to_stamp_splits_into_sec_and_nanosec():
    stamp = seconds_to_stamp(12.5)
    assert (stamp.sec, stamp.nanosec) == (12, 500_000_000)
    assert stamp_to_seconds(stamp) == 12.5
    assert stamp_to_seconds(Time(sec=3, nanosec=250_000_000)) == 3.25


def test_seconds_to_stamp_carries_a_rounded_up_second():
    stamp = seconds_to_stamp(0.9999999999)
    assert (stamp.sec, stamp.nanosec) == (1, 0)


@pytest.mark.parametrize("seconds", [-0.5, math.nan, math.inf, 2.0 ** 31])
def test_seconds_to_stamp_refuses_times_a_stamp_cannot_hold(seconds):
    with pytest.raises(MessageError, match="ROS stamp"):
        seconds_to_stamp(seconds)


# ---------------------------------------------------------------------------------------------
# Malformed input: one clear MessageError
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("key", ["decision_id", "phase", "stamp_s", "interval", "next_phase"])
def test_detector_frame_missing_key_is_named(key):
    msg = without_key(encode_detector_frame(detector_frame()), key)
    with pytest.raises(MessageError, match=f"missing key.*{re.escape(key)}"):
        decode_detector_frame(msg)


@pytest.mark.parametrize("key,bad", [("elapsed_s", "31 s"), ("green_s[1]", "fast"),
                                     ("in/e_w_in_1/count", "2.0"),
                                     ("in/:J3_0_0/speed_mps", ""),
                                     ("out/n_s_out_0/count", "seven"), ("decision_id", "4x")])
def test_detector_frame_non_number_is_named(key, bad):
    msg = with_value(encode_detector_frame(detector_frame()), key, bad)
    with pytest.raises(MessageError, match=f"{re.escape(key)}={re.escape(repr(bad))} is not"):
        decode_detector_frame(msg)


def test_detector_frame_lane_missing_a_figure_is_refused():
    msg = without_key(encode_detector_frame(detector_frame()), "in/e_w_in_1/halting")
    with pytest.raises(MessageError, match="missing key.*in/e_w_in_1/halting"):
        decode_detector_frame(msg)


def test_detector_frame_greens_not_numbered_in_order_are_refused():
    msg = without_key(encode_detector_frame(detector_frame()), "green_s[1]")
    with pytest.raises(MessageError, match=r"green_s\[2\].*green_s\[1\] was expected"):
        decode_detector_frame(msg)


def test_detector_frame_phase_beyond_its_greens_is_refused():
    msg = with_value(encode_detector_frame(detector_frame()), "next_phase", "3")
    with pytest.raises(MessageError, match="next_phase_index=3 outside 0..2"):
        decode_detector_frame(msg)


def test_detector_frame_negative_count_is_refused():
    msg = with_value(encode_detector_frame(detector_frame()), "in/e_w_in_0/halting", "-1")
    with pytest.raises(MessageError, match="negative value in halting"):
        decode_detector_frame(msg)


@pytest.mark.parametrize("key,match", [
    ("queue_veh", "unknown key 'queue_veh'"),
    ("phase", "'phase' appears twice"),
    ("in/e_w_in_0/count", "'in/e_w_in_0/count' appears twice"),
    ("in/e_w_in_0/queue", "quantity one of count, halting, speed_mps, departures"),
    ("in/count", "not in/<lane id>/<quantity>"),
    ("out/w_e_out_0/halting", "not out/<lane id>/count"),
])
def test_detector_frame_unknown_or_repeated_key_is_refused(key, match):
    msg = encode_detector_frame(detector_frame())
    msg.status[0].values = list(msg.status[0].values) + [KeyValue(key=key, value="1")]
    with pytest.raises(MessageError, match=match):
        decode_detector_frame(msg)


def test_detector_frame_decision_due_must_be_true_or_false():
    msg = with_value(encode_detector_frame(detector_frame()), "decision_due", "1")
    with pytest.raises(MessageError, match="decision_due='1' is not true/false"):
        decode_detector_frame(msg)


def test_message_with_other_than_one_status_is_refused():
    msg = encode_green_plan(green_plan())
    msg.status = list(msg.status) * 2
    with pytest.raises(MessageError, match="expected 1 status, got 2"):
        decode_green_plan(msg)
    msg.status = []
    with pytest.raises(MessageError, match="expected 1 status, got 0"):
        decode_green_plan(msg)


def test_plan_decoded_as_detector_frame_is_refused_by_status_name():
    with pytest.raises(MessageError, match="expected a 'detectors' status, got 'green_plan'"):
        decode_detector_frame(encode_green_plan(green_plan()))


@pytest.mark.parametrize("key", ["green_s", "controller", "decision_id"])
def test_green_plan_missing_key_is_named(key):
    msg = without_key(encode_green_plan(green_plan()), key)
    with pytest.raises(MessageError, match=f"missing key.*{key}"):
        decode_green_plan(msg)


@pytest.mark.parametrize("key,bad", [("green_s", "long"), ("phase", "2.0"),
                                     ("delta_s", "")])
def test_green_plan_non_number_is_named(key, bad):
    msg = with_value(encode_green_plan(green_plan()), key, bad)
    with pytest.raises(MessageError, match=f"{re.escape(key)}={re.escape(repr(bad))} is not"):
        decode_green_plan(msg)


def test_network_metrics_non_number_and_missing_stamp_are_refused():
    msg = encode_network_metrics(NetworkMetrics(60.0, {"att_s": 80.5}))
    with pytest.raises(MessageError, match="att_s='n/a' is not a number"):
        decode_network_metrics(with_value(msg, "att_s", "n/a"))
    msg = encode_network_metrics(NetworkMetrics(60.0, {"att_s": 80.5}))
    with pytest.raises(MessageError, match="missing key.*stamp_s"):
        decode_network_metrics(without_key(msg, "stamp_s"))


def test_encoding_refuses_what_decoding_could_not_read_back():
    with pytest.raises(MessageError, match="green_s='29' is not a number"):
        encode_green_plan(green_plan(green_s="29"))
    with pytest.raises(MessageError, match="decision_id=4.0 is not an integer"):
        encode_green_plan(green_plan(decision_id=4.0))
    with pytest.raises(MessageError, match="reserved"):
        encode_network_metrics(NetworkMetrics(1.0, {"stamp_s": 2.0}))
    with pytest.raises(MessageError, match="empty lane id"):
        encode_detector_frame(detector_frame(lane_ids=("", "b", "c", "d")))
