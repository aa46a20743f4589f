"""The corridor env: PettingZoo API, decisions as events, and the reward/tau bookkeeping of its
semi-MDP transitions (env and trainer) recomputed by hand from every second's detector frames."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from pettingzoo.test import parallel_api_test

from sim_node.simulation import Simulation
from trainer.env import NetworkEnv, EnvConfig
from trainer.mappo import PPOConfig, build_models, evaluate_values
from trainer.train import run_rollout
from tsc_ros.observation import reward

SHORT_S = 300
GAMMA = 0.9          # strong per-second discount, so a wrong exponent shows in the sums


def make_env(**overrides) -> NetworkEnv:
    settings = dict(duration_s=SHORT_S, turning="randomized")
    return NetworkEnv(EnvConfig(**{**settings, **overrides}))


@pytest.fixture
def recorded(monkeypatch):
    """Every frame the simulation produces, by second: {t: {intersection: DetectorFrame}}. The
    env's rewards come from `Simulation.readings`; the tests check them against these frames."""
    frames: dict[float, dict] = {}
    advance, observe = Simulation.advance, Simulation.observe

    def recording_advance(self):     # every frame built now (the env builds them only at decisions)
        out = advance(self)
        frames[self.now_s] = {i: out[i] for i in out}
        return out

    def recording_observe(self):
        out = observe(self)
        frames[self.now_s] = {i: out[i] for i in out}
        return out

    monkeypatch.setattr(Simulation, "advance", recording_advance)
    monkeypatch.setattr(Simulation, "observe", recording_observe)
    return frames


def hand_interval_reward(env: NetworkEnv, frames: dict, agent: str, start_s: float, end_s: float) -> float:
    """sum over t in (start, end] of gamma**(t - 1 - start) * r_t * reward_scale."""
    ec = env.env_config
    return sum(ec.gamma ** (t - 1 - start_s) * ec.reward_scale *
               reward(frames[t][agent], env.cfg.reward, env.speed_limit_mps)
               for t in np.arange(start_s + 1, end_s + 1))


def test_env_passes_the_pettingzoo_parallel_api_test():
    env = make_env()
    try:
        parallel_api_test(env, num_cycles=1000)
    finally:
        env.close()


def test_reward_of_a_frame_is_the_weighted_sum_of_its_detector_counts(recorded):
    env = make_env(duration_s=120)
    try:
        env.reset(seed=1000)
        while env.agents:
            env.step({a: 0 for a in env.agents})
        busy = max((f for t in recorded.values() for f in t.values()), key=lambda f: sum(f.counts))
        assert sum(busy.counts) > 0
        w, limit = env.cfg.reward, env.speed_limit_mps
        vehicles, halting, moved = sum(busy.counts), sum(busy.halting), sum(busy.departures)
        mean_speed = sum(c * v for c, v in zip(busy.counts, busy.speeds_mps)) / vehicles
        by_hand = (-w.travel_time * vehicles - w.waiting_time * halting
                   + w.speed * mean_speed / limit + w.throughput * moved)
        assert reward(busy, w, limit) == pytest.approx(by_hand, abs=1e-9)
    finally:
        env.close()


def _drive(env: NetworkEnv, seed: int, act_when_not_due: bool):
    """Run an episode; due agents cycle through the action set, others get +8 s (index 7) or
    nothing. Returns per-step records and the executors' rejection counts."""
    obs, infos = env.reset(seed=seed)
    records, applied = [], []
    count = 0
    while env.agents:
        actions = {}
        for a in env.agents:
            if infos[a]["decision_due"]:
                actions[a] = count % len(env.deltas_s)
                frame = env.frames[a]
                q = frame.next_phase_index
                applied.append((a, q, frame.green_s[q], env.deltas_s[actions[a]], env.sim.now_s))
                count += 1
            elif act_when_not_due:
                actions[a] = 7
        obs, rewards, _, _, infos = env.step(actions)
        records.append((env.sim.now_s, {a: env.frames[a].green_s for a in env.possible_agents},
                        rewards, {a: infos[a]["decision_due"] for a in env.possible_agents}))
    rejections = sum(sum(e.rejections.values()) for e in env.sim.executors.values())
    metrics = env.metrics()
    return records, applied, rejections, metrics


