"""ppo_update learns, for MAPPO and IPPO, on a two-intersection toy semi-MDP (numpy, no SUMO).

Toy: at each decision one of three approaches of an intersection is congested (uniformly at
random). Intersection 0 sees 4 detector features (the three approach queues, noisy, plus an
unrelated occupancy reading); intersection 1 has only three lanes, so its 3 features are padded
to 4. Five green adjustments, ordered from shortest to longest. Intersection 0 earns 1 for
adjustment k = the congested approach; intersection 1, with heavier demand, for the adjustment
two steps longer (k = approach + 2): the same observation calls for different actions at the
two intersections, so the agent one-hot must matter. Each decision lasts 5..30 simulated
seconds, the agents decide at their own times, and every episode is cut by the time limit, so
the update runs on unequal durations with truncation bootstraps.

(A cyclic relabelling between agents, e.g. k = (approach + 1) mod 3, is a poor toy: a policy
whose logits are additive in observation and agent id cannot solve it, PPO finds that additive
solution first, and its entropy collapses with one approach served wrongly.)
"""

import numpy as np
import pytest
import torch

from trainer.mappo import (AgentTransitions, PPOConfig, act, build_models, critic_input,
                           evaluate_values, merge_trajectories, pad_observation, ppo_update)

OBS_DIM, N_AGENTS, N_ACTIONS = 4, 2, 5
STATE_DIM = N_AGENTS * OBS_DIM
DECISIONS_PER_EPISODE = 12
EPISODES_PER_UPDATE = 4          # think: 4 rollout workers
UPDATES = 50                     # x 4 epochs x 2 minibatches = 400 gradient steps


@pytest.fixture(autouse=True)
def one_torch_thread():
    # These networks are tiny: intra-op threads only contend (several times slower on 2 cores).
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


def observe(rng: np.random.Generator, agent: int, congested: np.ndarray) -> np.ndarray:
    """Padded observations (..., OBS_DIM) for an array of congested-approach indices."""
    queues = np.eye(3)[congested] + rng.normal(0.0, 0.15, (*congested.shape, 3))
    if agent == 0:
        occupancy = rng.uniform(size=(*congested.shape, 1))
        return np.concatenate([queues, occupancy], axis=-1)
    # three lanes only: padded to OBS_DIM by the caller, as in the corridor
    return np.apply_along_axis(pad_observation, -1, queues, OBS_DIM)


def right_action(agent: int, congested: np.ndarray) -> np.ndarray:
    return congested + 2 * agent


def rollout(rng, actor, critic, cfg, generator) -> list[AgentTransitions]:
    """One episode per worker; each agent's decisions form a trajectory truncated at the end."""
    shape = (EPISODES_PER_UPDATE, DECISIONS_PER_EPISODE + 1)   # +1: the observation after
    congested = [rng.integers(0, 3, shape) for _ in range(N_AGENTS)]
    obs = [observe(rng, agent, congested[agent]) for agent in range(N_AGENTS)]
    # the global state at an agent's decision: both intersections' current observations
    # (the other one's drawn afresh: it decides at its own times)
    state = [np.concatenate([obs[0], observe(rng, 1, rng.integers(0, 3, shape))], axis=-1),
             np.concatenate([observe(rng, 0, rng.integers(0, 3, shape)), obs[1]], axis=-1)]
    trajectories = []
    for agent in range(N_AGENTS):
        inputs = critic_input(cfg.algo, obs[agent], state[agent])
        values = evaluate_values(critic, inputs.reshape(-1, inputs.shape[-1]), agent)
        values = values.reshape(shape)
        action, log_prob = act(actor, obs[agent][:, :-1].reshape(-1, OBS_DIM), agent,
                               greedy=False, generator=generator)
        action = action.reshape(shape[0], -1)
        log_prob = log_prob.reshape(shape[0], -1)
        reward = (action == right_action(agent, congested[agent][:, :-1])).astype(float)
        for worker in range(EPISODES_PER_UPDATE):
            trajectories.append(AgentTransitions(
                agent_index=agent, obs=obs[agent][worker, :-1],
                state=state[agent][worker, :-1], action=action[worker],
                log_prob=log_prob[worker], value=values[worker, :-1], reward=reward[worker],
                duration=rng.uniform(5.0, 30.0, DECISIONS_PER_EPISODE),
                done=np.zeros(DECISIONS_PER_EPISODE), last_value=values[worker, -1]))
    return trajectories


