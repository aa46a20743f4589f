"""A controller node fed bad, late or missing detector data keeps answering by its documented rules.

One real `python -m tsc_ros.controller` process for int3 (rl, with a policy whose answer depends
on the neighbours int2 and int4), fed by this test in place of the sim node: the test publishes
DetectorFrames on /int2, /int3 and /int4/detectors and reads the GreenPlans on /int3/green_plan.
Each expected plan is what `RLController.plan` gives for the frames the stale rule of
tsc_ros.controller says the node may use (its docstring: a neighbour frame whose stamp differs from
the own frame's by more than stale_after_s counts as absent; the node waits at most
neighbour_wait_s for neighbours that are behind). The frames are chosen so that the answer with
the neighbours differs from the answer without them, so each check can fail.

Proved, in one process lifetime:
- fresh neighbours are used;
- dropped neighbours (last frame 100 s old): the node waits neighbour_wait_s, then answers
  without them;
- neighbours 1 s behind (within stale_after_s): waited for, then used;
- delayed neighbours (arriving only after the answer): the node answers without them once
  neighbour_wait_s is over and does not answer the decision again when they arrive;
- neighbours stamped 10 s ahead: absent, answered at once;
- a neighbour frame of the wrong length (not the neighbour's lanes): that neighbour is absent,
  the other one is used, and the node logs it;
- an own frame of the wrong length claiming a decision: not answered, logged;
- bytes that are not a message on a detector topic: ignored;
- afterwards the node still answers, and stops cleanly (exit 0) on SIGINT.
"""
from __future__ import annotations

import time

import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.executors import SingleThreadedExecutor

from fault_helpers import corridor_network, make_policy, start_controller, synthetic_frame, wait_until
from msgs_py.ros_codec import (DETECTOR_QOS, PLAN_QOS, decode_green_plan, detectors_topic, green_plan_topic,
                               serialize_detector_frame)
from tsc_ros.rl_decision import RLController, load_policy_for

IDENT, NEIGHBOURS = "int3", ("int2", "int4")
WAIT_S, STALE_S = 0.5, 2.0


