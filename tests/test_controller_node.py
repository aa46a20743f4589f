"""The controller node's answering rules, driven in-process by serialized frames: which neighbour
frames a controller sees (the stale rule), the bounded wait for a neighbour's frame of the same
second, one answer per decision, and malformed or missing data never stopping the node. Plans
go out through the node's real publisher and are read back from /int3/green_plan by a
subscription in the same process; the lifecycle transitions are the node's own."""
import time

import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.experimental import EventsExecutor
from rclpy.lifecycle import TransitionCallbackReturn
from rclpy.parameter import Parameter

from msgs_py.messages import DetectorFrame, GreenPlan
from msgs_py.ros_codec import (DETECTOR_QOS, PLAN_QOS, decode_green_plan, detectors_topic, green_plan_topic,
                               serialize_detector_frame)
from sim_node.config import load_config
from sim_node.network import load_network
from sim_node.parameters import reads_by_intersection
from tsc_ros.bundle import build_controller, read_bundle
from tsc_ros.controller import ControllerNode
from tsc_ros.decision import watched
from tsc_ros.plans import NODE_CONTROLLERS

NETWORK = load_network(load_config("corridor.yaml"))
LAYOUTS = NETWORK.layouts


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
    """Stands in for the controller object: records what it was given and answers. It reads
    its neighbours (no `reads_neighbours` attribute: the default), as an rl controller does."""

    name = "recorder"

    def __init__(self):
        self.calls: list[tuple[DetectorFrame, dict]] = []

    def plan(self, own, neighbours):
        self.calls.append((own, dict(neighbours)))
        return GreenPlan(own.intersection, own.stamp_s, own.decision_id, own.next_phase_index, 20.0)


WAIT_S = 20.0       # a bound for a loaded machine, not a measured duration


class Plans:
    """What arrives on /int3/green_plan, read by a subscription of another node in the context."""

    def __init__(self, context):
        self.node = rclpy.create_node("plan_probe", context=context)
        self.received: list[GreenPlan] = []
        self.node.create_subscription(DiagnosticArray, green_plan_topic("int3"),
                                      lambda msg: self.received.append(decode_green_plan(msg)), PLAN_QOS)
        self.executor = rclpy.executors.SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)

    def ids(self, expect: int) -> list[int]:
        """Decision ids of the plans received, once `expect` have come (or WAIT_S passed), and
        whatever else comes in the next 0.3 s (a duplicate would)."""
        deadline = time.monotonic() + WAIT_S
        while len(self.received) < expect and time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.05)
        settle = time.monotonic() + 0.3
        while time.monotonic() < settle:
            self.executor.spin_once(timeout_sec=0.05)
        return [p.decision_id for p in self.received]


@pytest.fixture
def node(corridor_bundle):
    context = rclpy.Context()
    rclpy.init(context=context, args=["--ros-args", "-r", "__ns:=/int3", "-p", "intersection:=int3",
                                      "-p", f"bundle:={corridor_bundle}",
                                      "-p", "stale_after_s:=2.0", "-p", "neighbour_wait_s:=0.2",
                                      "-p", f"plan_match_wait_s:={WAIT_S}"])
    controller = ControllerNode(context=context)
    plans = Plans(context)
    try:
        assert controller.state == "unconfigured" and not controller.active
        assert controller.trigger_configure() == TransitionCallbackReturn.SUCCESS
        assert controller.trigger_activate() == TransitionCallbackReturn.SUCCESS
        assert controller.state == "active"
        recorder = Recorder()
        controller._install("recorder", read_bundle(corridor_bundle), controller.layout, recorder)   # subscribed to int2, int4
        controller.test_recorder, controller.test_plans = recorder, plans
        yield controller
    finally:
        plans.executor.shutdown()
        plans.node.destroy_node()
        controller.destroy_node()
        rclpy.try_shutdown(context=context)


