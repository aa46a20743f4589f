"""Process faults in real runs: SIGKILL a controller or the sim node and the corridor stays safe.

Each test starts real processes on the loopback DDS environment (`python -m tsc_ros.bringup` as a
subprocess, or the sim node and controller nodes directly), injects the fault with SIGKILL, and
then checks the executed signal states with the invariant checker (zero violations).

- A controller killed mid-run (lockstep): its intersection runs on fallback plans (each missed
  decision logged by the sim node and counted in the report), the other intersections miss
  nothing, bringup restarts the controller (on by default) and the decisions after the outage
  are answered again; the run finishes and writes its report. Bringup's exit status is 1, as
  its docstring says for a node that failed even if restarted, with an error line naming the
  controller.
- The sim node killed mid-run under bringup: bringup stops the controllers and exits 1 with an
  error line naming the sim node; no report, no process left. The state log the sim node got
  to write before it died (no END line) holds no violation either.
- A controller whose process hangs in its teardown after its node reached finalized: bringup
  kills it after its grace, says so, and the run does not fail for it.
- The sim node killed with the controllers started directly (no bringup to stop them): every
  controller notices that frames stopped (sim_timeout_s) and exits on its own with status 0;
  before the first frame (a slow handshake) none of them gives up. The cut state log holds no
  violation.
"""
from __future__ import annotations

import subprocess
import sys
import time

from bringup_helpers import finish, read_report, start_bringup
from fault_helpers import (alive, cut_log_violations, greens_started, invariant_violations, kill,
                           missed_decisions_logged, run_nodes, start_controller, tsc_processes, wait_for_nodes,
                           wait_for_output, wait_until)
from rosproc import start_ros_process

IDS = ("int1", "int2", "int3", "int4", "int5")
NODES = {"sim_node", *(f"{i}/controller" for i in IDS)}


def kill_a_controller_mid_run(tmp_path, ros_domain_id, victim: str, *options: str):
    """A lockstep fixed-time run of 1200 s under bringup in which the process of the controller
    node `victim` is killed mid-run; returns (bringup, exit status, its nodes' pids before the kill,
    every pid seen, report path, state log)."""
    report_path, state_log = tmp_path / "report.json", tmp_path / "state.log"
    bringup = start_bringup(tmp_path, ros_domain_id, "--controller", "fixed", "--duration", "1200",
                            "--report", str(report_path), "--state-log", str(state_log), "--metrics-period", "0",
                            *options)
    seen: set[int] = set()
    try:
        assert wait_for_output(bringup, "every controller is up", 50.0), bringup.describe()
        assert wait_for_output(bringup, "fixed controller for int3", 10.0), bringup.describe()
        nodes = wait_for_nodes(bringup.pid, NODES, 10.0)
        seen |= set(nodes.values())
        victim_id = victim.split("/")[0]
        assert wait_until(lambda: state_log.exists() and greens_started(state_log, victim_id) >= 2, 60.0), bringup.describe()   # mid-run
        kill(nodes[victim])
        code = finish(bringup, 50.0)
        seen |= set(run_nodes(bringup.pid).values())
    finally:
        bringup.stop()
    return bringup, code, nodes, seen, report_path, state_log


def test_killed_controller_falls_back_is_restarted_and_answers_again(tmp_path, ros_domain_id):
    bringup, code, _, seen, report_path, state_log = kill_a_controller_mid_run(tmp_path, ros_domain_id,
                                                                               "int3/controller")
    out, err = bringup.stdout(), bringup.stderr()

    # bringup: restarted it, finished the run, says it failed
    assert code == 1, bringup.describe()
    assert "int3/controller exited with status -9; restarting it" in out, out
    assert out.count("fixed controller for int3") == 2, out          # started, restarted
    errors = [line for line in err.splitlines() if line.startswith("error: ")]
    assert errors == ["error: int3/controller exited with status -9 during the run (1 restarts)"], err
    assert "ATT s" in out                                              # the metrics table: the run finished

    # the outage: int3's decisions fell back, one after another, then were answered again
    report = read_report(report_path)
    missed = missed_decisions_logged(out)
    assert set(missed) == {"int3"}, missed                             # nobody else missed anything
    ids = missed["int3"]
    assert ids == list(range(ids[0], ids[0] + len(ids))), ids          # one contiguous outage
    assert report["missed_decisions"] == len(ids) == report["plan_timeouts"] >= 1, report
    assert report["duration_s"] == 1200 and report["completed"] > 0
    taken = greens_started(state_log, "int3")                          # one green per decision taken
    assert taken >= ids[-1] + 3, (taken, ids)                          # answered after the restart
    assert report["decision_latency_count"] >= report["decisions"] - len(ids) - 5

    assert invariant_violations(state_log) == []
    assert tsc_processes(seen) == []


