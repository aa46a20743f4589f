"""Test helper for tests/faults/: find a run's processes, kill them, read what they logged, make
policy artifacts and detector frames, and check the executed signal states.

Everything here drives or inspects real processes (bringup, the sim node, controller nodes);
nothing replaces the code under test. Every wait is bounded.
"""
from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from bringup_helpers import command_line, descendants
from msgs_py.messages import DetectorFrame
from rosproc import REPOSITORY_ROOT, RosProcess, start_ros_process
from sim_node.config import load_config
from sim_node.invariants import check_state_log
from tsc_ros.layout import IntersectionLayout
from sim_node.road_network import Network
from sim_node.network import load_network
from tsc_ros.actions import ACTION_SETS
from tsc_ros.observation import observation_spec
from tsc_ros.policy import FORMAT_VERSION, layer_shapes, save_artifact
from tsc_ros.rl_decision import policy_expectations

FAULTS_DIR = Path(__file__).resolve().parent
ROGUE_SCRIPT = FAULTS_DIR / "rogue.py"


# ---------------------------------------------------------------------------------------------
# Waiting
# ---------------------------------------------------------------------------------------------

def wait_until(condition: Callable[[], bool], timeout_s: float, interval_s: float = 0.05) -> bool:
    """Poll `condition` until it holds or `timeout_s` passes; returns whether it held."""
    deadline = time.monotonic() + timeout_s
    while True:
        if condition():
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(interval_s)


def wait_for_output(process: RosProcess, text: str, timeout_s: float) -> bool:
    """Whether `text` shows up in the process's stdout or stderr within `timeout_s`."""
    return wait_until(lambda: text in process.stdout() or text in process.stderr(), timeout_s)


# ---------------------------------------------------------------------------------------------
# The processes of a bringup run
# ---------------------------------------------------------------------------------------------

def node_names(cmdline: str) -> list[str]:
    """The nodes of a command line bringup started: ``[sim_node]``, ``[<id>/controller]``, those
    of a process of several controllers (``--namespaces /<id>,...``), or [] for anything else."""
    if " -m sim_node" in cmdline:
        return ["sim_node"]
    match = re.search(r" -m tsc_ros\.controller .*__ns:=/(\w+)", cmdline)
    if match:
        return [f"{match.group(1)}/controller"]
    match = re.search(r" -m tsc_ros\.controller --namespaces (\S+)", cmdline)
    return [f"{ns.strip('/')}/controller" for ns in match.group(1).split(",")] if match else []


def node_name(cmdline: str) -> str | None:
    """The nodes of a command line bringup started, comma-separated, or None (not a node)."""
    return ",".join(node_names(cmdline)) or None


def run_nodes(bringup_pid: int) -> dict[str, int]:
    """The live nodes below a bringup process: node name -> pid (several nodes may share one)."""
    out = {}
    for pid in descendants(bringup_pid):
        for name in node_names(command_line(pid)):
            out[name] = pid
    return out


def wait_for_nodes(bringup_pid: int, names: set[str], timeout_s: float) -> dict[str, int]:
    found: dict[str, int] = {}

    def all_there() -> bool:
        found.clear()
        found.update(run_nodes(bringup_pid))
        return names <= set(found)

    if not wait_until(all_there, timeout_s):
        raise AssertionError(f"nodes {sorted(names - set(found))} of bringup {bringup_pid} not up "
                             f"within {timeout_s:g} s (have {sorted(found)})")
    return dict(found)


def alive(pid: int) -> bool:
    """Whether `pid` runs (a zombie counts as gone)."""
    try:
        with open(f"/proc/{pid}/stat") as stat:
            return stat.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (FileNotFoundError, ProcessLookupError):
        return False


def kill(pid: int) -> None:
    os.kill(pid, signal.SIGKILL)


def tsc_processes(pids) -> list[str]:
    """Command lines of those `pids` that are still tsc-ros nodes (for "nothing left running")."""
    return [command_line(p) for p in pids if alive(p) and node_name(command_line(p))]


# ---------------------------------------------------------------------------------------------
# Logs
# ---------------------------------------------------------------------------------------------

MISS_LINE = re.compile(r"\[sim_node\].*: (\w+): no plan for decision (\d+) within")
REJECT_LINE = re.compile(r"\[sim_node\].*: (\w+): plan rejected \((\w+)\)")


def missed_decisions_logged(output: str) -> dict[str, list[int]]:
    """Intersection -> decision ids the sim node logged as missed (no plan in time)."""
    out: dict[str, list[int]] = {}
    for ident, decision in MISS_LINE.findall(output):
        out.setdefault(ident, []).append(int(decision))
    return out


def rejections_logged(output: str) -> dict[tuple[str, str], int]:
    """(intersection, kind) -> how many times the sim node logged that rejection."""
    out: dict[tuple[str, str], int] = {}
    for ident, kind in REJECT_LINE.findall(output):
        out[(ident, kind)] = out.get((ident, kind), 0) + 1
    return out


# ---------------------------------------------------------------------------------------------
# Invariants
# ---------------------------------------------------------------------------------------------

def invariant_violations(state_log: Path, config: str = "corridor.yaml", acyclic=()) -> list[str]:
    """What sim_node.invariants finds wrong in a state log (empty: every invariant holds)."""
    cfg = load_config(config)
    network = load_network(cfg)
    return check_state_log(Path(state_log), network.layouts, acyclic)