@pytest.mark.parametrize("kind", NODE_CONTROLLERS)
def test_each_controller_kind_reads_what_the_sim_node_assumes_by_default(kind, corridor_bundle):
    """A node subscribes to the frames its controller reads (`watched`), and a sim node started
    without `reads` sends and awaits exactly those: the neighbours' for rl (the shipped policy
    sees its neighbours), none for fixed time and MaxPressure, which decide from their own."""
    assumed = reads_by_intersection({}, {i: l.neighbours for i, l in LAYOUTS.items()}, kind)
    for ident in LAYOUTS:
        layout, controller = build_controller(read_bundle(corridor_bundle), ident, kind)
        assert set(watched(layout, controller)) == assumed[ident]
        assert bool(assumed[ident]) == (kind == "rl")


def test_a_fixed_time_node_subscribes_to_its_own_frame_alone_and_answers_at_once(corridor_bundle):
    """Fixed time reads nothing of its neighbours: no subscription to their topics, and a due
    decision answered on its own frame, without waiting for neighbour frames of that second
    even though the neighbours' topics have a publisher."""
    context = rclpy.Context()
    rclpy.init(context=context, args=["--ros-args", "-r", "__ns:=/int3", "-p", "intersection:=int3",
                                      "-p", f"bundle:={corridor_bundle}",
                                      "-p", "neighbour_wait_s:=5.0", "-p", f"plan_match_wait_s:={WAIT_S}"])
    node = ControllerNode(context=context)
    plans = Plans(context)
    helper = rclpy.create_node("test_detectors_publisher", context=context)
    try:
        for n in ("int2", "int4"):
            helper.create_publisher(DiagnosticArray, detectors_topic(n), DETECTOR_QOS)
        assert node.trigger_configure() == TransitionCallbackReturn.SUCCESS
        assert node.trigger_activate() == TransitionCallbackReturn.SUCCESS
        assert node.controller.name == "fixed" and node.watched == ()
        assert helper.count_subscribers(detectors_topic("int2")) == 0
        assert helper.count_subscribers(detectors_topic("int3")) == 1
        node._on_own_frame(serialize_detector_frame(frame("int3", 50.0, due=True, decision_id=4)))
        assert node.answered == 1                   # at once: nothing awaited
        assert plans.ids(1) == [4]
    finally:
        plans.executor.shutdown()
        for n in (helper, plans.node, node):
            n.destroy_node()
        rclpy.try_shutdown(context=context)


def test_fresh_neighbour_frames_are_seen_and_stale_ones_are_absent(node):
    node._on_neighbour_frame("int2", serialize_detector_frame(frame("int2", 50.0)))
    node._on_neighbour_frame("int4", serialize_detector_frame(frame("int4", 47.0)))   # 3 s old
    node._on_own_frame(serialize_detector_frame(frame("int3", 50.0, due=True, decision_id=7)))
    [(own, neighbours)] = node.test_recorder.calls
    assert own.decision_id == 7
    assert set(neighbours) == {"int2"}
    assert neighbours["int2"] == frame("int2", 50.0)
    assert node.test_plans.ids(1) == [7]


def test_a_neighbour_frame_2_s_apart_still_counts(node):
    node._on_neighbour_frame("int2", serialize_detector_frame(frame("int2", 48.0)))
    node._on_neighbour_frame("int4", serialize_detector_frame(frame("int4", 52.0)))   # newer
    node._on_own_frame(serialize_detector_frame(frame("int3", 50.0, due=True)))
    [(_, neighbours)] = node.test_recorder.calls
    assert set(neighbours) == {"int2", "int4"}


def test_the_neighbour_frame_of_the_due_second_is_used_when_later_ones_are_in(node):
    """The lockstep sim node simulates on through the intergreen while a plan is owed, so a
    neighbour's frames of later seconds may be in before the controller answers: it answers from
    the frame of the due frame's second, as the offline run does; with none of that second, from
    the latest."""
    for t in (48.0, 49.0, 50.0, 51.0, 52.0):
        node._on_neighbour_frame("int2", serialize_detector_frame(frame("int2", t)))
    for t in (47.0, 49.0, 51.0):                   # int4 has no frame of second 50
        node._on_neighbour_frame("int4", serialize_detector_frame(frame("int4", t)))
    node._on_own_frame(serialize_detector_frame(frame("int3", 50.0, due=True, decision_id=12)))
    [(own, neighbours)] = node.test_recorder.calls
    assert own.stamp_s == 50.0
    assert neighbours["int2"] == frame("int2", 50.0)
    assert neighbours["int4"].stamp_s == 51.0
    assert node.test_plans.ids(1) == [12]


