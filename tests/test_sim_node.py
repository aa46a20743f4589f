"""The sim node against rogue controllers (in-process, real DDS on loopback): whatever arrives on
/<id>/green_plan, the run goes on, each rejection is counted by kind, and in lockstep only the
first plan the executor takes for an awaited decision counts."""
import math

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.experimental import EventsExecutor
from rclpy.node import Node

from msgs_py.messages import GreenPlan
from msgs_py.ros_codec import (DETECTOR_QOS, PLAN_QOS, decode_detector_frame, detectors_topic,
                               encode_green_plan, green_plan_topic)
from sim_node.node import SimNode


class RogueControllers(Node):
    """One node playing every controller: subscribes what the real ones would (so the sim
    node's handshake passes) and answers each decision in its intersection's way."""

    def __init__(self, layouts, behaviour, **options):
        super().__init__("rogue_controllers", **options)
        self.behaviour = behaviour
        self.pubs = {i: self.create_publisher(DiagnosticArray, green_plan_topic(i), PLAN_QOS) for i in layouts}
        for ident, layout in layouts.items():
            self.create_subscription(DiagnosticArray, detectors_topic(ident),
                                     lambda msg, i=ident: self.on_frame(i, msg), DETECTOR_QOS)
            for n in layout.neighbours:
                self.create_subscription(DiagnosticArray, detectors_topic(n), lambda msg: None, DETECTOR_QOS)

    def on_frame(self, ident, msg):
        frame = decode_detector_frame(msg)
        if not frame.decision_due:
            return
        plan = GreenPlan(ident, frame.stamp_s, frame.decision_id, frame.next_phase_index,
                         frame.green_s[frame.next_phase_index], 0.0, "rogue")
        kind = self.behaviour[ident]
        if kind == "wrong_topic":
            plan = GreenPlan("int4", *list(plan.__dict__.values())[1:])
        if kind == "nan":
            plan = GreenPlan(ident, plan.stamp_s, plan.decision_id, plan.phase_index, math.nan)
        msg = encode_green_plan(plan)
        if kind == "malformed":
            msg.status[0].name = "detectors"
        self.pubs[ident].publish(msg)
        if kind == "twice":
            self.pubs[ident].publish(msg)


def test_lockstep_sim_node_counts_every_kind_of_bad_plan_and_keeps_going():
    context = rclpy.Context()
    rclpy.init(context=context, args=["--ros-args", "-p", "duration:=100", "-p", "plan_timeout_s:=0.3",
                                      "-p", "handshake_timeout_s:=20", "-p", "metrics_period_s:=0"])
    behaviour = {"int1": "good", "int2": "twice", "int3": "wrong_topic", "int4": "malformed", "int5": "nan"}
    sim = rogue = executor = None
    try:
        sim = SimNode(context=context)
        rogue = RogueControllers(sim.layouts, behaviour, context=context)
        executor = EventsExecutor(context=context)
        executor.add_node(sim)
        executor.add_node(rogue)
        report = sim.run(executor)
        executors = sim.sim.executors
    finally:
        if executor is not None:
            executor.shutdown()
        for node in (sim, rogue):
            if node is not None:
                node.destroy_node()
        rclpy.try_shutdown(context=context)

    rejected = report["rejected_plans"]
    assert set(rejected) == {"duplicate", "wrong_topic", "malformed", "non_finite"}, rejected
    assert executors["int1"].misses == 0 and executors["int2"].misses == 0
    for ident in ("int3", "int4", "int5"):             # never a usable plan: every green fell back
        assert executors[ident].misses >= executors[ident].decisions - 1 > 0
    # a timeout wherever no plan the executor takes arrived (a refused plan does not end the wait);
    # a timed-out decision at the very end may not have become a miss yet
    silent = ("int3", "int4", "int5")
    assert sum(executors[i].misses for i in silent) <= report["plan_timeouts"] \
        <= sum(executors[i].decisions for i in silent)
    assert report["missed_decisions"] == sum(e.misses for e in executors.values())
    assert report["completed"] > 0