def test_actions_of_agents_without_a_due_decision_are_ignored():
    env = make_env()
    try:
        with_extra = _drive(env, 1000, act_when_not_due=True)
        without = _drive(env, 1000, act_when_not_due=False)
    finally:
        env.close()
    assert with_extra[0] == without[0]          # identical greens, rewards and decision times
    assert with_extra[2] == 0 and without[2] == 0   # nothing was even submitted for them
    assert with_extra[3]["missed_decisions"] == 0
    assert with_extra[3]["att_s"] == without[3]["att_s"]


def test_a_due_action_sets_the_next_green_to_previous_plus_delta_clipped():
    env = make_env()
    try:
        records, applied, _, _ = _drive(env, 1001, act_when_not_due=False)
    finally:
        env.close()
    checked = 0
    for agent, q, previous_s, delta_s, decided_s in applied:
        phase = env.layouts[agent].phases[q]
        expected = min(max(previous_s + delta_s, phase.min_green_s), phase.max_green_s)
        # the agent's next decision comes after phase q's green: its frame reports that green
        later = [(t, greens, due) for t, greens, _, due in records if t > decided_s and due[agent]]
        if later:
            assert later[0][1][agent][q] == expected, (agent, q, previous_s, delta_s)
            checked += 1
    assert checked >= 10
    assert len({d for *_, d, _ in applied}) == len(env.deltas_s)   # every action was exercised


def test_env_rewards_and_tau_match_a_hand_computation_from_every_seconds_frames(recorded):
    env = make_env(gamma=GAMMA, reward_scale=1.0)
    try:
        obs, infos = env.reset(seed=1002)
        last_decision = {a: None for a in env.possible_agents}
        interval_sum = {a: 0.0 for a in env.possible_agents}
        checked = 0
        while env.agents:
            now = env.sim.now_s
            actions = {}
            for a in env.agents:
                if infos[a]["decision_due"]:
                    actions[a] = 3
                    last_decision[a], interval_sum[a] = now, 0.0
            obs, rewards, _, truncations, infos = env.step(actions)
            for a in env.possible_agents:
                if last_decision[a] is None:
                    continue
                interval_sum[a] += rewards[a]
                if infos[a]["decision_due"] or truncations[a]:
                    start, end = last_decision[a], env.sim.now_s
                    assert infos[a]["tau_s"] == end - start
                    assert interval_sum[a] == pytest.approx(
                        hand_interval_reward(env, recorded, a, start, end), rel=1e-9, abs=1e-9)
                    checked += 1
    finally:
        env.close()
    assert checked >= 20


def test_trainer_transitions_are_the_semi_mdp_intervals_between_an_agents_decisions(recorded):
    env = make_env(gamma=GAMMA, reward_scale=1.0)
    ppo = PPOConfig(gamma=GAMMA)
    actor, critic, _ = build_models(ppo, env.spec.obs_dim, env.spec.state_dim,
                                    len(env.possible_agents), len(env.deltas_s))
    try:
        result = run_rollout(env, actor, critic, "mappo", 0, 1003, np.random.default_rng(0))
    finally:
        env.close()
    end_s = max(recorded)
    assert end_s == SHORT_S
    for traj in result.trajectories:
        agent = env.possible_agents[traj.agent_index]
        decided = sorted(t for t, frames in recorded.items() if frames[agent].decision_due and t < end_s)
        assert len(traj) == len(decided)
        bounds = [*decided, end_s]
        np.testing.assert_array_equal(traj.duration, np.diff(bounds))
        expected = [hand_interval_reward(env, recorded, agent, a, b) for a, b in zip(bounds, bounds[1:])]
        np.testing.assert_allclose(traj.reward, expected, rtol=1e-9, atol=1e-9)
        assert traj.state.shape == (len(traj), env.spec.state_dim)
        assert not traj.done.any()      # the time limit truncates; it never terminates
        # the values, computed in one batch after the episode, are the critic's at each decision
        one_by_one = [evaluate_values(critic, traj.state[k:k + 1], traj.agent_index)[0] for k in range(len(traj))]
        np.testing.assert_allclose(traj.value, one_by_one, rtol=1e-5, atol=1e-5)
    assert result.decisions == sum(len(t) for t in result.trajectories)
    assert len({t.agent_index for t in result.trajectories}) == len(env.possible_agents)


