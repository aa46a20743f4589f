"""Load: the 25-signal grid (params/grid5x5.yaml) runs in lockstep through ROS with no missed decision.

Runs bench/grid_load.py, the load benchmark, for a short simulated span: bringup starts the sim
node and 25 controller processes (27 DDS participants with bringup on one loopback domain, within the Fast DDS
profile's maxInitialPeersRange), the run finishes with every node up, no decision is missed or
timed out, and the invariant checker finds zero violations in the state log. The full hour is
`python bench/grid_load.py` (see its docstring); this is the same code path, shorter.

Start-up dominates here: 26 Python processes importing rclpy and building their controller
share the machine's CPUs; the simulated span is kept short so the test stays near a minute.
"""
from __future__ import annotations

import json
import sys

from fault_helpers import run_quiet
from rosproc import REPOSITORY_ROOT

DURATION_S = 120


def test_grid_of_25_signals_runs_lockstep_through_ros_without_missed_decisions(tmp_path):
    figures_path = tmp_path / "figures.json"
    done = run_quiet([sys.executable, str(REPOSITORY_ROOT / "bench" / "grid_load.py"), "--duration", str(DURATION_S),
                      "--no-pin", "--keep", str(tmp_path / "run"), "--json", str(figures_path)], 150.0)
    assert done.returncode == 0, (done.stdout, done.stderr)
    figures = json.loads(figures_path.read_text())
    assert figures["signals"] == 25 and figures["processes"] == 26 and figures["dds_participants"] == 27
    assert figures["dds_participants"] <= figures["max_initial_peers_range"], figures
    assert figures["decisions"] >= 50, figures
    assert figures["missed_decisions"] == 0 and figures["plan_timeouts"] == 0, figures
    assert figures["rejected_plans"] == {}, figures
    assert figures["invariant_violations"] == 0, figures
    assert figures["sim_s_per_wall_s"] > 0
    log = (tmp_path / "run" / "bringup.log").read_text()
    assert "started sim_node and 25 fixed controllers" in log
    assert "restarting" not in log and "Traceback" not in log
    assert "every controller reached finalized (25)" in log, log[-3000:]
    print(done.stdout)
