"""The controller node's answering rules, driven in-process by serialized frames: which neighbour
frames a controller sees (the stale rule), the bounded wait for a neighbour's frame of the same
second, one answer per decision, and malformed or missing data never stopping the node."""
import time

import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.experimental import EventsExecutor

from msgs_py.messages import DetectorFrame, GreenPlan
from msgs_py.ros_codec import DETECTOR_QOS, detectors_topic, serialize_detector_frame
from sim_node.config import load_config
from sim_node.network import load_network
from tsc_ros.controller import ControllerNode

LAYOUTS = load_network(load_config("corridor.yaml")).layouts


def frame(ident: str, stamp_s: float, *, due: bool = False, decision_id: int = 1) -> DetectorFrame:
    layout = LAYOUTS[ident]
    n_in, n_out, n_phases = len(layout.in_lanes), len(layout.out_lanes), len(layout.phases)
    return DetectorFrame(
        intersection=ident, stamp_s=stamp_s, phase_index=0, interval="green", elapsed_s=20.0,
        decision_due=due, decision_id=decision_id, next_phase_index=1 % n_phases,
        green_s=tuple(float(p.initial_green_s) for p in layout.phases), lane_ids=layout.in_lanes,
        counts=(2,) * n_in, halting=(1,) * n_in, speeds_mps=(3.5,) * n_in, departures=(0,) * n_in,
        out_lane_ids=layout.out_lanes, out_counts=(1,) * n_out)


class Recorder:
    """Stands in for the controller object: records what it was given and answers."""

    name = "recorder"

    def __init__(self):
        self.calls: list[tuple[DetectorFrame, dict]] = []

    def plan(self, own, neighbours):
        self.calls.append((own, dict(neighbours)))
        return GreenPlan(own.intersection, own.stamp_s, own.decision_id, own.next_phase_index, 20.0)


@pytest.fixture
def node():
    context = rclpy.Context()
    rclpy.init(context=context, args=["--ros-args", "-r", "__ns:=/int3", "-p", "intersection:=int3",
                                      "-p", "stale_after_s:=2.0", "-p", "neighbour_wait_s:=0.2"])
    controller = ControllerNode(context=context)
    recorder = Recorder()
    controller.controller = recorder
    published: list[GreenPlan] = []
    controller._publish = published.append
    controller.test_recorder, controller.test_published = recorder, published
    try:
        yield controller
    finally:
        controller.destroy_node()
        rclpy.try_shutdown(context=context)


def test_fresh_neighbour_frames_are_seen_and_stale_ones_are_absent(node):
    node._on_neighbour_frame("int2", serialize_detector_frame(frame("int2", 50.0)))
    node._on_neighbour_frame("int4", serialize_detector_frame(frame("int4", 47.0)))   # 3 s old
    node._on_own_frame(serialize_detector_frame(frame("int3", 50.0, due=True, decision_id=7)))
    [(own, neighbours)] = node.test_recorder.calls
    assert own.decision_id == 7
    assert set(neighbours) == {"int2"}
    assert neighbours["int2"] == frame("int2", 50.0)
    assert [p.decision_id for p in node.test_published] == [7]


def test_a_neighbour_frame_2_s_apart_still_counts(node):
    node._on_neighbour_frame("int2", serialize_detector_frame(frame("int2", 48.0)))
    node._on_neighbour_frame("int4", serialize_detector_frame(frame("int4", 52.0)))   # newer
    node._on_own_frame(serialize_detector_frame(frame("int3", 50.0, due=True)))
    [(_, neighbours)] = node.test_recorder.calls
    assert set(neighbours) == {"int2", "int4"}


def test_each_decision_is_answered_once_and_frames_without_one_not_at_all(node):
    node._on_own_frame(serialize_detector_frame(frame("int3", 10.0)))
    due = serialize_detector_frame(frame("int3", 11.0, due=True, decision_id=3))
    node._on_own_frame(due)
    node._on_own_frame(due)
    assert [p.decision_id for p in node.test_published] == [3]


