"""Replay a recorded run: publish its topics again, or check a controller against it.

Details: docs/internals.md, "Module notes", `sim_node/replay.py`."""
from __future__ import annotations

import argparse
import sys
import time
from collections import defaultdict
from collections.abc import Iterable, Mapping

from msgs_py.bag import Bag, BagError, replay_qos
from msgs_py.messages import DetectorFrame, GreenPlan, MessageError
from tsc_ros.bundle import Bundle

_POLL_S = 0.01


class ReplayError(ValueError):
    """Bad input for a replay (the message names file, option or value)."""


# ---------------------------------------------------------------------------------------------
# What a bag holds, decoded
# ---------------------------------------------------------------------------------------------

def recorded_frames(bag: Bag) -> dict[float, dict[str, DetectorFrame]]:
    """Simulated second -> intersection -> its recorded DetectorFrame."""
    from msgs_py.ros_codec import deserialize_detector_frame
    topics = [t for t in bag.topics if t.endswith("/detectors")]
    seconds: dict[float, dict[str, DetectorFrame]] = defaultdict(dict)
    for topic, _, data in bag.messages(topics):
        try:
            frame = deserialize_detector_frame(data)
        except MessageError as error:
            raise ReplayError(f"{bag.path}: a message on {topic} is not a detector frame: {error}") from None
        seconds[frame.stamp_s][frame.intersection] = frame
    return dict(seconds)


def decode_plan(data: bytes) -> GreenPlan:
    from msgs_py.ros_codec import deserialize_green_plan
    return deserialize_green_plan(data)


def plan_source(bag: Bag) -> str:
    """Which recorded plans say what ran: ``plan_taken`` (a ROS run's bag: the plans the sim node's
    executors took, whatever else was published) or ``green_plan`` (a bag without them, an offline
    run's: the plans its own controllers gave the executors, the first per decision)."""
    return "plan_taken" if any(t.endswith("/plan_taken") and info.count for t, info in bag.topics.items()) \
        else "green_plan"


def recorded_plans(bag: Bag) -> dict[tuple[str, int], GreenPlan]:
    """(intersection, decision id) -> the recorded plan that ran for it (`plan_source`): the
    executor's, else the first recorded plan naming it."""
    plans: dict[tuple[str, int], GreenPlan] = {}
    source = "/" + plan_source(bag)
    for topic, _, data in bag.messages([t for t in bag.topics if t.endswith(source)]):
        try:
            plan = decode_plan(data)
        except MessageError as error:
            raise ReplayError(f"{bag.path}: a message on {topic} is not a green plan: {error}") from None
        plans.setdefault((plan.intersection, plan.decision_id), plan)
    return plans


def plan_differences(recorded: Mapping[tuple[str, int], GreenPlan], produced: Mapping[tuple[str, int], GreenPlan],
                     intersections: Iterable[str]) -> list[str]:
    """Where `produced` differs from `recorded` for the decisions of `intersections`, in words."""
    out = []
    intersections = set(intersections)
    keys = sorted({k for k in (*recorded, *produced) if k[0] in intersections})
    for ident, decision in keys:
        a, b = recorded.get((ident, decision)), produced.get((ident, decision))
        where = f"{ident} decision {decision}"
        if a is None:
            out.append(f"{where} at {b.stamp_s:g} s: no recorded plan; got phase {b.phase_index} green {b.green_s!r} s")
        elif b is None:
            out.append(f"{where} at {a.stamp_s:g} s: recorded phase {a.phase_index} green {a.green_s!r} s; no plan")
        elif (a.phase_index, a.green_s, a.delta_s) != (b.phase_index, b.green_s, b.delta_s):
            out.append(f"{where} at {a.stamp_s:g} s: recorded phase {a.phase_index} green {a.green_s!r} s "
                       f"(delta {a.delta_s!r}), got phase {b.phase_index} green {b.green_s!r} s (delta {b.delta_s!r})")
    return out


def report(differences: list[str], compared: int, intersections: Iterable[str], what: str) -> int:
    for line in differences:
        print(line)
    print(f"{what}: {compared} recorded decisions of {', '.join(sorted(intersections))} compared, "
          f"{len(differences)} differences")
    return 1 if differences else 0


# ---------------------------------------------------------------------------------------------
# --check: a controller in this process
# ---------------------------------------------------------------------------------------------

