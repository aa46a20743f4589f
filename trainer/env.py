"""The multi-agent environment of a network (PettingZoo ParallelEnv) over the simulation core.

Details: docs/internals.md, "Module notes", `trainer/env.py`."""
from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from sim_node.config import NetworkConfig, load_config
from sim_node.demand import scenario_demand
from sim_node.fixed_time import start_plan, time_of_day_plans
from sim_node.network import load_network
from sim_node.road_network import Network
from sim_node.simulation import Simulation, SimulationOptions
from tsc_ros.actions import (DEFAULT_ACTION_BASE, DEFAULT_ACTION_SET, GreenBase, action_values,
                             frame_action_aliases, frame_action_mask, plan_from_action)
from tsc_ros.decision import plan_periods
from tsc_ros.observation import JAM_SPACING_M, build_observation, global_state, observation_spec, reward

TURNING_STRATEGIES = ("static", "randomized")
REWARDS = ("detector", "approach")
CRITIC_STATES = ("frames", "approach")
ACTION_MASKS = ("none", "aliases")


def valid_scenario_mix(mix) -> bool:
    """() or ((scenario, share), ...) with distinct names, shares > 0 and their sum < 1."""
    names = [name for name, _ in mix]
    return len(set(names)) == len(names) and all(share > 0 for _, share in mix) and sum(s for _, s in mix) < 1


def valid_volume_range(volume_range: tuple[float, float] | None) -> bool:
    """None (no demand randomization) or (lo, hi) with 0 < lo <= hi."""
    return volume_range is None or 0 < volume_range[0] <= volume_range[1]


@dataclass(frozen=True)
class EnvConfig:
    """What an episode is. `turning`: `static` uses the scenario's ratios, `randomized` draws
    them per episode with the config's `demand.randomization_delta` (Turning Ratio
    Randomization), unless `turning_noise` is given explicitly. `volume_range` (lo, hi), if set,
    draws each episode's volume scale uniformly from [lo, hi] with the episode's seed (demand
    randomization, an extension of the paper, which trains on the peak volume only); otherwise
    every episode runs at `volume_scale`. `scenario_mix` ((scenario, share), ...), if set, runs
    each episode in one of those scenarios with its share (drawn with the episode's seed, from
    its own start plan), the remaining share in `scenario`."""

    config: str = "corridor.yaml"
    scenario: str = "peak"
    scope: str = "neighbor"
    action_set: str = DEFAULT_ACTION_SET
    action_base: str = DEFAULT_ACTION_BASE   # tsc_ros.actions.ACTION_BASES: what Delta-t adjusts
    turning: str = "static"
    turning_noise: float | None = None
    volume_scale: float = 1.0
    volume_range: tuple[float, float] | None = None
    duration_s: int = 3600
    gamma: float = 0.99
    reward_scale: float = 0.01
    reward: str = "detector"          # REWARDS: the detector frame's, or the whole approach's
    critic_state: str = "frames"      # CRITIC_STATES: every frame, or frames + whole approaches
    action_mask: str = "none"         # ACTION_MASKS: "aliases" masks actions the clip makes equal
    actuation: tuple[str, ...] = ()   # the signal's local actuation (tsc_ros.executor.ACTUATIONS)
    scenario_mix: tuple[tuple[str, float], ...] = ()   # other scenarios and their shares of episodes