def test_each_decision_is_answered_once_and_frames_without_one_not_at_all(node):
    node._on_own_frame(serialize_detector_frame(frame("int3", 10.0)))
    due = serialize_detector_frame(frame("int3", 11.0, due=True, decision_id=3))
    node._on_own_frame(due)
    node._on_own_frame(due)
    assert node.test_plans.ids(1) == [3]


def test_malformed_and_missing_frames_never_stop_the_node(node):
    node._on_neighbour_frame("int2", b"\x00\x01\x00\x00garbage")
    node._on_own_frame(b"\x00\x01\x00\x00true but not a frame")       # passes the cheap filter
    assert node.answered == 0
    # no frame of int4 ever, no publisher of its topic: answered at once, without it
    node._on_own_frame(serialize_detector_frame(frame("int3", 20.0, due=True, decision_id=4)))
    [(_, neighbours)] = node.test_recorder.calls
    assert neighbours == {}
    assert node.test_plans.ids(1) == [4]


def test_a_controller_that_raises_costs_one_decision_not_the_node(node):
    class Broken:
        name = "broken"

        def plan(self, own, neighbours):
            raise ZeroDivisionError("bug")

    node.controller = Broken()
    node._on_own_frame(serialize_detector_frame(frame("int3", 30.0, due=True, decision_id=5)))
    assert node.answered == 0 and node.failed == 1
    node.controller = node.test_recorder
    node._on_own_frame(serialize_detector_frame(frame("int3", 31.0, due=True, decision_id=6)))
    assert node.test_plans.ids(1) == [6]


def test_a_live_neighbour_is_awaited_for_the_same_second_and_then_used(node):
    helper = rclpy.create_node("test_detectors_publisher", context=node.context)
    helper.create_publisher(DiagnosticArray, detectors_topic("int4"), DETECTOR_QOS)
    try:
        node._on_neighbour_frame("int2", serialize_detector_frame(frame("int2", 60.0)))
        node._on_neighbour_frame("int4", serialize_detector_frame(frame("int4", 59.0)))
        node._on_own_frame(serialize_detector_frame(frame("int3", 60.0, due=True, decision_id=8)))
        assert node.answered == 0                              # int4's frame of second 60 is due
        node._on_neighbour_frame("int4", serialize_detector_frame(frame("int4", 60.0)))
        [(_, neighbours)] = node.test_recorder.calls
        assert neighbours["int4"].stamp_s == 60.0 and set(neighbours) == {"int2", "int4"}
        assert node.test_plans.ids(1) == [8]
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
        assert node.answered == 0                       # int4 has a publisher: its frame of 70 is awaited
        while not node.answered and time.monotonic() - start < WAIT_S:
            executor.spin_once(timeout_sec=0.05)        # the wait timer fires in here
        waited = time.monotonic() - start
        [(_, neighbours)] = node.test_recorder.calls
        assert neighbours["int4"].stamp_s == 69.0       # 1 s old: fresh enough by the stale rule
        assert waited >= 0.15, waited                   # it did wait (a bound load cannot break)
        assert node.test_plans.ids(1) == [9]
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
    assert node.test_plans.ids(3) == [10**9, 12, 13]


def test_a_deactivated_node_answers_nothing_and_activate_answers_the_decision_due_then(node):
    assert node.trigger_deactivate() == TransitionCallbackReturn.SUCCESS
    assert node.state == "inactive" and node.count_publishers(green_plan_topic("int3")) == 0
    node._on_own_frame(serialize_detector_frame(frame("int3", 40.0, due=True, decision_id=20)))
    assert node.answered == 0 and node.test_recorder.calls == []
    assert node.trigger_activate() == TransitionCallbackReturn.SUCCESS
    assert node.test_plans.ids(1) == [20]          # due when it became active: answered at once
    node._on_own_frame(serialize_detector_frame(frame("int3", 41.0, due=True, decision_id=20)))
    assert node.test_plans.ids(1) == [20]          # and only once


