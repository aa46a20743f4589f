"""The ROS 2 controller node: one per intersection (or several in one process with
--namespaces), built from a controller bundle, answering each due decision of its intersection
with a GreenPlan from its own frame and the frames its controller reads. Its topics, waiting and
stale rules, lifecycle and the sim node's absence: docs/internals.md, "The controller node"."""
from __future__ import annotations

import faulthandler
import functools
import os
import signal
import sys
import threading
import time
from collections import Counter, deque
from collections.abc import Mapping

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.clock import Clock, ClockType
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.executors import ExternalShutdownException
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.task import Future
from rclpy.time_source import CLOCK_TOPIC, TimeSource
from rosgraph_msgs.msg import Clock as ClockMsg

from msgs_py.messages import DetectorFrame, GreenPlan, MessageError
from msgs_py.names import parent_namespace, ros_name
from msgs_py.plan_auth import KeyFile, PlanKeyError, sign_plan
from msgs_py.ros_cdr import CdrError, read_header
from msgs_py.ros_codec import (CLOCK_QOS, DETECTOR_QOS, DIAGNOSTICS_QOS, DIAGNOSTICS_TOPIC, PLAN_QOS, encode_health,
                               with_deadline,
                               deserialize_detector_frame, detectors_topic,
                               green_plan_topic, serialize_green_plan, stamp_to_seconds)
from tsc_ros.bundle import Bundle, BundleError, build_controller, read_bundle
from tsc_ros.decision import Controller, watched
from tsc_ros.errors import ConfigError
from tsc_ros.latency import CONTROLLER_COLUMNS, log_line, open_timing_log
from tsc_ros.layout import IntersectionLayout
from tsc_ros.parameters import Param, ParameterError
from tsc_ros.plans import NODE_CONTROLLERS
from tsc_ros.ros_params import add_live_callback, declare
from tsc_ros.ros_teardown import close_node
_DUE_MARK = b"true"
RECENT_FRAMES = 16          # neighbour frames kept per watched intersection (see the docstring)
_MATCH_POLL_S = 0.005
_SPIN_SLICE_S = 1.0
_WATCHDOG_PERIOD_S = 0.5
HEALTH_PERIOD_S = 1.0       # wall s between /diagnostics messages
TEARDOWN_REPORT_S = 10.0    # stop requested and still running: dump every thread's traceback
SUCCESS, FAILURE = TransitionCallbackReturn.SUCCESS, TransitionCallbackReturn.FAILURE


USAGE = """usage: python -m tsc_ros.controller --bundle DIR --intersection ID [--controller KIND] [--ros-args ...]
       python -m tsc_ros.controller --ros-args -r __ns:=/<id> -p bundle:=DIR [-p NAME:=VALUE ...] [--params-file FILE]
       python -m tsc_ros.controller --namespaces /<id>,/<id>,... --ros-args --params-file FILE

The ROS 2 controller node of one intersection (namespace /<id>), built from a controller bundle
(python -m sim_node.bundle CONFIG --out DIR). --bundle, --intersection and --controller set the
parameters of those names (--intersection also the namespace, its ROS name, unless the ROS
arguments give one). With --namespaces, one process
runs the controller nodes of several intersections on one executor (each node /<id>/controller
with its own parameters from the file, lifecycle and topics, as if it ran alone); bringup's
--controllers-per-process does this for simulation speed. Its parameters, diagnostics,
lifecycle and exit statuses: docs/ros.md."""


class ControllerNodeError(RuntimeError):
    """A parameter or config the controller node cannot start with (the message names it)."""


class NeighbourFrames(Mapping):
    """The neighbour frames a controller sees: what `given_frames(layout, controller, frames)`
    gives for the fresh watched intersections (in `watched` order), each decoded only when the
    controller reads it."""

    def __init__(self, node: "ControllerNode", idents: list[str]):
        self._node, self._idents = node, idents

    def __getitem__(self, ident: str) -> DetectorFrame:
        frame = self._node.frame(ident) if ident in self._idents else None
        if frame is None:
            raise KeyError(ident)
        return frame

    def __iter__(self):
        return (i for i in self._idents if self._node.frame(i) is not None)

    def __len__(self) -> int:
        return sum(1 for _ in self)

    def __contains__(self, ident) -> bool:
        return ident in self._idents and self._node.frame(ident) is not None