def check(bag: Bag, kind: str, bundle: Bundle, policy: str | None) -> int:
    from tsc_ros.bundle import build_controller
    from tsc_ros.decision import given_frames

    seconds = recorded_frames(bag)
    ids = sorted({i for frames in seconds.values() for i in frames})
    built = {i: build_controller(bundle, i, kind, policy) for i in ids}
    produced: dict[tuple[str, int], GreenPlan] = {}
    for stamp in sorted(seconds):
        frames = seconds[stamp]
        for ident, frame in frames.items():
            if frame.decision_due:
                layout, controller = built[ident]
                plan = controller.plan(frame, given_frames(layout, controller, frames))
                if plan is not None:
                    produced.setdefault((ident, frame.decision_id), plan)
    recorded = recorded_plans(bag)
    compared = sum(1 for k in recorded if k[0] in built)
    if plan_source(bag) == "plan_taken":
        # what ran is the reference: a decision nothing ran for (missed) has nothing to compare
        produced = {k: v for k, v in produced.items() if k in recorded}
    return report(plan_differences(recorded, produced, ids), compared, ids,
                  f"check {kind} against the {plan_source(bag)} plans of {bag.path.name}")


# ---------------------------------------------------------------------------------------------
# Play (and --compare) on ROS
# ---------------------------------------------------------------------------------------------

