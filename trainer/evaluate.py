"""Offline evaluation of a controller on a scenario over several seeds.

    python -m trainer.evaluate corridor.yaml --controller fixed|maxpressure|actuated|rl \
        --scenario peak|offpeak [--seeds N] [--turning-noise DELTA] [--volume-scale X] \
        [--duration S] [--policy DIR] [--json PATH|-]

Seed k (k = 0..N-1, offset by --seed-base) seeds SUMO and the turning-ratio draw. Seeds run in
parallel worker processes (libsumo allows one simulation per process).
"""
from __future__ import annotations

import argparse
import json
import multiprocessing
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from sim_node.config import ConfigError, load_config
from sim_node.demand import scenario_demand
from sim_node.episode import EpisodeSpec, episode_metrics, prepare_episode
from sim_node.metrics import format_table, summarize
from sim_node.network import load_network
from sim_node.simulation import Simulation
from sim_node.timing import CONTROLLERS
from tsc_ros.control import answer_due, episode_controllers


def run_episode(spec: EpisodeSpec) -> dict:
    """One simulated episode; returns the metrics and control counters as a dict."""
    episode = prepare_episode(spec)
    network, controllers = episode.network, episode_controllers(episode)
    with Simulation(network, episode.demand, episode.options) as sim:
        frames = sim.observe()
        while not sim.done:
            for p in answer_due(controllers, network.layouts, frames):
                sim.submit(p)
            frames = sim.advance()
        return episode_metrics(sim, episode)


def evaluate(specs: list[EpisodeSpec], workers: int = 2) -> list[dict]:
    if len(specs) == 1 or workers <= 1:
        return [run_episode(s) for s in specs]
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=min(workers, len(specs)), mp_context=ctx) as pool:
        return list(pool.map(run_episode, specs))


def write_json(target: str, data) -> None:
    """`--json PATH|-` of the evaluation CLIs: the data, indented, to a file or to stdout."""
    text = json.dumps(data, indent=2)
    if target == "-":
        print(text)
    else:
        Path(target).write_text(text + "\n")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m trainer.evaluate", description=__doc__.split("\n\n")[0])
    ap.add_argument("config", help="corridor YAML (a bare name resolves to the shipped params/)")
    ap.add_argument("--controller", choices=CONTROLLERS, default="fixed")
    ap.add_argument("--scenario", default=None,
                    help="a scenario of the config (default: its first, peak for the corridor; 'routes' for a route-file net)")
    ap.add_argument("--seeds", type=int, default=5, help="number of seeds (default 5)")
    ap.add_argument("--seed-base", type=int, default=0, help="first seed (default 0)")
    ap.add_argument("--turning-noise", type=float, default=0.0, metavar="DELTA",
                    help="turning-ratio randomization delta in [0, 1] (default 0: the configured ratios)")
    ap.add_argument("--volume-scale", type=float, default=1.0, metavar="X")
    ap.add_argument("--duration", type=int, default=None, metavar="S",
                    help="simulated seconds (default: the config's window, simulation.end_s - begin_s, else 3600)")
    ap.add_argument("--policy", default=None, metavar="DIR", help="policy artifact for --controller rl")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", default=None, metavar="PATH|-")
    args = ap.parse_args(argv)
    try:
        cfg = load_config(args.config)
        args.scenario = cfg.scenario(args.scenario)
        args.duration = cfg.simulation.window_s if args.duration is None else args.duration
        for name, value, ok in (("--seeds", args.seeds, args.seeds >= 1),
                                ("--turning-noise", args.turning_noise, 0.0 <= args.turning_noise <= 1.0),
                                ("--volume-scale", args.volume_scale, args.volume_scale > 0),
                                ("--duration", args.duration, args.duration >= 1)):
            if not ok:
                raise ConfigError(f"{name} = {value}: out of range")
        network = load_network(cfg)   # build once here, so workers find it cached and errors surface now
        scenario_demand(cfg, network, args.scenario, duration_s=args.duration, volume_scale=args.volume_scale,
                        turning_noise=args.turning_noise)    # refuses what the demand cannot honour
        if args.controller == "rl":
            # refuse a policy of another corridor (or a broken artifact) before any worker starts
            from tsc_ros.rl_controller import load_policy_for
            load_policy_for(network, args.policy)
    except (ConfigError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    specs = [EpisodeSpec(str(cfg.path), args.controller, args.scenario, args.seed_base + k, args.duration,
                         args.volume_scale, args.turning_noise, args.policy) for k in range(args.seeds)]
    try:
        result = summarize(args.controller, args.scenario, evaluate(specs, args.workers))
    except (ConfigError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(format_table([result]))
    if args.json:
        write_json(args.json, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
