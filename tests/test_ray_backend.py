"""The Ray backend (trainer.cluster): rollouts on Ray actors are the local pool's, a killed
worker is replaced and its episode rerun, training and the experiment set give the same results
on both backends, bad Ray options exit 2, and Ray stays on loopback and leaves no process.

One local Ray (2 CPUs, started as trainer.cluster starts it) serves the module; the command
lines join it with --ray-address, except the experiment set, which starts and stops its own."""
from __future__ import annotations

import csv
import ipaddress
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))
from bringup_helpers import command_line, descendants  # noqa: E402

from sim_node.config import load_config  # noqa: E402
from trainer.cluster import ray_session  # noqa: E402
from trainer.env import NetworkEnv, EnvConfig  # noqa: E402
from trainer.mappo import PPOConfig, build_models, merge_trajectories, ppo_update  # noqa: E402
from trainer.train import _worker_rollout, rollout_pool  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
EPISODE_S = 120
RAY_PROCESS = re.compile(r"raylet|gcs_server|ray::|ray/dashboard|ray/_private|default_worker")


def ray_processes(pids) -> list[int]:
    return [p for p in pids if RAY_PROCESS.search(command_line(p))]


def wait_gone(pids, what: str) -> None:
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        alive = [p for p in pids if os.path.exists(f"/proc/{p}") and command_line(p)]
        if not alive:
            return
        time.sleep(0.5)
    raise AssertionError(f"{what}: Ray processes still running: {[command_line(p)[:120] for p in alive]}")


def sockets_of(pids: set[int]) -> list[tuple[str, str, str]]:
    """(state, local address, peer address) of every TCP/UDP socket the processes hold (ss)."""
    out = subprocess.run(["ss", "-tuanpH"], capture_output=True, text=True, check=True).stdout
    found = []
    for line in out.splitlines():
        owners = {int(p) for p in re.findall(r"pid=(\d+)", line)}
        if owners & pids:
            fields = line.split()
            found.append((fields[1], fields[4], fields[5]))
    return found


def is_loopback(host: str) -> bool:
    host = host.split("%")[0].strip("[]").removeprefix("::ffff:")
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:                    # "*": every address
        return False


def assert_loopback_only(pids: set[int], held: list | None = None) -> None:
    """Every socket of the processes (or `held`, seen before) is bound to loopback and talks to
    loopback (or to no one)."""
    held = sockets_of(pids) if held is None else held
    assert held, "no socket found: the check would see nothing"
    for state, local, peer in held:
        assert is_loopback(local.rsplit(":", 1)[0]), (state, local, peer)
        peer_host, peer_port = peer.rsplit(":", 1)
        assert peer_port == "*" or is_loopback(peer_host), (state, local, peer)


@pytest.fixture(scope="module")
def ray_address():
    """A local Ray of 2 CPUs in this process; its GCS address. At the end: every Ray process gone."""
    with ray_session(num_cpus=2):
        import ray

        address = ray.get_runtime_context().gcs_address
        started = ray_processes(descendants(os.getpid()))
        yield address
    wait_gone(set(started) | set(ray_processes(descendants(os.getpid()))), "after ray.shutdown")


def env_and_models(seed: int = 3):
    env_config = EnvConfig(config=str(load_config("corridor.yaml").path), scenario="peak", scope="neighbor",
                           turning="randomized", duration_s=EPISODE_S, action_mask="aliases")
    env = NetworkEnv(env_config)        # spaces only (no SUMO)
    ppo = PPOConfig(algo="mappo", hidden_sizes=(16, 16), seed=seed, update_epochs=2)
    models = build_models(ppo, env.spec.obs_dim, env.state_dim, len(env.possible_agents), len(env.deltas_s))
    return env_config, ppo, env, models


def assert_same_results(a: list, b: list) -> None:
    assert [r.episode for r in a] == [r.episode for r in b] and [r.seed for r in a] == [r.seed for r in b]
    for x, y in zip(a, b):
        assert x.metrics == y.metrics and x.episode_return == y.episode_return and x.decisions == y.decisions
        assert len(x.trajectories) == len(y.trajectories) > 0
        for s, t in zip(x.trajectories, y.trajectories):
            for name in ("agent_index", "obs", "action", "log_prob", "value", "reward", "duration", "done",
                         "last_value", "state", "mask"):
                np.testing.assert_array_equal(getattr(s, name), getattr(t, name), err_msg=name)