class NetworkEnv(ParallelEnv):
    metadata = {"name": "tsc_corridor_v0", "render_modes": []}

    def __init__(self, env_config: EnvConfig | None = None, *, cfg: NetworkConfig | None = None,
                 network: Network | None = None):
        self.env_config = ec = env_config or EnvConfig()
        if ec.turning not in TURNING_STRATEGIES:
            raise ValueError(f"turning strategy {ec.turning!r}: expected static or randomized")
        if not valid_volume_range(ec.volume_range):
            raise ValueError(f"volume range {ec.volume_range}: expected 0 < lo <= hi")
        if ec.reward not in REWARDS:
            raise ValueError(f"reward {ec.reward!r}: expected one of {', '.join(REWARDS)}")
        if ec.critic_state not in CRITIC_STATES:
            raise ValueError(f"critic state {ec.critic_state!r}: expected one of {', '.join(CRITIC_STATES)}")
        if ec.action_mask not in ACTION_MASKS:
            raise ValueError(f"action mask {ec.action_mask!r}: expected one of {', '.join(ACTION_MASKS)}")
        self._truth = ec.reward == "approach" or ec.critic_state == "approach"
        self.cfg = cfg or load_config(ec.config)
        self.network = network or load_network(self.cfg)
        self.layouts = self.network.layouts
        self.possible_agents = list(self.layouts)
        self.agents: list[str] = []
        self.spec = observation_spec(self.layouts, ec.scope, self.cfg.detectors.range_m)
        self.deltas_s = action_values(ec.action_set)
        if not valid_scenario_mix(ec.scenario_mix):
            raise ValueError(f"scenario mix {ec.scenario_mix}: expected shares > 0 summing to less than 1")
        # every scenario an episode may run, with the plan its signals start from
        self.plans = {name: start_plan(self.network, name) for name in (ec.scenario, *dict(ec.scenario_mix))}
        # what each agent's Delta-t adjusts, per scenario: the previous green, or the green of the
        # scenario's fixed-time plan in force (the plans its fixed-time controller runs)
        self.bases = {name: {a: GreenBase(ec.action_base, plan_periods(
            lay, self.plans[name], time_of_day_plans(self.network, name, None, ec.duration_s))
            if ec.action_base == "program" else ()) for a, lay in self.layouts.items()} for name in self.plans}
        self.speed_limit_mps = self.network.speed_limit_mps
        self.sim: Simulation | None = None
        self.frames = {}
        self._features: dict[str, np.ndarray] = {}    # this second's local features (see _observations)
        self._capacity = {i: np.array([lay.edge_length_m(e) / JAM_SPACING_M for e in lay.in_edges])
                          for i, lay in self.layouts.items()}

    # -- spaces --------------------------------------------------------------------------
    @functools.lru_cache(maxsize=None)
    def observation_space(self, agent):
        return spaces.Box(low=-np.inf, high=np.inf, shape=(self.spec.obs_dim,), dtype=np.float32)

    @functools.lru_cache(maxsize=None)
    def action_space(self, agent):
        return spaces.Discrete(len(self.deltas_s))

    # -- episode -------------------------------------------------------------------------
    def turning_noise(self) -> float:
        ec = self.env_config
        if ec.turning_noise is not None:
            return ec.turning_noise
        return self.cfg.demand.randomization_delta if ec.turning == "randomized" else 0.0

    def volume_scale(self, seed: int, volume_range: tuple[float, float] | None = None) -> float:
        """The episode's volume scale: fixed, or drawn with the episode seed from `volume_range`
        (the argument, else the env config's)."""
        ec = self.env_config
        volume_range = volume_range or ec.volume_range
        if volume_range is None:
            return ec.volume_scale
        rng = np.random.default_rng(np.random.SeedSequence([seed, 0x701E]))
        return float(rng.uniform(*volume_range))

    def scenario_of(self, seed: int) -> str:
        """The episode's scenario: `scenario`, or one of `scenario_mix` with its share, drawn with
        the episode seed (independently of the volume draw)."""
        ec = self.env_config
        if not ec.scenario_mix:
            return ec.scenario
        u = float(np.random.default_rng(np.random.SeedSequence([seed, 0x5CE7])).uniform())
        for name, share in ec.scenario_mix:
            if u < share:
                return name
            u -= share
        return ec.scenario

    def reset(self, seed: int | None = None, options: dict | None = None):
        self.close()
        ec = self.env_config
        self.episode_seed = int(seed) if seed is not None else 0
        self.episode_scenario = self.scenario_of(self.episode_seed)
        # options={"volume_range": (lo, hi)}: this episode draws its volume from that range
        self.episode_volume_scale = self.volume_scale(self.episode_seed, (options or {}).get("volume_range"))
        demand = scenario_demand(self.cfg, self.network, self.episode_scenario, duration_s=ec.duration_s,
                                 volume_scale=self.episode_volume_scale, turning_noise=self.turning_noise(),
                                 seed=self.episode_seed)
        self.sim = Simulation(self.network, demand, SimulationOptions(
            seed=self.episode_seed, start=self.plans[self.episode_scenario].starts, approach_truth=self._truth,
            actuation=frozenset(ec.actuation)))
        self.agents = list(self.possible_agents)
        self.base = self.bases[self.episode_scenario]
        self.frames, self._features = self.sim.observe(), {}
        self._last_decision_s = {a: 0.0 for a in self.agents}
        rewards = self._run_until_decision()
        self._pending_rewards = rewards     # rewards before the first decision count for no one
        return self._observations(), self._infos()

    def step(self, actions: dict):
        if self.sim is None or not self.agents:
            raise RuntimeError("step() called before reset() or after the episode ended")
        for agent in self.agents:
            if self.frames.decision_due(agent):      # (the frame is built only when it is due)
                frame = self.frames[agent]
                if agent not in actions:
                    raise KeyError(f"agent {agent} has a decision due and no action")
                delta = self.deltas_s[int(actions[agent])]
                self.sim.submit(plan_from_action(frame, delta, "rl", self.base[agent]))
                self._last_decision_s[agent] = frame.stamp_s
        rewards = self._run_until_decision(advance_first=True)
        done = self.sim.done
        observations, infos = self._observations(), self._infos()
        terminations = {a: False for a in self.agents}
        truncations = {a: done for a in self.agents}
        if done:
            self.agents = []
        return observations, rewards, terminations, truncations, infos

    def _run_until_decision(self, advance_first: bool = False) -> dict[str, float]:
        ec = self.env_config
        rewards = {a: 0.0 for a in self.possible_agents}
        first = True
        sim, weights, limit, last = self.sim, self.cfg.reward, self.speed_limit_mps, self._last_decision_s
        gamma, scale, approach = ec.gamma, ec.reward_scale, ec.reward == "approach"
        while not sim.done and (first and advance_first or not self._any_due()):
            first = False
            self.frames, self._features = sim.advance(), {}
            now = sim.now_s
            truth = sim.approach_truth() if approach else None
            for agent in self.possible_agents:     # the frames themselves are built only at decisions
                r = approach_reward(truth[agent], weights) if truth else reward(sim.readings(agent), weights, limit)
                rewards[agent] += gamma ** (now - 1.0 - last[agent]) * r * scale
        return rewards

    def _any_due(self) -> bool:
        return any(self.frames.decision_due(a) for a in self.possible_agents)

    def _observations(self) -> dict:
        return {a: build_observation(self.spec, a, self.frames, self._features) for a in self.possible_agents}

    def _infos(self) -> dict:
        now = self.sim.now_s
        return {a: {"decision_due": self.frames.decision_due(a), "sim_time_s": now,
                    "tau_s": now - self._last_decision_s[a], "agent_index": k}
                for k, a in enumerate(self.possible_agents)}

    def action_aliases(self, agent: str) -> tuple[int, ...] | None:
        """For `agent`'s due decision, each action's alias (`tsc_ros.actions.action_aliases`: the
        action the executor runs identically), or None when the env config masks nothing."""
        if self.env_config.action_mask == "none":
            return None
        return frame_action_aliases(self.frames[agent], self.layouts[agent].phases, self.deltas_s, self.base[agent])

    def action_mask(self, agent: str) -> np.ndarray | None:
        """The actions `agent` may choose at its due decision (those that are their own alias),
        or None when the env config masks nothing."""
        if self.env_config.action_mask == "none":
            return None
        return np.array(frame_action_mask(self.frames[agent], self.layouts[agent].phases, self.deltas_s,
                                          self.base[agent]))

    @property
    def state_dim(self) -> int:
        extra = sum(3 * len(lay.in_edges) for lay in self.layouts.values())
        return self.spec.state_dim + (extra if self.env_config.critic_state == "approach" else 0)

    def state(self) -> np.ndarray:
        frames = global_state(self.spec, self.frames, self._features)
        if self.env_config.critic_state == "frames":
            return frames
        truth = self.sim.approach_truth()
        parts = [frames]
        for ident, capacity in self._capacity.items():
            parts.append((np.asarray(truth[ident], dtype=np.float64) / capacity).ravel().astype(np.float32))
        return np.concatenate(parts)

    def metrics(self) -> dict:
        """Close the episode's simulation and return its tripinfo metrics."""
        if self.sim is None:
            raise RuntimeError("no episode to report")
        m = self.sim.close().as_dict()
        m["decisions"] = sum(e.decisions for e in self.sim.executors.values())
        m["missed_decisions"] = sum(e.misses for e in self.sim.executors.values())
        m["volume_scale"] = self.episode_volume_scale
        m["scenario"] = self.episode_scenario
        return m

    def close(self):
        if self.sim is not None:
            self.sim.close()
            self.sim = None


def approach_reward(truth: tuple[tuple[int, ...], tuple[int, ...], tuple[int, ...]], weights) -> float:
    """One second's privileged reward of an intersection from `Simulation.approach_truth()`:
    minus travel time and waiting accrued on its whole approaches, entry backlog included."""
    vehicles, halting, pending = truth
    backlog = sum(pending)
    return -(weights.travel_time * (sum(vehicles) + backlog) + weights.waiting_time * (sum(halting) + backlog))