PARAMETERS = (
    Param("intersection", "", "the intersection id this node controls ('': the namespace, which is its "
                              "ROS name, msgs_py.names.ros_name)"),
    Param("bundle", "", "the controller bundle's folder (python -m sim_node.bundle CONFIG --out DIR): the "
                        "layouts, plans, MaxPressure settings and policy this node runs"),
    Param("controller", "fixed", "decision logic; a set loads the new controller and swaps it in between "
                                 "two decisions", choices=NODE_CONTROLLERS, live=True),
    Param("policy", "", "policy artifact directory for controller rl ('': the bundle's); a set loads and "
                        "checks it, then swaps it in between two decisions", live=True),
    Param("neighbours", [], "this intersection's neighbours, whose frames an rl controller reads ([]: the "
                            "bundle's topology)"),
    Param("stale_after_s", 2.0, "a neighbour frame further than this from the own frame's stamp counts as "
                                "absent (simulated s)", lo=0.0, live=True),
    Param("neighbour_wait_s", 0.5, "wall s to wait for neighbours' frames of the own frame's second",
          lo=0.0, live=True),
    Param("plan_match_wait_s", 2.0, "wall s to wait for the sim node's plan subscription before sending a plan",
          lo=0.0, live=True),
    Param("sim_timeout_s", 10.0, "wall s without own frames after which the sim node counts as gone and "
                                 "the node exits 0 (0: never)", lo=0.0),
    Param("frame_deadline_s", 0.0, "wall s: a watched intersection's frames requested with this deadline (DDS "
          "deadline QoS), each missed period counted and a WARN on /diagnostics (0: none; the sim node must offer "
          "one at most as long, its frame_deadline_s; bringup sets both in realtime)", lo=0.0, hi=3600.0),
    Param("plan_key", "", "the intersection's plan key file (msgs_py.plan_auth: 64 hex digits, mode 0600): "
                          "every plan is signed with it, and the file is reread when it changes (rotation); "
                          "'': plans go out unsigned, which a sim node that authenticates refuses"),
    Param("timing_log", "", "one line per decision answered: intersection, decision id, when its due frame "
                            "reached the node and when the plan went out (tsc_ros.latency; '': none)"),
    Param("autostart", True, "configure and activate at start-up, exit 2 if configure fails (false: stay "
                             "unconfigured until a lifecycle manager, bringup or `ros2 lifecycle set`, "
                             "drives the transitions)"),
)