def train(algo: str, seed: int, updates: int, **overrides):
    settings = dict(algo=algo, seed=seed, hidden_sizes=(32, 32), update_epochs=4,
                    num_minibatches=2, lr_actor=1e-3, lr_critic=1e-3, ent_coef=0.01)
    cfg = PPOConfig(**{**settings, **overrides})
    actor, critic, optimisers = build_models(cfg, OBS_DIM, STATE_DIM, N_AGENTS, N_ACTIONS)
    rng = np.random.default_rng(seed)
    generator = torch.Generator().manual_seed(seed)
    history = []
    for _ in range(updates):
        batch = merge_trajectories(rollout(rng, actor, critic, cfg, generator), cfg)
        history.append(ppo_update(actor, critic, optimisers, batch, cfg))
    return actor, critic, history


def greedy_accuracy(actor, agent: int, rng: np.random.Generator, n: int = 600) -> float:
    congested = rng.integers(0, 3, n)
    obs = observe(rng, agent, congested)
    action, _ = act(actor, obs, agent, greedy=True, generator=None)
    return float(np.mean(action == right_action(agent, congested)))


@pytest.mark.parametrize("algo", ["mappo", "ippo"])
def test_ppo_update_learns_the_observation_dependent_action(algo):
    actor, _, history = train(algo, seed=1, updates=UPDATES)
    rng = np.random.default_rng(123)
    for agent in range(N_AGENTS):
        accuracy = greedy_accuracy(actor, agent, rng)
        assert accuracy > 0.9, f"{algo}: agent {agent} greedy accuracy {accuracy:.2f}"
    # before training the policy is near uniform: accuracy ~ 1/5, entropy ~ log 5
    assert history[0]["losses/entropy"] > 0.9 * np.log(N_ACTIONS)
    assert history[-1]["losses/entropy"] < history[0]["losses/entropy"]
    for stats in history:
        assert all(np.isfinite(v) for k, v in stats.items() if k != "losses/explained_variance")


def test_untrained_policy_does_not_pass_the_accuracy_bar():
    # guards the learning test against a toy that any policy would pass
    actor, _, _ = train("mappo", seed=1, updates=0)
    rng = np.random.default_rng(123)
    assert max(greedy_accuracy(actor, agent, rng) for agent in range(N_AGENTS)) < 0.7


def test_training_is_deterministic_for_a_seed():
    first, critic_a, stats_a = train("mappo", seed=5, updates=3)
    second, critic_b, stats_b = train("mappo", seed=5, updates=3)
    for a, b in zip(list(first.state_dict().values()) + list(critic_a.state_dict().values()),
                    list(second.state_dict().values()) + list(critic_b.state_dict().values())):
        assert torch.equal(a, b)
    assert stats_a == stats_b
    other, _, _ = train("mappo", seed=6, updates=3)
    assert not torch.equal(first.layers[0].weight, other.layers[0].weight)


def test_ppo_update_reports_the_logged_scalars():
    _, _, history = train("ippo", seed=0, updates=1)
    assert set(history[0]) == {
        "losses/policy_loss", "losses/value_loss", "losses/entropy", "losses/approx_kl",
        "losses/clipfrac", "losses/actor_grad_norm", "losses/critic_grad_norm",
        "losses/explained_variance", "losses/explained_variance_fitted"}


def test_config_refuses_typos_and_bad_values():
    with pytest.raises(TypeError, match="gama"):
        PPOConfig(**{"gama": 0.99})
    with pytest.raises(ValueError, match="algo"):
        PPOConfig(algo="qmix")
    assert PPOConfig(**{"hidden_sizes": [128, 128]}).hidden_sizes == (128, 128)