def test_a_killed_process_of_several_controllers_is_restarted_with_all_of_them(tmp_path, ros_domain_id):
    # --controllers-per-process 3: int1-int3 in one process, int4 and int5 in another
    bringup, code, nodes, seen, report_path, state_log = kill_a_controller_mid_run(
        tmp_path, ros_domain_id, "int2/controller", "--controllers-per-process", "3")
    assert nodes["int1/controller"] == nodes["int3/controller"] != nodes["int4/controller"], nodes
    out, err = bringup.stdout(), bringup.stderr()

    assert code == 1, bringup.describe()
    assert "controllers[int1,int2,int3] exited with status -9; restarting it" in out, out
    for ident in ("int1", "int2", "int3"):
        assert out.count(f"fixed controller for {ident}") == 2, out     # started, restarted with the process
    assert out.count("fixed controller for int4") == 1, out
    errors = [line for line in err.splitlines() if line.startswith("error: ")]
    assert errors == ["error: controllers[int1,int2,int3] exited with status -9 during the run (1 restarts)"], err
    assert "every controller reached finalized (5)" in out, out

    report = read_report(report_path)
    missed = missed_decisions_logged(out)
    assert set(missed) <= {"int1", "int2", "int3"} and missed, missed     # only the killed process's
    assert report["missed_decisions"] == sum(map(len, missed.values())) >= 1, report
    for ident in ("int1", "int2", "int3"):
        assert greens_started(state_log, ident) >= max(missed.get(ident, [0])) + 3   # answered after the restart
    assert invariant_violations(state_log) == []
    assert tsc_processes(seen) == []


def test_killed_sim_node_stops_bringup_with_an_error_naming_it(tmp_path, ros_domain_id):
    report_path, state_log = tmp_path / "report.json", tmp_path / "state.log"
    bringup = start_bringup(tmp_path, ros_domain_id, "--controller", "fixed", "--duration", "3600",
                            "--report", str(report_path), "--state-log", str(state_log))
    try:
        assert wait_for_output(bringup, "every controller is up", 50.0), bringup.describe()
        nodes = wait_for_nodes(bringup.pid, NODES, 10.0)
        assert wait_until(lambda: state_log.exists() and greens_started(state_log, "int1") >= 2, 60.0), bringup.describe()   # running
        kill(nodes["sim_node"])
        code = finish(bringup, 90.0)
    finally:
        bringup.stop()
    err = bringup.stderr()
    assert code == 1, bringup.describe()
    errors = [line for line in err.splitlines() if line.startswith("error: ")]
    assert any("sim_node" in line and ("-9" in line or "SIGKILL" in line) for line in errors), err
    # the controllers were stopped by bringup (the shutdown transition), not waited out until
    # their own sim_timeout_s noticed the silence
    out = bringup.stdout()
    assert out.count("finalized (from active)") == len(IDS) and "the sim node is gone" not in out, out
    assert tsc_processes(nodes.values()) == []
    assert not report_path.exists()                        # no report passes for this run's
    assert "ATT s" not in bringup.stdout()
    violations, checked = cut_log_violations(state_log)
    assert violations == [] and checked >= 20, (violations, checked)