def _transition(callback):
    """A lifecycle callback that logs what it raised (rclpy turns an exception into ERROR
    without a word) and then reports ERROR."""
    @functools.wraps(callback)
    def run(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            return callback(self, state)
        except Exception as error:
            self.get_logger().error(f"{callback.__name__[3:]} failed: {type(error).__name__}: {error}")
            return TransitionCallbackReturn.ERROR
    return run


class ControllerNode(LifecycleNode):
    """Answers the decisions of one intersection from its own frame and the frames of the
    intersections its controller reads (an rl policy: its neighbours')."""

    def __init__(self, **node_options):
        super().__init__("controller", **node_options)
        self.params = declare(self, PARAMETERS)
        # the node lives at <run namespace>/<intersection>/controller: the run's topics are under
        # the namespace above its own (msgs_py.names), its intersection the last part of its own
        self.run_ns = parent_namespace(self.get_namespace())
        self.ident = self.params["intersection"] or self.get_namespace().rstrip("/").rpartition("/")[2]
        self.stale_after_s = self.params["stale_after_s"]
        self.neighbour_wait_s = self.params["neighbour_wait_s"]
        self.plan_match_wait_s = self.params["plan_match_wait_s"]
        self.sim_timeout_s = self.params["sim_timeout_s"]
        self.autostart = self.params["autostart"]
        # tsc_ros.latency: a line per decision answered
        self._timing = (open_timing_log(self.params["timing_log"], CONTROLLER_COLUMNS)
                        if self.params["timing_log"] else None)
        self.finished = Future()         # done when finalized (or the sim node is gone)
        self.sim_gone = False
        self._last_own_at: float | None = None

        # configure builds these; activate adds the plan publisher
        self.kind = self.params["controller"]
        self.controller: Controller | None = None
        self.layout: IntersectionLayout | None = None
        self.watched: tuple[str, ...] = ()
        self._shapes: dict = {}
        self._frame_subs: dict = {}
        self._plan_pub = None
        self._key: KeyFile | None = None          # configure reads it (parameter plan_key)
        self._key_error = ""
        self._latest: dict[str, bytes] = {}              # the own intersection's latest frame
        self._recent: dict[str, deque[bytes]] = {}      # watched: their last RECENT_FRAMES frames
        self._given: dict[str, bytes | None] = {}        # watched: the frames of the decision answered
        self._decoded: dict[str, tuple[bytes, DetectorFrame | None]] = {}
        self._warned: set[str] = set()
        self._pending: DetectorFrame | None = None
        self._pending_deadline = 0.0
        self._answered_id = -1
        # health, on /diagnostics once per wall second
        self.answered = 0                 # decisions answered with a plan
        self.failed = 0                   # due decisions the controller failed to answer
        self._last_failed = False
        self._stale: tuple[str, ...] = ()     # watched intersections absent at the last decision
        self.deadline_misses: Counter[str] = Counter()    # per watched intersection: missed frame periods
        self._deadline_reported: Counter[str] = Counter()
        self._last_latency_ms = float("nan")  # own due frame in -> plan out, wall ms
        self._pending_since = 0.0
        self._health_pub = self.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, DIAGNOSTICS_QOS)
        self.create_timer(HEALTH_PERIOD_S, self._publish_health, clock=Clock(clock_type=ClockType.STEADY_TIME))
        # wall clock: under use_sim_time the simulated clock stands still while lockstep waits
        self._wait_timer = self._make_wait_timer()
        if self.sim_timeout_s > 0:
            self.create_timer(min(_WATCHDOG_PERIOD_S, self.sim_timeout_s / 2), self._check_sim,
                              clock=Clock(clock_type=ClockType.STEADY_TIME))
        add_live_callback(self, PARAMETERS, self._apply_parameters)

    @property
    def state(self) -> str:
        """The lifecycle state: unconfigured, inactive, active, finalized (or a transition)."""
        return self._state_machine.current_state[1]

    @property
    def active(self) -> bool:
        return self._plan_pub is not None

    # -- the lifecycle -------------------------------------------------------------------
    @_transition
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            # a key that cannot be used stops configure: unsigned plans would only be refused
            self._key = KeyFile(self.params["plan_key"]) if self.params["plan_key"] else None
            self._install(*self._build(self.params["controller"], self.params["policy"]))
        except (ControllerNodeError, ConfigError, ValueError) as error:
            self.get_logger().error(str(error))
            return FAILURE
        return SUCCESS

    @_transition
    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        # the sim node's handshake takes a plan publisher as "controller ready"
        self._plan_pub = self.create_publisher(DiagnosticArray, green_plan_topic(self.ident, self.run_ns), PLAN_QOS)
        self.get_logger().info(f"active: answering the decisions of {self.ident} ({self._label()})")
        frame = self.frame(self.ident)      # a decision due right now is answered, not missed
        if frame is not None and frame.decision_due and frame.decision_id != self._answered_id:
            self._take_due(frame, time.monotonic())
        return SUCCESS

    @_transition
    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._stop_answering()
        self.get_logger().info(f"inactive: not answering; the signal executor keeps the previous green of "
                               f"{self.ident}")
        return SUCCESS

    @_transition
    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._release()
        self.get_logger().info("unconfigured: controller and subscriptions released")
        return SUCCESS

    @_transition
    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._release()
        self.get_logger().info(f"finalized (from {state.label})")
        if not self.finished.done():
            self.finished.set_result(True)
        return SUCCESS

    @_transition
    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._release()
        return SUCCESS                       # back to unconfigured

    def destroy_node(self) -> None:
        if self._timing is not None:
            self._timing.close()
        super().destroy_node()

    def finalize(self) -> None:
        """The shutdown transition, from whatever primary state the node is in (SIGINT,
        SIGTERM, the sim node gone); nothing if it is finalized already."""
        if self.state != "finalized":
            self.trigger_shutdown()

    def _stop_answering(self) -> None:
        self._wait_timer.cancel()
        self._pending = None
        if self._plan_pub is not None:
            self.destroy_publisher(self._plan_pub)
            self._plan_pub = None

    def _release(self) -> None:
        """Back to what __init__ left: no plan publisher, no controller, no subscriptions."""
        self._stop_answering()
        for subscription in self._frame_subs.values():
            self.destroy_subscription(subscription)
        self._frame_subs.clear()
        self._latest.clear()
        self._recent.clear()
        self._given.clear()
        self._decoded.clear()
        self.controller, self.layout, self.watched = None, None, ()

    # -- building and swapping the controller ----------------------------------------------
    def _build(self, kind: str, policy: str) -> tuple[str, Bundle, IntersectionLayout, Controller]:
        if not self.params["bundle"]:
            raise ControllerNodeError("parameter bundle is empty: the node runs from a controller bundle "
                                      "(python -m sim_node.bundle CONFIG --out DIR)")
        try:
            bundle = read_bundle(self.params["bundle"])
        except BundleError as error:
            raise ControllerNodeError(f"parameter bundle={self.params['bundle']!r}: {error}") from None
        neighbours = tuple(self.params["neighbours"]) or None       # []: the bundle's topology
        layout, controller = build_controller(bundle, self.ident, kind, policy or None, neighbours)
        self.ident = layout.id        # the bundle's id, also when the namespace gave its ROS name
        return kind, bundle, layout, controller

    def _install(self, kind: str, bundle: Bundle, layout: IntersectionLayout, controller: Controller) -> None:
        """Use `controller` from the next decision on, subscribed to whatever it reads."""
        self.kind, self.layout, self.controller = kind, layout, controller
        self.watched = watched(layout, controller)     # the intersections listened to
        # what a frame of each intersection read here must look like
        self._shapes = {i: (bundle.layouts[i].in_lanes, bundle.layouts[i].out_lanes, len(bundle.layouts[i].phases))
                        for i in (self.ident, *self.watched)}
        qos = with_deadline(DETECTOR_QOS, self.params["frame_deadline_s"])

        def events(ident: str) -> SubscriptionEventCallbacks:
            return SubscriptionEventCallbacks(deadline=lambda info, ident=ident: self._on_deadline(ident, info))
        if self.ident not in self._frame_subs:
            self._frame_subs[self.ident] = self.create_subscription(
                DiagnosticArray, detectors_topic(self.ident, self.run_ns), self._on_own_frame, qos, raw=True,
                event_callbacks=events(self.ident))
        for n in self.watched:
            if n not in self._frame_subs:
                self._frame_subs[n] = self.create_subscription(
                    DiagnosticArray, detectors_topic(n, self.run_ns), lambda raw, n=n: self._on_neighbour_frame(n, raw),
                    qos, raw=True, event_callbacks=events(n))
        self.get_logger().info(f"{kind} controller for {self.ident}; listens to "
                               f"{', '.join(self.watched) or 'no other intersection'}")

    def _label(self) -> str:
        if self.controller is None:
            return self.kind
        return getattr(self.controller, "label", self.controller.name)

    def _make_wait_timer(self):
        return self.create_timer(max(self.neighbour_wait_s, 1e-3), self._on_wait_timeout,
                                 clock=Clock(clock_type=ClockType.STEADY_TIME), autostart=False)

    def _apply_parameters(self, changes: Mapping) -> None:
        """The on-set callback's work (it runs between two callbacks, so never inside a decision).
        Unconfigured, a new controller or policy is only noted: configure loads and checks it."""
        if "controller" in changes or "policy" in changes:
            kind = changes.get("controller", self.kind)
            policy = changes.get("policy", self.params["policy"])
            if self.controller is not None:
                try:
                    built = self._build(kind, policy)
                except (ControllerNodeError, ConfigError, ValueError) as error:
                    name = "policy" if "policy" in changes else "controller"
                    raise ParameterError(f"parameter {name}={changes[name]!r}: {error} (the running "
                                         f"{self._label()} controller stays)") from None
                self._install(*built)
            self.kind = kind
            self.params.update(controller=kind, policy=policy)
        for name in ("stale_after_s", "neighbour_wait_s", "plan_match_wait_s"):
            if name in changes:
                setattr(self, name, changes[name])
                self.params[name] = changes[name]
        if "neighbour_wait_s" in changes:
            self._wait_timer.cancel()
            self.destroy_timer(self._wait_timer)
            self._wait_timer = self._make_wait_timer()

    # -- frames in -----------------------------------------------------------------------
    @staticmethod
    def _raw_stamp_s(raw: bytes | None) -> float | None:
        """Simulated time of a serialized frame from its header alone; None if none or unreadable."""
        if raw is None:
            return None
        try:
            return stamp_to_seconds(read_header(raw).stamp)
        except CdrError:
            return None

    def _frame_at(self, ident: str, stamp_s: float) -> bytes | None:
        """The frame of watched `ident` stamped `stamp_s` if one of its recent ones is, else its
        latest (None if none)."""
        recent = self._recent.get(ident)
        if not recent:
            return None
        for raw in reversed(recent):
            stamp = self._raw_stamp_s(raw)
            if stamp == stamp_s:
                return raw
            if stamp is not None and stamp < stamp_s:
                break
        return recent[-1]

    def frame(self, ident: str) -> DetectorFrame | None:
        """The own latest frame, or the frame of a watched intersection given to the decision
        being answered, decoded once; None if none or malformed."""
        raw = self._given.get(ident) if ident != self.ident else self._latest.get(ident)
        if raw is None:
            return None
        cached = self._decoded.get(ident)
        if cached is not None and cached[0] is raw:
            return cached[1]
        try:
            frame = deserialize_detector_frame(raw)
            if frame.intersection != ident:
                raise MessageError(f"frame of {frame.intersection!r} on {detectors_topic(ident, self.run_ns)}")
        except (MessageError, ValueError) as error:
            frame = None
            self._warn_once(ident, f"ignoring a malformed frame on {detectors_topic(ident, self.run_ns)}: {error}")
        else:
            lanes, out_lanes, n_phases = self._shapes[ident]
            if frame.lane_ids != lanes or frame.out_lane_ids != out_lanes or len(frame.green_s) != n_phases:
                self._warn_once(f"{ident}:shape", (
                    f"ignoring a malformed frame on {detectors_topic(ident, self.run_ns)}: {len(frame.lane_ids)} lanes, "
                    f"{len(frame.out_lane_ids)} outgoing lanes, {len(frame.green_s)} phases; the layout of "
                    f"{ident} has {len(lanes)}, {len(out_lanes)}, {n_phases} (or other lane ids)"))
                frame = None
        self._decoded[ident] = (raw, frame)
        return frame

    def _warn_once(self, key: str, text: str) -> None:
        if key not in self._warned:
            self._warned.add(key)
            self.get_logger().warning(f"{text} (further ones are not logged)")

    def _on_own_frame(self, raw: bytes) -> None:
        self._latest[self.ident] = raw
        self._last_own_at = time.monotonic()
        if _DUE_MARK not in raw:
            return
        frame = self.frame(self.ident)
        # one answer per decision: a repeat of the last answered one is dropped; any other id is
        # answered (the sim node takes only the plan of the decision it owes), so a forged frame
        # with a far-ahead id costs one rejected plan, not the decisions that follow
        if frame is None or not frame.decision_due or frame.decision_id == self._answered_id or not self.active:
            return
        self._take_due(frame, self._last_own_at)

    def _take_due(self, frame: DetectorFrame, since: float) -> None:
        """Answer `frame`'s decision, due since `since` (time.monotonic: when its frame came in)."""
        self._pending = frame
        self._pending_since = since
        self._pending_deadline = self._pending_since + self.neighbour_wait_s
        self._try_answer()

    def _on_neighbour_frame(self, ident: str, raw: bytes) -> None:
        recent = self._recent.get(ident)
        if recent is None:
            recent = self._recent[ident] = deque(maxlen=RECENT_FRAMES)
        recent.append(raw)
        if self._pending is not None:
            self._try_answer()

    def _check_sim(self) -> None:
        """The watchdog: frames came, then none for sim_timeout_s: the sim node is gone."""
        if self._last_own_at is None or self.finished.done():
            return
        silent_s = time.monotonic() - self._last_own_at
        if silent_s > self.sim_timeout_s:
            self.get_logger().warning(
                f"no message on {detectors_topic(self.ident, self.run_ns)} for {silent_s:.1f} s (sim_timeout_s "
                f"{self.sim_timeout_s:g}): the sim node is gone; shutting down")
            self.sim_gone = True
            self.finished.set_result(True)

    def _on_wait_timeout(self) -> None:
        self._wait_timer.cancel()
        if self._pending is not None:
            self._try_answer(force=True)

    # -- plans out -----------------------------------------------------------------------
    def _try_answer(self, force: bool = False) -> None:
        frame = self._pending
        behind, fresh = [], []
        self._given = {}
        for n in self.watched:
            raw = self._given[n] = self._frame_at(n, frame.stamp_s)
            stamp_s = self._raw_stamp_s(raw)
            if stamp_s is None or stamp_s < frame.stamp_s:
                behind.append(n)
            if stamp_s is not None and abs(stamp_s - frame.stamp_s) <= self.stale_after_s:
                fresh.append(n)       # the stale rule: older or newer by more is absent
        if behind and not force and time.monotonic() < self._pending_deadline:
            if any(self.count_publishers(detectors_topic(n, self.run_ns)) > 0 for n in behind):
                if self._wait_timer.is_canceled():
                    self._wait_timer.reset()     # fires neighbour_wait_s from now: the bound
                return
        self._wait_timer.cancel()
        self._pending = None
        self._answered_id = frame.decision_id
        self._stale = tuple(n for n in self.watched if n not in fresh)
        try:
            plan = self.controller.plan(frame, NeighbourFrames(self, fresh))
        except Exception as error:   # a controller bug must cost one decision, not the node
            self.failed += 1
            self._last_failed = True
            self._warn_once("plan", f"{self._label()} controller failed on decision {frame.decision_id}: "
                                    f"{type(error).__name__}: {error}; no plan sent")
            return
        self._last_failed = False
        if plan is not None:
            sent_at = self._publish(plan)
            self.answered += 1
            self._last_latency_ms = (time.monotonic() - self._pending_since) * 1e3
            if self._timing is not None:
                log_line(self._timing, self.ident, frame.decision_id, self._pending_since, sent_at)

    def _reload_key(self) -> None:
        """Rotation: a changed key file signs from the next plan on; an unusable one is refused
        and the key in use stays (an error the operator sees, not unsigned plans)."""
        if self._key is None:
            return
        try:
            key = self._key.reload()
        except PlanKeyError as error:
            self._key_error = str(error)
            self._warn_once(f"key {error}", f"{error}; still signing with key {self._key.key.key_id}")
            return
        self._key_error = ""
        if key is not None:
            self.get_logger().info(f"plan key {key.key_id} from {self._key.path}: signing with it from now on")

    def _on_deadline(self, ident: str, info) -> None:
        """DDS: `ident`'s frames missed their deadline (frame_deadline_s) `total_count_change` times."""
        self.deadline_misses[ident] += info.total_count_change

    def _publish_health(self) -> None:
        """One status: ERROR when the last decision failed or the sim node is gone, WARN when the
        node is not active (it answers nothing), a watched intersection was absent (stale or
        silent) at the last decision or a replaced key file was refused, else OK."""
        self._reload_key()
        if self._last_failed or self.sim_gone:
            level = "ERROR"
            text = "the sim node is gone" if self.sim_gone else "the controller failed on the last decision"
        elif not self.active:
            level, text = "WARN", f"{self.state}: not answering decisions"
        elif fresh := [i for i in self.deadline_misses if self.deadline_misses[i] > self._deadline_reported[i]]:
            level, text = "WARN", (f"frames missed their {self.params['frame_deadline_s']:g}-s deadline since the last "
                                   f"report: {', '.join(f'{i} ({self.deadline_misses[i] - self._deadline_reported[i]})' for i in fresh)}")
        elif self._stale:
            level, text = "WARN", f"absent at the last decision: {', '.join(self._stale)}"
        elif self._key_error:
            level, text = "WARN", self._key_error
        else:
            level, text = "OK", f"{self.answered} decisions answered"
        age_s = time.monotonic() - self._last_own_at if self._last_own_at is not None else float("nan")
        policy = self.params["policy"] if self.kind == "rl" else ""
        self._health_pub.publish(encode_health(self.get_clock().now().to_msg(), [(
            level, f"{self.ident}/controller", self.ident, text, (
                ("state", self.state), ("controller", self._label()), ("policy", policy),
                ("answered_decisions", self.answered), ("missed_decisions", self.failed),
                ("frame_deadline_misses", sum(self.deadline_misses.values())),
                ("stale_neighbours", ",".join(self._stale)),
                ("plan_key", self._key.key.key_id if self._key is not None else "none (unsigned)"),
                ("last_decision_latency_ms", self._last_latency_ms), ("last_frame_age_s", age_s)))]))
        self._deadline_reported = Counter(self.deadline_misses)

    def _publish(self, plan: GreenPlan) -> float:
        """Send `plan`; returns time.monotonic just before it went out (the sim node may take it
        before `publish` returns here)."""
        if self._plan_pub.get_subscription_count() == 0:
            # a plan sent before the sim node's subscription matched would be lost
            deadline = time.monotonic() + self.plan_match_wait_s
            while self._plan_pub.get_subscription_count() == 0 and time.monotonic() < deadline:
                time.sleep(_MATCH_POLL_S)
        if self._key is not None:
            plan = sign_plan(plan, self._key.key)
        data = serialize_green_plan(plan)     # the bytes of encode_green_plan, faster
        sent_at = time.monotonic()
        self._plan_pub.publish(data)
        return sent_at


