"""Health on /diagnostics: every controller and the sim node report their status once per wall
second, and a SIGKILLed controller turns into an ERROR of its intersection from the sim node
(the plan topic's liveliness lease)."""
import os
import signal
import sys
import time

import pytest

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus

from msgs_py.ros_codec import DIAGNOSTICS_QOS, DIAGNOSTICS_TOPIC
from rosproc import DiagnosticsWatch, start_ros_process
from sim_node.config import load_config

# wall-clock deadlines: the ROS tier runs these alone, after the rest (Makefile, test)
pytestmark = pytest.mark.realtime

WAIT_S = 120.0     # a bound for a loaded machine, not a measured duration


def test_every_node_reports_health_and_a_killed_controller_is_an_error(tmp_path, ros_domain_id, corridor_bundles):
    cfg = load_config("corridor.yaml")
    bundle = corridor_bundles()
    context = rclpy.Context()
    rclpy.init(context=context)
    seen: list[tuple[float, DiagnosticStatus]] = []
    node = rclpy.create_node("health_watch", context=context)
    node.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC,
                             lambda msg: seen.extend((time.monotonic(), s) for s in msg.status), DIAGNOSTICS_QOS)
    executor = rclpy.executors.SingleThreadedExecutor(context=context)
    executor.add_node(node)

    def spin_until(condition) -> bool:
        deadline = time.monotonic() + WAIT_S
        while time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.1)
            if condition():
                return True
        return False

    controllers = {ident: start_ros_process(
        [sys.executable, "-m", "tsc_ros.controller", "--ros-args", "-r", f"__ns:=/{ident}",
         "-p", f"bundle:={bundle}", "-p", "controller:=maxpressure",
         "-p", "use_sim_time:=true"], name=f"{ident}_controller", log_dir=tmp_path, domain_id=ros_domain_id)
        for ident in cfg.ids}
    sim = start_ros_process(
        [sys.executable, "-m", "sim_node", "--ros-args", "-p", f"config:={cfg.path}", "-p", "controller:=maxpressure",
         "-p", "duration:=3600", "-p", "mode:=realtime", "-p", "rate:=5.0", "-p", "handshake_timeout_s:=120.0"],
        name="sim_node", log_dir=tmp_path, domain_id=ros_domain_id)
    try:
        names = {f"{i}/controller" for i in cfg.ids} | {f"sim_node: {i} controller" for i in cfg.ids} | {"sim_node"}
        ok = lambda: names <= {s.name for _, s in seen if s.level == DiagnosticStatus.OK and
                               dict((v.key, v.value) for v in s.values).get("alive", "true") == "true"}
        assert spin_until(ok), sim.describe()
        mine = [s for _, s in seen if s.name == "int3/controller"]
        assert {v.key for v in mine[-1].values} >= {"controller", "policy", "missed_decisions", "stale_neighbours",
                                                     "last_decision_latency_ms"}
        controllers["int3"].popen.send_signal(signal.SIGKILL)
        killed_at = time.monotonic()
        error = lambda: any(t > killed_at and s.name == "sim_node: int3 controller" and s.level == DiagnosticStatus.ERROR
                            for t, s in seen)
        assert spin_until(error), sim.describe()
        first = min(t for t, s in seen if t > killed_at and s.name == "sim_node: int3 controller"
                    and s.level == DiagnosticStatus.ERROR)
        print(f"ERROR on /diagnostics {first - killed_at:.2f} s after the SIGKILL")   # reported, not asserted
        assert "lost its liveliness" in sim.stderr() + sim.stdout()
        others = [s for t, s in seen if t > killed_at and s.name == "sim_node: int2 controller"]
        assert others and others[-1].level != DiagnosticStatus.ERROR
    finally:
        sim.stop(timeout_s=30)
        for process in controllers.values():
            process.stop(timeout_s=30)
        node.destroy_node()
        rclpy.try_shutdown(context=context)


