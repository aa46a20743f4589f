"""The fast CDR path (msgs_py.ros_cdr and the codec's serialize/deserialize_detector_frame) gives
exactly what rclpy's serialization of the codec's messages gives, in both directions."""
import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.serialization import deserialize_message, serialize_message

from msgs_py.messages import DetectorFrame, MessageError
from msgs_py.ros_cdr import (CdrError, cdr_key, read_diagnostic_array, read_header, read_single_status,
                              write_diagnostic_array)
from msgs_py.ros_codec import (decode_detector_frame, decode_green_plan, deserialize_detector_frame,
                               deserialize_green_plan, encode_detector_frame, encode_green_plan,
                               serialize_detector_frame, serialize_green_plan)
from msgs_py.messages import GreenPlan
from sim_node.config import load_config
from sim_node.demand import scenario_demand
from sim_node.network import load_network
from sim_node.simulation import Simulation, SimulationOptions


@pytest.fixture(scope="module")
def simulated_frames() -> list[DetectorFrame]:
    """Every intersection's frame for 120 simulated seconds of peak traffic (varied lengths of
    every figure, so every alignment case of the strings occurs)."""
    cfg = load_config("corridor.yaml")
    network = load_network(cfg)
    demand = scenario_demand(cfg, network, "peak", duration_s=120, seed=1)
    frames = []
    with Simulation(network, demand, SimulationOptions(seed=1)) as sim:
        frames += sim.observe().values()
        while not sim.done:
            frames += sim.advance().values()
    return frames


def as_view_equal(view, msg: DiagnosticArray) -> bool:
    if (view.header.stamp.sec, view.header.stamp.nanosec, view.header.frame_id) != \
            (msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id):
        return False
    if len(view.status) != len(msg.status):
        return False
    for mine, theirs in zip(view.status, msg.status):
        if (mine.level, mine.name, mine.message, mine.hardware_id) != \
                (theirs.level, theirs.name, theirs.message, theirs.hardware_id):
            return False
        if [(kv.key, kv.value) for kv in mine.values] != [(kv.key, kv.value) for kv in theirs.values]:
            return False
    return True


def test_serialized_frames_deserialize_in_rclpy_to_the_codecs_message(simulated_frames):
    for frame in simulated_frames:
        data = serialize_detector_frame(frame)
        assert deserialize_message(data, DiagnosticArray) == encode_detector_frame(frame)


def test_serialized_frames_have_rclpys_length(simulated_frames):
    for frame in simulated_frames[:50]:
        assert len(serialize_detector_frame(frame)) == len(serialize_message(encode_detector_frame(frame)))


def test_rclpy_bytes_read_back_to_the_same_frame(simulated_frames):
    for frame in simulated_frames:
        data = serialize_message(encode_detector_frame(frame))
        assert deserialize_detector_frame(data) == frame
        assert deserialize_detector_frame(data) == decode_detector_frame(deserialize_message(data, DiagnosticArray))


def test_reader_sees_what_rclpy_wrote_for_any_strings_and_statuses():
    msg = DiagnosticArray()
    msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id = 7, 123456789, "ç-int"
    msg.status = [DiagnosticStatus(level=DiagnosticStatus.WARN, name="a", message="", hardware_id="hé",
                                   values=[KeyValue(key="k" * n, value="v" * (n % 5)) for n in range(1, 9)]),
                  DiagnosticStatus(level=DiagnosticStatus.OK, name="", message="xyz", hardware_id="",
                                   values=[])]
    view = read_diagnostic_array(serialize_message(msg))
    assert as_view_equal(view, msg)
    header = read_header(serialize_message(msg))
    assert (header.stamp.sec, header.stamp.nanosec, header.frame_id) == (7, 123456789, "ç-int")
    written = write_diagnostic_array(7, 123456789, "ç-int", [
        (status.level[0], status.name, status.message, status.hardware_id,
         [cdr_key(kv.key) for kv in status.values], [kv.value for kv in status.values]) for status in msg.status])
    assert deserialize_message(written, DiagnosticArray) == msg


def test_reader_reads_green_plans_as_rclpy_does():
    msg = encode_green_plan(GreenPlan("int3", 42.0, 7, 1, 23.5, -2.0, "fixed"))
    assert as_view_equal(read_diagnostic_array(serialize_message(msg)), msg)


