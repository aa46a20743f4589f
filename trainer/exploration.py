"""What exploring costs before anything is learnt: a policy that keeps (Delta-t = 0) with
probability K and otherwise picks one of the other Delta-t uniformly, with each action base
(`--action-base`), against always keeping, on the same seeds and the same local actuation.

    python -m trainer.exploration CONFIG [--keep-prob 0.5] [--seed-base 100 --seeds 5] [--json PATH]

The untrained policy of `trainer.train` starts so (`--init-keep-prob`), so this is the price its
first episodes pay: with the `previous` base each adjustment carries over to every later green of
the phase, and the greens drift as a random walk away from the plan; with `program` each holds for
one green. Prints AD, ATT and throughput per base, paired differences against keeping.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from sim_node.config import load_config
from tsc_ros.actions import ACTION_BASES
from tsc_ros.plans import parse_actuation
from trainer.env import EnvConfig, NetworkEnv
from trainer.stats import paired_difference
from trainer.train_config import SELECT_SEED_BASE

KEEP = "keep"
"""The reference: Delta-t = 0 at every decision (the plan, under the local actuation)."""


def explore(config: str, scenario: str, base: str, keep_prob: float, seed: int,
            actuation: tuple[str, ...], duration_s: int) -> dict:
    """One episode of the random policy on action base `base` (KEEP: always keep): its metrics.
    The actions are drawn with the episode's seed, the same for every base."""
    env = NetworkEnv(EnvConfig(config=config, scenario=scenario, duration_s=duration_s, actuation=actuation,
                               action_base="previous" if base == KEEP else base))
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0xE8]))
    n = len(env.deltas_s)
    obs, infos = env.reset(seed=seed)
    while env.agents:
        actions = {}
        for agent in env.agents:
            if infos[agent]["decision_due"]:
                explore_here = base != KEEP and rng.uniform() >= keep_prob
                actions[agent] = int(rng.integers(1, n)) if explore_here else 0
        obs, _, _, _, infos = env.step(actions)
    return env.metrics()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m trainer.exploration", description=__doc__.split("\n\n")[0])
    ap.add_argument("config")
    ap.add_argument("--scenario", default=None, help="default: the config's first")
    ap.add_argument("--keep-prob", type=float, default=0.5, help="probability of Delta-t = 0 (default 0.5, "
                                                                   "trainer.train's --init-keep-prob)")
    ap.add_argument("--seed-base", type=int, default=SELECT_SEED_BASE, help="first seed (default: the selection seeds')")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--duration", type=int, default=None, help="simulated s (default: the config's window)")
    ap.add_argument("--actuation", default="gap_out,skip,presence", help="the signals' local actuation "
                                                                          "(default: trainer.train's)")
    ap.add_argument("--json", default=None, metavar="PATH", help="write the per-seed metrics there")
    args = ap.parse_args(argv)
    if not 0.0 <= args.keep_prob <= 1.0:
        ap.error(f"--keep-prob = {args.keep_prob}: out of range (0..1)")
    if args.seeds < 1:
        ap.error(f"--seeds = {args.seeds}: out of range")
    cfg = load_config(args.config)
    config, scenario = str(cfg.path), args.scenario or cfg.default_scenario
    if scenario not in cfg.demand.scenarios:
        ap.error(f"--scenario {scenario}: not a scenario of {cfg.path} ({', '.join(cfg.demand.scenarios)})")
    duration_s = args.duration or cfg.simulation.window_s
    actuation = parse_actuation(args.actuation, "--actuation")
    seeds = list(range(args.seed_base, args.seed_base + args.seeds))
    runs = {b: [explore(config, scenario, b, args.keep_prob, s, actuation, duration_s) for s in seeds]
            for b in (KEEP, *ACTION_BASES)}
    print(f"{args.config} ({scenario}, {duration_s} s): keep with p {args.keep_prob}, seeds {seeds[0]}..{seeds[-1]}, "
          f"actuation {args.actuation}")
    print(f"{'policy':<18}{'AD s':>9}{'ATT s':>9}{'veh/h':>8}   AD against keeping")
    for base, metrics in runs.items():
        ad = [m["ad_s"] for m in metrics]
        line = f"{base if base == KEEP else 'random, ' + base:<18}{np.mean(ad):9.2f}" \
               f"{np.mean([m['att_s'] for m in metrics]):9.2f}{np.mean([m['throughput_vph'] for m in metrics]):8.0f}"
        if base != KEEP:
            mean, se = paired_difference(ad, [m["ad_s"] for m in runs[KEEP]])
            line += f"   {mean:+.2f} ± {se:.2f} s" if se is not None else f"   {mean:+.2f} s (one seed)"
        print(line)
    if args.json:
        Path(args.json).write_text(json.dumps({"config": config, "keep_prob": args.keep_prob, "seeds": seeds,
                                               "actuation": args.actuation, "runs": runs}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