def test_the_behaviour_cloning_anchor_pulls_the_policy_to_the_teacher_and_needs_its_actions():
    rng = np.random.default_rng(4)
    n = 64
    obs = rng.normal(size=(n, OBS_DIM)).astype(np.float32)
    teacher = (obs[:, 0] > 0).astype(np.int64) * 3              # action 3 where feature 0 > 0, else 0
    trajectory = dict(agent_index=0, obs=obs, action=rng.integers(0, N_ACTIONS, n),
                      log_prob=np.full(n, np.log(1 / N_ACTIONS)), value=np.zeros(n), reward=np.zeros(n),
                      duration=np.full(n, 5.0), done=np.zeros(n), last_value=0.0)

    def agreement(bc_coef: float) -> float:
        cfg = PPOConfig(algo="ippo", bc_coef=bc_coef, update_epochs=4, num_minibatches=2, seed=1)
        actor, critic, optimisers = build_models(cfg, OBS_DIM, OBS_DIM, N_AGENTS, N_ACTIONS)
        batch = merge_trajectories([AgentTransitions(**trajectory, teacher_action=teacher)], cfg)
        for _ in range(30):
            stats = ppo_update(actor, critic, optimisers, batch, cfg)
        assert ("losses/bc_loss" in stats) == (bc_coef > 0)
        chosen, _ = act(actor, obs, 0, greedy=True, generator=None)
        return float((chosen == teacher).mean())

    assert agreement(1.0) > 0.9
    assert agreement(0.0) < 0.7            # the rewards alone carry no such preference
    cfg = PPOConfig(algo="ippo", bc_coef=1.0)
    actor, critic, optimisers = build_models(cfg, OBS_DIM, OBS_DIM, N_AGENTS, N_ACTIONS)
    with pytest.raises(ValueError, match="teacher actions"):
        ppo_update(actor, critic, optimisers, merge_trajectories([AgentTransitions(**trajectory)], cfg), cfg)
    with pytest.raises(ValueError, match="teacher actions and some do not"):
        merge_trajectories([AgentTransitions(**trajectory), AgentTransitions(**trajectory, teacher_action=teacher)],
                           cfg)


def test_rollout_sampling_on_the_numpy_actor_matches_the_torch_actor():
    """Rollouts sample on the deployed numpy forward pass; the update recomputes log-probs with
    the torch actor: both give the same log-probabilities and the same greedy action (masks
    included), and sampling follows the probabilities and never picks a masked action."""
    from trainer.mappo import act, numpy_actor, sample_actions

    actor, _, _ = build_models(PPOConfig(), 12, 20, 3, 9)
    with torch.no_grad():
        for param in actor.parameters():
            param.add_(torch.randn(param.shape, generator=torch.Generator().manual_seed(3)) * 0.5)
    actor.set_input_normalisation(np.full((3, 12), 0.2), np.full((3, 12), 0.7))
    policy = numpy_actor(actor)
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(64, 12)).astype(np.float32)
    index = rng.integers(0, 3, size=64)
    mask = rng.random((64, 9)) < 0.6
    mask[:, 4] = True                                   # keep is always allowed
    for m in (None, mask):
        greedy_np, lp_np = sample_actions(policy, obs, index, True, None, mask=m)
        greedy_t, lp_t = act(actor, obs, index, True, None, mask=m)
        assert np.array_equal(greedy_np, greedy_t)
        assert np.allclose(lp_np, lp_t, atol=1e-5)
    drawn, lp = sample_actions(policy, obs, index, False, np.random.default_rng(1), mask=mask)
    assert mask[np.arange(64), drawn].all()
    _, lp_torch = act(actor, obs, index, False, torch.Generator().manual_seed(0), mask=mask)
    with torch.no_grad():     # the sampled actions' log-probs as the update recomputes them
        from trainer.mappo import masked_log_softmax
        full = masked_log_softmax(actor(torch.as_tensor(obs), torch.as_tensor(index)), torch.as_tensor(mask))
    assert np.allclose(lp, full[np.arange(64), drawn].numpy(), atol=1e-5)
    # frequencies follow the probabilities: one state, many draws
    one = np.repeat(obs[:1], 20000, axis=0)
    picks, _ = sample_actions(policy, one, np.repeat(index[:1], 20000), False, np.random.default_rng(2),
                              mask=np.repeat(mask[:1], 20000, axis=0))
    expected = np.exp(full[0].numpy().astype(np.float64))
    assert np.allclose(np.bincount(picks, minlength=9) / 20000, expected, atol=0.015)
    with pytest.raises(ValueError, match="numpy Generator"):
        sample_actions(policy, obs, index, False, None)
