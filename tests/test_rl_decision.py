"""RLController: the deployed numpy policy answers exactly as the trained torch actor acts in
the env, refuses artifacts of another corridor, and never needs torch."""
from __future__ import annotations

import json
import shutil
from dataclasses import replace
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from sim_node.config import DEFAULT_POLICY_DIR, resolve_policy_dir
from sim_node.config import load_config
from sim_node.fixed_time import start_plan
from sim_node.network import load_network
from trainer.env import NetworkEnv, EnvConfig
from trainer.mappo import PPOConfig, build_models, export_actor
from trainer.train import greedy_actions
from tsc_ros.decision import given_frames, make_controller
from tsc_ros.policy import PolicyMismatchError
from tsc_ros.rl_decision import RLController, load_policy_for, policy_expectations

REPO = Path(__file__).resolve().parents[1]


def manifest_for(env: NetworkEnv, scope: str) -> dict:
    expect = policy_expectations(env.network, env.spec)
    return {"config_hash": expect["config_hash"], "algo": "mappo",
            "intersections": expect["intersections"], "neighbours": expect["neighbours"],
            "scope": scope, "observation_layout": expect["observation_layout"],
            "action_set": {"name": env.env_config.action_set, "values_s": [float(v) for v in env.deltas_s]},
            "training_command": "test", "seed": 0, "git_revision": "test", "evaluation": {}}


def untrained_but_opinionated_actor(env: NetworkEnv, seed: int):
    """A freshly built actor with larger weights and a non-trivial input normalisation, so its
    greedy actions vary with the observation (a near-uniform init would always pick one)."""
    actor, _, _ = build_models(PPOConfig(seed=seed), env.spec.obs_dim, env.spec.state_dim,
                               len(env.possible_agents), len(env.deltas_s))
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for param in actor.parameters():
            param.add_(torch.randn(param.shape, generator=generator) * 0.3)
    mean = np.full((actor.n_agents, actor.obs_dim), 0.1)
    std = np.full((actor.n_agents, actor.obs_dim), 0.5)
    actor.set_input_normalisation(mean, std)
    return actor


@pytest.fixture(scope="module")
def artifact(tmp_path_factory):
    env = NetworkEnv(EnvConfig(duration_s=400, turning="randomized", scope="neighbor"))
    actor = untrained_but_opinionated_actor(env, seed=4)
    directory = export_actor(actor, tmp_path_factory.mktemp("rl") / "policy", manifest_for(env, "neighbor"))
    return env, actor, directory


def test_rl_controller_plans_equal_the_envs_greedy_torch_actions_on_the_same_frames(artifact):
    env, actor, directory = artifact
    policy = load_policy_for(env.network, directory)
    plan = start_plan(env.network, "peak")
    controllers = {i: make_controller("rl", env.layouts[i], plan, policy) for i in env.layouts}
    assert all(isinstance(c, RLController) and c.name == "rl" and not c.acyclic for c in controllers.values())
    obs, infos = env.reset(seed=1000)
    compared, chosen = 0, set()
    try:
        while env.agents:
            actions = greedy_actions(env, actor, obs, infos)
            for agent, action in actions.items():
                frame = env.frames[agent]
                layout = env.layouts[agent]
                answer = controllers[agent].plan(frame, given_frames(layout, controllers[agent], env.frames))
                np.testing.assert_allclose(controllers[agent].observation(frame, given_frames(layout, controllers[agent], env.frames)),
                                           obs[agent], rtol=0, atol=1e-6)
                assert answer.delta_s == env.deltas_s[action]
                q = frame.next_phase_index
                assert (answer.intersection, answer.decision_id, answer.phase_index) == \
                    (agent, frame.decision_id, q)
                assert answer.green_s == frame.green_s[q] + env.deltas_s[action]
                assert answer.controller == f"rl:{controllers[agent].policy.directory.name}"
                compared += 1
                chosen.add(action)
            obs, _, _, _, infos = env.step(actions)
    finally:
        env.close()
    assert compared >= 30
    assert len(chosen) >= 2, "the actor always chose the same action: the check proves little"


