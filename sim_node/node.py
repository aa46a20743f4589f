"""The ROS 2 sim node: one `Simulation` on the ROS graph, publishing /clock and every
intersection's detector frames and taking the plans the controller nodes send (lockstep or
realtime). How it runs, its handshake, QoS and report: docs/internals.md, "The sim node"."""
from __future__ import annotations

import dataclasses
import functools
import json
import sys
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import libsumo
import numpy as np
import rclpy
from rcl_interfaces.msg import SetParametersResult
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.clock import Clock, ClockType
from rclpy.duration import Duration
from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.task import Future
from rosgraph_msgs.msg import Clock as ClockMsg

from msgs_py.messages import GreenPlan, MessageError
from msgs_py.names import ros_name
from msgs_py.plan_auth import PlanKeyError, PlanVerifier, key_file_name
from msgs_py.ros_codec import (CLOCK_QOS, CLOCK_TOPIC, RECORDED_CLOCK_QOS, DETECTOR_QOS, DIAGNOSTICS_QOS, DIAGNOSTICS_TOPIC, FIELD_CLOCK_QOS,
                               METRICS_QOS, metrics_topic,
                               PLAN_INBOX_QOS, PLAN_TAKEN_QOS, deserialize_green_plan, encode_health, encode_plan_rejection,
                               detectors_topic, encode_network_metrics, serialize_detector_frame,
                               green_plan_topic, plan_rejected_topic, plan_taken_topic, recorded_if, recorder_unmatched, seconds_to_stamp,
                               with_deadline)
from sim_node.config import ConfigError, clock_text, load_config
from sim_node.episode import Episode, EpisodeSpec, episode_metrics, prepare_episode, running_metrics
from sim_node.metrics import summarize
from sim_node.parameters import SIM_PARAMETERS, parse_reads, reads_by_intersection
from sim_node.simulation import Frames, Simulation, SumoRefused
from sim_node.threads import EVENT_THREAD_PREFIX, move_threads, other_cpus
from tsc_ros.latency import SIM_COLUMNS, log_line, open_timing_log
from tsc_ros.plans import parse_actuation
from tsc_ros.ros_params import add_live_callback, declare
from tsc_ros.ros_teardown import close_node

_HANDSHAKE_POLL_S = 0.02
HEALTH_PERIOD_S = 1.0      # wall s between /diagnostics messages
RECORDER_ACK_TIMEOUT_S = 20.0   # a recorded run's end: wall s for every reader to acknowledge what it got


class SimNodeError(RuntimeError):
    """A parameter or a start-up condition that stops the sim node (the message names it)."""


@dataclass(frozen=True)
class SimNodeSettings:
    spec: EpisodeSpec
    mode: str
    frames: str
    reads: dict[str, frozenset[str]]      # the `reads` parameter: intersection -> the others it reads
    rate: float
    plan_timeout_s: float
    handshake_timeout_s: float
    settle_s: float
    metrics_period_s: int
    report: Path | None


def _refuse_sim_time(parameters) -> SetParametersResult:
    if any(p.name == "use_sim_time" and p.value for p in parameters):
        return SetParametersResult(successful=False, reason="use_sim_time stays false: the sim node publishes /clock")
    return SetParametersResult(successful=True)