def updated_weights(results: list, ppo: PPOConfig, env: NetworkEnv) -> tuple[dict, dict]:
    actor, critic, optimisers = build_models(ppo, env.spec.obs_dim, env.state_dim, len(env.possible_agents),
                                             len(env.deltas_s))
    stats = ppo_update(actor, critic, optimisers, merge_trajectories(
        [t for r in results for t in r.trajectories], ppo), ppo)
    return stats, actor.state_dict()


def test_ray_actors_roll_out_the_local_pools_episodes_and_a_killed_worker_is_replaced(ray_address):
    env_config, ppo, env, (actor, critic, _) = env_and_models()
    init_args = (env_config, ppo, False, "queue")
    tasks = [(e, 0, actor.state_dict(), critic.state_dict()) for e in (0, 1)]
    with rollout_pool("local", 2, init_args) as pool:
        local = pool.map(_worker_rollout, tasks)
    with rollout_pool("ray", 2, init_args) as pool:
        assert_same_results(pool.map(_worker_rollout, tasks), local)
        pids = pool.pids()
        assert len(set(pids)) == 2 and os.getpid() not in pids
        assert_loopback_only(set(pids) | set(ray_processes(descendants(os.getpid()))))
        # kill the first worker while the episodes are handed out: Ray restarts it (its
        # constructor builds a new simulation) and reruns the episode it had
        results: list = []
        runner = threading.Thread(target=lambda: results.extend(pool.map(_worker_rollout, tasks)))
        runner.start()
        os.kill(pids[0], signal.SIGKILL)
        runner.join(timeout=240)
        assert not runner.is_alive()
        after = pool.pids()
        assert after[0] != pids[0] and after[1] == pids[1]        # replaced, the other one untouched
        assert_same_results(results, local)
    # ... so the update from the rerun batch is the update from the local batch
    local_stats, local_weights = updated_weights(local, ppo, env)
    ray_stats, ray_weights = updated_weights(results, ppo, env)
    assert ray_stats == local_stats
    for name in local_weights:
        torch.testing.assert_close(ray_weights[name], local_weights[name], rtol=0, atol=0)


def run(module: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", module, *args], cwd=REPO, capture_output=True, text=True,
                          timeout=600, env={**os.environ, "PYTHONUNBUFFERED": "1"})


def rows(out: Path) -> list[dict]:
    timing = {"rollout_wall_s", "elapsed_s"}
    return [{k: v for k, v in r.items() if k not in timing} for r in csv.DictReader(open(out / "training.csv"))]


def assert_same_actor(a: Path, b: Path) -> None:
    with np.load(a / "actor.npz") as x, np.load(b / "actor.npz") as y:
        assert sorted(x.files) == sorted(y.files)
        for name in x.files:
            np.testing.assert_array_equal(x[name], y[name], err_msg=name)


def test_a_two_episode_run_on_ray_trains_what_the_local_backend_trains(ray_address, tmp_path):
    recipe = ("corridor.yaml", "--episodes", "2", "--duration", str(EPISODE_S), "--workers", "2",
              "--eval-seeds", "1", "--eval-duration", str(EPISODE_S), "--hidden", "16", "16", "--update-epochs", "2",
              "--obs-norm", "warmup", "--critic-time", "--action-mask", "aliases")
    local, on_ray = tmp_path / "local", tmp_path / "ray"
    done = run("trainer.train", *recipe, "--out", str(local))
    assert done.returncode == 0, done.stderr[-3000:]
    done = run("trainer.train", *recipe, "--out", str(on_ray), "--backend", "ray", "--ray-address", ray_address)
    assert done.returncode == 0, done.stderr[-3000:]
    assert rows(on_ray) == rows(local) and len(rows(local)) == 2          # transitions -> the learning curve
    assert_same_actor(local, on_ray)
    a, b = (json.loads((d / "manifest.json").read_text()) for d in (local, on_ray))
    assert a["evaluation"]["peak"] == b["evaluation"]["peak"]
    assert "--backend ray" in b["training_command"]


