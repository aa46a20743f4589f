"""The corridor on ROS 2 end to end: bringup starts the sim node and a controller process per
intersection, plans flow on /<id>/green_plan (read by another process), the report is complete;
bad input stops bringup and the sim node before anything runs.
"""
import os
import subprocess
import sys

import numpy as np
import pytest
import yaml

from bringup_helpers import finish, read_report, start_bringup
from rosproc import start_ros_process
from sim_node.config import PARAMS_DIR
from sim_node.metrics import METRIC_KEYS
from tsc_ros.latency import decision_stages, slowest_decision, stage_summary

SUMMARY_KEYS = {"scenario", "controller", "seeds", "per_seed", *METRIC_KEYS,
                *(f"{k}_std" for k in METRIC_KEYS)}
ROS_KEYS = {"mode", "missed_decisions", "decisions", "plan_timeouts", "rejected_plans",
            "decision_latency_count", "decision_latency_median_ms", "decision_latency_p99_ms",
            "decision_latency_max_ms", "sim_s_per_wall_s", "wall_s", "handshake_s", "duration_s", "realtime_lag_s", "wall_split_s"}


def echoed(text: str) -> list[dict]:
    return [doc for doc in yaml.safe_load_all(text) if doc is not None]


def wait_for_subscriber(topic: str, timeout_s: float) -> bool:
    """Whether a subscription to `topic` shows up in the ROS graph within `timeout_s`."""
    import time

    import rclpy
    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        node = rclpy.create_node("test_graph_probe", context=context)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if node.count_subscribers(topic) > 0:
                return True
            time.sleep(0.05)
        return False
    finally:
        rclpy.try_shutdown(context=context)


def test_bringup_lockstep_run_publishes_plans_and_reports_every_key(tmp_path, ros_domain_id):
    # the watcher subscribes first; plans are volatile, so the run must also outlast the discovery
    # of each new controller's publisher by the watcher: on a loaded 2-core machine a 240-s
    # lockstep run (about a second of wall time) once ended before it, so the run is 1800 s
    echo = start_ros_process([sys.executable, "-m", "tsc_ros.echo", "/int3/green_plan", "--once",
                              "--timeout", "90"], name="echo", log_dir=tmp_path, domain_id=ros_domain_id)
    bringup = None
    try:
        assert wait_for_subscriber("/int3/green_plan", 20.0), echo.describe()
        report_path = tmp_path / "report.json"
        timing = tmp_path / "timing"
        timing.mkdir()
        bringup = start_bringup(tmp_path, ros_domain_id, "--controller", "fixed", "--mode", "lockstep",
                                "--duration", "1800", "--report", str(report_path), "--timing-log", str(timing))
        assert finish(bringup) == 0, bringup.describe()
        assert echo.wait(20.0) == 0, echo.describe()
    finally:
        echo.stop()
        if bringup is not None:
            bringup.stop()

    [plan] = echoed(echo.stdout())
    assert plan["header"]["frame_id"] == "int3"
    [status] = plan["status"]
    assert status["name"] == "green_plan"
    values = {pair["key"]: pair["value"] for pair in status["values"]}
    assert set(values) == {"stamp_s", "decision_id", "phase", "green_s", "delta_s", "controller", "auth"}
    assert values["auth"].startswith("hmac-sha256:")          # signed with the run's key of int3
    assert values["controller"] == "fixed"
    assert int(values["decision_id"]) >= 1

    report = read_report(report_path)
    assert SUMMARY_KEYS | ROS_KEYS <= set(report), sorted(SUMMARY_KEYS | ROS_KEYS - set(report))
    assert report["controller"] == "fixed" and report["scenario"] == "peak" and report["mode"] == "lockstep"
    assert report["seeds"] == [0]
    assert report["completed"] > 0
    assert report["decisions"] > 0
    assert report["missed_decisions"] == 0
    assert report["plan_timeouts"] == 0
    assert report["rejected_plans"] == {}
    assert report["decision_latency_count"] >= report["decisions"] - 5   # only plans owed at the end go untaken
    split = report["wall_split_s"]
    assert set(split) == {"wait", "simulate", "publish", "sumo_step"} and min(split.values()) >= 0
    assert split["simulate"] > 0 and split["publish"] > 0
    assert split["wait"] + split["simulate"] + split["publish"] <= report["wall_s"]
    assert 0 < split["sumo_step"] < split["simulate"]          # SUMO's step is part of simulating
    assert 0 < report["decision_latency_median_ms"] <= report["decision_latency_p99_ms"]
    assert report["sim_s_per_wall_s"] > 0
    # the timing logs split each decision's latency into its stages (tsc_ros.latency)
    assert sorted(p.name for p in timing.iterdir()) == [*(f"controller_int{k}.txt" for k in range(1, 6)), "sim_node.txt"]
    stages = decision_stages(timing)
    assert stages["total"].size == report["decision_latency_count"]       # every plan taken was answered by a node
    assert min(v.min() for v in stages.values()) >= 0
    assert np.allclose(stages["deliver"] + stages["answer"] + stages["take"], stages["total"])
    median_ms, p99_ms = stage_summary(stages)["total"]
    assert abs(median_ms - report["decision_latency_median_ms"]) < 0.01     # logged to the microsecond
    assert abs(p99_ms - report["decision_latency_p99_ms"]) < 0.01
    slowest = slowest_decision(stages)       # where an outlier's time went
    assert abs(slowest["total"] - report["decision_latency_max_ms"]) < 0.01
    assert abs(slowest["deliver"] + slowest["answer"] + slowest["take"] - slowest["total"]) < 1e-6
    out = bringup.stdout()
    for node in ("sim_node", *(f"int{k}/controller" for k in range(1, 6))):
        assert f"[{node}] " in out, f"no line prefixed with {node}:\n{out}"
    assert "ATT s" in out and "fixed" in out          # the metrics table