class Feed:
    """The test's stand-in for the sim node: detector publishers and a plan subscription."""

    def __init__(self):
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node("test_detector_feed", context=self.context)
        self.pubs = {i: self.node.create_publisher(DiagnosticArray, detectors_topic(i), DETECTOR_QOS)
                     for i in (IDENT, *NEIGHBOURS)}
        self.plans: list[tuple[float, object]] = []
        self.node.create_subscription(DiagnosticArray, green_plan_topic(IDENT),
                                      lambda m: self.plans.append((time.monotonic(), decode_green_plan(m))), PLAN_QOS)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def connected(self) -> bool:
        self.executor.spin_once(timeout_sec=0.05)
        return (all(p.get_subscription_count() >= 1 for p in self.pubs.values())
                and self.node.count_publishers(green_plan_topic(IDENT)) >= 1)

    def send(self, frame) -> float:
        self.pubs[frame.intersection].publish(serialize_detector_frame(frame))
        return time.monotonic()

    def send_bytes(self, ident: str, data: bytes) -> None:
        self.pubs[ident].publish(data)

    def spin(self, seconds: float) -> None:
        deadline = time.monotonic() + seconds
        while (left := deadline - time.monotonic()) > 0:
            self.executor.spin_once(timeout_sec=min(left, 0.05))

    def plan_for(self, decision_id: int, timeout_s: float):
        """(arrival time, plan) of the first plan naming `decision_id`, or None."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for arrival, plan in self.plans:
                if plan.decision_id == decision_id:
                    return arrival, plan
            self.executor.spin_once(timeout_sec=0.05)
        return None

    def close(self) -> None:
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


def pick_seeds(reference: RLController, layouts):
    """Queue seeds for the three frames so that the answer with both neighbours, with int4 only
    and with none all differ (so each rule below changes the plan it checks)."""
    for seed in range(200):
        own = synthetic_frame(layouts[IDENT], 100, decision_id=1, due=True, seed=seed)
        n2 = synthetic_frame(layouts["int2"], 100, seed=seed + 1000)
        n4 = synthetic_frame(layouts["int4"], 100, seed=seed + 2000)
        both = reference.plan(own, {"int2": n2, "int4": n4}).green_s
        only4 = reference.plan(own, {"int4": n4}).green_s
        none = reference.plan(own, {}).green_s
        if len({both, only4, none}) == 3:
            return seed, seed + 1000, seed + 2000
    raise AssertionError("no frames found whose answer depends on the neighbours: the test policy is too flat")


@pytest.fixture
def setup(tmp_path, ros_domain_id, corridor_bundles):
    network = corridor_network()
    policy_dir = make_policy(tmp_path / "policy", seed=4)
    reference = RLController(network.layouts[IDENT], load_policy_for(network, policy_dir))
    controller = start_controller(tmp_path, ros_domain_id, IDENT, f"bundle:={corridor_bundles()}", "controller:=rl",
                                  f"policy:={policy_dir}", f"neighbour_wait_s:={WAIT_S}",
                                  f"stale_after_s:={STALE_S}")
    feed = Feed()
    try:
        yield network.layouts, reference, controller, feed
    finally:
        feed.close()
        controller.stop()


def test_controller_follows_the_stale_rule_and_survives_bad_frames(setup):
    layouts, reference, controller, feed = setup
    own_seed, seed2, seed4 = pick_seeds(reference, layouts)
    assert wait_until(feed.connected, 40.0), controller.describe()

    def frames(t, d, own_kw=None):
        own = synthetic_frame(layouts[IDENT], t, decision_id=d, due=True, seed=own_seed, **(own_kw or {}))
        return own, synthetic_frame(layouts["int2"], t, seed=seed2), synthetic_frame(layouts["int4"], t, seed=seed4)

    def expect(own, neighbours):
        return reference.plan(own, neighbours)

    def answer(d, timeout_s=30.0):
        got = feed.plan_for(d, timeout_s)
        assert got is not None, f"no plan for decision {d}:\n{controller.describe()}"
        return got

    # 1. fresh neighbours are used
    own, n2, n4 = frames(100, 1)
    feed.send(n2), feed.send(n4)
    feed.send(own)
    _, plan = answer(1)
    assert plan == expect(own, {"int2": n2, "int4": n4})

    # 2. dropped: the neighbours' last frames are 100 s old; waited for, then absent
    own, _, _ = frames(200, 2)
    sent = feed.send(own)
    arrival, plan = answer(2)
    assert plan == expect(own, {}) and plan != expect(own, {"int2": n2, "int4": n4})
    assert arrival - sent >= WAIT_S - 0.1, arrival - sent      # it waited (load cannot shorten that)

    # 3. one second behind, within stale_after_s: waited for, then used
    own, _, _ = frames(300, 3)
    n2, n4 = (synthetic_frame(layouts[i], 299, seed=s) for i, s in (("int2", seed2), ("int4", seed4)))
    feed.send(n2), feed.send(n4)
    feed.send(own)
    _, plan = answer(3)
    assert plan == expect(own, {"int2": n2, "int4": n4})

    # 4. delayed past neighbour_wait_s: answered without them, and not again when they arrive
    own, n2, n4 = frames(400, 4)
    feed.send(own)
    _, plan = answer(4)
    assert plan == expect(own, {}), plan
    feed.send(n2), feed.send(n4)                     # only now, after the answer
    feed.spin(1.0)
    assert [p for _, p in feed.plans if p.decision_id == 4] == [plan]

    # 5. stamped 10 s ahead of the own frame: absent
    own, _, _ = frames(500, 5)
    n2, n4 = (synthetic_frame(layouts[i], 510, seed=s) for i, s in (("int2", seed2), ("int4", seed4)))
    feed.send(n2), feed.send(n4)
    feed.send(own)
    _, plan = answer(5)
    assert plan == expect(own, {})

    # 6. a neighbour frame of the wrong length: that neighbour is absent, the other one used
    own, _, n4 = frames(600, 6)
    bad2 = synthetic_frame(layouts["int2"], 600, seed=seed2, n_lanes=2)
    feed.send(bad2), feed.send(n4)
    feed.send(own)
    _, plan = answer(6)
    assert plan == expect(own, {"int4": n4})
    assert wait_until(lambda: f"malformed frame on {detectors_topic('int2')}" in controller.stderr(), 5.0), \
        controller.describe()

    # 7. an own frame of the wrong length claiming a decision: not answered, logged; garbage ignored
    bad_own = synthetic_frame(layouts[IDENT], 700, decision_id=7, due=True, seed=own_seed, n_lanes=3)
    feed.send(bad_own)
    for ident in (IDENT, "int2"):
        feed.send_bytes(ident, b"\x00\x01\x00\x00" + b"\xff" * 40)
    assert feed.plan_for(7, 1.5) is None, "a frame of the wrong length was answered"
    log = controller.stderr()
    assert f"malformed frame on {detectors_topic(IDENT)}" in log and "lanes" in log, controller.describe()

    # 8. still answering, with fresh neighbours used again
    own, n2, n4 = frames(800, 8)
    feed.send(n2), feed.send(n4)
    feed.send(own)
    _, plan = answer(8)
    assert plan == expect(own, {"int2": n2, "int4": n4})

    assert controller.running(), controller.describe()
    assert controller.stop() == 0, controller.describe()
    assert "Traceback" not in controller.stderr(), controller.describe()
