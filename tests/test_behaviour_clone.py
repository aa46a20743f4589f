"""The behaviour-cloning warm start of trainer.train: teacher episodes, and the DAgger rounds in
which the clone drives and the teacher only labels the states the clone leads to."""
from __future__ import annotations

import numpy as np
import torch

from trainer.env import NetworkEnv, EnvConfig
from trainer.mappo import PPOConfig, build_models
from trainer.train import teacher_rollout
from tsc_ros.baselines import DeltaRule

SHORT_S = 400


def always(env: NetworkEnv, delta_s: float):
    """An actor whose greedy action is `delta_s` from every state."""
    actor, _, _ = build_models(PPOConfig(), env.spec.obs_dim, env.spec.state_dim, len(env.possible_agents),
                               len(env.deltas_s))
    last = actor.layers[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.fill_(-5.0)
        last.bias[list(env.deltas_s).index(delta_s)] = 5.0
    return actor


def green_feature(env: NetworkEnv, obs: np.ndarray) -> np.ndarray:
    """The previous greens (s) in observations of the local part (see tsc_ros.observation)."""
    p = env.spec.max_phases
    return obs[:, p + 1:2 * p + 1] * 60.0


def test_teacher_labels_are_the_rule_and_a_student_drives_the_dagger_episode():
    env = NetworkEnv(EnvConfig(duration_s=SHORT_S, turning="randomized"))
    try:
        t_obs, t_agent, t_label, _ = teacher_rollout(env, "queue", seed=5)
        s_obs, s_agent, s_label, _ = teacher_rollout(env, "queue", seed=5, student=always(env, 8.0))
    finally:
        env.close()
    assert len(t_obs) == len(t_agent) == len(t_label) > 20
    assert len(s_obs) == len(s_agent) == len(s_label) > 20
    # the student's +8 s drove the episode: every intersection's greens only grow, up to gmax,
    # while the teacher's own episode also cut greens
    for agent in range(len(env.possible_agents)):
        greens = green_feature(env, s_obs[s_agent == agent])
        assert (np.diff(greens, axis=0) >= -1e-4).all()
        assert greens[-1].sum() > greens[0].sum()
    assert (np.diff(green_feature(env, t_obs[t_agent == 0]), axis=0) < -1e-4).any()
    # ... and the labels are still the rule's: it asks for cuts from the long greens it was led to
    cut = [k for k, d in enumerate(env.deltas_s) if d < 0]
    assert np.isin(s_label, cut).mean() > 0.5
    assert not np.isin(s_label, [list(env.deltas_s).index(8.0)]).all()


def test_a_teacher_label_is_what_the_rule_plans_for_that_frame():
    env = NetworkEnv(EnvConfig(duration_s=SHORT_S, turning="static"))
    rules = {a: DeltaRule(env.layouts[a], "queue-floor") for a in env.possible_agents}
    seen = []
    try:
        obs, infos = env.reset(seed=2)
        while env.agents:
            due = [a for a in env.agents if infos[a]["decision_due"]]
            seen += [(a, list(env.deltas_s).index(rules[a].plan(env.frames[a]).delta_s)) for a in due]
            obs, _, _, _, infos = env.step({a: label for a, label in seen[-len(due):]} if due else {})
        _, agents, labels, _ = teacher_rollout(env, "queue-floor", seed=2, volume_range=None)
    finally:
        env.close()
    assert [(env.possible_agents[a], int(x)) for a, x in zip(agents, labels)] == seen


def test_training_rollouts_record_the_teachers_action_of_every_decision():
    from trainer.train import run_rollout, teacher_rules

    env = NetworkEnv(EnvConfig(duration_s=SHORT_S, turning="randomized"))
    actor, critic, _ = build_models(PPOConfig(), env.spec.obs_dim, env.spec.state_dim, len(env.possible_agents),
                                    len(env.deltas_s))
    try:
        result = run_rollout(env, actor, critic, "mappo", 0, 7, np.random.default_rng(0),
                             teacher=teacher_rules(env, "queue"))
        plain = run_rollout(env, actor, critic, "mappo", 0, 7, np.random.default_rng(0))
    finally:
        env.close()
    for with_labels, without in zip(result.trajectories, plain.trajectories):
        np.testing.assert_array_equal(with_labels.action, without.action)      # labels do not act
        assert without.teacher_action is None
        assert with_labels.teacher_action.shape == with_labels.action.shape
        # the queue rule's labels from the recorded observations: cut from long greens, extend short ones
        assert len(set(with_labels.teacher_action.tolist())) > 1