@pytest.mark.parametrize("module, extra, message", [
    ("trainer.train", ["--ray-address", "auto"], "--ray-address auto needs --backend ray"),
    ("trainer.train", ["--backend", "ray", "--ray-address", "127.0.0.1:1"],
     "--ray-address 127.0.0.1:1: no Ray cluster answers there"),
    ("trainer.train", ["--backend", "ray", "--ray-address", "nowhere"], "--ray-address nowhere: expected HOST:PORT"),
    ("trainer.experiments", ["--ray-address", "127.0.0.1:1"], "--ray-address 127.0.0.1:1 needs --backend ray"),
    ("trainer.experiments", ["--backend", "ray", "--ray-address", "127.0.0.1:1"],
     "--ray-address 127.0.0.1:1: no Ray cluster answers there"),
])
def test_bad_ray_options_exit_2_naming_the_option(module, extra, message, tmp_path):
    out = tmp_path / "run"
    args = ["--episodes", "1", "--out", str(out)] if module == "trainer.train" else ["--out", str(out)]
    done = run(module, "corridor.yaml", *args, *extra)
    assert done.returncode == 2 and message in done.stderr, done.stderr[-2000:]
    assert "Traceback" not in done.stderr
    assert not out.exists()                                  # nothing half-done


def test_workers_beyond_the_clusters_cpus_exit_2(ray_address, tmp_path):
    done = run("trainer.train", "corridor.yaml", "--episodes", "1", "--out", str(tmp_path / "run"),
               "--backend", "ray", "--ray-address", ray_address, "--workers", "3")
    assert done.returncode == 2 and "--workers 3: the Ray cluster has 2 CPUs" in done.stderr, done.stderr[-2000:]
    assert "Traceback" not in done.stderr and not (tmp_path / "run").exists()


def run_watching_ray(module: str, *args: str) -> tuple[subprocess.CompletedProcess, set[int], list]:
    """Run a command line; also the Ray processes it started and their sockets, seen while it ran."""
    cmd = [sys.executable, "-m", module, *args]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    seen: set[int] = set()
    sockets: list = []
    output: list[str] = []
    reader = threading.Thread(target=lambda: output.extend(proc.communicate()))
    reader.start()
    deadline = time.monotonic() + 600
    while reader.is_alive() and time.monotonic() < deadline:
        running = set(ray_processes(descendants(proc.pid)))
        seen |= running
        sockets += sockets_of(running) if running else []
        reader.join(timeout=0.5)
    if reader.is_alive():
        proc.kill()
        reader.join()
    wait_gone(seen, f"after {module}")
    return subprocess.CompletedProcess(cmd, proc.returncode, *output), seen, sockets


def test_the_experiment_set_on_ray_gives_the_local_results_and_resumes(tmp_path):
    tiny = ("corridor.yaml", "--only", "table3", "--episodes", "2", "--duration", str(EPISODE_S), "--seeds", "1",
            "--workers", "1", "--recipe", "plain", "--train-arg=--episodes-per-update", "--train-arg=1")
    local, on_ray = tmp_path / "local", tmp_path / "ray"
    done = run("trainer.experiments", *tiny, "--out", str(local))
    assert done.returncode == 0, done.stderr[-3000:]
    # without --ray-address: a local Ray with this machine's cores, started and stopped by the run
    done, seen, sockets = run_watching_ray("trainer.experiments", *tiny, "--out", str(on_ray), "--backend", "ray")
    assert done.returncode == 0, done.stderr[-3000:]
    assert seen, "the run started no Ray process"
    assert_loopback_only(seen, sockets)
    assert sorted(p.name for p in (local / "eval").iterdir()) == sorted(p.name for p in (on_ray / "eval").iterdir())
    for path in (local / "eval").iterdir():
        assert json.loads(path.read_text()) == json.loads((on_ray / "eval" / path.name).read_text()), path.name
    for name in ("ippo_neighbor_randomized_exp2", "mappo_neighbor_randomized_exp2"):
        assert rows(on_ray / "runs" / name) == rows(local / "runs" / name)
        assert_same_actor(local / "runs" / name, on_ray / "runs" / name)
    readme = [(d / "README.md").read_text().replace(str(d), "OUT").splitlines() for d in (local, on_ray)]
    assert readme[0][3:] == readme[1][3:]
    assert any(line.startswith("| ippo_neighbor_randomized_exp2 |") for line in readme[0])
    cells = {p: p.stat().st_mtime_ns for p in [*(on_ray / "eval").iterdir(), *(on_ray / "runs").glob("*/manifest.json")]}
    again, seen, _ = run_watching_ray("trainer.experiments", *tiny, "--out", str(on_ray), "--backend", "ray")
    assert again.returncode == 0, again.stderr[-3000:]
    assert not seen and "trained" not in again.stdout            # every cell resumed: nothing for Ray to do
    assert {p: p.stat().st_mtime_ns for p in cells} == cells
    assert (on_ray / "README.md").read_text().replace(str(on_ray), "OUT").splitlines()[3:] == readme[1][3:]