def test_malformed_and_missing_frames_never_stop_the_node(node):
    node._on_neighbour_frame("int2", b"\x00\x01\x00\x00garbage")
    node._on_own_frame(b"\x00\x01\x00\x00true but not a frame")       # passes the cheap filter
    assert node.test_published == []
    # no frame of int4 ever, no publisher of its topic: answered at once, without it
    node._on_own_frame(serialize_detector_frame(frame("int3", 20.0, due=True, decision_id=4)))
    [(_, neighbours)] = node.test_recorder.calls
    assert neighbours == {}
    assert [p.decision_id for p in node.test_published] == [4]


def test_a_controller_that_raises_costs_one_decision_not_the_node(node):
    class Broken:
        name = "broken"

        def plan(self, own, neighbours):
            raise ZeroDivisionError("bug")

    node.controller = Broken()
    node._on_own_frame(serialize_detector_frame(frame("int3", 30.0, due=True, decision_id=5)))
    assert node.test_published == []
    node.controller = node.test_recorder
    node._on_own_frame(serialize_detector_frame(frame("int3", 31.0, due=True, decision_id=6)))
    assert [p.decision_id for p in node.test_published] == [6]


def test_a_live_neighbour_is_awaited_for_the_same_second_and_then_used(node):
    helper = rclpy.create_node("test_detectors_publisher", context=node.context)
    helper.create_publisher(DiagnosticArray, detectors_topic("int4"), DETECTOR_QOS)
    try:
        node._on_neighbour_frame("int2", serialize_detector_frame(frame("int2", 60.0)))
        node._on_neighbour_frame("int4", serialize_detector_frame(frame("int4", 59.0)))
        node._on_own_frame(serialize_detector_frame(frame("int3", 60.0, due=True, decision_id=8)))
        assert node.test_published == []                       # int4's frame of second 60 is due
        node._on_neighbour_frame("int4", serialize_detector_frame(frame("int4", 60.0)))
        [(_, neighbours)] = node.test_recorder.calls
        assert neighbours["int4"].stamp_s == 60.0 and set(neighbours) == {"int2", "int4"}
    finally:
        helper.destroy_node()


def test_the_wait_for_a_neighbour_is_bounded_by_neighbour_wait_s(node):
    helper = rclpy.create_node("test_detectors_publisher", context=node.context)
    helper.create_publisher(DiagnosticArray, detectors_topic("int4"), DETECTOR_QOS)
    executor = EventsExecutor(context=node.context)
    executor.add_node(node)
    try:
        node._on_neighbour_frame("int4", serialize_detector_frame(frame("int4", 69.0)))
        start = time.monotonic()
        node._on_own_frame(serialize_detector_frame(frame("int3", 70.0, due=True, decision_id=9)))
        while not node.test_published and time.monotonic() - start < 5.0:
            executor.spin_once(timeout_sec=0.05)
        waited = time.monotonic() - start
        [(_, neighbours)] = node.test_recorder.calls
        assert neighbours["int4"].stamp_s == 69.0       # 1 s old: fresh enough by the stale rule
        assert 0.15 <= waited < 2.0, waited
    finally:
        executor.shutdown()
        helper.destroy_node()


def test_a_forged_frame_with_a_far_ahead_decision_id_does_not_silence_later_decisions(node):
    """Anyone can publish on /int3/detectors: a well-formed frame claiming decision 10**9 is
    answered (the sim node rejects that plan: it owes another decision), and the real decisions
    after it are still answered, each once."""
    node._on_own_frame(serialize_detector_frame(frame("int3", 30.0, due=True, decision_id=10**9)))
    real = serialize_detector_frame(frame("int3", 31.0, due=True, decision_id=12))
    node._on_own_frame(real)
    node._on_own_frame(real)
    node._on_own_frame(serialize_detector_frame(frame("int3", 60.0, due=True, decision_id=13)))
    assert [p.decision_id for p in node.test_published] == [10**9, 12, 13]