def test_the_sim_node_reports_health_while_it_waits_for_its_controllers(ros_domain_id):
    """No controller comes: all through the handshake /diagnostics says whom the sim node waits
    for (it spins while it waits), and the wait ends with what is missing."""
    from sim_node.node import SimNode

    context = rclpy.Context()
    rclpy.init(context=context, args=["--ros-args", "-p", "duration:=60", "-p", "handshake_timeout_s:=10.0"])
    sim = SimNode(context=context)
    probe = rclpy.create_node("health_watch", context=context)
    seen: list[DiagnosticStatus] = []
    probe.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, lambda msg: seen.extend(msg.status),
                              DIAGNOSTICS_QOS)
    executor = rclpy.executors.SingleThreadedExecutor(context=context)
    executor.add_node(sim)
    executor.add_node(probe)
    try:
        missing = sim.wait_for_controllers(executor)
        assert "/int3/green_plan has no publisher" in missing
        waiting = [s for s in seen if s.name == "sim_node" and s.message.startswith("handshake: waiting")]
        assert waiting and "/int3/green_plan has no publisher" in waiting[-1].message
        idle = [s for s in seen if s.name == "sim_node: int3 controller"]
        assert idle and idle[-1].message == "waiting for the controller"
    finally:
        executor.shutdown()
        sim.destroy_node()
        probe.destroy_node()
        rclpy.try_shutdown(context=context)


def test_a_stalled_detector_feed_is_a_warn_of_its_controllers_within_the_frame_deadline(tmp_path, ros_domain_id):
    """Realtime at 1x: bringup offers the frames with a 2-s deadline (DDS deadline QoS) and the
    controllers request it. The sim node stopped (SIGSTOP) for 4 s: the controllers reading int3
    say so on /diagnostics (WARN, the missed periods counted) before the feed comes back, not
    after sim_timeout_s; a run without a stall counts no miss."""
    from bringup_helpers import command_line, descendants, finish, read_report, start_bringup
    watch = DiagnosticsWatch("deadline_watch")
    report_path = tmp_path / "report.json"
    bringup = start_bringup(tmp_path, ros_domain_id, "--controller", "fixed", "--mode", "realtime", "--rate", "1",
                            "--duration", "40", "--report", str(report_path))

    def values(status):
        return dict((v.key, v.value) for v in status.values)
    try:
        answering = lambda: any(s.name == "int3/controller" and s.level == DiagnosticStatus.OK
                                and values(s)["answered_decisions"] != "0" for _, s in watch.seen)
        assert watch.spin_until(answering, WAIT_S, bringup), bringup.describe()
        assert all(values(s)["frame_deadline_misses"] == "0" for _, s in watch.seen if s.name.endswith("/controller"))
        [sim_pid] = [p for p in descendants(bringup.pid) if " -m sim_node " in command_line(p) + " "]
        os.kill(sim_pid, signal.SIGSTOP)
        stopped_at = time.monotonic()
        try:
            warned = lambda: any(t > stopped_at and s.name == "int3/controller" and s.level == DiagnosticStatus.WARN
                                 and "deadline" in s.message for t, s in watch.seen)
            assert watch.spin_until(warned, 4.0, bringup), [(round(t - stopped_at, 2), s.name, s.message)
                                                           for t, s in watch.seen[-12:]]
            first = min(t for t, s in watch.seen if t > stopped_at and s.name == "int3/controller"
                        and "deadline" in s.message)
            print(f"int3/controller WARN {first - stopped_at:.2f} s after the sim node stopped")
            # the 2-s deadline plus up to a health period (1 s); the margin is for a loaded machine
            assert first - stopped_at <= 3.5
        finally:
            os.kill(sim_pid, signal.SIGCONT)
        assert finish(bringup) == 0, bringup.describe()
    finally:
        bringup.stop()
        watch.close()
    report = read_report(report_path)
    assert report["frame_deadline_s"] == 2.0
    assert sum(report["frame_deadline_misses"].values()) >= 1, report["frame_deadline_misses"]