def test_configure_checks_the_policy_and_shutdown_ends_in_finalized(node):
    assert node.trigger_deactivate() == TransitionCallbackReturn.SUCCESS
    assert node.trigger_cleanup() == TransitionCallbackReturn.SUCCESS
    assert node.state == "unconfigured" and node.controller is None
    assert node.count_subscribers(detectors_topic("int3")) == 0
    node.set_parameters([Parameter("policy", value="/nonexistent/policy"),
                         Parameter("controller", value="rl")])          # noted, not loaded yet
    assert node.trigger_configure() == TransitionCallbackReturn.FAILURE
    assert node.state == "unconfigured" and node.controller is None
    node.set_parameters([Parameter("controller", value="maxpressure")])
    assert node.trigger_configure() == TransitionCallbackReturn.SUCCESS
    assert node.state == "inactive" and node.controller.name == "maxpressure"
    assert node.count_subscribers(detectors_topic("int3")) == 1
    assert not node.finished.done()
    node.finalize()
    assert node.state == "finalized" and node.finished.done() and node.controller is None
    node.finalize()                                 # once finalized, nothing more happens
    assert node.state == "finalized"


def test_the_controller_nodes_of_one_process_share_one_clock_subscription(corridor_bundle):
    """bringup --controllers-per-process: the nodes of a process on simulated time follow /clock
    through one subscription (not one each), and each node's use_sim_time stays its own."""
    from rosgraph_msgs.msg import Clock as ClockMsg
    from builtin_interfaces.msg import Time as TimeMsg
    from msgs_py.ros_codec import CLOCK_QOS
    from tsc_ros.controller import share_sim_clock

    context = rclpy.Context()
    rclpy.init(context=context, args=["--ros-args", "-p", "use_sim_time:=true", "-p", f"bundle:={corridor_bundle}"])
    nodes = [ControllerNode(namespace=f"/int{k}", context=context) for k in (1, 2, 3)]
    wall = ControllerNode(namespace="/int4", context=context,
                          parameter_overrides=[Parameter("use_sim_time", value=False)])
    probe = rclpy.create_node("clock_probe", context=context,
                              parameter_overrides=[Parameter("use_sim_time", value=False)])
    clock_pub = probe.create_publisher(ClockMsg, "/clock", CLOCK_QOS)
    executor = EventsExecutor(context=context)
    try:
        assert probe.count_subscribers("/clock") == 3
        assert share_sim_clock([*nodes, wall]) is not None
        assert probe.count_subscribers("/clock") == 1
        for node in (*nodes, wall, probe):
            executor.add_node(node)

        def now_s(node) -> float:
            return node.get_clock().now().nanoseconds / 1e9

        def publish_until_seen(t_s: float, nodes_on_sim) -> None:
            deadline = time.monotonic() + WAIT_S
            while time.monotonic() < deadline:
                clock_pub.publish(ClockMsg(clock=TimeMsg(sec=int(t_s))))
                executor.spin_once(timeout_sec=0.05)
                if all(now_s(n) == t_s for n in nodes_on_sim):
                    return
            raise AssertionError(f"clocks at {[now_s(n) for n in nodes_on_sim]}, /clock at {t_s}")

        publish_until_seen(120.0, nodes)
        assert abs(now_s(wall) - time.time()) < 60.0         # the wall-time node stays on wall time
        # use_sim_time stays live per node: off, that node is on wall time; on, it follows /clock again
        nodes[1].set_parameters([Parameter("use_sim_time", value=False)])
        publish_until_seen(121.0, [nodes[0], nodes[2]])
        assert abs(now_s(nodes[1]) - time.time()) < 60.0
        nodes[1].set_parameters([Parameter("use_sim_time", value=True)])
        publish_until_seen(122.0, nodes)
        assert probe.count_subscribers("/clock") == 1
    finally:
        executor.shutdown()
        for node in (*nodes, wall, probe):
            node.destroy_node()
        rclpy.try_shutdown(context=context)
