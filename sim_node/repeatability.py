"""Does SUMO repeat a run of this net? The same episode several times in one process, the
process's memory laid out differently before each, compared trip for trip.

    python -m sim_node.repeatability CONFIG [--controller fixed|maxpressure|actuated]
        [--actuation gap_out,skip,presence] [--scenario S] [--seeds N] [--seed-base K]
        [--runs R] [--duration S] [--forced] [--json PATH|-]

SUMO is meant to repeat a run exactly for the same inputs and seed. On some nets it does not:
the same inputs give other trips once the process's memory is laid out otherwise (another run
before it, other allocations). Paired comparisons on such a net (a policy against its start,
one plan against another) then carry SUMO's own variation. Per seed, every run after the
first is preceded by allocations of pseudo-random sizes, kept alive, and the trip metrics and
the signal states of each run are compared with the first run's. With `--forced` the repeats
run no controller: each second they show the signal states the first run showed (its state
log), so a repeat that differs differs inside SUMO, whatever the controllers and detectors do.
Prints per seed the runs' AD and whether they agree, then how many seeds repeated; exits 0
either way (2 on bad input).
"""
from __future__ import annotations

import argparse
import random
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

from sim_node.closed_loop import run_closed_loop
from sim_node.config import ConfigError, load_config
from sim_node.episode import EpisodeSpec, episode_controllers, episode_metrics, prepare_episode
from sim_node.metrics import write_json
from sim_node.simulation import Simulation
from tsc_ros.plans import CONTROLLERS, run_actuation

COMPARED = ("completed", "unfinished", "att_s", "awt_s", "ad_s")


def run_once(spec: EpisodeSpec) -> tuple[dict, str]:
    """One episode of `spec`: its metrics and its state log's text (the signal states as run)."""
    episode = prepare_episode(spec)
    controllers = episode_controllers(episode)
    with Simulation(episode.network, episode.demand, episode.options) as sim:
        run_closed_loop(sim, controllers, episode.network.layouts)
        metrics = episode_metrics(sim, episode)
    return metrics, Path(spec.state_log).read_text()


def state_schedule(state_log: str) -> dict[int, dict[str, str]]:
    """A state log's signal states by the second they were set, by signal."""
    schedule: dict[int, dict[str, str]] = {}
    for line in state_log.splitlines():
        fields = line.split()
        if line.startswith("#") or len(fields) != 6:       # comments, the closing END line
            continue
        schedule.setdefault(int(fields[0]), {})[fields[1]] = fields[5]
    return schedule


def replay_once(spec: EpisodeSpec, state_log: str) -> tuple[dict, str]:
    """`spec` run with no controller, each second the signal states `state_log` shows then."""
    episode = prepare_episode(spec)
    schedule = state_schedule(state_log)
    with Simulation(episode.network, episode.demand, episode.options) as sim:
        while not sim.done:
            sim.advance(states=schedule.get(int(sim.now_s), {}))
        metrics = episode_metrics(sim, episode)
    return metrics, state_log


def check_seed(spec: EpisodeSpec, runs: int, ballast: list, forced: bool = False) -> dict:
    """`runs` runs of `spec`, the heap disturbed before each after the first (`ballast` keeps the
    allocations alive); their figures and whether each equals the first trip for trip. `forced`:
    the repeats replay the first run's signal states instead of running its controllers."""
    rows = []
    first = None
    for k in range(runs):
        if k:
            rng = random.Random(1000 * spec.seed + k)
            ballast.extend(bytearray(rng.randint(16, 256 * 1024)) for _ in range(rng.randint(50, 400)))
        if k and forced:
            metrics, states = replay_once(replace(spec, state_log=None), first[1])
        else:
            metrics, states = run_once(spec)
        figures = {key: metrics[key] for key in COMPARED}
        same = first is None or (figures == first[0] and states == first[1])
        if first is None:
            first = (figures, states)
        rows.append({"run": k, **figures, "same_as_first": same})
    return {"seed": spec.seed, "runs": rows, "repeated": all(r["same_as_first"] for r in rows)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sim_node.repeatability", description=__doc__.split("\n\n")[0])
    ap.add_argument("config")
    ap.add_argument("--controller", choices=[c for c in CONTROLLERS if c != "rl"], default="fixed")
    ap.add_argument("--actuation", default=None, help="local actuation of fixed (default none)")
    ap.add_argument("--scenario", default=None, help="a scenario of the config (default: its first)")
    ap.add_argument("--seeds", type=int, default=3, help="seeds K..K+N-1 (default 3)")
    ap.add_argument("--seed-base", type=int, default=0, metavar="K")
    ap.add_argument("--runs", type=int, default=3, help="runs per seed (default 3, at least 2)")
    ap.add_argument("--duration", type=int, default=0, metavar="S", help="simulated s (default: the config's window)")
    ap.add_argument("--forced", action="store_true",
                    help="the repeats replay the first run's signal states (no controller): SUMO alone")
    ap.add_argument("--json", default=None, metavar="PATH|-")
    args = ap.parse_args(argv)
    try:
        if args.seeds < 1:
            raise ConfigError(f"--seeds = {args.seeds}: out of range (at least 1)")
        if args.runs < 2:
            raise ConfigError(f"--runs = {args.runs}: out of range (at least 2: a run is compared with another)")
        if args.duration < 0:
            raise ConfigError(f"--duration = {args.duration}: out of range")
        cfg = load_config(args.config)
        scenario = cfg.scenario(args.scenario)
        actuation = run_actuation(args.controller, args.actuation)
    except (ConfigError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    ballast: list = []
    seeds = []
    with tempfile.TemporaryDirectory(prefix="tsc-repeat-") as work:
        for seed in range(args.seed_base, args.seed_base + args.seeds):
            spec = EpisodeSpec(str(cfg.path), args.controller, scenario, seed, args.duration, actuation=actuation,
                               state_log=str(Path(work) / f"states_{seed}.log"))
            try:
                result = check_seed(spec, args.runs, ballast, args.forced)
            except (ConfigError, ValueError) as exc:
                print(f"error: {exc}", file=sys.stderr)
                return 2
            seeds.append(result)
            ads = ", ".join(f"{r['ad_s']:.2f}" for r in result["runs"])
            print(f"seed {seed}: AD {ads} s: {'repeated' if result['repeated'] else 'NOT repeated'}", flush=True)
    repeated = sum(r["repeated"] for r in seeds)
    what = f"{args.controller}" + (f" --actuation {','.join(actuation)}" if actuation else "") \
        + (", the repeats replaying its signal states" if args.forced else "")
    print(f"{cfg.path}: {what}: {repeated} of {len(seeds)} seeds repeated over {args.runs} runs each")
    if args.json:
        write_json(args.json, {"config": str(cfg.path), "controller": args.controller, "actuation": list(actuation),
                               "scenario": scenario, "forced": args.forced, "seeds": seeds,
                               "repeated_seeds": repeated})
    return 0


if __name__ == "__main__":
    sys.exit(main())
