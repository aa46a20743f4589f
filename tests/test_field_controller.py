"""The controller runs where SUMO and torch are not installed: a real sim node process and one
controller process per intersection, the controllers started from a bundle with sumo, sumolib,
libsumo, traci and torch unimportable (tests/without_sumo.py), answer every decision of a
lockstep run; and `python -X importtime -m tsc_ros.controller --help` imports none of them, nor
the simulator's package."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

from rosproc import REPOSITORY_ROOT, start_ros_process, write_bundle
from sim_node.config import load_config
from without_sumo import BLOCKED, MARK

WRAPPER = Path(__file__).with_name("without_sumo.py")
POLICY = REPOSITORY_ROOT / "params" / "policies" / "corridor_mappo_neighbor_randomized"


@pytest.mark.parametrize("controller", ["maxpressure", "rl"])
def test_controllers_without_sumo_or_torch_answer_every_decision_of_a_real_sim_node(
        tmp_path, ros_domain_id, controller):
    cfg = load_config("corridor.yaml")
    bundle = write_bundle(tmp_path, policy=POLICY if controller == "rl" else None)
    policy = str(POLICY) if controller == "rl" else "''"
    report = tmp_path / "report.json"
    controllers = [start_ros_process(
        [sys.executable, str(WRAPPER), "tsc_ros.controller", "--bundle", str(bundle), "--intersection", ident,
         "--controller", controller, "--ros-args", "-p", "use_sim_time:=true"],
        name=f"{ident}_controller", log_dir=tmp_path, domain_id=ros_domain_id) for ident in cfg.ids]
    sim = start_ros_process(
        [sys.executable, "-m", "sim_node", "--ros-args", "-p", f"config:={cfg.path}",
         "-p", f"controller:={controller}", "-p", f"policy:={policy}", "-p", "duration:=300",
         "-p", "mode:=lockstep", "-p", "plan_timeout_s:=20.0", "-p", "handshake_timeout_s:=120.0",
         "-p", "metrics_period_s:=0", "-p", f"report:={report}"],
        name="sim_node", log_dir=tmp_path, domain_id=ros_domain_id)
    try:
        assert sim.wait(300) == 0, sim.describe()
    finally:
        sim.stop()
        codes = [c.stop(timeout_s=30) for c in controllers]
    for process in controllers:
        assert MARK not in process.stderr(), process.describe()
        assert "Traceback" not in process.stderr(), process.describe()
    assert codes == [0] * len(controllers), "\n".join(c.describe() for c in controllers)
    result = json.loads(report.read_text())
    assert result["decisions"] > 5 * len(cfg.ids), result
    assert result["missed_decisions"] == 0 and result["plan_timeouts"] == 0, result
    assert result["rejected_plans"] == {}, result


def test_controller_help_imports_no_simulator_or_torch():
    done = subprocess.run([sys.executable, "-X", "importtime", "-m", "tsc_ros.controller", "--help"],
                          capture_output=True, text=True, timeout=120, cwd=REPOSITORY_ROOT)
    assert done.returncode == 0, done.stderr
    assert "--ros-args" in done.stdout
    imported = [line.rsplit("|", 1)[-1].strip() for line in done.stderr.splitlines()
                if line.startswith("import time:") and "|" in line]
    assert {"rclpy", "tsc_ros.bundle", "tsc_ros.decision"} <= set(imported)     # the listing is real
    assert [m for m in imported if m.split(".")[0] in (*BLOCKED, "sim_node", "trainer")] == []