def cut_log_violations(state_log: Path, config: str = "corridor.yaml", acyclic=()) -> tuple[list[str], int]:
    """The invariant check of a state log whose writer was killed: the lines it got to disk, up to
    the last complete one, closed with an END at the last change (that last segment counts as
    cut by the end of the run). Returns the violations and the number of change lines checked."""
    text = Path(state_log).read_text()
    lines = text.splitlines(keepends=True)
    if lines and not lines[-1].endswith("\n"):
        lines.pop()                              # half written when the process died
    rows = [line for line in lines if line.strip() and not line.startswith("#")]
    assert rows and not rows[-1].startswith("END"), f"{state_log}: expected a log cut before its END line"
    closed = Path(state_log).with_suffix(".closed.log")
    closed.write_text("".join(lines) + f"END {rows[-1].split()[0]}\n")
    return invariant_violations(closed, config, acyclic), len(rows)


def greens_started(state_log: Path, ident: str) -> int:
    """How many greens of `ident` began after t = 0 in a state log (one per decision taken)."""
    count = 0
    for line in Path(state_log).read_text().splitlines():
        parts = line.split()
        if len(parts) == 6 and parts[1] == ident and parts[3] == "green" and parts[0] != "0":
            count += 1
    return count


# ---------------------------------------------------------------------------------------------
# Policy artifacts and detector frames
# ---------------------------------------------------------------------------------------------

def make_policy(directory: Path, config: str = "corridor.yaml", seed: int = 0, scope: str = "neighbor",
                hidden: tuple[int, ...] = (32,)) -> Path:
    """A valid artifact for `config` with random weights (numpy only): what loading checks is
    the manifest and the arrays, not how the weights were learnt."""
    network = load_network(load_config(config))
    spec = observation_spec(network.layouts, scope, network.config.detectors.range_m)
    values = [float(v) for v in ACTION_SETS["exp2"]]
    n_agents = len(spec.intersections)
    rng = np.random.default_rng(seed)
    weights = {name: rng.normal(0.0, 1.5, shape)
               for name, shape in layer_shapes(spec.obs_dim, n_agents, list(hidden), len(values)).items()}
    manifest = {
        **policy_expectations(network, spec),
        "format_version": FORMAT_VERSION, "algo": "mappo",
        "normalisation": {"mean": [[0.0] * spec.obs_dim] * n_agents, "std": [[1.0] * spec.obs_dim] * n_agents},
        "action_set": {"name": "exp2", "values_s": values},
        "hidden_sizes": list(hidden), "activation": "tanh",
        "training_command": "tests/faults/fault_helpers.make_policy", "seed": seed,
        "git_revision": "test", "evaluation": {},
    }
    return save_artifact(directory, weights, manifest)


def rewrite_manifest(directory: Path, change: Callable[[dict], None]) -> None:
    path = directory / "manifest.json"
    manifest = json.loads(path.read_text())
    change(manifest)
    path.write_text(json.dumps(manifest))


def synthetic_frame(layout: IntersectionLayout, stamp_s: float, *, decision_id: int = 0, due: bool = False,
                    seed: int = 0, n_lanes: int | None = None) -> DetectorFrame:
    """A frame shaped like the sim node's for `layout` (or with `n_lanes` lanes: the wrong
    length), queues drawn from `seed`; a due frame asks for the green of the next phase."""
    rng = np.random.default_rng(seed)
    lanes = layout.in_lanes if n_lanes is None else tuple(f"bogus_{k}" for k in range(n_lanes))
    counts = tuple(int(c) for c in rng.integers(0, 14, len(lanes)))
    n_phases = len(layout.phases)
    return DetectorFrame(
        intersection=layout.id, stamp_s=float(stamp_s), phase_index=0, interval="green",
        elapsed_s=float(layout.phases[0].initial_green_s), decision_due=due, decision_id=decision_id,
        next_phase_index=1 % n_phases, green_s=tuple(float(p.initial_green_s) for p in layout.phases),
        lane_ids=lanes, counts=counts, halting=tuple(c // 2 for c in counts),
        speeds_mps=tuple(0.0 if c == 0 else 3.0 for c in counts), departures=(0,) * len(lanes),
        out_lane_ids=layout.out_lanes, out_counts=(0,) * len(layout.out_lanes))


def corridor_network(config: str = "corridor.yaml") -> Network:
    return load_network(load_config(config))


# ---------------------------------------------------------------------------------------------
# Starting nodes directly (no bringup)
# ---------------------------------------------------------------------------------------------

def start_controller(tmp_path: Path, domain_id: int, ident: str, *params: str, name: str | None = None
                     ) -> RosProcess:
    """`python -m tsc_ros.controller` for `ident` in namespace /<ident>; `params` are extra
    `name:=value` parameters."""
    argv = [sys.executable, "-m", "tsc_ros.controller", "--ros-args", "-r", f"__ns:=/{ident}",
            "-p", f"intersection:={ident}"]
    for p in params:
        argv += ["-p", p]
    return start_ros_process(argv, name=name or f"controller_{ident}", log_dir=tmp_path, domain_id=domain_id)


def start_rogue(tmp_path: Path, domain_id: int, *options: str, name: str = "rogue") -> RosProcess:
    return start_ros_process([sys.executable, str(ROGUE_SCRIPT), *options], name=name, log_dir=tmp_path,
                             domain_id=domain_id, extra_env={"PYTHONPATH": str(REPOSITORY_ROOT)})


def stop_all(processes) -> None:
    for process in processes:
        if process is not None:
            process.stop()


def run_quiet(argv: list[str], timeout_s: float, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run(argv, capture_output=True, text=True, timeout=timeout_s, cwd=REPOSITORY_ROOT, **kwargs)