def test_volume_range_draws_each_episodes_volume_from_its_seed_and_scales_the_demand():
    env = make_env(duration_s=60, volume_range=(0.3, 1.0))
    scales = [env.volume_scale(seed) for seed in range(20)]
    assert all(0.3 <= s <= 1.0 for s in scales) and len(set(scales)) == 20
    assert scales == [env.volume_scale(seed) for seed in range(20)]          # reproducible per seed
    assert make_env(duration_s=60).volume_scale(5) == 1.0                      # off: the scenario volume
    env.reset(seed=3)
    used = sum(env.sim.demand.entry_vph.values())
    env.close()
    from sim_node.demand import scenario_demand
    full = sum(scenario_demand(env.cfg, env.network, "peak", seed=3).entry_vph.values())
    assert used == pytest.approx(scales[3] * full)
    assert env.episode_volume_scale == scales[3]
    env.reset(seed=3, options={"volume_range": (0.4, 0.4)})      # one episode's own range (BC teachers)
    assert env.episode_volume_scale == 0.4
    assert sum(env.sim.demand.entry_vph.values()) == pytest.approx(0.4 * full)
    env.close()
    with pytest.raises(ValueError, match="volume range"):
        make_env(volume_range=(0.0, 1.0))


def test_scenario_mix_runs_a_share_of_episodes_in_another_scenario_from_its_own_start_plan():
    from sim_node.demand import scenario_demand
    from sim_node.fixed_time import start_plan
    env = make_env(duration_s=60, scenario_mix=(("offpeak", 0.25),))
    drawn = [env.scenario_of(seed) for seed in range(400)]
    assert drawn == [env.scenario_of(seed) for seed in range(400)]            # reproducible per seed
    assert set(drawn) == {"peak", "offpeak"} and 0.18 < drawn.count("offpeak") / 400 < 0.32
    assert make_env(duration_s=60).scenario_of(5) == "peak"
    seed = drawn.index("offpeak")
    env.reset(seed=seed)
    offpeak = scenario_demand(env.cfg, env.network, "offpeak", seed=seed)
    assert env.sim.demand.entry_vph == offpeak.entry_vph
    plan = start_plan(env.network, "offpeak").starts
    assert {i: tuple(e.greens_s) for i, e in env.sim.executors.items()} == {i: tuple(s.greens_s) for i, s in plan.items()}
    env.close()
    for bad in ((("offpeak", 1.0),), (("offpeak", 0.2), ("offpeak", 0.1)), (("offpeak", -0.1),)):
        with pytest.raises(ValueError, match="scenario mix"):
            make_env(scenario_mix=bad)


def test_train_refuses_a_scenario_mix_it_cannot_run(capsys):
    from trainer.train import main
    for text, says in (("peak=0.2", "not another scenario"), ("rush=0.2", "not another scenario"),
                       ("offpeak=1.5", "sum to less than 1"), ("offpeak", "SCENARIO=SHARE")):
        assert main(["corridor.yaml", "--out", "/nonexistent/run", "--episodes", "1",
                     "--scenario-mix", text]) == 2
        assert says in capsys.readouterr().err


def test_training_logs_each_episodes_scenario_under_a_mix(tmp_path):
    import csv
    from trainer.train import main
    out = tmp_path / "run"
    assert main(["corridor.yaml", "--out", str(out), "--duration", "60", "--workers", "1", "--episodes-per-update",
                 "2", "--eval-seeds", "0", "--episodes", "2", "--scenario-mix", "offpeak=0.5"]) == 0
    env = make_env(scenario_mix=(("offpeak", 0.5),))
    rows = list(csv.DictReader(open(out / "training.csv")))
    assert len(rows) == 2 and all(r["scenario"] == env.scenario_of(int(r["seed"])) for r in rows)