def share_sim_clock(nodes: list) -> TimeSource | None:
    """One /clock subscription for the controller nodes of a process instead of one per node.

    Each rclpy node on simulated time (`use_sim_time`) subscribes /clock through a time source of
    its own, so a process of N controller nodes ran N Python callbacks per clock message on top
    of the frames' (25 on the grid in one process), and the frames of due decisions queued behind
    them (docs/ros.md, "One /clock subscription per process"). Here every
    node on simulated time gives its own subscription up and one time source, subscribed through
    the first of them, sets all their clocks. A node's `use_sim_time` keeps its meaning and stays
    live: set to false, that node's own time source turns its clock back to wall time; set to
    true again, the shared time source is what feeds it. Returns the shared time source (None:
    fewer than two nodes on simulated time, nothing changed).

    rclpy has no public handle on a node's own time source; `Node._time_source` is the one its
    constructor makes (rclpy Humble to Jazzy), and `TimeSource.detach_node` drops its /clock
    subscription while its clock stays attached.
    """
    on_sim = [node for node in nodes if node._time_source.ros_time_is_active]
    if len(on_sim) < 2:
        return None
    shared = TimeSource()
    on_sim[0].create_subscription(ClockMsg, CLOCK_TOPIC, shared.clock_callback, CLOCK_QOS)
    shared.ros_time_is_active = True     # no node attached: this subscribes nothing itself
    for node in on_sim:
        node._time_source.detach_node()
        shared.attach_clock(node.get_clock())
    return shared