@pytest.mark.realtime
def test_bringup_realtime_run_answers_decisions_in_time(tmp_path, ros_domain_id):
    report_path = tmp_path / "report.json"
    # 10x: yellow + all-red (5 s) leave a controller 500 ms of wall time per decision
    bringup = start_bringup(tmp_path, ros_domain_id, "--controller", "maxpressure", "--mode", "realtime",
                            "--rate", "10", "--duration", "120", "--report", str(report_path))
    assert finish(bringup) == 0, bringup.describe()
    report = read_report(report_path)
    assert report["mode"] == "realtime" and report["controller"] == "maxpressure"
    assert report["decisions"] > 10
    # how many plans come in time depends on the machine's load: some must, and every decision
    # is either answered by a plan in time or counted as missed
    assert report["missed_decisions"] < report["decisions"], report
    assert report["decision_latency_count"] >= report["decisions"] - report["missed_decisions"] - 5, report
    # paced, not free-running: never faster than the rate (load only makes it slower)
    assert report["sim_s_per_wall_s"] <= 10 * 1.05, report
    assert report["completed"] > 0


def test_bringup_refuses_a_bad_config_with_one_message_and_starts_nothing(tmp_path, ros_domain_id):
    config = yaml.safe_load((PARAMS_DIR / "corridor.yaml").read_text())
    config["signal"]["yellow_s"] = "three"
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(config))
    env_tmp = tmp_path / "tmpdir"
    env_tmp.mkdir()
    result = subprocess.run([sys.executable, "-m", "tsc_ros.bringup", str(bad), "--duration", "60"],
                            capture_output=True, text=True, timeout=60,
                            env={**os.environ, "TMPDIR": str(env_tmp)})
    assert result.returncode == 2, result
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("error: ") and "bad.yaml" in lines[0] and "yellow_s" in lines[0] \
        and "three" in lines[0], lines[0]
    assert result.stdout == ""                      # no node output, no "started"
    assert list(env_tmp.iterdir()) == []            # no run directory either


def test_bringup_refuses_an_unknown_scenario_before_starting(tmp_path):
    result = subprocess.run([sys.executable, "-m", "tsc_ros.bringup", "corridor.yaml", "--scenario", "rush"],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    assert "rush" in result.stderr and "scenario" in result.stderr
    assert result.stdout == ""


def test_sim_node_alone_in_lockstep_stops_when_no_controller_comes_up(tmp_path, ros_domain_id):
    sim = start_ros_process([sys.executable, "-m", "sim_node", "--ros-args", "-p", "config:=corridor.yaml",
                             "-p", "duration:=60", "-p", "handshake_timeout_s:=1.0"],
                            name="sim_node", log_dir=tmp_path, domain_id=ros_domain_id)
    try:
        code = sim.wait(40.0)
    finally:
        sim.stop()
    assert code == 1, sim.describe()
    assert "controllers not up after 1 s" in sim.stderr() and "/int1/green_plan has no publisher" in sim.stderr()


def test_sim_node_names_a_bad_parameter_and_exits_2(tmp_path, ros_domain_id):
    sim = start_ros_process([sys.executable, "-m", "sim_node", "--ros-args", "-p", "mode:=fast"],
                            name="sim_node", log_dir=tmp_path, domain_id=ros_domain_id)
    try:
        code = sim.wait(40.0)
    finally:
        sim.stop()
    assert code == 2, sim.describe()
    assert "parameter mode='fast'" in sim.stderr()