class SimNode(Node):
    """Owns the Simulation; publishes clock, detectors and metrics; takes plans."""

    def __init__(self, **node_options):
        super().__init__("sim_node", **node_options)
        # the node is the /clock source: on simulated time it would wait for itself
        if self.get_parameter("use_sim_time").value:
            raise SimNodeError("parameter use_sim_time=True: the sim node publishes /clock and runs on wall time")
        self.add_on_set_parameters_callback(_refuse_sim_time)
        self.params = declare(self, SIM_PARAMETERS)
        self.settings = self._read_settings()
        # tsc_ros.latency: a line per decision answered
        self._timing = open_timing_log(self.params["timing_log"], SIM_COLUMNS) if self.params["timing_log"] else None
        add_live_callback(self, SIM_PARAMETERS, self._apply_parameters)
        prepare_start = time.perf_counter()
        self.episode: Episode = prepare_episode(self.settings.spec)
        self._prepare_wall_s = time.perf_counter() - prepare_start
        self.layouts = self.episode.network.layouts
        self.ids = tuple(self.layouts)

        self.field = self.params["field"]
        self.host = None                # field: the virtual ASCs (sim_node.field.AscHost)
        if self.field:
            self._field_targets = self._read_field()
        # the run's namespace (bringup --namespace): its intersections' topics are under it
        self.run_ns = ns = self.get_namespace()
        # a recorded run: deep histories, so a recorder that falls behind for a moment misses nothing
        kept = recorded_if(self.params["recorder"])
        # field: the bridges act on each tick, so a lost one would cost a lockstep second its command
        clock_qos = kept(FIELD_CLOCK_QOS) if self.field else RECORDED_CLOCK_QOS if self.params["recorder"] else CLOCK_QOS
        self._clock_pub = self.create_publisher(ClockMsg, CLOCK_TOPIC, clock_qos)
        self._metrics_pub = self.create_publisher(DiagnosticArray, metrics_topic(ns), kept(METRICS_QOS))
        # field: the bridges publish the frames and take the plans; the ASCs run the signals
        frame_qos = with_deadline(kept(DETECTOR_QOS), self.params["frame_deadline_s"])
        self.frame_deadline_misses: Counter[str] = Counter()    # periods this node sent no frame in
        self._detector_pubs = {} if self.field else {
            i: self.create_publisher(DiagnosticArray, detectors_topic(i, ns), frame_qos,
                                     event_callbacks=PublisherEventCallbacks(
                                         deadline=functools.partial(self._on_frame_deadline, i)))
            for i in self.ids}
        self._verifier = self._plan_verifier()
        # what the executors took, byte for byte: a recording then says what ran (docs/ros.md)
        self._taken_pubs = {} if self.field else {
            i: self.create_publisher(DiagnosticArray, plan_taken_topic(i, ns), kept(PLAN_TAKEN_QOS)) for i in self.ids}
        # and what they refused, with the reason
        self._rejected_pubs = {} if self.field else {
            i: self.create_publisher(DiagnosticArray, plan_rejected_topic(i, ns), kept(PLAN_TAKEN_QOS))
            for i in self.ids}
        # unauthenticated plans per intersection, per controller label they claim, per reason: rclpy
        # (Jazzy) gives a subscription callback no publisher GID, so the label is what there is
        self._unauthenticated: dict[str, dict[str, Counter[str]]] = {i: {} for i in self.ids}
        self._unauthenticated_new = Counter()          # since the last /diagnostics message
        self._plan_publishers: dict[str, set[str]] = {i: set() for i in self.ids}
        self._plan_subs = {} if self.field else {i: self.create_subscription(
            DiagnosticArray, green_plan_topic(i, ns), functools.partial(self._on_plan, i), PLAN_INBOX_QOS, raw=True,
            event_callbacks=SubscriptionEventCallbacks(liveliness=functools.partial(self._on_liveliness, i)))
            for i in self.ids}
        # health: once per wall second, and at once when a controller's liveliness changes
        self._alive: dict[str, int | None] = {i: None for i in self.ids}   # None: never seen
        self._missed_reported = {i: 0 for i in self.ids}
        self._waiting_for: list[str] = []     # the handshake: what is not matched yet
        self._health_pub = self.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, kept(DIAGNOSTICS_QOS))
        self.create_timer(HEALTH_PERIOD_S, self._publish_health, clock=Clock(clock_type=ClockType.STEADY_TIME))
        # a recorded run: what the recorder says it has not matched yet (None: not heard from).
        # Its subscriptions seen from here are not enough: DDS matches each side on its own, and
        # what this node sends before the recorder has matched it is lost to the bag.
        self._recorder_unmatched: tuple[str, ...] | None = None
        if self.params["recorder"]:
            self.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, self._on_diagnostics, DIAGNOSTICS_QOS)

        self.sim: Simulation | None = None
        self._finished = False
        self._awaiting: dict[str, int] = {}       # lockstep: intersection -> decision id awaited
        self._blocking: set[str] = set()          # lockstep: awaited ones the node blocks on now
        self._closed: dict[str, tuple[int, bool]] = {}   # lockstep: last decision whose wait is
                                                         # over, and whether a plan answered it
        self._due_sent: dict[tuple[str, int], tuple[float, float]] = {}   # (id, decision) ->
                                                                          # (time.monotonic at publish, stamp)
        self._latencies_s: list[float] = []
        self._latency_periods: list[int] = []    # the figures period of each latency's decision
        self._periods: list[dict] = []           # ros_per_period, one per figures period done
        self.rejections: Counter[str] = Counter()
        self._logged_rejections: set[tuple[str, str]] = set()
        self.plan_timeouts = 0
        self._split_s = [0.0, 0.0, 0.0]    # wall s of the run: waiting or pacing, simulating, publishing
        self._frames_published = 0
        # the other intersections each one's controller reads (the `reads` parameter, else by kind)
        self._reads = self._reads_of(self.settings.reads)
        self.realtime_lag_s = 0.0
        self._behind_logged = False
        self._arrived = 0
        # spin_until_future_complete stays inside the executor between callbacks (spin_once
        # returns to Python after each); these futures say when to come back
        self._answered = Future()
        self._never = Future()
        if self.params["move_dds_timer"]:
            self._move_dds_timer()

    def _move_dds_timer(self) -> None:
        """The DDS timer thread off the node's CPUs (sim_node.threads); the node's participant,
        and with it the thread, exists once the node does. Logged, never fatal: it is about speed."""
        log, cpus = self.get_logger(), other_cpus()
        if not cpus:
            log.info("move_dds_timer: the node runs on every CPU; the DDS timer thread stays with it")
            return
        try:
            moved = move_threads(EVENT_THREAD_PREFIX, cpus)
        except OSError as error:
            log.warning(f"move_dds_timer: cannot move the DDS timer thread to CPU "
                        f"{', '.join(map(str, sorted(cpus)))}: {error}")
            return
        if moved:
            log.info(f"DDS timer thread on CPU {', '.join(map(str, sorted(cpus)))}")
        else:
            log.warning(f"move_dds_timer: no thread named {EVENT_THREAD_PREFIX}* in this process (another "
                        "middleware?): nothing moved")

    # -- parameters ----------------------------------------------------------------------
    def _read_settings(self) -> SimNodeSettings:
        p = self.params
        policy = p["policy"] or None
        if p["controller"] == "rl" and policy is None:
            raise SimNodeError("parameter policy is empty: controller rl needs the policy artifact directory")
        cfg = load_config(p["config"])      # '' scenario, '' begin and 0 duration: the config's own
        scenario = cfg.scenario(p["scenario"] or None, "parameter scenario")
        _, duration = cfg.window(scenario, p["begin"] or None, p["duration"] or None,
                                 ("parameter begin", "parameter duration"))
        spec = EpisodeSpec(config=p["config"], controller=p["controller"], scenario=scenario, seed=p["seed"],
                           duration_s=duration, volume_scale=p["volume_scale"],
                           turning_noise=p["turning_noise"], policy=policy, state_log=p["state_log"] or None,
                           fcd_output=p["fcd_output"] or None, begin=p["begin"] or None,
                           actuation=parse_actuation(p["actuation"], "parameter actuation"))
        if p["frames"] == "decisions" and p["mode"] != "lockstep":
            # a field detector reports every second; controllers' sim_timeout_s watches for that
            raise SimNodeError(f"parameter frames={p['frames']!r}: only in lockstep mode (mode={p['mode']!r})")
        return SimNodeSettings(spec=spec, mode=p["mode"], frames=p["frames"], reads=parse_reads(p["reads"], cfg.ids),
                               rate=p["rate"],
                               plan_timeout_s=p["plan_timeout_s"],
                               handshake_timeout_s=p["handshake_timeout_s"], settle_s=p["settle_s"],
                               metrics_period_s=p["metrics_period_s"],
                               report=Path(p["report"]) if p["report"] else None)

    def _plan_verifier(self) -> PlanVerifier | None:
        """The plan keys of every intersection (parameter plan_keys), or None: not authenticated."""
        directory = self.params["plan_keys"]
        if not directory:
            self.get_logger().warning(
                "parameter plan_keys is empty: plans are NOT authenticated; any node on the ROS domain can "
                "answer decisions (docs/ros.md, \"Plan authentication\")")
            return None
        files = {i: Path(directory) / key_file_name(ros_name(i)) for i in self.ids}
        try:
            verifier = PlanVerifier(files, self.params["key_rotation_window_s"])
        except PlanKeyError as error:
            raise SimNodeError(f"parameter plan_keys={directory!r}: {error}") from None
        self.get_logger().info(f"plans authenticated with the keys of {directory} ("
                               + ", ".join(f"{i} {k.key.key_id}" for i, k in verifier.files.items()) + ")")
        return verifier

    def _read_field(self):
        """The field file's ASC ports and credentials, checked: every intersection's ASC on
        127.0.0.1 (the virtual ASCs serve loopback only)."""
        from tsc_ros.field.targets import load_targets    # the field extra (pysnmp): a field run only

        from .virtual_asc import LOOPBACK
        if not self.params["asc_file"]:
            raise SimNodeError("parameter asc_file is empty: field ntcip needs the field file of the ASCs")
        targets = load_targets(self.params["asc_file"])
        where = f"field file {self.params['asc_file']}"
        for ident in self.ids:
            target = targets.target(ident, where)
            if target.host != LOOPBACK:
                raise SimNodeError(f"{where}: key ascs.{ident}.host: {target.host!r}: a virtual ASC serves "
                                   f"{LOOPBACK} only")
        # the cabinets' phase numbering, as the bridges read it from the same file
        self._field_mappings = {i: targets.mapping(i, self.layouts[i], where) for i in self.ids}
        unknown = sorted(set(self.params["muted_ascs"]) - set(self.ids))
        if unknown:
            raise SimNodeError(f"parameter muted_ascs: {', '.join(unknown)}: not intersections of the config")
        return targets

    def _reads_of(self, reads: dict[str, frozenset[str]]) -> dict[str, frozenset[str]]:
        return reads_by_intersection(reads, {i: self.layouts[i].neighbours for i in self.ids},
                                     self.settings.spec.controller)

    def _apply_parameters(self, changes) -> None:
        """Live parameters: the next tick, wait or metrics message uses them (`reads`: the
        frames sent from the next due second on; the handshake is over by then)."""
        settings = dict(changes)
        if "reads" in changes:
            settings["reads"] = parse_reads(changes["reads"], self.ids)    # ParameterError: refused
            self._reads = self._reads_of(settings["reads"])
        self.params.update(changes)
        if "muted_ascs" in changes and self.host is not None:
            self.host.mute(set(changes["muted_ascs"]))
        settings = {k: v for k, v in settings.items() if k in SimNodeSettings.__dataclass_fields__}
        self.settings = dataclasses.replace(self.settings, **settings)
        self.get_logger().info(", ".join(f"{k} = {v!r}" for k, v in changes.items()))

    # -- plans in --------------------------------------------------------------------------
    def _on_plan(self, ident: str, data: bytes) -> None:
        arrival = time.monotonic()
        if self._finished or self.sim is None:
            return
        try:
            plan = deserialize_green_plan(data)     # decode_green_plan's plan, without rclpy's message
        except MessageError as error:
            self._reject(ident, "malformed", str(error))
            return
        rejected = functools.partial(self._reject, ident, plan=plan)
        if self._verifier is not None:
            # before anything else reads the plan: an unauthenticated one must not end a wait,
            # count as an answer's latency or reach the executor
            reason, notes = self._verifier.verify(ident, plan)
            for line in notes:
                self.get_logger().warning(line)
            if reason is not None:
                self._unauthenticated_plan(ident, plan, reason)
                return
        if plan.intersection != ident:
            rejected("wrong_topic", f"plan names {plan.intersection!r} on {green_plan_topic(ident, self.run_ns)}")
            return
        sent = self._due_sent.pop((ident, plan.decision_id), None)
        if sent is not None:
            self._latencies_s.append(arrival - sent[0])
            if self._timing is not None:
                log_line(self._timing, ident, plan.decision_id, sent[0], arrival)
            self._latency_periods.append(int(sent[1] // self.params["figures_period_s"]))
        awaited = False
        if self.settings.mode == "lockstep":
            # the first plan the executor takes for an awaited decision is the answer; nothing
            # later may change what runs, or the run would depend on timing. A plan it rejects
            # (NaN, wrong phase, ...) does not end the wait: a rogue or broken publisher must not
            # cost a decision the real controller answers
            awaited = self._awaiting.get(ident) == plan.decision_id
            if not awaited:
                closed_id, answered = self._closed.get(ident, (-1, False))
                if plan.decision_id == closed_id and answered:
                    rejected("duplicate", f"decision {plan.decision_id} was answered already")
                    return
                if plan.decision_id <= closed_id:
                    rejected("late", f"decision {plan.decision_id} is no longer awaited")
                    return
        kind = self.sim.submit(plan)
        if kind is not None:
            rejected(kind, f"decision {plan.decision_id}, phase {plan.phase_index}, green {plan.green_s!r} s")
            return
        self._taken_pubs[ident].publish(data)
        if awaited:
            del self._awaiting[ident]
            self._closed[ident] = (plan.decision_id, True)
            if ident in self._blocking:
                self._blocking.discard(ident)
                if not self._blocking:
                    self._answered.set_result(True)
        if ident not in self.episode.options.acyclic:
            phase = self.layouts[ident].phases[plan.phase_index]
            if not phase.min_green_s <= plan.green_s <= phase.max_green_s:
                self._note(ident, "clipped", f"decision {plan.decision_id}, phase {plan.phase_index}: green "
                                             f"{plan.green_s!r} s outside [{phase.min_green_s}, {phase.max_green_s}] "
                                             "is clipped into it")

    def _unauthenticated_plan(self, ident: str, plan: GreenPlan, reason: str) -> None:
        """Rejection kind ``unauthenticated``, counted per claimed label and reason; the first one
        of a label goes to /diagnostics at once (WARN), not at the next periodic message."""
        self.rejections["unauthenticated"] += 1
        self._unauthenticated_new[ident] += 1
        self._publish_rejection(ident, "unauthenticated", reason, plan)
        label = plan.controller or "(no label)"
        by_label = self._unauthenticated[ident]
        first = label not in by_label
        counts = by_label.setdefault(label, Counter())
        counts[reason] += 1
        topic = green_plan_topic(ident, self.run_ns)
        # who could have sent it: the graph's publishers on the topic (no GID per message)
        publishers = sorted(f"{info.node_namespace.rstrip('/')}/{info.node_name}"
                            for info in self.get_publishers_info_by_topic(topic)) if counts[reason] == 1 else []
        self._plan_publishers[ident].update(publishers)
        if counts[reason] == 1:
            self.get_logger().warning(
                f"{ident}: plan rejected (unauthenticated, {reason}): decision {plan.decision_id} claimed by "
                f"{label!r} on {topic}, whose publishers are {', '.join(publishers) or 'gone'} (further ones "
                "of this label and reason are counted, not logged)")
        if first:
            self._publish_health()

    def _on_liveliness(self, ident: str, event) -> None:
        was, self._alive[ident] = self._alive[ident], event.alive_count
        if event.alive_count == 0 and was:
            self.get_logger().error(f"{ident}: the controller's plan publisher lost its liveliness "
                                    f"({green_plan_topic(ident, self.run_ns)}): no plans come from it")
            self._publish_health()
        elif event.alive_count > 0 and was == 0:
            self.get_logger().info(f"{ident}: a plan publisher is alive again on {green_plan_topic(ident, self.run_ns)}")
            self._publish_health()

    def _publish_health(self) -> None:
        """/diagnostics: the sim node itself, then one status per intersection's controller as
        seen from here (ERROR: its plan publisher is not alive; WARN: decisions missed since the
        last report)."""
        if self._verifier is not None:
            for line in self._verifier.reload():      # key rotation (msgs_py.plan_auth)
                self.get_logger().warning(line)
        executors = self.sim.executors if self.sim is not None else {}
        latency_ms = self._latencies_s[-1] * 1e3 if self._latencies_s else float("nan")
        missed = sum(e.misses for e in executors.values())
        text = (f"{self.settings.mode}, t = {self.sim.now_s:g} s, {missed} missed decisions" if self.sim else
                f"handshake: waiting for the controllers ({'; '.join(self._waiting_for)})" if self._waiting_for else
                f"{self.settings.mode}, not started")
        statuses = [("OK", "sim_node", "network", text,
                     (("mode", self.settings.mode), ("stamp_s", float(self.sim.now_s if self.sim else 0.0)),
                      ("missed_decisions", missed), ("plan_timeouts", self.plan_timeouts),
                      ("rejected_plans", sum(self.rejections.values())),
                      ("last_decision_latency_ms", latency_ms), ("controller", self.settings.spec.controller),
                      ("plan_authentication", self._verifier is not None),
                      ("unauthenticated_plans", self.rejections["unauthenticated"])))]
        if self._verifier is None:      # said, not a WARN: a run of one's own on a private domain is fine
            statuses[0] = (*statuses[0][:3], text + "; plans are not authenticated (plan_keys empty)", statuses[0][4])
        if self.field:
            host = self.host
            for ident in self.ids:
                asc = host.ascs[ident] if host is not None else None
                if asc is None:
                    level, text = "OK", "virtual ASC not started"
                elif asc.in_backup:
                    level, text = "WARN", "virtual ASC in backupMode: its own plan (no bridge command)"
                else:
                    level, text = "OK", "virtual ASC under system control"
                statuses.append((level, f"sim_node: {ident} virtual ASC", ident, text, (
                    ("backup_entries", asc.backup_entries if asc else 0), ("sets", asc.sets if asc else 0),
                    ("muted", ident in self.params["muted_ascs"]))))
            self._health_pub.publish(encode_health(self.get_clock().now().to_msg(), statuses))
            return
        for ident in self.ids:
            executor = executors.get(ident)
            misses = executor.misses if executor is not None else 0
            alive = self._alive[ident]
            fresh = self._unauthenticated_new.pop(ident, 0)
            if alive == 0:
                level, text = "ERROR", "controller not alive: no plans come from it"
            elif fresh:
                labels = ", ".join(repr(label) for label in self._unauthenticated[ident])
                level, text = "WARN", (f"{fresh} unauthenticated plans since the last report (claimed by {labels}): "
                                       "someone else publishes on this intersection's plan topic")
            elif misses > self._missed_reported[ident]:
                level, text = "WARN", f"{misses - self._missed_reported[ident]} decisions missed since the last report"
            else:
                level, text = "OK", "answering" if alive else "waiting for the controller"
            self._missed_reported[ident] = misses
            statuses.append((level, f"sim_node: {ident} controller", ident, text, (
                ("alive", bool(alive)), ("decisions", executor.decisions if executor is not None else 0),
                ("missed_decisions", misses),
                ("unauthenticated_plans", sum(sum(c.values()) for c in self._unauthenticated[ident].values())))))
        self._health_pub.publish(encode_health(self.get_clock().now().to_msg(), statuses))

    def _note(self, ident: str, kind: str, detail: str) -> None:
        """A taken plan that the executor changes (kind "clipped"): logged once per intersection."""
        if (ident, kind) not in self._logged_rejections:
            self._logged_rejections.add((ident, kind))
            self.get_logger().warning(f"{ident}: plan {kind}: {detail} (further ones here are counted in "
                                      "the report's clipped_plans, not logged)")

    def _publish_rejection(self, ident: str, kind: str, detail: str, plan: GreenPlan | None) -> None:
        if ident in self._rejected_pubs:
            self._rejected_pubs[ident].publish(encode_plan_rejection(
                seconds_to_stamp(self.sim.now_s if self.sim is not None else 0.0), ident, kind, detail, plan))

    def _reject(self, ident: str, kind: str, detail: str, plan: GreenPlan | None = None) -> None:
        """Refused: counted by kind, logged once per kind and intersection, and on plan_rejected."""
        self.rejections[kind] += 1
        self._publish_rejection(ident, kind, detail, plan)
        if (ident, kind) not in self._logged_rejections:
            self._logged_rejections.add((ident, kind))
            self.get_logger().warning(f"{ident}: plan rejected ({kind}): {detail} "
                                      "(further rejections of this kind here are counted, not logged)")

    # -- frames out ------------------------------------------------------------------------
    def _publish(self, frames: Frames, due: list[str]) -> None:
        """Clock and frames of the second of `frames`, in which the decisions of `due` fell due."""
        idents = self.ids
        if self.settings.frames == "decisions":
            if not due:
                return   # nobody answers at this second: what a controller reads is a due second's
            # the frames the due intersections' controllers read; whatever else they read is not
            # read at this second by anyone
            needed = set(due).union(*(self._reads[d] for d in due))
            idents = tuple(i for i in self.ids if i in needed)
        now_s = self.sim.now_s
        self._clock_pub.publish(ClockMsg(clock=seconds_to_stamp(now_s)))
        self._frames_published += len(idents)
        # frames nobody answers first: a controller that gets its due frame then finds its
        # neighbours' frames of the same second already there
        for ident in [*(i for i in idents if i not in due), *(i for i in idents if i in due)]:
            frame = frames[ident]
            data = serialize_detector_frame(frame)     # the bytes of encode_detector_frame, faster
            if frame.decision_due:
                self._due_sent[(ident, frame.decision_id)] = (time.monotonic(), frame.stamp_s)
            self._detector_pubs[ident].publish(data)

    def _on_frame_deadline(self, ident: str, info) -> None:
        self.frame_deadline_misses[ident] += info.total_count_change

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        unmatched = recorder_unmatched(msg)
        if unmatched is not None:
            self._recorder_unmatched = unmatched

    def _recorder_gaps(self, topics: Sequence[str]) -> list[str]:
        """Of this node's recorded `topics`, what the recorder does not hear yet."""
        if not self.params["recorder"]:
            return []
        if self._recorder_unmatched is None:
            return ["the recorder has not reported on /diagnostics"]
        return [f"{topic}: the recorder has not matched this node's publisher" for topic in topics
                if topic in self._recorder_unmatched]

    def _publish_metrics(self) -> None:
        self._metrics_pub.publish(encode_network_metrics(running_metrics(self.sim, self._arrived)))

    # -- the run ---------------------------------------------------------------------------
    def wait_for_controllers(self, executor) -> list[str]:
        """Block until every controller's plan publisher and detector subscriptions have matched
        (bounded by handshake_timeout_s); returns what is still missing (empty: all there).
        Spins `executor` meanwhile, so /diagnostics says the node is waiting, and for whom."""
        recorder = int(self.params["recorder"])
        readers = {i: recorder + 1 + sum(i in self._reads[d] for d in self.ids) for i in self.ids}
        # the recorder subscribes to the sim node's topics once it hears every controller's plans
        # (sim_node.recorder), so its subscriptions here mean it misses nothing
        recorded = [(CLOCK_TOPIC, self._clock_pub), (DIAGNOSTICS_TOPIC, self._health_pub),
                    *((plan_taken_topic(i, self.run_ns), self._taken_pubs[i]) for i in self.ids),
                    *((plan_rejected_topic(i, self.run_ns), self._rejected_pubs[i]) for i in self.ids)]
        if self.settings.metrics_period_s:
            recorded.append((metrics_topic(self.run_ns), self._metrics_pub))
        deadline = time.monotonic() + self.settings.handshake_timeout_s
        while True:
            missing = [f"{green_plan_topic(i, self.run_ns)} has no publisher" for i in self.ids
                       if self._plan_subs[i].get_publisher_count() < 1]
            missing += [f"{detectors_topic(i, self.run_ns)} has {self._detector_pubs[i].get_subscription_count()} of "
                        f"{readers[i]} subscriptions" for i in self.ids
                        if self._detector_pubs[i].get_subscription_count() < readers[i]]
            missing += [f"{topic} has no recorder subscription" for topic, pub in recorded
                        if recorder and pub.get_subscription_count() < 1]
            if not missing:
                missing = self._recorder_gaps([topic for topic, _ in recorded]
                                              + [detectors_topic(i, self.run_ns) for i in self.ids])
            self._waiting_for = missing
            if not missing or time.monotonic() >= deadline:
                return missing
            executor.spin_until_future_complete(self._never, timeout_sec=_HANDSHAKE_POLL_S)

    def run(self, executor) -> dict:
        """Handshake, simulate the episode, write the report; returns the report."""
        if self.field:
            return self.run_field(executor)
        settings = self.settings
        log = self.get_logger()
        log.info(f"{settings.spec.controller} on {settings.spec.scenario}, seed {settings.spec.seed}, "
                 f"{settings.spec.duration_s} s, {settings.mode}"
                 + (f" at {settings.rate:g}x" if settings.mode == "realtime" else "")
                 + f"; waiting up to {settings.handshake_timeout_s:g} s for the controllers of {', '.join(self.ids)}")
        handshake_start = time.monotonic()
        missing = self.wait_for_controllers(executor)
        if settings.settle_s > 0 and not missing:
            # matched is not settled: the first plans are slow until the graph has been spun a
            # moment (the measurements: docs/ros.md, "How the speed got here")
            executor.spin_until_future_complete(self._never, timeout_sec=settings.settle_s)
        handshake_s = time.monotonic() - handshake_start
        if missing:
            text = "; ".join(missing)
            if settings.mode == "lockstep":
                raise SimNodeError(f"controllers not up after {settings.handshake_timeout_s:g} s: {text}")
            log.warning(f"starting without every controller: {text}")
        else:
            log.info(f"every controller is up ({handshake_s:.2f} s); stepping")
        # prepare_episode ran in __init__; its wall time counts like run_episode's does
        wall_s = self._prepare_wall_s
        start = time.perf_counter()
        episode = self.episode
        lockstep = settings.mode == "lockstep"
        with Simulation(episode.network, episode.demand, episode.options) as sim:
            self.sim = sim
            frames = sim.observe()
            due = [i for i in self.ids if frames.decision_due(i)]    # no frame built to ask
            self._publish(frames, due)
            next_tick = time.monotonic() + 1.0 / settings.rate
            clock = time.perf_counter
            split = self._split_s
            while not sim.done:
                t0 = clock()
                if lockstep:
                    self._await_plans(executor, frames, due)
                else:      # rate and metrics_period_s are live: read at every second
                    next_tick = self._pace(executor, next_tick, 1.0 / self.settings.rate)
                t1 = clock()
                frames = sim.advance()
                due = [i for i in self.ids if frames.decision_due(i)]
                self._arrived += libsumo.simulation.getArrivedNumber()
                t2 = clock()
                if lockstep and self._awaiting:
                    # plans that came in while SUMO stepped (libsumo holds the GIL then: no callback
                    # runs) are taken now, not after this second's frames have gone out
                    executor.spin_until_future_complete(self._never, timeout_sec=0.0)
                t3 = clock()
                self._publish(frames, due)
                split[0] += (t1 - t0) + (t3 - t2)
                split[1] += t2 - t1
                split[2] += clock() - t3
                period = self.settings.metrics_period_s
                if period and int(sim.now_s) % period == 0:
                    self._publish_metrics()
                if int(sim.now_s) % self.params["figures_period_s"] == 0 or sim.done:
                    self._period_done(sim)
            self._finished = True
            per_seed = episode_metrics(sim, episode)
        wall_s += time.perf_counter() - start
        return self._write_report(per_seed, wall_s, handshake_s)

    def _spin_while(self, executor, busy, timeout_s: float) -> bool:
        """Spin `executor` (parameter sets, /diagnostics) while `busy()` and `timeout_s` lasts;
        returns whether it is still busy."""
        deadline = time.monotonic() + timeout_s
        while busy():
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return True
            executor.spin_until_future_complete(self._never, timeout_sec=min(_HANDSHAKE_POLL_S, remaining))
        return False

    def run_field(self, executor) -> dict:
        """The field path: the ASCs time the signals and serve SNMP (sim_node.field.AscHost);
        each second t they sense the simulation, /clock t goes out, the bridges GET, publish the
        frames, take the plans and SET; in lockstep the node steps once every ASC took its SET of
        t (at most command_wait_s), in realtime at the next tick. The loop of `run_field` offline,
        spread over processes: a lockstep run gives its metrics."""
        from .field import AscHost, field_episode       # the field extra (pysnmp): a field run only
        from .virtual_asc import LOOPBACK

        settings = self.settings
        log = self.get_logger()
        episode = field_episode(self.episode)
        targets = self._field_targets
        lockstep = settings.mode == "lockstep"
        start = time.perf_counter()
        with Simulation(episode.network, episode.demand, episode.options) as sim:
            self.sim = sim
            self.host = host = AscHost(sim, {i: targets.ascs[i].port for i in self.ids}, targets.credentials,
                                       backup_time_s=self.params["backup_time_s"],
                                       log=lambda line: log.warning(line), mappings=self._field_mappings)
            try:
                host.mute(set(self.params["muted_ascs"]))
                log.info(f"field ntcip: {len(self.ids)} virtual ASCs on {LOOPBACK} "
                         f"({', '.join(f'{i}:{targets.ascs[i].port}' for i in self.ids)}); {settings.mode}; "
                         f"waiting up to {settings.handshake_timeout_s:g} s for every bridge to configure its ASC")
                handshake_start = time.monotonic()
                recorder = int(self.params["recorder"])

                def missing() -> list[str]:
                    configured = set(host.configured())
                    gaps = [f"{i}: no bridge has configured its ASC" for i in self.ids if i not in configured]
                    if recorder:
                        gaps += [f"{topic} has no recorder subscription" for topic in (CLOCK_TOPIC, DIAGNOSTICS_TOPIC)
                                 if self.count_subscribers(self.resolve_topic_name(topic)) < 2]
                        gaps += self._recorder_gaps((CLOCK_TOPIC,)) if not gaps else []
                    self._waiting_for = gaps
                    return gaps
                self._spin_while(executor, missing, settings.handshake_timeout_s)
                gaps = missing()
                handshake_s = time.monotonic() - handshake_start
                if gaps:
                    if lockstep:
                        raise SimNodeError(f"bridges not up after {settings.handshake_timeout_s:g} s: {'; '.join(gaps)}")
                    log.warning(f"starting without every bridge: {'; '.join(gaps)}")
                else:
                    log.info(f"every bridge is up ({handshake_s:.2f} s); stepping")
                if settings.settle_s > 0:
                    self._spin_while(executor, lambda: True, settings.settle_s)
                wall_s = self._prepare_wall_s + time.perf_counter() - start
                start = time.perf_counter()
                split = self._split_s
                clock = time.perf_counter
                next_tick = time.monotonic() + 1.0 / settings.rate
                self.uncommanded = 0        # lockstep: ASC seconds stepped without their bridge's SET
                while True:
                    t0 = clock()
                    host.sense()
                    self._clock_pub.publish(ClockMsg(clock=seconds_to_stamp(sim.now_s)))
                    t1 = clock()
                    if lockstep:
                        late: list[str] = []

                        deadline = time.monotonic() + self.params["command_wait_s"]
                        while True:
                            # on the condition, not in the executor: rclpy's EventsExecutor spins
                            # busy, and its hold on the GIL slowed the agents' answers tenfold
                            late[:] = host.wait_commanded(self.ids, min(0.25, max(0.0, deadline - time.monotonic())))
                            executor.spin_until_future_complete(self._never, timeout_sec=0.0)
                            if not late or time.monotonic() >= deadline:
                                break
                        self.uncommanded += len(late)
                    else:
                        next_tick = self._pace(executor, next_tick, 1.0 / self.settings.rate)
                    t2 = clock()
                    if sim.done:
                        break
                    host.step_and_advance()
                    self._arrived += libsumo.simulation.getArrivedNumber()
                    t3 = clock()
                    split[0] += t2 - t1
                    split[1] += t3 - t2
                    split[2] += t1 - t0
                    period = self.settings.metrics_period_s
                    if period and int(sim.now_s) % period == 0:
                        self._publish_metrics()
                    if int(sim.now_s) % self.params["figures_period_s"] == 0:
                        self._period_done(sim)
                self._period_done(sim)
                self._finished = True
                asc_figures = {i: {"backup_entries": a.backup_entries, "sets": a.sets, "in_backup": a.in_backup}
                               for i, a in host.ascs.items()}
            finally:
                host.close()
                self.host = None
            per_seed = episode_metrics(sim, episode)
        wall_s += time.perf_counter() - start
        report = self._write_report(per_seed, wall_s, handshake_s, field={
            "protocol": "ntcip", "ascs": asc_figures, "uncommanded_seconds": self.uncommanded})
        return report

    def _period_done(self, sim: Simulation) -> None:
        """The ROS figures of the figures period that just ended (`ros_per_period`), logged. The
        latencies of the last second's plans still in flight join it when they arrive (the report
        is written after)."""
        k, period = len(self._periods), self.params["figures_period_s"]
        executors = sim.executors.values()
        decisions, missed = sum(e.decisions for e in executors), sum(e.misses for e in executors)
        before = self._periods[-1] if self._periods else {"decisions_total": 0, "missed_total": 0}
        clock = sim.demand.clock_s
        row = {"period": k, "begin_s": k * period, "end_s": int(sim.now_s),
               "clock": None if clock is None else clock_text(clock + k * period),
               "decisions": decisions - before["decisions_total"],
               "missed_decisions": missed - before["missed_total"],
               "decisions_total": decisions, "missed_total": missed}
        self._periods.append(row)
        lat = self._period_latencies_ms(k)
        span = (f"{row['clock']}-{clock_text(clock + sim.now_s)}" if clock is not None
                else f"t = {row['begin_s']}-{row['end_s']} s")
        self.get_logger().info(
            f"period {k} ({span}) done: {row['decisions']} decisions, {row['missed_decisions']} missed, "
            f"decision latency p99 {np.percentile(lat, 99) if lat.size else float('nan'):.2f} ms, "
            f"t = {sim.now_s:.0f} s")

    def _period_latencies_ms(self, k: int) -> np.ndarray:
        return np.asarray([v for v, h in zip(self._latencies_s, self._latency_periods) if h == k]) * 1e3

    def _await_plans(self, executor, frames: Frames, due: list[str]) -> None:
        """Lockstep, before the tick of the current second: note the decisions that fell due in
        `frames` (those of `due`), take the plans that came in, and block (at most
        plan_timeout_s) for those the tick needs."""
        sim = self.sim
        for ident in due:
            self._awaiting[ident] = frames[ident].decision_id
        if not self._awaiting:
            return
        executor.spin_until_future_complete(self._never, timeout_sec=0.0)
        # an awaited decision is its executor's owed one until the tick that takes the plan
        self._blocking = {i for i in self._awaiting if sim.executors[i].due.needed_by_s <= sim.now_s}
        if not self._blocking:
            return
        self._answered = Future()       # completed by _on_plan when the last blocking plan is in
        deadline = time.monotonic() + self.settings.plan_timeout_s
        while self._blocking:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                break
            executor.spin_until_future_complete(self._answered, timeout_sec=remaining)
        for ident in sorted(self._blocking):
            decision_id = self._awaiting.pop(ident)
            self.plan_timeouts += 1
            self._closed[ident] = (decision_id, False)
            self.get_logger().warning(
                f"{ident}: no plan for decision {decision_id} within {self.settings.plan_timeout_s:g} s "
                "(the previous green runs: a missed decision)")
        self._blocking = set()

    def _pace(self, executor, next_tick: float, tick: float) -> float:
        """Realtime: process plans until the wall time of the next second; returns the one after.

        Behind schedule (the machine cannot keep the rate), the plans already in are still taken,
        and the schedule restarts from now instead of rushing to catch up, which would squeeze
        the controllers' time to answer.
        """
        executor.spin_until_future_complete(self._never, timeout_sec=0.0)
        while (remaining := next_tick - time.monotonic()) > 0:
            executor.spin_until_future_complete(self._never, timeout_sec=remaining)
        if remaining < -tick:
            self.realtime_lag_s += -remaining
            if not self._behind_logged:
                self._behind_logged = True
                self.get_logger().warning(
                    f"cannot keep {self.settings.rate:g}x: {-remaining:.2f} s behind the wall clock; "
                    "going on from now (realtime_lag_s in the report sums such delays)")
            return time.monotonic() + tick
        return next_tick + tick

    def _period_row(self, row: dict) -> dict:
        lat = self._period_latencies_ms(row["period"])
        out = {k: v for k, v in row.items() if not k.endswith("_total")}
        out.update({"decision_latency_count": int(lat.size),
                    "decision_latency_median_ms": float(np.median(lat)) if lat.size else None,
                    "decision_latency_p99_ms": float(np.percentile(lat, 99)) if lat.size else None})
        return out

    def _write_report(self, per_seed: dict, wall_s: float, handshake_s: float, field: dict | None = None) -> dict:
        spec = self.settings.spec
        report = summarize(spec.controller, spec.scenario, [per_seed])
        if field is not None:      # bringup adds the bridges' figures (decisions, the SNMP link)
            report["field"] = field
        if spec.actuation:         # as trainer.evaluate's JSON says it
            report["actuation"] = list(spec.actuation)
        latencies_ms = np.asarray(self._latencies_s) * 1e3
        report.update({
            "mode": self.settings.mode,
            "duration_s": spec.duration_s,
            "decisions": per_seed["decisions"],
            "missed_decisions": per_seed["missed_decisions"],
            "plan_timeouts": self.plan_timeouts,
            "realtime_lag_s": self.realtime_lag_s,
            # frame_deadline_s > 0: per intersection, the deadline periods in which no frame went out
            "frame_deadline_s": self.params["frame_deadline_s"],
            "frame_deadline_misses": {i: self.frame_deadline_misses[i] for i in self.ids
                                      if self.frame_deadline_misses[i]},
            "rejected_plans": dict(sorted((k, v) for k, v in self.rejections.items() if v)),
            "plan_authentication": self._verifier is not None,
            # per intersection: per claimed controller label, per reason; and the nodes that
            # published on its plan topic when they came (no GID per message in rclpy Jazzy)
            "unauthenticated_plans": {i: {"by_label": {label: dict(sorted(c.items())) for label, c in labels.items()},
                                          "publishers": sorted(self._plan_publishers[i])}
                                      for i, labels in self._unauthenticated.items() if labels},
            "decision_latency_count": int(latencies_ms.size),
            "decision_latency_median_ms": float(np.median(latencies_ms)) if latencies_ms.size else None,
            "decision_latency_p99_ms": float(np.percentile(latencies_ms, 99)) if latencies_ms.size else None,
            "decision_latency_max_ms": float(latencies_ms.max()) if latencies_ms.size else None,
            "wall_s": wall_s,
            "handshake_s": handshake_s,
            "sim_s_per_wall_s": spec.duration_s / wall_s,
            "wall_split_s": {**dict(zip(("wait", "simulate", "publish"), self._split_s)),
                             "sumo_step": self.sim.step_wall_s},
            "frames": self.settings.frames, "frames_published": self._frames_published,
            "figures_period_s": self.params["figures_period_s"],
            "ros_per_period": [self._period_row(row) for row in self._periods],
        })
        if self.settings.report is not None:
            self.settings.report.parent.mkdir(parents=True, exist_ok=True)
            self.settings.report.write_text(json.dumps(report, indent=2) + "\n")
        self.get_logger().info(
            f"done: {per_seed['completed']} trips completed, ATT {report['att_s']:.1f} s, "
            f"{report['missed_decisions']} missed of {report['decisions']} decisions, "
            f"{report['sim_s_per_wall_s']:.0f} sim s per wall s"
            + (f"; report {self.settings.report}" if self.settings.report else ""))
        return report


    def wait_for_recorder(self) -> bool:
        """A recorded run's end: wait, at most RECORDER_ACK_TIMEOUT_S, until every reader of this
        node's publishers (the recorder's among them) has acknowledged every message. A sample
        lost on the way is repaired only on the writer's next heartbeat, and what is still
        unacknowledged when this node exits is lost to the bag: a lockstep run of 150 s lasts
        about a second, and a test's bag lost /clock from second 70 on and three plan_taken
        streams that way. Returns whether everything was acknowledged (a WARN names the topic
        otherwise)."""
        if not self.params["recorder"]:
            return True
        deadline = time.monotonic() + RECORDER_ACK_TIMEOUT_S
        publishers = [self._clock_pub, self._health_pub, self._metrics_pub, *self._detector_pubs.values(),
                      *self._taken_pubs.values(), *self._rejected_pubs.values()]
        for publisher in publishers:
            left = deadline - time.monotonic()
            if left <= 0 or not publisher.wait_for_all_acked(Duration(nanoseconds=int(left * 1e9))):
                self.get_logger().warning(f"{publisher.topic_name}: not every message acknowledged within "
                                          f"{RECORDER_ACK_TIMEOUT_S:g} s of the run's end; the bag may miss some")
                return False
        return True

    def destroy_node(self) -> None:
        if self._timing is not None:
            self._timing.close()
        super().destroy_node()


USAGE = """usage: python -m sim_node --ros-args [-p NAME:=VALUE ...] [--params-file FILE]   (or tsc-sim)

The ROS 2 sim node: one simulation of a config on /clock, the detector frames of every
intersection, the plans taken from /<id>/green_plan. Its parameters: docs/ros.md."""


def main(argv: list[str] | None = None) -> int:
    from rclpy.experimental import EventsExecutor

    args = sys.argv[1:] if argv is None else argv[1:]
    if {"-h", "--help"} & set(args[:args.index("--ros-args")] if "--ros-args" in args else args):
        print(USAGE)
        return 0
    rclpy.init(args=argv)
    node = executor = None
    code = 0
    try:
        try:
            node = SimNode()
        except (SimNodeError, ConfigError, ValueError) as error:
            # bad parameters or config: one clear message, nothing simulated
            rclpy.logging.get_logger("sim_node").error(str(error))
            return 2
        executor = EventsExecutor()
        executor.add_node(node)
        try:
            node.run(executor)
            node.wait_for_recorder()
        except SimNodeError as error:
            node.get_logger().error(str(error))
            code = 1
        except SumoRefused as error:       # a user's files that SUMO refused mid-run
            node.get_logger().error(str(error))
            code = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        code = 130
    finally:
        close_node(executor, node)
    return code


if __name__ == "__main__":
    sys.exit(main())