OWN_OPTIONS = ("--namespaces", "--bundle", "--intersection", "--controller")


def _own_options(args: list[str]) -> tuple[list[str] | None, list[str]]:
    """The options before --ros-args: the namespaces of the nodes this process runs (None: one
    node, namespaced by the ROS arguments) and the ROS arguments the others stand for.
    ControllerNodeError if malformed."""
    own = args[:args.index("--ros-args")] if "--ros-args" in args else args
    given: dict[str, str] = {}
    for k in range(0, len(own), 2):
        if own[k] not in OWN_OPTIONS or k + 1 >= len(own) or own[k] in given:
            raise ControllerNodeError(f"arguments {' '.join(own)!r}: expected {' VALUE, '.join(OWN_OPTIONS)} VALUE "
                                      "(each at most once) before --ros-args")
        given[own[k]] = own[k + 1]
    names = None
    if "--namespaces" in given:
        names = [n.strip() for n in given["--namespaces"].split(",")]
        if not all(n.startswith("/") and len(n) > 1 for n in names) or len(set(names)) != len(names):
            raise ControllerNodeError(f"--namespaces {given['--namespaces']!r}: expected distinct namespaces "
                                      "such as /int1,/int2")
        if "--intersection" in given:
            raise ControllerNodeError("--intersection names one node's intersection: not with --namespaces")
    ros_args = [a for option in OWN_OPTIONS[1:] if option in given
                for a in ("-p", f"{option[2:]}:={given[option]}")]
    rest = args[len(own) + 1:] if "--ros-args" in args else []
    if "--intersection" in given and not any(a.startswith("__ns:=") for a in rest):
        ros_args += ["-r", f"__ns:=/{ros_name(given['--intersection'])}"]
    return names, (["--ros-args", *ros_args] if ros_args else [])


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv[1:]
    if {"-h", "--help"} & set(args[:args.index("--ros-args")] if "--ros-args" in args else args):
        print(USAGE)
        return 0
    try:
        namespaces, own_ros_args = _own_options(args)
    except ControllerNodeError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    argv = [*(sys.argv if argv is None else argv), *own_ros_args]
    from rclpy.experimental import EventsExecutor
    from rclpy.signals import SignalHandlerOptions

    # SIGINT / SIGTERM only set a flag that the spin loop checks between slices: with rclpy's own
    # handlers a KeyboardInterrupt is raised inside whichever callback runs at that moment, which
    # the EventsExecutor logs as a callback failure and after which the node may neither spin nor
    # exit.
    stop = threading.Event()
    rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)   # reads --ros-args only

    def request_stop(*_) -> None:
        stop.set()
        # a teardown that hangs (in DDS, at 26 nodes stopping at once) says where, once
        faulthandler.dump_traceback_later(TEARDOWN_REPORT_S, exit=False)

    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, request_stop)
    nodes: list[ControllerNode] = []
    executor = None
    try:
        try:
            for namespace in namespaces or [None]:
                nodes.append(ControllerNode() if namespace is None else ControllerNode(namespace=namespace))
        except (ControllerNodeError, ConfigError, ValueError) as error:
            rclpy.logging.get_logger("controller").error(str(error))
            return 2
        share_sim_clock(nodes)
        executor = EventsExecutor()
        for node in nodes:
            executor.add_node(node)
        for node in nodes:
            if node.autostart:
                if node.trigger_configure() != SUCCESS:
                    return 2              # on_configure logged the one line saying why
                node.trigger_activate()
        # Not executor.spin(): EventsExecutor.spin() of rclpy 7.1 (Jazzy) busy-waits and never
        # sees SIGINT/SIGTERM. Spinning on a future that never completes stays inside the
        # executor between messages (spin_once returns to Python after every one, about 1.6x
        # the CPU per message) and returns at each slice, so a shutdown is noticed. The process
        # runs until every one of its nodes has finished.
        while rclpy.ok() and not stop.is_set():
            running = [node for node in nodes if not node.finished.done()]
            if not running:
                break
            executor.spin_until_future_complete(running[0].finished, timeout_sec=_SPIN_SLICE_S)
        # however the run ended (a signal, the shutdown transition from a lifecycle manager, the
        # sim node gone), a teardown that hangs from here on prints every thread's traceback
        faulthandler.dump_traceback_later(TEARDOWN_REPORT_S, exit=False)
        for node in nodes:
            node.finalize()      # a signal or the sim node gone: the same transition to finalized
    except ExternalShutdownException:     # the context was shut down from elsewhere
        pass
    finally:
        # the hang report stays armed until the process is gone: a teardown that hangs says where
        close_node(executor, nodes)
        # the status is decided: a signal from now on (a supervisor stopping what it thinks still
        # runs) must not turn it into death by that signal while the native teardown finishes at
        # interpreter exit, which can take seconds on a loaded machine (Python restores the
        # default handlers then, but leaves an ignored signal ignored)
        for signum in (signal.SIGINT, signal.SIGTERM):
            signal.signal(signum, signal.SIG_IGN)
    return 0


def run() -> None:
    """The process: `main`, then its end without the interpreter's finalization (the console
    script `tsc-controller` and `python -m tsc_ros.controller`).

    Every ROS entity is gone once `main` returns (close_node: the executor, the nodes, the
    context, in that order) and the status is decided; what is left is finalization, where
    native destructors run, and with many controller processes stopping at once on a loaded
    machine one of them can hang there. So the process ends here, its output flushed."""
    status = main()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(status)


if __name__ == "__main__":
    run()