def test_controllers_exit_on_their_own_when_the_sim_node_dies(tmp_path, ros_domain_id, corridor_bundles):
    sim_timeout_s = 3.0
    controllers = [start_controller(tmp_path, ros_domain_id, i, f"bundle:={corridor_bundles()}", "controller:=fixed",
                                    "use_sim_time:=true", f"sim_timeout_s:={sim_timeout_s}")
                   for i in IDS]
    sim = None
    try:
        # what is tested: a handshake slower than sim_timeout_s, and nobody gives up before the first frame
        time.sleep(sim_timeout_s + 1.5)
        assert all(c.running() for c in controllers), "\n".join(c.describe() for c in controllers)
        sim = start_ros_process([sys.executable, "-m", "sim_node", "--ros-args", "-p", "config:=corridor.yaml",
                                 "-p", "controller:=fixed", "-p", "duration:=3600", "-p", "handshake_timeout_s:=40.0",
                                 "-p", f"state_log:={tmp_path / 'state.log'}"],
                                name="sim_node", log_dir=tmp_path, domain_id=ros_domain_id)
        assert wait_for_output(sim, "every controller is up", 45.0), sim.describe()
        # frames and plans flow: decisions have been taken
        assert wait_until(lambda: (tmp_path / "state.log").exists() and greens_started(tmp_path / "state.log", "int1") >= 2, 60.0), sim.describe()
        assert sim.running(), sim.describe()
        kill(sim.pid)
        killed_at = time.monotonic()
        codes = [c.wait(60.0) for c in controllers]
        exited_s = time.monotonic() - killed_at
    finally:
        for process in (*controllers, sim):
            if process is not None:
                process.stop()
    assert codes == [0] * len(IDS), "\n".join(c.describe() for c in controllers)
    assert exited_s >= sim_timeout_s - 0.5, exited_s      # they waited sim_timeout_s (load cannot shorten it)
    for c in controllers:
        assert "the sim node is gone" in c.stderr() and "finalized (from active)" in c.stderr(), c.describe()
        assert "Traceback" not in c.stderr(), c.describe()
    assert not any(alive(c.pid) for c in controllers)
    violations, checked = cut_log_violations(tmp_path / "state.log")
    assert violations == [] and checked >= 20, (violations, checked)


HANG_IN_TEARDOWN = '''
import sys
if "tsc_ros.controller" in sys.orig_argv and "__ns:=/int3" in sys.orig_argv:
    import time
    import tsc_ros.ros_teardown as teardown
    real = teardown.close_node

    def close_node(*args, **kwargs):      # what a DDS teardown stuck on a loaded machine looks like
        time.sleep(120)
        real(*args, **kwargs)
    teardown.close_node = close_node
'''


def on_domain(pid: int, domain_id: int) -> bool:
    """Whether process `pid` runs on ROS domain `domain_id` (its environment; False once gone)."""
    try:
        with open(f"/proc/{pid}/environ", "rb") as environ:
            return f"ROS_DOMAIN_ID={domain_id}".encode() in environ.read().split(b"\0")
    except OSError:
        return False


def test_a_controller_stuck_in_its_teardown_after_finalized_fails_nothing(tmp_path, ros_domain_id):
    """A controller whose nodes reached finalized but whose process then hangs tearing its DDS
    entities down (seen with 25 processes stopping at once on 2 CPUs) has done its work: bringup
    kills it after its grace and says so, and the run does not fail for it."""
    hook = tmp_path / "hook"
    hook.mkdir()
    (hook / "sitecustomize.py").write_text(HANG_IN_TEARDOWN)
    report = tmp_path / "report.json"
    bringup = start_bringup(tmp_path, ros_domain_id, "--controller", "fixed", "--duration", "300",
                            "--report", str(report), extra_env={"PYTHONPATH": str(hook)})
    code = finish(bringup)
    out = bringup.stdout() + bringup.stderr()
    assert code == 0, bringup.describe()
    assert "[bringup] int3/controller reached finalized but its process did not end within 20 s" in out, out[-3000:]
    assert "error:" not in out and read_report(report)["missed_decisions"] == 0
    # the stuck process is gone (this run's: another test's run beside it has its own domain)
    left = [pid for pid in subprocess.run(["pgrep", "-f", "tsc_ros.controller .*__ns:=/int3"], capture_output=True,
                                          text=True).stdout.split() if on_domain(int(pid), ros_domain_id)]
    assert left == [], left
