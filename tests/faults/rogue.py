"""A rogue ROS node for the fault tests: bad GreenPlans and bad detector frames, on the real topics.

    python tests/faults/rogue.py [--plans int3,int2] [--answer int3] [--frames int2,int3] [--period S]

--plans: for every decision a listed intersection's sim node frame says is due, publish on its
/<id>/green_plan bad plans of --burst kinds (default 4), taking turns through every kind (NaN,
+inf, -inf, negative and huge greens, the wrong phase, another or an unknown intersection, a
future, a past and a negative decision id, a NaN stamp, a value that is not a number), and
bytes that are not a message, next to the real controller's answer (which of them the sim node
sees first is a race). A burst should stay within the sim node's plan inbox (KEEP_LAST 100): a
longer one can push the real answer out of the queue before it is read (a flood, not bad
content).

--answer: be the only controller of the listed intersections: for each decision publish every
bad kind above except the finite ones first, then the only plan that can be taken, a finite
green far out of range (-40 s for odd decision ids, 1e12 s for even ones), then both of those
again. One publisher keeps its order, so what the sim node sees is deterministic.

--takeover: for every decision a listed intersection's frame says is due, publish at once one
well-formed plan a real controller could have sent (the due phase, its maximum green, label
"rogue"): unsigned, or with --sign-with KEYFILE signed with that key (a wrong one). It also
watches /diagnostics and reports when the sim node first said WARN about unauthenticated plans of
that intersection after its first plan (`warn_after_s`, wall s).

--frames: every --period seconds, publish on each listed /<id>/detectors a frame of the wrong
length (two made-up lanes instead of the layout's) that claims a new decision is due, and bytes
that are not a message.

Prints "rogue ready" once its publishers exist, and at SIGINT one JSON line with what it sent
(and, with --takeover, `warn_after_s`).
Runs on the environment its parent gives it (tests start it with rosproc, loopback DDS).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

from msgs_py.messages import DetectorFrame, GreenPlan, MessageError
from msgs_py.plan_auth import read_plan_key, sign_plan
from msgs_py.ros_codec import (DETECTOR_QOS, DIAGNOSTICS_QOS, DIAGNOSTICS_TOPIC, PLAN_QOS, deserialize_detector_frame,
                               detectors_topic, encode_green_plan, green_plan_topic, serialize_detector_frame,
                               serialize_green_plan)
from sim_node.config import load_config
from sim_node.network import load_network

GARBAGE = b"\x00\x01\x00\x00" + b"\xff\xfe" * 20


def bad_plans(frame: DetectorFrame, others: list[str], answering: bool = False) -> list[tuple[str, DiagnosticArray]]:
    """(kind, message) for one due frame: every kind of bad plan (answering: the finite
    out-of-range greens last, the first of them the answer)."""
    ident, d, q, t = frame.intersection, frame.decision_id, frame.next_phase_index, frame.stamp_s
    n = len(frame.green_s)
    plan = lambda green, **kw: GreenPlan(**{"intersection": ident, "stamp_s": t, "decision_id": d,
                                            "phase_index": q, "green_s": green, "delta_s": 0.0,
                                            "controller": "rogue", **kw})
    finite = [("negative", encode_green_plan(plan(-40.0))), ("huge", encode_green_plan(plan(1e12)))]
    out = [("nan", encode_green_plan(plan(math.nan))),
           ("+inf", encode_green_plan(plan(math.inf))),
           ("-inf", encode_green_plan(plan(-math.inf))),
           ("out_of_order", encode_green_plan(plan(20.0, phase_index=(q + 1) % n))),
           ("wrong_intersection", encode_green_plan(plan(20.0, intersection=others[0]))),
           ("unknown_intersection", encode_green_plan(plan(20.0, intersection="int99"))),
           ("future_decision", encode_green_plan(plan(20.0, decision_id=d + 1000))),
           ("negative_decision", encode_green_plan(plan(20.0, decision_id=-5))),
           ("nan_stamp", encode_green_plan(plan(math.nan, stamp_s=math.nan)))]
    if d > 1:
        out.append(("past_decision", encode_green_plan(plan(20.0, decision_id=d - 1))))
    malformed = encode_green_plan(plan(20.0))
    for pair in malformed.status[0].values:
        if pair.key == "green_s":
            pair.value = "twenty"
    out.append(("malformed", malformed))
    if not answering:
        return finite + out
    if d % 2 == 0:
        finite.reverse()
    return out + finite + finite


def wrong_length_frame(ident: str, n_phases: int, k: int, stamp_s: float) -> DetectorFrame:
    return DetectorFrame(intersection=ident, stamp_s=stamp_s, phase_index=0, interval="green", elapsed_s=10.0,
                         decision_due=True, decision_id=1_000_000 + k, next_phase_index=1 % n_phases,
                         green_s=(20.0,) * n_phases, lane_ids=("bogus_0", "bogus_1"), counts=(5, 7),
                         halting=(2, 3), speeds_mps=(1.0, 0.5), departures=(0, 0))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="corridor.yaml")
    ap.add_argument("--plans", default="", help="comma-separated intersections to send bad plans to")
    ap.add_argument("--answer", default="", help="comma-separated intersections to be the only controller of")
    ap.add_argument("--takeover", default="", help="comma-separated intersections to answer with well-formed plans")
    ap.add_argument("--sign-with", default=None, metavar="KEYFILE", help="--takeover: sign with this (wrong) key")
    ap.add_argument("--frames", default="", help="comma-separated intersections to send bad frames as")
    ap.add_argument("--period", type=float, default=0.2, help="seconds between bad frames")
    ap.add_argument("--burst", type=int, default=4, help="--plans: bad plans per decision")
    args = ap.parse_args(argv)
    network = load_network(load_config(args.config))
    ids = list(network.layouts)
    answer_ids = [i for i in args.answer.split(",") if i]
    takeover_ids = [i for i in args.takeover.split(",") if i]
    wrong_key = read_plan_key(args.sign_with) if args.sign_with else None
    plan_ids = [i for i in args.plans.split(",") if i] + answer_ids + takeover_ids
    frame_ids = [i for i in args.frames.split(",") if i]
    sent: dict[str, int] = {}
    rclpy.init()
    node = rclpy.create_node("rogue")
    plan_pubs = {i: node.create_publisher(DiagnosticArray, green_plan_topic(i), PLAN_QOS) for i in plan_ids}
    frame_pubs = {i: node.create_publisher(DiagnosticArray, detectors_topic(i), DETECTOR_QOS) for i in frame_ids}
    handled: dict[str, int] = {}
    turn: dict[str, int] = {}
    latest_stamp = {"t": 0.0}

    def on_frame(ident: str, raw: bytes) -> None:
        try:
            frame = deserialize_detector_frame(raw)
        except MessageError:
            return                       # our own garbage
        if frame.lane_ids != network.layouts[ident].in_lanes:
            return                       # our own wrong-length frames
        latest_stamp["t"] = max(latest_stamp["t"], frame.stamp_s)
        if ident not in plan_pubs or not frame.decision_due or frame.decision_id <= handled.get(ident, 0):
            return
        handled[ident] = frame.decision_id
        if ident in takeover_ids:
            phase = network.layouts[ident].phases[frame.next_phase_index]
            plan = GreenPlan(intersection=ident, stamp_s=frame.stamp_s, decision_id=frame.decision_id,
                             phase_index=frame.next_phase_index, green_s=float(phase.max_green_s), delta_s=0.0,
                             controller="rogue")
            if wrong_key is not None:
                plan = sign_plan(plan, wrong_key)
            plan_pubs[ident].publish(serialize_green_plan(plan))
            watch.setdefault("first_plan_at", time.monotonic())
            sent["takeover"] = sent.get("takeover", 0) + 1
            return
        plan_pubs[ident].publish(GARBAGE)
        sent["garbage"] = sent.get("garbage", 0) + 1
        battery = bad_plans(frame, [i for i in ids if i != ident], answering=ident in answer_ids)
        if ident not in answer_ids:
            start = turn.get(ident, 0)
            turn[ident] = start + args.burst
            battery = [battery[(start + k) % len(battery)] for k in range(args.burst)]
        for kind, msg in battery:
            plan_pubs[ident].publish(msg)
            sent[kind] = sent.get(kind, 0) + 1

    # an rl controller also reads its neighbours' frames (the sim node's handshake counts on it in an
    # rl run; in a fixed-time one they are more subscriptions than it waits for, which it accepts)
    neighbours = {n for i in answer_ids for n in network.layouts[i].neighbours}
    for ident in sorted(set(plan_ids) | set(frame_ids) | neighbours):
        node.create_subscription(DiagnosticArray, detectors_topic(ident),
                                 lambda raw, i=ident: on_frame(i, raw), DETECTOR_QOS, raw=True)
    counter = {"k": 0}
    watch: dict[str, float] = {}

    def on_health(msg: DiagnosticArray) -> None:
        # the sim node's per-intersection status saying it refused plans it could not authenticate
        if "first_plan_at" not in watch or "warned_at" in watch:
            return
        for status in msg.status:
            if (status.name in {f"sim_node: {i} controller" for i in takeover_ids}
                    and status.level == DiagnosticStatus.WARN and "unauthenticated" in status.message):
                watch["warned_at"] = time.monotonic()

    if takeover_ids:
        node.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, on_health, DIAGNOSTICS_QOS)

    def send_frames() -> None:
        counter["k"] += 1
        for ident, pub in frame_pubs.items():
            frame = wrong_length_frame(ident, len(network.layouts[ident].phases), counter["k"], latest_stamp["t"])
            pub.publish(serialize_detector_frame(frame))
            pub.publish(GARBAGE)
            sent["wrong_length_frame"] = sent.get("wrong_length_frame", 0) + 1

    if frame_pubs:
        node.create_timer(args.period, send_frames)
    print("rogue ready", flush=True)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        while rclpy.ok():
            executor.spin_once(timeout_sec=0.2)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        out = {"sent": sent}
        if takeover_ids:
            out["warn_after_s"] = (watch["warned_at"] - watch["first_plan_at"]) if "warned_at" in watch else None
        print(json.dumps(out), flush=True)
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
