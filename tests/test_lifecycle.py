"""The controllers as managed nodes, over the standard lifecycle_msgs services that
`ros2 lifecycle get|set` calls: a controller started with autostart off is driven through
configure, activate, deactivate, cleanup and shutdown from another process; configure refuses a
broken policy and leaves the node unconfigured; the plan publisher exists only while active; the
shutdown transition ends the process with status 0. Under bringup (lockstep, rl) int3's policy
is swapped mid-run with a live parameter set, as `ros2 param set /int3/controller policy DIR`
does: no decision is missed, int3's plans (every one of them, from the run's recording) name
the old policy up to the swap and the new one after it, and every controller reports the
transition to finalized at the end."""
from __future__ import annotations

import sys
import time

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from lifecycle_msgs.msg import Transition, TransitionEvent
from lifecycle_msgs.srv import ChangeState, GetAvailableTransitions, GetState
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient
from rclpy.qos import QoSProfile

from bringup_helpers import finish, read_report, start_bringup
from msgs_py.bag import Bag
from msgs_py.ros_codec import PLAN_QOS, decode_green_plan, green_plan_topic
from rosproc import REPOSITORY_ROOT, start_ros_process
from sim_node.replay import recorded_plans

WAIT_S = 60.0      # a bound for a loaded machine, not a measured duration
POLICIES = REPOSITORY_ROOT / "params" / "policies"
# two policies trained with the same local actuation (none), so that the swap is allowed
OLD, NEW = POLICIES / "corridor_mappo_neighbor_randomized", POLICIES / "corridor_mappo_scratch_noactuation"
IDS = ("int1", "int2", "int3", "int4", "int5")


class Probe:
    """A node of the test's own: service calls and subscriptions, spun until a result is in."""

    def __init__(self):
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node("lifecycle_probe", context=self.context)
        self.executor = rclpy.executors.SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def until(self, condition, timeout_s: float = WAIT_S) -> bool:
        deadline = time.monotonic() + timeout_s
        while not condition():
            if time.monotonic() >= deadline:
                return False
            self.executor.spin_once(timeout_sec=0.05)
        return True

    def call(self, client, request, resend_s: float | None = None):
        """One service call; `resend_s`: for a query, ask again if no answer came within it (DDS
        may drop a request sent before the server has matched the new client's writer)."""
        assert client.wait_for_service(timeout_sec=WAIT_S), client.srv_name
        deadline = time.monotonic() + WAIT_S
        while True:
            future = client.call_async(request)
            if self.until(future.done, resend_s or WAIT_S):
                return future.result()
            assert resend_s is not None and time.monotonic() < deadline, f"no answer from {client.srv_name}"

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


def test_a_controller_is_driven_through_its_lifecycle_over_the_standard_services(tmp_path, ros_domain_id,
                                                                                  corridor_bundles):
    controller = start_ros_process(
        [sys.executable, "-m", "tsc_ros.controller", "--ros-args", "-r", "__ns:=/int3",
         "-p", f"bundle:={corridor_bundles()}", "-p", "controller:=rl",
         "-p", f"policy:={tmp_path / 'missing'}", "-p", "autostart:=false"],
        name="controller", log_dir=tmp_path, domain_id=ros_domain_id)
    probe = Probe()
    try:
        get = probe.node.create_client(GetState, "/int3/controller/get_state")
        change = probe.node.create_client(ChangeState, "/int3/controller/change_state")
        available = probe.node.create_client(GetAvailableTransitions, "/int3/controller/get_available_transitions")
        params = AsyncParameterClient(probe.node, "/int3/controller")

        def state() -> str:
            return probe.call(get, GetState.Request(), resend_s=2.0).current_state.label

        def transition(label: str) -> bool:
            assert change.wait_for_service(timeout_sec=WAIT_S)
            future = change.call_async(ChangeState.Request(transition=Transition(label=label)))
            if probe.until(future.done, 5.0):
                return future.result().success
            # no answer (DDS may drop a first reply to a new client): the state says whether it ran
            return state() == {"configure": "inactive", "activate": "active", "deactivate": "inactive",
                               "cleanup": "unconfigured", "shutdown": "finalized"}[label]

        def plan_publishers() -> int:
            return probe.node.count_publishers(green_plan_topic("int3"))

        assert state() == "unconfigured", controller.describe()
        labels = {t.transition.label for t in probe.call(available, GetAvailableTransitions.Request(), resend_s=2.0)
                  .available_transitions}
        assert {"configure", "shutdown"} <= labels
        assert not transition("configure")                       # the policy does not exist
        assert state() == "unconfigured"
        assert probe.until(lambda: "missing/manifest.json" in controller.stderr(), 10.0), controller.describe()

        assert params.wait_for_services(timeout_sec=WAIT_S)
        set_policy = params.set_parameters([Parameter("policy", value=str(NEW))])
        assert probe.until(set_policy.done) and set_policy.result().results[0].successful
        assert transition("configure") and state() == "inactive"
        assert plan_publishers() == 0                             # configured, not answering
        assert transition("activate") and state() == "active"
        assert probe.until(lambda: plan_publishers() == 1), controller.describe()
        assert transition("deactivate") and state() == "inactive"
        assert probe.until(lambda: plan_publishers() == 0), controller.describe()
        assert transition("cleanup") and state() == "unconfigured"
        assert transition("shutdown")
        assert controller.wait(WAIT_S) == 0, controller.describe()
    finally:
        probe.close()
        controller.stop()
    log = controller.stderr()
    assert "finalized (from unconfigured)" in log and "Traceback" not in log, controller.describe()