def play(bag: Bag, topics: list[str], rate: float, wait_s: float, compare: bool, plan_timeout_s: float,
         domain: int | None) -> int:
    from tsc_ros.ros_environment import apply_ros_environment
    apply_ros_environment(domain)
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.experimental import EventsExecutor
    from rclpy.task import Future
    from rosgraph_msgs.msg import Clock

    from msgs_py.ros_codec import CLOCK_TOPIC, PLAN_INBOX_QOS, deserialize_detector_frame
    from tsc_ros.ros_teardown import close_node

    rclpy.init()
    node = rclpy.create_node("replay")
    executor = EventsExecutor()
    executor.add_node(node)
    never = Future()
    try:
        # a namespaced run's bag holds /<namespace>/clock (bringup --namespace): the same message
        pubs = {t: node.create_publisher(Clock if t == CLOCK_TOPIC or t.endswith("/clock") else DiagnosticArray, t,
                                         replay_qos(bag.topics[t].offered_qos_profiles)) for t in topics}
        produced: dict[tuple[str, int], GreenPlan] = {}
        awaited: dict[tuple[str, int], bool] = {}
        plan_subs = {}
        if compare:
            def on_plan(raw: bytes) -> None:
                try:
                    plan = decode_plan(raw)
                except MessageError:
                    return
                produced.setdefault((plan.intersection, plan.decision_id), plan)
            for t in bag.topics:
                if t.endswith("/green_plan"):
                    plan_subs[t.rsplit("/", 2)[-2]] = node.create_subscription(
                        DiagnosticArray, t, on_plan, PLAN_INBOX_QOS, raw=True)
        detector_pubs = {t: p for t, p in pubs.items() if t.endswith("/detectors")}
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline:
            # someone listens (with --compare: a controller answers), and every subscription the
            # graph knows of on a detectors topic has matched
            if compare:
                ready = any(s.get_publisher_count() > 0 for s in plan_subs.values())
            else:
                ready = any(p.get_subscription_count() > 0 for p in detector_pubs.values())
            if ready and all(p.get_subscription_count() >= node.count_subscribers(t)
                             for t, p in detector_pubs.items()):
                break
            executor.spin_until_future_complete(never, timeout_sec=_POLL_S)
        live = sorted(i for i, s in plan_subs.items() if s.get_publisher_count() > 0)
        if compare and not live:
            print(f"error: no controller publishes on any /<id>/green_plan within --wait {wait_s:g} s",
                  file=sys.stderr)
            return 2
        if compare:
            print(f"comparing the plans of {', '.join(live)} with {bag.path.name}", flush=True)
        start_wall, first_ns, sent = time.monotonic(), None, 0
        for topic, log_ns, data in bag.messages(topics):
            first_ns = log_ns if first_ns is None else first_ns
            if rate > 0:
                due = start_wall + (log_ns - first_ns) / 1e9 / rate
                while (remaining := due - time.monotonic()) > 0:
                    executor.spin_until_future_complete(never, timeout_sec=remaining)
            pubs[topic].publish(data)
            sent += 1
            if compare and topic.endswith("/detectors") and b"true" in data:
                frame = deserialize_detector_frame(data)
                if frame.decision_due and frame.intersection in live:
                    key = (frame.intersection, frame.decision_id)
                    awaited[key] = True
                    stop = time.monotonic() + plan_timeout_s
                    while key not in produced and time.monotonic() < stop:
                        executor.spin_until_future_complete(never, timeout_sec=_POLL_S)
            else:
                executor.spin_until_future_complete(never, timeout_sec=0.0)
        print(f"played {sent} messages on {len(topics)} topics from {bag.path.name}", flush=True)
        if not compare:
            return 0
        executor.spin_until_future_complete(never, timeout_sec=0.5)     # late plans
        recorded = recorded_plans(bag)
        compared = sum(1 for k in recorded if k[0] in live)
        return report(plan_differences(recorded, produced, live), compared, live,
                      f"compare live controllers with {bag.path.name}")
    finally:
        close_node(executor, node)


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m sim_node.replay", description=__doc__.split("\n\n")[0])
    ap.add_argument("bag", help="an MCAP bag recorded by bringup or trainer.evaluate --record")
    ap.add_argument("--rate", type=float, default=1.0, metavar="X",
                    help="recorded (simulated) seconds per wall second (default 1; 0: as fast as possible)")
    ap.add_argument("--topics", nargs="+", default=None, metavar="T", help="play only these topics")
    ap.add_argument("--wait", type=float, default=10.0, metavar="S",
                    help="wall s to wait for subscribers (and, with --compare, controllers) before playing")
    ap.add_argument("--compare", action="store_true", help="compare the plans of running controller nodes")
    ap.add_argument("--plan-timeout", type=float, default=2.0, metavar="S",
                    help="--compare: wall s to wait for a due plan")
    ap.add_argument("--check", default=None, metavar="KIND", help="compare a controller of KIND, in this process")
    ap.add_argument("--policy", default=None, metavar="DIR", help="--check rl: the policy artifact")
    ap.add_argument("--config", default=None, help="--check: corridor YAML (default: the bag's)")
    ap.add_argument("--scenario", default=None, help="--check: start plan scenario (default: the bag's)")
    ap.add_argument("--network", default=None, metavar="FILE", help="--check: network description")
    ap.add_argument("--bundle", default=None, metavar="DIR", help="--check: the controller bundle (instead of "
                                                                  "--config, --scenario and --network)")
    ap.add_argument("--domain", type=int, default=None, metavar="N", help="ROS domain id")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        bag = Bag(args.bag)
        if args.rate < 0:
            raise ReplayError(f"--rate {args.rate:g}: must be >= 0")
        if args.check is not None:
            from tsc_ros.bundle import read_bundle
            from tsc_ros.plans import NODE_CONTROLLERS, parse_actuation

            from .bundle import network_bundle
            from .config import load_config
            from .road_network import cached_network, read_network
            if args.check not in NODE_CONTROLLERS:
                raise ReplayError(f"--check {args.check!r}: not one of {', '.join(NODE_CONTROLLERS)}")
            info = bag.run_info
            policy = args.policy or (info.get("policy") if args.check == info.get("controller") else None) or None
            try:
                if args.bundle:
                    bundle = read_bundle(args.bundle)
                else:
                    cfg = load_config(args.config or info.get("config") or "corridor.yaml")
                    scenario = cfg.scenario(args.scenario or info.get("scenario") or None, "--scenario")
                    begin = info.get("begin") or None if scenario == info.get("scenario") else None
                    # the recorded signals' actuation: an rl policy trained with another is refused
                    actuation = parse_actuation(info.get("actuation", ""), "the bag's actuation")
                    network = read_network(args.network, cfg) if args.network else cached_network(cfg)
                    bundle = network_bundle(network, scenario, begin, None, actuation)
                return check(bag, args.check, bundle, policy)
            except ValueError as error:       # ConfigError included
                raise ReplayError(str(error)) from None
        topics = bag.check_topics(args.topics) if args.topics else list(bag.topics)
        if args.compare:
            topics = [t for t in topics if not t.endswith(("/green_plan", "/plan_taken"))]
        return play(bag, topics, args.rate, args.wait, args.compare, args.plan_timeout, args.domain)
    except (BagError, ReplayError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