# plans as controllers send them, rogue ones too (the executor, not the codec, survives those)
PLANS = [GreenPlan("int3", 42.0, 7, 1, 23.5, -2.0, "fixed"),
         GreenPlan("int1", 3599.000000001, 123456, 0, 1e-9, -0.30000000000000004, "rl:corridor_mappo_scratch"),
         GreenPlan("int5", 0.0, 0, 3, 60.0, 8.0, ""),
         GreenPlan("", -3.0, -1, 7, -5.0, float("inf"), "x" * 300),
         GreenPlan("ç-int", float("nan"), 2, 2, float("nan"), float("-inf"), "é")]


def same_plan(a: GreenPlan, b: GreenPlan) -> bool:
    return repr(a) == repr(b)      # NaN != NaN; their reprs are equal


@pytest.mark.parametrize("plan", PLANS)
def test_serialized_plans_are_the_codecs_message_and_read_back_from_either_side(plan):
    data = serialize_green_plan(plan)
    assert deserialize_message(data, DiagnosticArray) == encode_green_plan(plan)
    rclpy_bytes = serialize_message(encode_green_plan(plan))
    assert len(data) == len(rclpy_bytes)
    for wire in (data, rclpy_bytes):
        assert same_plan(deserialize_green_plan(wire), plan)
        assert same_plan(deserialize_green_plan(wire), decode_green_plan(deserialize_message(wire, DiagnosticArray)))


def test_a_malformed_plan_is_one_message_error_as_the_full_decoder_names_it():
    data = serialize_green_plan(PLANS[0])
    for cut in (3, 20, len(data) - 1):
        with pytest.raises(MessageError, match="green_plan"):
            deserialize_green_plan(data[:cut])
    wrong = serialize_message(encode_detector_frame(DetectorFrame(
        intersection="int3", stamp_s=1.0, phase_index=0, interval="green", elapsed_s=0.0, decision_due=False,
        decision_id=0, next_phase_index=0, green_s=(10.0,), lane_ids=(), counts=(), halting=(), speeds_mps=(),
        departures=(), out_lane_ids=(), out_counts=())))
    with pytest.raises(MessageError) as fast:
        deserialize_green_plan(wrong)
    with pytest.raises(MessageError) as full:
        decode_green_plan(deserialize_message(wrong, DiagnosticArray))
    assert str(fast.value) == str(full.value)


@pytest.mark.parametrize("cut", [3, 10, 20, 200, -1])
def test_truncated_bytes_are_refused_not_misread(simulated_frames, cut):
    data = serialize_detector_frame(simulated_frames[-1])
    with pytest.raises(MessageError):
        deserialize_detector_frame(data[:cut])


def test_big_endian_or_garbage_is_refused():
    with pytest.raises(CdrError):
        read_diagnostic_array(b"\x00\x00\x00\x00" + b"\x00" * 40)
    with pytest.raises(CdrError):
        read_header(b"")
    with pytest.raises(MessageError):
        deserialize_detector_frame(b"\x00\x01\x00\x00" + b"\xff" * 64)


@pytest.mark.parametrize("key,bad", [("in/{lane}/count", "x"), ("decision_due", "yes"), ("stamp_s", "soon"),
                                     ("in/{lane}/speed_mps", "fast")])
def test_a_bad_value_in_a_known_layout_is_named_like_the_full_decoder_names_it(simulated_frames, key, bad):
    good = simulated_frames[-1]
    deserialize_detector_frame(serialize_detector_frame(good))      # the layout is known now
    key = key.format(lane=good.lane_ids[0])
    msg = encode_detector_frame(good)
    [pair] = [kv for kv in msg.status[0].values if kv.key == key]
    pair.value = bad
    data = serialize_message(msg)
    with pytest.raises(MessageError) as fast:
        deserialize_detector_frame(data)
    with pytest.raises(MessageError) as full:
        decode_detector_frame(deserialize_message(data, DiagnosticArray))
    assert str(fast.value) == str(full.value) and key in str(fast.value)


