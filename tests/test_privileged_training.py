"""What training may see and the deployed actor may not, and how the learner uses it: the
whole-approach ground truth and reward, the critic's privileged state, action masking of
clip aliases (the same at rollout, update and in the numpy controller), the time-aware
critic's terminal end, and the critic's own epochs."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from trainer.env import NetworkEnv, EnvConfig, approach_reward
from trainer.mappo import (AgentTransitions, PPOConfig, act, build_models, merge_trajectories,
                           ppo_update)
from trainer.train import run_rollout
from tsc_ros.actions import ACTION_SETS, action_aliases
from tsc_ros.observation import JAM_SPACING_M

EXP2 = ACTION_SETS["exp2"]          # (0, 1, -1, 2, -2, 4, -4, 8, -8)


# -- action aliases ---------------------------------------------------------------------------

def test_at_the_minimum_green_every_shortening_is_an_alias_of_keep():
    aliases = action_aliases(15, 15, 70, EXP2)
    assert [aliases[EXP2.index(d)] for d in (-1, -2, -4, -8)] == [0, 0, 0, 0]
    assert [aliases[EXP2.index(d)] for d in (0, 1, 2, 4, 8)] == [EXP2.index(d) for d in (0, 1, 2, 4, 8)]


def test_near_a_bound_the_smallest_adjustment_reaching_it_stands_for_the_others():
    aliases = action_aliases(17, 15, 70, EXP2)         # -2, -4 and -8 all give 15 s
    assert aliases[EXP2.index(-4)] == aliases[EXP2.index(-8)] == EXP2.index(-2)
    assert aliases[EXP2.index(-1)] == EXP2.index(-1)
    top = action_aliases(69, 15, 70, EXP2)             # +1, +2, +4, +8 all give 70 s
    assert {top[EXP2.index(d)] for d in (1, 2, 4, 8)} == {EXP2.index(1)}
    assert action_aliases(40, 15, 70, EXP2) == tuple(range(len(EXP2)))   # nothing clipped


# -- ground truth and the privileged reward ---------------------------------------------------

def test_the_whole_approach_holds_at_least_what_its_detectors_see():
    env = NetworkEnv(EnvConfig(duration_s=400, reward="approach", critic_state="approach"))
    try:
        env.reset(seed=11)
        checked = 0
        while env.agents:
            env.step({a: 0 for a in env.agents if env.frames[a].decision_due})
            truth = env.sim.approach_truth()
            for ident, layout in env.layouts.items():
                vehicles, halting, _ = truth[ident]
                frame = env.frames[ident]
                for e, edge in enumerate(layout.in_edges):
                    lanes = [k for k, lane in enumerate(frame.lane_ids)
                             if any(l.in_lane == lane and l.in_edge == edge for l in layout.links)]
                    # a lane-area detector also counts the one vehicle per lane whose back is still
                    # on the lane while its front is in the junction (crossing, or a left turner
                    # waiting inside it); the edge count does not
                    assert vehicles[e] >= sum(frame.counts[k] for k in lanes) - len(lanes)
                    assert halting[e] >= sum(frame.halting[k] for k in lanes) - len(lanes)
                    assert halting[e] <= vehicles[e]
                checked += 1
        assert checked >= 5 * 40
    finally:
        env.close()


def test_the_approach_reward_counts_the_entry_backlog_as_present_and_halting():
    from sim_node.config import RewardSpec
    weights = RewardSpec(travel_time=1.0, waiting_time=2.0)
    assert approach_reward(((3, 1), (2, 0), (0, 4)), weights) == -(1.0 * (4 + 4) + 2.0 * (2 + 4))


def test_the_privileged_critic_state_appends_every_approach_per_jam_capacity():
    env = NetworkEnv(EnvConfig(duration_s=120, critic_state="approach"))
    plain = NetworkEnv(EnvConfig(duration_s=120))
    assert plain.state_dim == plain.spec.state_dim
    extra = sum(3 * len(lay.in_edges) for lay in env.layouts.values())
    assert env.state_dim == env.spec.state_dim + extra
    try:
        env.reset(seed=2)
        while env.agents and env.sim.now_s < 100:
            env.step({a: 0 for a in env.agents if env.frames[a].decision_due})
        state = env.state()
        assert state.shape == (env.state_dim,)
        truth, tail = env.sim.approach_truth(), state[env.spec.state_dim:]
        first = next(iter(env.layouts.values()))
        capacity = np.array([first.edge_length_m(e) / JAM_SPACING_M for e in first.in_edges])
        n = len(first.in_edges)
        ident = next(iter(env.layouts))
        np.testing.assert_allclose(tail[:n], np.asarray(truth[ident][0]) / capacity, rtol=1e-6)
        assert tail[:n].sum() > 0
    finally:
        env.close()


def test_without_privileged_signals_nothing_is_subscribed_and_truth_is_refused():
    env = NetworkEnv(EnvConfig(duration_s=60))
    try:
        env.reset(seed=0)
        with pytest.raises(RuntimeError, match="approach_truth"):
            env.sim.approach_truth()
    finally:
        env.close()


# -- masks at rollout and update --------------------------------------------------------------

def _models(env, **ppo):
    cfg = PPOConfig(seed=3, **ppo)
    actor, critic, optimisers = build_models(cfg, env.spec.obs_dim, env.state_dim + 1,
                                             len(env.possible_agents), len(env.deltas_s))
    return cfg, actor, critic, optimisers


def test_masked_rollouts_never_take_an_alias_and_the_update_keeps_their_log_probs():
    env = NetworkEnv(EnvConfig(duration_s=400, action_mask="aliases", critic_state="approach",
                                reward="approach"))
    cfg, actor, critic, optimisers = _models(env, update_epochs=1, num_minibatches=1)
    with torch.no_grad():                      # make -8 s the favourite everywhere
        actor.layers[-1].bias[list(env.deltas_s).index(-8)] = 5.0
    try:
        result = run_rollout(env, actor, critic, "mappo", 0, 5, np.random.default_rng(1),
                             critic_time=True)
    finally:
        env.close()
    masked = 0
    for t in result.trajectories:
        assert t.mask is not None and t.mask[np.arange(len(t)), t.action].all()
        masked += int((~t.mask).any(axis=1).sum())
        assert t.done[-1] == 1 and not t.done[:-1].any()   # the hour's end is terminal for a timed critic
    assert masked > 0                          # minor greens start at their minimum: -8 was masked there
    batch = merge_trajectories(result.trajectories, cfg)
    obs = torch.as_tensor(batch.obs)
    index = torch.as_tensor(batch.agent_index)
    from trainer.mappo import masked_log_softmax
    with torch.no_grad():
        log_probs = masked_log_softmax(actor(obs, index), torch.as_tensor(batch.mask))
    recomputed = log_probs.gather(-1, torch.as_tensor(batch.action).unsqueeze(-1)).squeeze(-1)
    np.testing.assert_allclose(recomputed.numpy(), batch.log_prob, atol=1e-5)
    stats = ppo_update(actor, critic, optimisers, batch, cfg)
    assert np.isfinite(stats["losses/entropy"]) and np.isfinite(stats["losses/policy_loss"])


def test_a_transition_whose_action_its_mask_forbids_is_refused():
    with pytest.raises(ValueError, match="forbids"):
        AgentTransitions(agent_index=0, obs=np.zeros((1, 3)), action=[2], log_prob=[0.0], value=[0.0],
                         reward=[0.0], duration=[1.0], done=[0.0], last_value=0.0,
                         mask=np.array([[True, True, False]]))


def test_greedy_torch_and_numpy_actors_pick_the_same_allowed_action():
    from tsc_ros.policy import NumpyActor
    from trainer.mappo import actor_weights
    torch.manual_seed(0)
    cfg = PPOConfig(seed=9)
    actor, _, _ = build_models(cfg, 6, 6, 2, 9)
    with torch.no_grad():
        for p in actor.parameters():
            p.add_(torch.randn(p.shape) * 0.5)
    numpy_actor = NumpyActor(actor_weights(actor), actor.input_mean.numpy(), actor.input_std.numpy())
    rng = np.random.default_rng(0)
    for _ in range(50):
        obs = rng.normal(size=(1, 6)).astype(np.float32)
        mask = rng.random((1, 9)) < 0.5
        mask[0, rng.integers(9)] = True
        chosen, _ = act(actor, obs, 1, greedy=True, generator=None, mask=mask)
        assert mask[0, chosen[0]]
        assert numpy_actor.greedy_action(obs[0], 1, mask[0]) == chosen[0]


# -- the critic's own epochs ------------------------------------------------------------------

def test_critic_epochs_give_the_critic_more_steps_than_the_actor():
    env = NetworkEnv(EnvConfig(duration_s=200))
    cfg, actor, critic, optimisers = _models(env, update_epochs=2, critic_epochs=7, num_minibatches=2)
    try:
        result = run_rollout(env, actor, critic, "mappo", 0, 7, np.random.default_rng(2),
                             critic_time=True)
    finally:
        env.close()
    ppo_update(actor, critic, optimisers, merge_trajectories(result.trajectories, cfg), cfg)

    def steps(optimiser):
        return {int(s["step"]) for s in optimiser.state.values()}

    assert steps(optimisers.actor) == {2 * 2} and steps(optimisers.critic) == {7 * 2}
    assert PPOConfig().critic_epochs == PPOConfig().update_epochs


# -- the deployed actor applies the mask its manifest names -----------------------------------

def _export(env, actor, directory, masking):
    from trainer.mappo import export_actor
    from tsc_ros.rl_decision import policy_expectations
    expect = policy_expectations(env.network, env.spec)
    manifest = {"config_hash": expect["config_hash"], "algo": "mappo", "intersections": expect["intersections"],
                "neighbours": expect["neighbours"], "scope": env.spec.scope,
                "observation_layout": expect["observation_layout"],
                "action_set": {"name": "exp2", "values_s": [float(v) for v in env.deltas_s], "masking": masking},
                "training_command": "test", "seed": 0, "git_revision": "test", "evaluation": {}}
    return export_actor(actor, directory, manifest)


def test_a_masking_policy_answers_as_the_masked_rollout_and_a_plain_one_as_before(tmp_path):
    from tsc_ros.rl_decision import RLController, load_policy_for
    from trainer.train import greedy_actions
    env = NetworkEnv(EnvConfig(duration_s=300, action_mask="aliases"))
    _, actor, _, _ = _models(env)
    with torch.no_grad():
        actor.layers[-1].bias[list(env.deltas_s).index(-8)] = 5.0
    masked = load_policy_for(env.network, _export(env, actor, tmp_path / "masked", "aliases"))
    plain = load_policy_for(env.network, _export(env, actor, tmp_path / "plain", "none"))
    controllers = {a: RLController(env.layouts[a], masked) for a in env.possible_agents}
    plains = {a: RLController(env.layouts[a], plain) for a in env.possible_agents}
    compared = differing = 0
    try:
        obs, infos = env.reset(seed=4)
        while env.agents:
            actions = greedy_actions(env, actor, obs, infos)
            for a, k in actions.items():
                neighbours = {n: env.frames[n] for n in controllers[a].reads}
                assert controllers[a].action(env.frames[a], neighbours) == k
                differing += plains[a].action(env.frames[a], neighbours) != k
                compared += 1
            obs, _, _, _, infos = env.step(actions)
    finally:
        env.close()
    assert compared > 50 and differing > 0     # at the minimum, the plain policy still says -8


def test_an_unknown_masking_in_a_manifest_is_refused(tmp_path):
    from tsc_ros.policy import PolicyArtifactError
    env = NetworkEnv(EnvConfig(duration_s=60))
    _, actor, _, _ = _models(env)
    with pytest.raises(PolicyArtifactError, match="masking"):
        _export(env, actor, tmp_path / "bad", "sometimes")
