"""Bad input is refused before anything starts.

A corridor.yaml that is malformed, has an unknown key or an out-of-range value (negative yellow,
gmin > gmax, turning ratios not summing to one, an unknown traffic-light id, a missing net file,
...) makes `python -m tsc_ros.bringup` print exactly one ``error:`` line naming the file, the key
and the value, and exit 2 with nothing started: no output on stdout, no run directory in its
TMPDIR, and no sim node or controller process seen among its children while it ran (sampled
from /proc every few milliseconds).

A policy artifact made for another corridor (config hash), for the same corridor with other
intersections, or with a truncated actor.npz is refused with a message naming the manifest key or
the file, by bringup (``--controller rl --policy DIR``) and by ``trainer.evaluate --controller rl
--policy DIR``; both exit 2, and the evaluator runs no episode.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from bringup_helpers import command_line, descendants
from fault_helpers import make_policy, node_name, rewrite_manifest
from rosproc import REPOSITORY_ROOT
from sim_node.config import PARAMS_DIR, load_config
from sim_node.network import build_generated_net

SHIPPED = PARAMS_DIR / "corridor.yaml"
RUN_TIMEOUT_S = 60.0


def process_kind(cmdline: str) -> str | None:
    """A node bringup starts, or a worker process of trainer.evaluate; None for anything else."""
    if "multiprocessing" in cmdline:
        return "evaluate worker"
    return node_name(cmdline)


def run_watched(argv: list[str], tmp_path: Path) -> tuple[subprocess.CompletedProcess, set[str], list[Path]]:
    """Run `argv` with a private TMPDIR; returns the result, the nodes and worker processes
    seen among its descendants while it ran, and what it left in TMPDIR."""
    env_tmp = tmp_path / "tmpdir"
    env_tmp.mkdir(exist_ok=True)
    out, err = tmp_path / "stdout", tmp_path / "stderr"
    seen: set[str] = set()
    with open(out, "w") as stdout, open(err, "w") as stderr:
        popen = subprocess.Popen(argv, cwd=REPOSITORY_ROOT, stdout=stdout, stderr=stderr, stdin=subprocess.DEVNULL,
                                 env={**os.environ, "TMPDIR": str(env_tmp)})
        deadline = time.monotonic() + RUN_TIMEOUT_S
        while popen.poll() is None and time.monotonic() < deadline:
            for pid in descendants(popen.pid):
                name = process_kind(command_line(pid))
                if name:
                    seen.add(name)
            time.sleep(0.005)
        if popen.poll() is None:
            popen.kill()
            popen.wait(10)
            raise AssertionError(f"{argv} did not finish within {RUN_TIMEOUT_S:g} s")
    result = subprocess.CompletedProcess(argv, popen.returncode, out.read_text(), err.read_text())
    return result, seen, sorted(env_tmp.iterdir())


def corridor(mutate) -> dict:
    raw = yaml.safe_load(SHIPPED.read_text())
    mutate(raw)
    return raw


def unknown_traffic_light(raw):
    raw["network"] = {"kind": "sumo", "net_file": str(build_generated_net(load_config("corridor.yaml")))}
    raw["intersections"].append({"id": "int9"})


BAD_CONFIGS = {
    # name: (how to break the shipped corridor, key named, value named)
    "negative_yellow": (lambda r: r["signal"].update(yellow_s=-3), "signal.yellow_s", "-3"),
    "yellow_not_a_number": (lambda r: r["signal"].update(yellow_s="three"), "signal.yellow_s", "three"),
    "gmin_above_gmax": (lambda r: r["phase_plans"]["two_phase"][1].update(min_green_s=50, max_green_s=20),
                        "phase_plans.two_phase[1].min_green_s", "50"),
    "turning_ratios_sum": (lambda r: r["demand"]["turning"]["int3"]["W"].update(L=0.5),
                           "demand.turning.int3.W", "0.5"),
    "unknown_top_level_key": (lambda r: r.update(colour="red"), "colour", "red"),
    "unknown_nested_key": (lambda r: r["signal"].update(yelow_s=3), "signal.yelow_s", "3"),
    "detector_range_out_of_range": (lambda r: r["detectors"].update(range_m=0), "detectors.range_m", "0"),
    "all_red_too_long": (lambda r: r["signal"].update(all_red_s=60), "signal.all_red_s", "60"),
    "unknown_traffic_light": (unknown_traffic_light, "intersections.int9", "int9"),
    "missing_net_file": (lambda r: r["network"].update(kind="sumo", net_file="missing.net.xml"),
                         "network.net_file", "missing.net.xml"),
}


def assert_refused(result, seen, left, *must_contain: str):
    assert result.returncode == 2, (result.returncode, result.stdout, result.stderr)
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("error: "), lines[0]
    for text in must_contain:
        assert text in lines[0], f"{text!r} not in {lines[0]!r}"
    assert result.stdout == "", result.stdout          # no "started", no node output
    assert seen == set(), f"nodes were started: {seen}"
    assert left == [], f"a run directory was made: {left}"


@pytest.mark.parametrize("name", sorted(BAD_CONFIGS))
def test_bringup_refuses_a_bad_config_naming_file_key_and_value(tmp_path, name):
    mutate, key, value = BAD_CONFIGS[name]
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(corridor(mutate)))
    result, seen, left = run_watched([sys.executable, "-m", "tsc_ros.bringup", str(path), "--controller", "fixed",
                                      "--duration", "60"], tmp_path)
    assert_refused(result, seen, left, str(path), key, value)


def test_bringup_refuses_malformed_yaml_naming_file_and_line(tmp_path):
    path = tmp_path / "broken.yaml"
    text = SHIPPED.read_text().replace("yellow_s: 3", "yellow_s: [3", 1)
    path.write_text(text)
    result, seen, left = run_watched([sys.executable, "-m", "tsc_ros.bringup", str(path), "--controller", "fixed"],
                                     tmp_path)
    assert_refused(result, seen, left, str(path), "line", "malformed YAML")


@pytest.mark.parametrize("option,value,says", [
    ("--rate", "0", "--rate=0.0: must be > 0"),
    ("--seed", "-1", "--seed=-1: must be >= 0"),
    ("--plan-timeout", "-2", "--plan-timeout=-2.0: must be > 0"),
    ("--metrics-period", "-5", "--metrics-period=-5: must be >= 0"),
])
def test_bringup_refuses_an_option_out_of_the_sim_nodes_range(tmp_path, option, value, says):
    # the option sets a sim node parameter: the parameter's own range (sim_node.parameters) decides
    result, seen, left = run_watched([sys.executable, "-m", "tsc_ros.bringup", "corridor.yaml", "--controller", "fixed",
                                      "--duration", "60", option, value], tmp_path)
    assert_refused(result, seen, left, says)


@pytest.mark.parametrize("options,says", [
    (("--controllers-per-process", "0"), "--controllers-per-process 0: must be at least 1"),
    (("--frames", "decisions", "--mode", "realtime"), "--frames decisions: only with --mode lockstep"),
    (("--timing-log", "/nonexistent"), "--timing-log /nonexistent: not a directory"),
])
def test_bringup_refuses_an_option_of_its_own_out_of_range(tmp_path, options, says):
    result, seen, left = run_watched([sys.executable, "-m", "tsc_ros.bringup", "corridor.yaml", "--controller", "fixed",
                                      "--duration", "60", *options], tmp_path)
    assert_refused(result, seen, left, says)


@pytest.mark.parametrize("namespaces,says", [
    ("int3", "--namespaces 'int3': expected distinct namespaces"),
    ("/int3,/int3", "--namespaces '/int3,/int3': expected distinct namespaces"),
])
def test_a_controller_process_refuses_malformed_namespaces(tmp_path, namespaces, says):
    result = subprocess.run([sys.executable, "-m", "tsc_ros.controller", "--namespaces", namespaces, "--ros-args",
                             "-p", "config:=corridor.yaml"], capture_output=True, text=True, timeout=RUN_TIMEOUT_S,
                            cwd=REPOSITORY_ROOT)
    assert result.returncode == 2, (result.stdout, result.stderr)
    assert [line for line in result.stderr.splitlines() if line.strip()] == [f"error: {says} such as /int1,/int2"]


@pytest.mark.parametrize("option,value,says", [
    ("--volume-scale", "0", "--volume-scale=0.0: must be > 0"),
    ("--turning-noise", "1.5", "--turning-noise=1.5: must be >= 0, <= 1"),
])
def test_evaluate_refuses_an_option_out_of_the_sim_nodes_range(tmp_path, option, value, says):
    result, seen, _ = run_watched([sys.executable, "-m", "trainer.evaluate", "corridor.yaml", "--controller", "fixed",
                                   "--seeds", "2", "--duration", "60", option, value], tmp_path)
    assert result.returncode == 2, (result.stdout, result.stderr)
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert lines == [f"error: {says}"], result.stderr


# ---------------------------------------------------------------------------------------------
# Policy artifacts that do not fit the corridor
# ---------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def good_policy(tmp_path_factory) -> Path:
    return make_policy(tmp_path_factory.mktemp("policy") / "good")


def other_corridor_policy(base: Path, good: Path) -> Path:
    return make_policy(base / "grid", config="grid5x5.yaml")


def changed_hash_policy(base: Path, good: Path) -> Path:
    out = base / "hash"
    shutil.copytree(good, out)
    rewrite_manifest(out, lambda m: m.update(config_hash="0123456789abcdef"))
    return out


def reordered_intersections_policy(base: Path, good: Path) -> Path:
    out = base / "order"
    shutil.copytree(good, out)
    rewrite_manifest(out, lambda m: m.update(intersections=list(reversed(m["intersections"]))))
    return out


def truncated_actor_policy(base: Path, good: Path) -> Path:
    out = base / "truncated"
    shutil.copytree(good, out)
    actor = out / "actor.npz"
    actor.write_bytes(actor.read_bytes()[: actor.stat().st_size // 2])
    return out


BAD_POLICIES = {
    # name: (make it, what the error names)
    "other_corridor": (other_corridor_policy, ("manifest key 'config_hash' does not match",)),
    "changed_config_hash": (changed_hash_policy, ("manifest key 'config_hash' does not match", "0123456789abcdef")),
    "other_intersections": (reordered_intersections_policy, ("manifest key 'intersections' does not match",)),
    "truncated_actor": (truncated_actor_policy, ("actor.npz", "truncated or corrupt")),
}


def test_the_good_policy_loads(good_policy):
    # the refusals below are about what was changed, not about the artifact maker
    from sim_node.network import load_network
    from tsc_ros.rl_decision import load_policy_for
    load_policy_for(load_network(load_config("corridor.yaml")), good_policy)


@pytest.mark.parametrize("name", sorted(BAD_POLICIES))
def test_bringup_refuses_a_policy_made_for_something_else(tmp_path, good_policy, name):
    make, texts = BAD_POLICIES[name]
    policy = make(tmp_path, good_policy)
    result, seen, left = run_watched([sys.executable, "-m", "tsc_ros.bringup", "corridor.yaml", "--controller", "rl",
                                      "--policy", str(policy), "--duration", "60"], tmp_path)
    assert_refused(result, seen, left, str(policy), *texts)


@pytest.mark.parametrize("name", sorted(BAD_POLICIES))
def test_evaluate_refuses_a_policy_made_for_something_else(tmp_path, good_policy, name):
    make, texts = BAD_POLICIES[name]
    policy = make(tmp_path, good_policy)
    # two seeds: the refusal must come before the evaluator starts its worker processes
    result, seen, _ = run_watched([sys.executable, "-m", "trainer.evaluate", "corridor.yaml", "--controller", "rl",
                                   "--policy", str(policy), "--seeds", "2", "--duration", "600"], tmp_path)
    assert result.returncode == 2, (result.stdout, result.stderr)
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    for text in (str(policy), *texts):
        assert text in lines[0], f"{text!r} not in {lines[0]!r}"
    assert result.stdout == ""                       # no metrics table: no episode ran
    assert seen == set(), f"started {seen} before refusing the policy"


def test_bringup_refuses_plan_keys_others_may_read_naming_the_file_and_mode(tmp_path):
    from msgs_py.plan_auth import write_plan_key
    keys = tmp_path / "keys"
    keys.mkdir()
    for ident in load_config("corridor.yaml").ids:
        write_plan_key(keys / f"{ident}.key")
    os.chmod(keys / "int4.key", 0o640)
    result, seen, left = run_watched([sys.executable, "-m", "tsc_ros.bringup", "corridor.yaml", "--controller", "fixed",
                                      "--duration", "60", "--plan-keys", str(keys)], tmp_path)
    assert_refused(result, seen, left, "--plan-keys", str(keys / "int4.key"), "mode 0640")
    (keys / "int5.key").unlink()
    os.chmod(keys / "int4.key", 0o600)
    result, seen, left = run_watched([sys.executable, "-m", "tsc_ros.bringup", "corridor.yaml", "--controller", "fixed",
                                      "--duration", "60", "--plan-keys", str(keys)], tmp_path)
    assert_refused(result, seen, left, str(keys / "int5.key"), "no such file")


def test_the_sim_node_and_a_controller_refuse_an_unusable_plan_key(tmp_path, ros_domain_id, corridor_bundles):
    from msgs_py.plan_auth import write_plan_key
    from rosproc import start_ros_process
    keys = tmp_path / "keys"
    keys.mkdir()
    for ident in load_config("corridor.yaml").ids:
        write_plan_key(keys / f"{ident}.key")
    os.chmod(keys / "int2.key", 0o644)
    sim = start_ros_process([sys.executable, "-m", "sim_node", "--ros-args", "-p", "config:=corridor.yaml",
                             "-p", f"plan_keys:={keys}"], name="sim_node", log_dir=tmp_path, domain_id=ros_domain_id)
    controller = start_ros_process([sys.executable, "-m", "tsc_ros.controller", "--ros-args", "-r", "__ns:=/int2",
                                    "-p", f"bundle:={corridor_bundles()}", "-p", f"plan_key:={keys / 'int2.key'}"],
                                   name="controller", log_dir=tmp_path, domain_id=ros_domain_id)
    try:
        assert sim.wait(RUN_TIMEOUT_S) == 2, sim.describe()
        assert controller.wait(RUN_TIMEOUT_S) == 2, controller.describe()
    finally:
        sim.stop()
        controller.stop()
    for process in (sim, controller):
        assert f"{keys / 'int2.key'} has mode 0644" in process.stderr(), process.describe()