def test_a_frame_with_a_lane_less_reads_right_after_known_layouts(simulated_frames):
    good = simulated_frames[-1]
    deserialize_detector_frame(serialize_detector_frame(good))
    fewer = DetectorFrame(**{**good.__dict__, "lane_ids": good.lane_ids[1:], "counts": good.counts[1:],
                             "halting": good.halting[1:], "speeds_mps": good.speeds_mps[1:],
                             "departures": good.departures[1:]})
    assert deserialize_detector_frame(serialize_detector_frame(fewer)) == fewer


def test_frames_are_read_in_bulk_and_bytes_that_are_not_canonical_string_by_string(simulated_frames, monkeypatch):
    """The frame decoder takes our writer's frames in one pass of bytes operations, keys left
    undecoded (`read_single_status`); the general reader takes KeyValues so too
    (`_tail_strings`); rclpy's bytes (unzeroed padding), texts empty or of 255 bytes and more,
    several statuses and a stray padding byte go string by string, and every one reads as rclpy
    reads it."""
    import random
    from msgs_py import ros_cdr, ros_codec

    singles = []
    single = ros_cdr.read_single_status
    monkeypatch.setattr(ros_codec, "read_single_status", lambda data: singles.append(single(data)) or singles[-1])
    for frame in simulated_frames[:50]:
        deserialize_detector_frame(serialize_detector_frame(frame))    # the first of each layout learns it
    for frame in simulated_frames[:50]:
        assert deserialize_detector_frame(serialize_detector_frame(frame)) == frame
    assert len(singles) == 100 and all(found is not None for found in singles)

    taken = []
    bulk = ros_cdr._tail_strings
    monkeypatch.setattr(ros_cdr, "_tail_strings", lambda *a: taken.append(bulk(*a)) or taken[-1])
    for frame in simulated_frames[:50]:
        assert read_diagnostic_array(serialize_detector_frame(frame)).status[0].values == \
            [(kv.key, kv.value) for kv in encode_detector_frame(frame).status[0].values]
    assert len(taken) == 50 and all(strings is not None for strings in taken)

    rng = random.Random(5)

    def text() -> str:
        n = rng.choice([0, 1, 2, 3, 4, 5, 7, 253, 254, 255, 256, 300])
        return "".join(rng.choice("aé9-_/ ") for _ in range(n))[:n]

    read_singly = []
    for _ in range(300):
        msg = DiagnosticArray()
        msg.header.stamp.sec, msg.header.frame_id = rng.randrange(10**6), text()
        msg.status = [DiagnosticStatus(level=DiagnosticStatus.OK, name=text(), message=text(), hardware_id=text(),
                                       values=[KeyValue(key=text(), value=text()) for _ in range(rng.randrange(6))])
                      for _ in range(rng.randrange(1, 4))]
        written = write_diagnostic_array(msg.header.stamp.sec, 0, msg.header.frame_id, [
            (s.level[0], s.name, s.message, s.hardware_id, [cdr_key(kv.key) for kv in s.values], [kv.value for kv in s.values])
            for s in msg.status])
        for data in (serialize_message(msg), written):
            assert as_view_equal(read_diagnostic_array(data), msg)
            found = read_single_status(data)       # None, or exactly what the message holds
            read_singly.append(found is not None)
            if found is not None:
                [status] = msg.status
                assert found == (msg.header.frame_id, status.name, "\x00".join(kv.key for kv in status.values).encode(),
                                 [kv.value for kv in status.values])
    assert any(strings is None for strings in taken[50:]) and any(strings is not None for strings in taken[50:])
    assert any(read_singly) and not all(read_singly)

    # a padding byte that is not zero (rclpy leaves whatever its buffer held): the same KeyValues,
    # read string by string
    data = bytearray(write_diagnostic_array(7, 0, "int3", [(0, "n", "m", "h", [cdr_key("ab"), cdr_key("d")], ["c", "e"])]))
    pad = data.index(b"ab\x00") + 3            # the key "ab" takes 4 + 3 bytes: one byte of padding
    assert data[pad] == 0
    data[pad] = 0x20
    view = read_diagnostic_array(bytes(data))
    assert taken[-1] is None and [tuple(kv) for kv in view.status[0].values] == [("ab", "c"), ("d", "e")]