@pytest.mark.parametrize("key, value", [
    ("config_hash", "0123456789abcdef"),
    ("intersections", ["int1", "int2", "int3", "int4", "int6"]),
    ("neighbours", {"int1": ["int2"], "int2": ["int1"], "int3": ["int4"], "int4": ["int3", "int5"],
                    "int5": ["int4"]}),
    ("scope", "local"),
])
def test_an_artifact_for_another_corridor_or_layout_is_refused_naming_the_key(artifact, tmp_path, key, value):
    env, _, directory = artifact
    other = tmp_path / "other"
    shutil.copytree(directory, other)
    manifest = json.loads((other / "manifest.json").read_text())
    manifest[key] = value
    if key == "intersections":
        manifest["neighbours"] = {i: [] for i in value}
        manifest["observation_layout"] = {new: manifest["observation_layout"][old]
                                          for old, new in zip(env.possible_agents, value)}
    (other / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(PolicyMismatchError) as err:
        load_policy_for(env.network, other)
    # the scope changes the expected layout: then the layout (or obs_dim) is what differs
    assert err.value.key in ({key} if key != "scope" else {"observation_layout", "obs_dim", "scope"})
    assert "does not match" in str(err.value)


def test_an_altered_action_set_is_refused(artifact, tmp_path):
    env, _, directory = artifact
    other = tmp_path / "other"
    shutil.copytree(directory, other)
    manifest = json.loads((other / "manifest.json").read_text())
    manifest["action_set"]["values_s"][-1] = -9.0
    (other / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(PolicyMismatchError, match="action_set"):
        load_policy_for(env.network, other)


def test_the_shipped_policy_loads_by_default_for_the_shipped_corridor():
    network = load_network(load_config("corridor.yaml"))
    policy = load_policy_for(network, resolve_policy_dir(None))
    assert policy.directory == DEFAULT_POLICY_DIR
    assert policy.manifest["scope"] == "neighbor" and policy.manifest["algo"] == "mappo"
    assert policy.manifest["evaluation"]["peak"]["seeds"] == list(range(20))
    assert policy.actuation == ("gap_out", "skip", "presence") and policy.masking == "aliases"


def test_rl_decision_module_runs_an_episode_without_importing_torch(artifact):
    _, _, directory = artifact
    code = (
        "import sys\n"
        "import tsc_ros.rl_decision\n"
        "from trainer.evaluate import EpisodeSpec, run_episode\n"
        f"m = run_episode(EpisodeSpec('corridor.yaml', 'rl', 'peak', 0, 120, policy={str(directory)!r}))\n"
        "assert m['decisions'] > 0, m\n"
        "leaked = sorted(n for n in sys.modules if n == 'torch' or n.startswith('torch.'))\n"
        "print('torch modules:', leaked)\n"
        "sys.exit(1 if leaked else 0)\n")
    done = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "torch modules: []" in done.stdout


def test_a_program_based_policy_adjusts_the_running_plans_green_in_the_env_and_the_controller_alike(tmp_path):
    """--action-base program: Delta-t adjusts the next phase's green of the fixed-time plan in
    force, not the previous green. The env submits exactly the plan the deployed controller
    answers (what was trained is what runs), and every green is the plan's + Delta-t, whatever
    the greens before it were."""
    env = NetworkEnv(EnvConfig(duration_s=400, scenario="offpeak", scope="neighbor", action_base="program"))
    actor = untrained_but_opinionated_actor(env, seed=5)
    manifest = manifest_for(env, "neighbor")
    manifest["action_set"]["base"] = "program"
    directory = export_actor(actor, tmp_path / "policy", manifest)
    policy = load_policy_for(env.network, directory)
    assert policy.base == "program"
    plan = start_plan(env.network, "offpeak")
    controllers = {i: make_controller("rl", env.layouts[i], plan, policy) for i in env.layouts}
    submitted = []
    obs, infos = env.reset(seed=1001)
    submit = env.sim.submit
    env.sim.submit = lambda p: (submitted.append(p), submit(p))[1]
    compared, drifted = 0, 0
    try:
        while env.agents:
            actions = greedy_actions(env, actor, obs, infos)
            answers = {}
            for agent, action in actions.items():
                frame = env.frames[agent]
                q = frame.next_phase_index
                answer = controllers[agent].plan(frame, given_frames(env.layouts[agent], controllers[agent], env.frames))
                assert answer.green_s == plan.starts[agent].greens_s[q] + env.deltas_s[action]
                drifted += frame.green_s[q] != plan.starts[agent].greens_s[q]
                answers[agent] = answer
            submitted.clear()
            obs, _, _, _, infos = env.step(actions)
            assert {p.intersection: replace(p, controller="") for p in submitted} == \
                {a: replace(p, controller="") for a, p in answers.items()}
            compared += len(answers)
    finally:
        env.close()
    assert compared >= 30
    assert drifted > 0, "no previous green ever differed from the plan's: the check proves little"


def test_the_program_base_follows_the_time_of_day_plan_in_force():
    from msgs_py.messages import DetectorFrame
    from tsc_ros.actions import GreenBase, plan_from_action
    from tsc_ros.executor import SignalStart

    base = GreenBase("program", ((0.0, SignalStart((30, 20), 0)), (3600.0, SignalStart((40, 25), 5))))
    frame = lambda stamp: DetectorFrame("int1", stamp, 0, "yellow", 3.0, True, 7, 1, (33.0, 18.0), ("l0",), (0,), (0,),
                                        (0.0,), (0,))
    assert plan_from_action(frame(100.0), -2.0, "rl", base).green_s == 18.0      # the first plan's 20 - 2
    assert plan_from_action(frame(3600.0), 4.0, "rl", base).green_s == 29.0     # the second's 25 + 4
    assert plan_from_action(frame(100.0), 1.0, "rl").green_s == 19.0            # the paper's: previous 18 + 1
    with pytest.raises(ValueError, match="action base 'program' needs"):
        GreenBase("program")
    with pytest.raises(ValueError, match="action base 'later'"):
        GreenBase("later")
