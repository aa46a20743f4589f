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
import math
import multiprocessing
import sys
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from sim_node.config import ConfigError, load_config
from sim_node.demand import Demand, scenario_demand
from sim_node.metrics import METRIC_KEYS
from sim_node.network import Network, load_network
from sim_node.simulation import Simulation, SimulationOptions
from tsc_ros.baselines import FixedTimePlan
from tsc_ros.control import CONTROLLERS, Controller, answer_due, make_controller, start_plan


@dataclass(frozen=True)
class EpisodeSpec:
    config: str
    controller: str
    scenario: str
    seed: int
    duration_s: int = 3600
    volume_scale: float = 1.0
    turning_noise: float = 0.0
    policy: str | None = None
    state_log: str | None = None


@dataclass
class Episode:
    """Everything an episode needs before SUMO starts; the offline loop and the ROS sim node
    (sim_node.node) both build their run from this, so the two paths cannot drift apart."""

    spec: EpisodeSpec
    network: Network
    demand: Demand
    plan: FixedTimePlan
    controllers: dict[str, Controller]     # empty for SUMO's actuated reference
    options: SimulationOptions

    @property
    def actuated(self) -> bool:
        return self.spec.controller == "actuated"


def prepare_episode(spec: EpisodeSpec) -> Episode:
    """Config, network, demand, the start plan, one controller per intersection and the
    simulation options (acyclic where the controller says so) of `spec`."""
    cfg = load_config(spec.config)
    network = load_network(cfg)
    demand = scenario_demand(cfg, network, spec.scenario, duration_s=spec.duration_s,
                             volume_scale=spec.volume_scale, turning_noise=spec.turning_noise, seed=spec.seed)
    plan = start_plan(network, spec.scenario)
    actuated = spec.controller == "actuated"
    policy = None
    if spec.controller == "rl":
        from tsc_ros.rl_controller import load_policy_for
        policy = load_policy_for(network, spec.policy)
    controllers = {} if actuated else {
        i: make_controller(spec.controller, network.layouts[i], plan, policy) for i in network.layouts}
    acyclic = frozenset(i for i, c in controllers.items() if getattr(c, "acyclic", False))
    options = SimulationOptions(seed=spec.seed, start=plan.starts, acyclic=acyclic, actuated=actuated,
                                state_log=Path(spec.state_log) if spec.state_log else None)
    return Episode(spec, network, demand, plan, controllers, options)


def episode_metrics(sim: Simulation, episode: Episode) -> dict:
    """Close `sim` and return its trip metrics, control counters and seed as one dict (the
    per-seed record of the JSON output)."""
    metrics = sim.close().as_dict()
    executors = sim.executors.values()
    metrics["decisions"] = sum(e.decisions for e in executors)
    metrics["missed_decisions"] = 0 if episode.actuated else sum(e.misses for e in executors)
    metrics["clipped_plans"] = sum(e.clipped for e in executors)
    metrics["seed"] = episode.spec.seed
    return metrics


def run_episode(spec: EpisodeSpec) -> dict:
    """One simulated episode; returns the metrics and control counters as a dict."""
    episode = prepare_episode(spec)
    network, controllers = episode.network, episode.controllers
    with Simulation(network, episode.demand, episode.options) as sim:
        frames = sim.observe()
        while not sim.done:
            for p in answer_due(controllers, network.layouts, frames):
                sim.submit(p)
            frames = sim.advance()
        return episode_metrics(sim, episode)


def summarize(controller: str, scenario: str, per_seed: list[dict]) -> dict:
    out = {"scenario": scenario, "controller": controller, "seeds": [r["seed"] for r in per_seed]}
    for key in METRIC_KEYS:
        values = [float(r[key]) for r in per_seed]
        mean = sum(values) / len(values)
        out[key] = mean
        out[f"{key}_std"] = math.sqrt(sum((v - mean) ** 2 for v in values) / len(values))
    out["per_seed"] = per_seed
    return out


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


def format_table(rows: list[dict]) -> str:
    head = f"{'controller':<12} {'scenario':<9} {'ATT s':>14} {'AWT s':>14} {'AD s':>14} {'VC veh/h':>15} {'unfinished':>10} {'backlog':>8}"
    lines = [head, "-" * len(head)]
    for r in rows:
        cell = lambda k, w, f=".1f": f"{r[k]:{f}} ± {r[k + '_std']:{f}}".rjust(w)
        lines.append(f"{r['controller']:<12} {r['scenario']:<9} {cell('att_s', 14)} {cell('awt_s', 14)} "
                     f"{cell('ad_s', 14)} {cell('throughput_vph', 15, '.0f')} {r['unfinished']:>10.1f} {r['backlog']:>8.1f}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m trainer.evaluate", description=__doc__.split("\n\n")[0])
    ap.add_argument("config", help="corridor YAML (a bare name resolves to the shipped params/)")
    ap.add_argument("--controller", choices=CONTROLLERS, default="fixed")
    ap.add_argument("--scenario", default="peak")
    ap.add_argument("--seeds", type=int, default=5, help="number of seeds (default 5)")
    ap.add_argument("--seed-base", type=int, default=0, help="first seed (default 0)")
    ap.add_argument("--turning-noise", type=float, default=0.0, metavar="DELTA",
                    help="turning-ratio randomization delta in [0, 1] (default 0: the configured ratios)")
    ap.add_argument("--volume-scale", type=float, default=1.0, metavar="X")
    ap.add_argument("--duration", type=int, default=3600, metavar="S", help="simulated seconds (default 3600)")
    ap.add_argument("--policy", default=None, metavar="DIR", help="policy artifact for --controller rl")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", default=None, metavar="PATH|-")
    args = ap.parse_args(argv)
    try:
        cfg = load_config(args.config)
        if args.scenario not in cfg.demand.scenarios:
            raise ConfigError(f"{cfg.path}: --scenario {args.scenario!r}: not under demand.scenarios "
                              f"(have {', '.join(cfg.demand.scenarios)})")
        for name, value, ok in (("--seeds", args.seeds, args.seeds >= 1),
                                ("--turning-noise", args.turning_noise, 0.0 <= args.turning_noise <= 1.0),
                                ("--volume-scale", args.volume_scale, args.volume_scale > 0),
                                ("--duration", args.duration, args.duration >= 1)):
            if not ok:
                raise ConfigError(f"{name} = {value}: out of range")
        network = load_network(cfg)   # build once here, so workers find it cached and errors surface now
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
