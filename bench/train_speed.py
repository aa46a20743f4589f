"""Training rollout speed beside the bare simulation core, measured in the same run.

    python bench/train_speed.py [--duration S] [--repeats N] [--scope neighbor] [--algo mappo]
        [--reward detector|approach] [--critic-state frames|approach] [--action-mask none|aliases]
        [--critic-time]

A training rollout is `trainer.train.run_rollout`: the PettingZoo env over the core, every
agent's observation and the critic state built at each decision, torch sampling and values,
transitions recorded. The bare core is `trainer.evaluate.run_episode` with the fixed-time
controller on the same scenario. Runs alternate (rollout, core, rollout, core, ...) in this one
process, so machine load hits both alike. Printed: agent decisions per wall second and
simulated seconds per wall second (median over repeats), and the rollout / core ratio.
"""
from __future__ import annotations

import argparse
import statistics
import time

import torch

from trainer.env import ACTION_MASKS, CRITIC_STATES, REWARDS, CorridorEnv, EnvConfig
from trainer.evaluate import EpisodeSpec, run_episode
from trainer.mappo import PPOConfig, build_models
from sim_node.config import load_config
from trainer.train import episode_seed, run_rollout


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("config", nargs="?", default="corridor.yaml")
    ap.add_argument("--duration", type=int, default=3600, metavar="S")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--scope", default="neighbor")
    ap.add_argument("--algo", default="mappo")
    ap.add_argument("--reward", choices=REWARDS, default="detector")
    ap.add_argument("--critic-state", choices=CRITIC_STATES, default="frames")
    ap.add_argument("--action-mask", choices=ACTION_MASKS, default="none")
    ap.add_argument("--critic-time", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(1)
    scenario = load_config(args.config).default_scenario      # what trainer.train trains on
    env = CorridorEnv(EnvConfig(config=args.config, scenario=scenario, scope=args.scope,
                                turning="randomized", duration_s=args.duration, reward=args.reward,
                                critic_state=args.critic_state, action_mask=args.action_mask))
    ppo = PPOConfig(algo=args.algo)
    actor, critic, _ = build_models(ppo, env.spec.obs_dim, env.state_dim + int(args.critic_time),
                                    len(env.possible_agents), len(env.deltas_s))
    rollout_speed, rollout_decisions, core_speed = [], [], []
    for k in range(args.repeats):
        seed = episode_seed(0, k)
        generator = torch.Generator().manual_seed(k)
        result = run_rollout(env, actor, critic, ppo.algo, k, seed, generator, critic_time=args.critic_time)
        rollout_speed.append(result.sim_s / result.wall_s)
        rollout_decisions.append(result.decisions / result.wall_s)
        started = time.perf_counter()
        run_episode(EpisodeSpec(str(env.cfg.path), "fixed", scenario, seed, args.duration))
        core_speed.append(args.duration / (time.perf_counter() - started))
        print(f"repeat {k}: rollout {rollout_speed[-1]:.0f} sim-s/s, {rollout_decisions[-1]:.1f} "
              f"decisions/s ({result.decisions} decisions); core (fixed) {core_speed[-1]:.0f} sim-s/s")
    r, d, c = (statistics.median(v) for v in (rollout_speed, rollout_decisions, core_speed))
    print(f"\n{args.duration} s {scenario} episodes, {args.repeats} repeats, {args.algo}/{args.scope}, reward {args.reward}, "
          f"critic state {args.critic_state}{' + time' if args.critic_time else ''}, mask {args.action_mask}, one process")
    print(f"training rollout : {r:8.0f} simulated s per wall s   {d:7.1f} agent decisions per wall s")
    print(f"bare core (fixed): {c:8.0f} simulated s per wall s")
    print(f"rollout / core   : {r / c:8.2f}")


if __name__ == "__main__":
    main()
