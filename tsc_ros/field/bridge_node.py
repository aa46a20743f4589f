"""The ROS field bridge node of one intersection: the controller node's green plans become NTCIP
1202 phase control on the intersection's signal controller (ASC), and the ASC's phase status and
detectors become the DetectorFrames the controller consumes, so the controller node is unchanged.

    python -m tsc_ros.field.bridge_node --ros-args -r __ns:=/int1 -p bundle:=DIR \
        -p asc_file:=field.yaml -p controller:=maxpressure [-p tick:=clock|wall]

Topics: publishes /<id>/detectors (the frame of each second, built from what the ASC answered),
subscribes /<id>/green_plan, and with `tick: clock` (a simulation) /clock, one cycle per
simulated second; with `tick: wall` (a cabinet) a 1-s steady timer. A cycle is the field
bridge's protocol (tsc_ros.field.bridge): one GET, the frame, the plan when a decision is due
(awaited at most `plan_timeout_s`, else a miss), one SET. /diagnostics: the SNMP link once per
wall second and at once when it fails or comes back (ERROR: the ASC did not answer or refused).

The SNMP client runs on an asyncio loop in the main thread; rclpy spins in a thread of its own:
a cycle waiting on the ASC never holds up a plan, a diagnostics message or a shutdown.
Bad parameters or a bad field file (tsc_ros.field.targets): one error line, exit 2.
"""
from __future__ import annotations

import asyncio
import json
import signal
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rosgraph_msgs.msg import Clock as ClockMsg

from msgs_py.messages import GreenPlan, MessageError
from msgs_py.plan_auth import PlanKeyError, PlanVerifier
from msgs_py.names import parent_namespace
from msgs_py.ros_codec import (DETECTOR_QOS, DIAGNOSTICS_QOS, DIAGNOSTICS_TOPIC, FIELD_CLOCK_QOS, PLAN_INBOX_QOS,
                               PLAN_TAKEN_QOS, deserialize_green_plan, encode_plan_rejection, plan_rejected_topic,
                               plan_taken_topic, recorded_if, seconds_to_stamp,
                               detectors_topic, encode_health, green_plan_topic, serialize_detector_frame,
                               stamp_to_seconds)
from tsc_ros.bundle import BundleError, read_bundle
from tsc_ros.errors import ConfigError
from tsc_ros.parameters import Param, ParameterError
from tsc_ros.plans import ACYCLIC_CONTROLLERS, NODE_CONTROLLERS
from tsc_ros.ros_params import declare
from tsc_ros.ros_teardown import close_node

from . import ntcip
from .bridge import FieldBridge
from .snmp import FieldError, SnmpClient, close_loop
from .targets import FieldFileError, load_targets

TICKS = ("clock", "wall")
HEALTH_PERIOD_S = 1.0
_HANDSHAKE_POLL_S = 0.02

PARAMETERS = (
    Param("intersection", "", "the intersection id ('': the namespace, its ROS name)"),
    Param("bundle", "", "the controller bundle's folder: the layout, the start greens"),
    Param("controller", "fixed", "the controller node's kind (MaxPressure's plans name the next phase: acyclic)",
          choices=NODE_CONTROLLERS),
    Param("asc_file", "", "the field file: the ASC's host and port and the SNMP credentials "
                          "(tsc_ros.field.targets; readable by its owner alone)"),
    Param("backup_time_s", 5, "unitBackupTime set on the ASC: s without a control SET before it runs its own plan",
          lo=1, hi=65535),
    Param("timeout_s", 0.5, "wall s per SNMP request before the link counts as failed (no retry)", lo=0.01, hi=10.0),
    Param("retries", 0, "resends of a request that timed out before the link counts as failed (lockstep runs "
                        "under load: GET and SET are idempotent within a second)", lo=0, hi=5),
    Param("plan_timeout_s", 2.0, "wall s to wait for the controller's plan of a due decision, then a miss "
                                 "(the next phase at its last green)", lo=0.0, lo_open=True),
    Param("tick", "clock", "clock: a cycle per simulated second of /clock; wall: a cycle per wall second",
          choices=TICKS),
    Param("handshake_timeout_s", 60.0, "wall s to wait for the controller (and /clock) before giving up (exit 1)",
          lo=0.0, lo_open=True),
    Param("report", "", "JSON file of the bridge's figures, written at exit ('': none)"),
    Param("plan_key", "", "the intersection's plan key file (msgs_py.plan_auth): a plan that fails its check is "
                          "refused, counted and reported ('': plans are not authenticated)"),
    Param("recorder", False, "a recorded run: the frames offered with a deep history (msgs_py.ros_codec.recorded), "
                             "so a recorder that falls behind for a moment misses none"),
)