def test_int3_swaps_its_policy_in_a_lockstep_run_without_a_missed_decision(tmp_path, ros_domain_id):
    report_path, bag_path = tmp_path / "report.json", tmp_path / "run.mcap"
    probe = Probe()
    seen: dict[str, list] = {i: [] for i in IDS}          # what the probe hears, to time the swap
    finals: dict[str, list[str]] = {i: [] for i in IDS}
    for ident in IDS:
        probe.node.create_subscription(DiagnosticArray, green_plan_topic(ident),
                                       lambda msg, i=ident: seen[i].append(decode_green_plan(msg)), PLAN_QOS)
        probe.node.create_subscription(TransitionEvent, f"/{ident}/controller/transition_event",
                                       lambda msg, i=ident: finals[i].append(msg.goal_state.label),
                                       QoSProfile(depth=10))
    params = AsyncParameterClient(probe.node, "/int3/controller")
    bringup = start_bringup(tmp_path, ros_domain_id, "--controller", "rl", "--policy", str(OLD),
                            "--duration", "600", "--report", str(report_path), "--metrics-period", "0",
                            "--plan-timeout", "20", "--record", str(bag_path))
    try:
        assert params.wait_for_services(timeout_sec=WAIT_S), bringup.describe()
        # as soon as int3 has answered with the old policy: swap, while the run goes on
        assert probe.until(lambda: len(seen["int3"]) >= 1), bringup.describe()
        swap = params.set_parameters([Parameter("policy", value=str(NEW))])
        assert probe.until(swap.done), bringup.describe()
        assert swap.result().results[0].successful, swap.result().results[0].reason
        assert probe.until(lambda: bringup.popen.poll() is not None
                           and all("finalized" in finals[i] for i in IDS), WAIT_S), bringup.describe()
        code = finish(bringup)
    finally:
        bringup.stop()
        probe.close()
    assert code == 0, bringup.describe()
    report = read_report(report_path)
    assert report["missed_decisions"] == 0 and report["plan_timeouts"] == 0, report
    assert report["rejected_plans"] == {}, report

    old, new = f"rl:{OLD.name}", f"rl:{NEW.name}"
    plans = recorded_plans(Bag(bag_path))                    # every plan of the run, by decision
    int3 = [plans[k] for k in sorted(k for k in plans if k[0] == "int3")]
    ids = [p.decision_id for p in int3]
    assert ids == list(range(ids[0], ids[0] + len(ids))) and len(ids) >= 10, ids   # each decision answered
    names = [p.controller for p in int3]
    swapped_at = names.index(new)
    print(f"int3: {swapped_at} plans by {old}, then {len(names) - swapped_at} by {new}")   # reported, not asserted
    assert swapped_at >= 1 and set(names[:swapped_at]) == {old} and set(names[swapped_at:]) == {new}, names
    for ident in IDS:
        if ident != "int3":
            assert {p.controller for k, p in plans.items() if k[0] == ident} == {old}, ident
    out = bringup.stdout()
    assert "every controller reached finalized (5)" in out, out
    assert out.count("finalized (from active)") == 5, out