class BridgeNodeError(RuntimeError):
    """A parameter or file the bridge cannot start with (the message names it)."""


class BridgeNode(Node):
    def __init__(self, loop: asyncio.AbstractEventLoop, **node_options):
        super().__init__("field_bridge", **node_options)
        self.loop = loop
        p = self.params = declare(self, PARAMETERS)
        self.run_ns = parent_namespace(self.get_namespace())      # as the controller's (tsc_ros.controller)
        self.ident = p["intersection"] or self.get_namespace().rstrip("/").rpartition("/")[2]
        if not p["bundle"]:
            raise BridgeNodeError("parameter bundle is empty: the bridge needs the controller bundle's folder")
        if not p["asc_file"]:
            raise BridgeNodeError("parameter asc_file is empty: the bridge needs the field file naming its ASC")
        bundle = read_bundle(p["bundle"])
        self.ident = bundle.intersection(self.ident, "parameter intersection")
        targets = load_targets(p["asc_file"])
        target = targets.target(self.ident, f"field file {p['asc_file']}")
        layout = bundle.layouts[self.ident]
        self.client = SnmpClient(target.host, target.port, targets.credentials, timeout_s=p["timeout_s"],
                                  retries=p["retries"])
        mapping = targets.mapping(self.ident, layout, f"field file {p['asc_file']}")
        self.bridge = FieldBridge(layout, mapping, self.client,
                                  acyclic=p["controller"] in ACYCLIC_CONTROLLERS,
                                  greens_s=bundle.plan.starts[self.ident].greens_s)
        self.configured = False
        self.link_error: str | None = None
        self.skipped_ticks = 0        # seconds whose cycle never ran: the previous one was still busy
        self.clock_mismatches = 0
        self._last_tick: int | None = None
        self._tick_event = asyncio.Event()
        self._waiting: tuple[int, asyncio.Future] | None = None      # (decision id, its plan)
        # the bridge executes plans here, so it checks them as the sim node does in simulation
        self.verifier = None
        if p["plan_key"]:
            try:
                self.verifier = PlanVerifier({self.ident: p["plan_key"]})
            except PlanKeyError as error:
                raise BridgeNodeError(f"parameter plan_key={p['plan_key']!r}: {error}") from None
        self.unauthenticated: Counter[str] = Counter()       # by reason
        self._unauthenticated_reported = 0
        kept = recorded_if(p["recorder"])          # a recorded run: deep histories
        self._frames_pub = self.create_publisher(DiagnosticArray, detectors_topic(self.ident, self.run_ns),
                                                 kept(DETECTOR_QOS))
        self._plan_sub = self.create_subscription(DiagnosticArray, green_plan_topic(self.ident, self.run_ns), self._on_plan,
                                                  PLAN_INBOX_QOS, raw=True)
        # the bridge executes plans on the field path: what it took, byte for byte, and what it
        # refused and why, as the sim node says them in simulation (a recording says what ran)
        self._taken_pub = self.create_publisher(DiagnosticArray, plan_taken_topic(self.ident, self.run_ns),
                                                kept(PLAN_TAKEN_QOS))
        self._rejected_pub = self.create_publisher(DiagnosticArray, plan_rejected_topic(self.ident, self.run_ns),
                                                   kept(PLAN_TAKEN_QOS))
        self._sim_s = 0.0      # the latest reading's stamp: the rejections' stamp
        if p["tick"] == "clock":
            self.create_subscription(ClockMsg, "/clock", self._on_clock, FIELD_CLOCK_QOS)
        self._health_pub = self.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, DIAGNOSTICS_QOS)
        self.create_timer(HEALTH_PERIOD_S, self.publish_health, clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.get_logger().info(f"{self.ident}: ASC at {target.host}:{target.port} "
                               f"({'SNMPv2c community' if targets.credentials.community else 'SNMPv3 authPriv'}), "
                               f"tick {p['tick']}")

    # -- from the rclpy thread --------------------------------------------------------------
    def _on_clock(self, msg: ClockMsg) -> None:
        t = int(round(stamp_to_seconds(msg.clock)))
        self.loop.call_soon_threadsafe(self._note_tick, t)

    def _on_plan(self, data: bytes) -> None:
        try:
            plan = deserialize_green_plan(data)
        except MessageError as error:
            self.get_logger().warning(f"ignoring a malformed plan on {green_plan_topic(self.ident, self.run_ns)}: {error}")
            self._rejected("malformed", str(error), None)
            return
        if self.verifier is not None:
            reason, _ = self.verifier.verify(self.ident, plan)
            if reason is not None:
                if not self.unauthenticated[reason]:
                    self.get_logger().warning(f"refusing a plan on {green_plan_topic(self.ident, self.run_ns)} claimed by "
                                              f"{plan.controller!r}: {reason} (further ones are counted)")
                self.unauthenticated[reason] += 1
                self._rejected("unauthenticated", reason, plan)
                return
        self.loop.call_soon_threadsafe(self._take_plan, plan, data)

    def _rejected(self, kind: str, detail: str, plan: GreenPlan | None) -> None:
        self._rejected_pub.publish(encode_plan_rejection(seconds_to_stamp(self._sim_s), self.ident, kind, detail, plan))

    # -- on the asyncio loop ---------------------------------------------------------------
    def _note_tick(self, t: int) -> None:
        if self._last_tick is not None and t <= self._last_tick:
            return
        if self._last_tick is not None and self._tick_event.is_set():
            self.skipped_ticks += 1        # the cycle of the last tick has not begun: this one replaces it
        self._last_tick = t
        self._tick_event.set()

    def _take_plan(self, plan: GreenPlan, data: bytes) -> None:
        # the first plan naming the awaited decision is the answer; any other is not this cycle's
        if self._waiting is not None and plan.decision_id == self._waiting[0] and not self._waiting[1].done():
            self._waiting[1].set_result((plan, data))
        else:
            awaited = "none" if self._waiting is None or self._waiting[1].done() else str(self._waiting[0])
            self._rejected("not_awaited", f"decision {plan.decision_id} is not awaited (awaiting: {awaited})", plan)

    def _link(self, error: Exception | None) -> None:
        text = None if error is None else str(error)
        if text == self.link_error:
            return
        was, self.link_error = self.link_error, text
        if text is None:
            self.get_logger().info(f"{self.ident}: SNMP link back ({self.client.name})")
        elif was is None:
            self.get_logger().error(f"{self.ident}: SNMP link failed: {text}")
        self.publish_health()     # at once, not at the next period: the 2-s reporting bound

    async def handshake(self) -> None:
        """Until the controller reads the frames and publishes plans (and /clock has its
        publisher), then the ASC configured (retried each second while it does not answer)."""
        deadline = time.monotonic() + self.params["handshake_timeout_s"]

        def missing() -> list[str]:
            out = []
            if self._frames_pub.get_subscription_count() < 1:
                out.append(f"{detectors_topic(self.ident, self.run_ns)} has no subscription")
            if self._plan_sub.get_publisher_count() < 1:
                out.append(f"{green_plan_topic(self.ident, self.run_ns)} has no publisher")
            if self.params["tick"] == "clock" and self.count_publishers(self.resolve_topic_name("/clock")) < 1:
                out.append("/clock has no publisher")
            return out

        while (gaps := missing()):
            if time.monotonic() > deadline:
                raise BridgeNodeError(f"not up after {self.params['handshake_timeout_s']:g} s: {'; '.join(gaps)}")
            await asyncio.sleep(_HANDSHAKE_POLL_S)
        while True:
            try:
                await self.bridge.configure(self.params["backup_time_s"])
                self._link(None)
                self.configured = True
                return
            except FieldError as error:
                self._link(error)
            if time.monotonic() > deadline:
                raise BridgeNodeError(f"the ASC {self.client.name} did not take its configuration within "
                                      f"{self.params['handshake_timeout_s']:g} s: {self.link_error}")
            await asyncio.sleep(1.0)

    async def cycle(self, t: int | None) -> None:
        """One second: GET, the frame, the plan if a decision is due, SET (FieldError: reported,
        nothing of it applied; the ASC's backup timer covers a bridge that stays silent)."""
        bridge = self.bridge
        try:
            reading = await bridge.read()
        except FieldError as error:
            self._link(error)
            return
        if t is not None and reading.stamp_s != t:
            self.clock_mismatches += 1
            self._link(FieldError(f"{self.ident}: the ASC's clock reads {reading.stamp_s} s at t = {t} s"))
            return
        self._link(None)
        frame = bridge.observe(reading)
        self._sim_s = frame.stamp_s
        if bridge.decision_due:
            self._waiting = (frame.decision_id, self.loop.create_future())
        self._frames_pub.publish(serialize_detector_frame(frame))
        if bridge.decision_due:
            try:
                plan, data = await asyncio.wait_for(self._waiting[1], self.params["plan_timeout_s"])
            except asyncio.TimeoutError:
                plan = data = None
                self.get_logger().warning(f"{self.ident}: no plan for decision {frame.decision_id} within "
                                          f"{self.params['plan_timeout_s']:g} s: a missed decision")
            self._waiting = None
            kind = bridge.answer(plan)
            if plan is not None and kind is None:
                self._taken_pub.publish(data)
            elif plan is not None:
                self._rejected(kind, f"decision {plan.decision_id}, phase {plan.phase_index}, green {plan.green_s!r} s",
                               plan)
        try:
            await bridge.command()
        except FieldError as error:
            self._link(error)

    async def run(self, stop: asyncio.Event) -> None:
        await self.handshake()
        self.get_logger().info(f"{self.ident}: ASC configured (unitBackupTime {self.params['backup_time_s']} s); "
                               "commanding it")
        wall = self.params["tick"] == "wall"
        next_tick = time.monotonic()
        while not stop.is_set():
            if wall:
                await self.cycle(None)
                next_tick += 1.0
                delay = next_tick - time.monotonic()
                if delay < 0:
                    self.skipped_ticks += int(-delay)
                    next_tick = time.monotonic()
                try:
                    await asyncio.wait_for(stop.wait(), max(0.0, delay))
                except asyncio.TimeoutError:
                    pass
                continue
            ticked = asyncio.ensure_future(self._tick_event.wait())
            stopped = asyncio.ensure_future(stop.wait())
            await asyncio.wait((ticked, stopped), return_when=asyncio.FIRST_COMPLETED)
            ticked.cancel()
            stopped.cancel()
            if stop.is_set():
                break
            self._tick_event.clear()
            await self.cycle(self._last_tick)

    # -- figures -------------------------------------------------------------------------
    def figures(self) -> dict:
        b = self.bridge
        return {**self.client.figures.as_dict(), "asc": self.client.name, "decisions": b.decisions,
                "missed_decisions": b.misses, "clipped_plans": b.clipped, "asc_ended_greens": b.asc_ended_greens,
                "rejected_plans": {**dict(b.rejections), **({"unauthenticated": sum(self.unauthenticated.values())}
                                                            if self.unauthenticated else {})},
                "skipped_ticks": self.skipped_ticks,
                "clock_mismatches": self.clock_mismatches, "backup_seen": len(b.backup_seen_s),
                "last_error": self.client.figures.last_error}

    def publish_health(self) -> None:
        f = self.client.figures
        if self.link_error is not None:
            level, text = "ERROR", f"ASC {self.client.name} not answering: {self.link_error}"
        elif not self.configured:
            level, text = "WARN", "waiting for the controller and the ASC"
        elif sum(self.unauthenticated.values()) > self._unauthenticated_reported:
            fresh = sum(self.unauthenticated.values()) - self._unauthenticated_reported
            level, text = "WARN", f"{fresh} unauthenticated plans refused since the last report"
        elif self.bridge.control_status == ntcip.CONTROL_STATUS_BACKUP and self.bridge.decisions:
            level, text = "WARN", "the ASC runs its own plan (backupMode)"
        else:
            level, text = "OK", f"{f.requests} requests, {f.failures} failed"
        self._health_pub.publish(encode_health(self.get_clock().now().to_msg(), [(
            level, f"{self.ident}/field_bridge", self.ident, text, (
                ("asc", self.client.name), ("requests", f.requests), ("failures", f.failures),
                ("rtt_p50_ms", f.percentile_ms(0.5)), ("rtt_p99_ms", f.percentile_ms(0.99)),
                ("last_error", f.last_error), ("control_status", self.bridge.control_status),
                ("decisions", self.bridge.decisions), ("missed_decisions", self.bridge.misses),
                ("plan_authentication", self.verifier is not None),
                ("unauthenticated_plans", sum(self.unauthenticated.values()))))]))
        self._unauthenticated_reported = sum(self.unauthenticated.values())

    def write_report(self) -> None:
        if self.params["report"]:
            path = Path(self.params["report"])
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps({self.ident: self.figures()}, indent=1) + "\n")


def main(argv: list[str] | None = None) -> int:
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    argv = sys.argv if argv is None else argv
    if {"-h", "--help"} & set(argv[1:argv.index("--ros-args")] if "--ros-args" in argv else argv[1:]):
        print(__doc__)
        return 0
    rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    loop = asyncio.new_event_loop()
    asyncio.set_event_loop(loop)
    stop = asyncio.Event()
    for signum in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(signum, stop.set)
    node = executor = None
    code = 0
    spinning = threading.Event()
    spinner = None
    try:
        try:
            node = BridgeNode(loop)
        except (BridgeNodeError, FieldFileError, BundleError, ConfigError, ParameterError, ValueError) as error:
            rclpy.logging.get_logger("field_bridge").error(str(error))
            return 2
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        spinning.set()

        def spin() -> None:
            while spinning.is_set() and rclpy.ok():
                executor.spin_once(timeout_sec=0.1)

        spinner = threading.Thread(target=spin, name="rclpy-spin", daemon=True)
        spinner.start()
        task = loop.create_task(node.run(stop))
        waiter = loop.create_task(stop.wait())
        loop.run_until_complete(asyncio.wait((task, waiter), return_when=asyncio.FIRST_COMPLETED))
        if task.done():
            task.result()           # BridgeNodeError from the handshake
        else:
            task.cancel()
            loop.run_until_complete(asyncio.gather(task, return_exceptions=True))
    except BridgeNodeError as error:
        node.get_logger().error(str(error))
        code = 1
    finally:
        spinning.clear()
        if spinner is not None:
            spinner.join(timeout=5.0)
        if node is not None:
            node.write_report()
            node.client.close()
        close_node(executor, node)
        close_loop(loop)
    return code


if __name__ == "__main__":
    sys.exit(main())
