"""Offline evaluation of a controller on a scenario over several seeds.

    python -m trainer.evaluate corridor.yaml --controller fixed|maxpressure|actuated|rl \
        --scenario peak|offpeak|day [--begin HH:MM] [--seeds N] [--turning-noise DELTA] \
        [--volume-scale X] [--duration S] [--policy DIR] [--json PATH|-] \
        [--record RUN.mcap [--metrics-period S]] [--fcd FCD.xml]

`--scenario day` runs the 24-hour profile (`--begin HH:MM --duration S`: any window of it); the
metrics table is followed by the same figures per simulated hour (`per_hour` in the JSON).

Seed k (k = 0..N-1, offset by --seed-base) seeds SUMO and the turning-ratio draw. Seeds run in
parallel worker processes (libsumo allows one simulation per process).

`--record RUN.mcap` (one seed only) writes the run as a ROS 2 bag with the topics, message types,
QoS metadata and bytes of a lockstep ROS run of the same spec, logged at simulated time
(docs/recording.md); `--fcd FCD.xml` (one seed only) keeps SUMO's floating car data for the
time-space diagram of `python -m sim_node.plot`.
"""
from __future__ import annotations

import argparse
import multiprocessing
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from sim_node.config import ConfigError, load_config, resolve_policy_dir, uncontrolled_note
import libsumo

from sim_node.demand import scenario_demand
from sim_node.episode import EpisodeSpec, episode_metrics, prepare_episode, run_info, running_metrics
from sim_node.metrics import format_hours, format_table, summarize, write_json
from sim_node.network import load_network
from sim_node.parameters import SIM_PARAMETERS
from tsc_ros.parameters import param
from sim_node.simulation import Simulation
from tsc_ros.plans import CONTROLLERS, run_actuation
from sim_node.episode import episode_controllers
from sim_node.closed_loop import run_closed_loop
from tsc_ros.decision import answer_due

METRICS_PERIOD_S = param(SIM_PARAMETERS, "metrics_period_s").default   # of a recorded run: the sim node's


def run_episode(spec: EpisodeSpec, record: str | None = None, metrics_period_s: int = METRICS_PERIOD_S) -> dict:
    """One simulated episode; returns the metrics and control counters as a dict.

    `record`: write the run as an MCAP bag (msgs_py.bag.RunWriter): /clock, every frame and
    plan, and /network/metrics every `metrics_period_s` simulated seconds (0: none), the topics
    and bytes a lockstep ROS run of the same spec publishes."""
    episode = prepare_episode(spec)
    network, controllers = episode.network, episode_controllers(episode)
    bag = None
    if record:
        from msgs_py.bag import RunWriter
        bag = RunWriter(record, tuple(network.layouts), metrics=metrics_period_s > 0, run_info=run_info(spec, "offline"))
    try:
        with Simulation(network, episode.demand, episode.options) as sim:
            if bag is None:
                run_closed_loop(sim, controllers, network.layouts)
                return episode_metrics(sim, episode)
            start_s, arrived = sim.now_s, 0

            def record(frames) -> None:
                nonlocal arrived
                if sim.now_s > start_s:
                    arrived += libsumo.simulation.getArrivedNumber()
                bag.clock(sim.now_s)
                bag.frames(frames)
                if metrics_period_s and sim.now_s > start_s and int(sim.now_s) % metrics_period_s == 0:
                    bag.metrics(running_metrics(sim, arrived))

            last = run_closed_loop(sim, controllers, network.layouts, observe=record,
                                   on_plan=lambda plan, _: bag.plan(plan))
            for plan in answer_due(controllers, network.layouts, last):   # the ROS controllers answer these too
                bag.plan(plan)
            return episode_metrics(sim, episode)
    finally:
        if bag:
            bag.close()


def evaluate(specs: list[EpisodeSpec], workers: int = 2) -> list[dict]:
    if len(specs) == 1 or workers <= 1:
        return [run_episode(s) for s in specs]
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=min(workers, len(specs)), mp_context=ctx) as pool:
        return list(pool.map(run_episode, specs))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m trainer.evaluate", description=__doc__.split("\n\n")[0])
    ap.add_argument("config", help="corridor YAML (a bare name resolves to the shipped params/)")
    ap.add_argument("--controller", choices=CONTROLLERS, default="fixed")
    ap.add_argument("--scenario", default=None,
                    help="a scenario of the config (default: its first, peak for the corridor; 'routes' for a route-file net)")
    ap.add_argument("--begin", default=None, metavar="HH:MM",
                    help="a scenario that follows the profile (day): the window's begin (default: the scenario's)")
    ap.add_argument("--seeds", type=int, default=5, help="number of seeds (default 5)")
    ap.add_argument("--seed-base", type=int, default=0, help="first seed (default 0)")
    ap.add_argument("--turning-noise", type=float, default=0.0, metavar="DELTA",
                    help="turning-ratio randomization delta in [0, 1] (default 0: the configured ratios)")
    ap.add_argument("--volume-scale", type=float, default=1.0, metavar="X")
    ap.add_argument("--duration", type=int, default=None, metavar="S",
                    help="simulated seconds (default: the config's window, simulation.end_s - begin_s, else 3600)")
    ap.add_argument("--policy", default=None, metavar="DIR", help="policy artifact for --controller rl")
    ap.add_argument("--actuation", default=None, metavar="gap_out,skip",
                    help="local actuation of the cyclic signals (fixed, rl): gap_out, skip, presence (with gap_out), "
                         "comma-separated, or none (default: none; for rl, what the policy was trained with)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", default=None, metavar="PATH|-")
    ap.add_argument("--record", default=None, metavar="RUN.mcap", help="write the run as a ROS 2 bag (one seed)")
    ap.add_argument("--metrics-period", type=int, default=METRICS_PERIOD_S, metavar="S",
                    help=f"with --record: simulated s between /network/metrics messages (default {METRICS_PERIOD_S}; 0: none)")
    ap.add_argument("--fcd", default=None, metavar="FCD.xml", help="SUMO floating car data of the run (one seed)")
    args = ap.parse_args(argv)
    try:
        cfg = load_config(args.config)
        if note := uncontrolled_note(cfg):
            print(f"note: {note}", file=sys.stderr)
        args.scenario = cfg.scenario(args.scenario)
        if args.seeds < 1:
            raise ConfigError(f"--seeds = {args.seeds}: out of range")
        for option, name in (("--turning-noise", "turning_noise"), ("--volume-scale", "volume_scale"),
                             ("--duration", "duration"), ("--metrics-period", "metrics_period_s")):
            value = getattr(args, option[2:].replace("-", "_"))
            if value is not None:     # the range of the sim node's parameter for the same thing
                param(SIM_PARAMETERS, name).check(value, option)
        _, args.duration = cfg.window(args.scenario, args.begin, args.duration or None)   # None or 0: the window's
        for option, value in (("--record", args.record), ("--fcd", args.fcd)):
            if value is not None and args.seeds != 1:
                raise ConfigError(f"{option} {value}: records one episode; give --seeds 1 (not {args.seeds})")
            if value is not None and not Path(value).resolve().parent.is_dir():
                raise ConfigError(f"{option} {value}: directory {Path(value).resolve().parent} does not exist")
        if args.record is not None and args.controller == "actuated":
            raise ConfigError("--record: the actuated reference runs inside SUMO and publishes no plans; "
                              "record fixed, maxpressure or rl")
        network = load_network(cfg)   # build once here, so workers find it cached and errors surface now
        scenario_demand(cfg, network, args.scenario, duration_s=args.duration, volume_scale=args.volume_scale,
                        turning_noise=args.turning_noise, begin=args.begin)    # refuses what the demand cannot honour
        trained = ()
        if args.controller == "rl":
            # refuse a policy of another corridor (or a broken artifact) before any worker starts
            from tsc_ros.rl_decision import load_policy_for
            trained = load_policy_for(network, resolve_policy_dir(args.policy, network.config)).actuation
        actuation = run_actuation(args.controller, args.actuation, trained)
    except (ConfigError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    specs = [EpisodeSpec(str(cfg.path), args.controller, args.scenario, args.seed_base + k, args.duration,
                         args.volume_scale, args.turning_noise, args.policy, fcd_output=args.fcd,
                         actuation=actuation, begin=args.begin)
             for k in range(args.seeds)]
    try:
        if args.record:
            per_seed = [run_episode(specs[0], record=args.record, metrics_period_s=args.metrics_period)]
        else:
            per_seed = evaluate(specs, args.workers)
        result = summarize(args.controller, args.scenario, per_seed)
        if actuation:
            result["actuation"] = list(actuation)
    except (ConfigError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(format_table([result]))
    if len(result.get("per_hour", ())) > 1:
        print()
        print(format_hours(result))
    if args.record:
        print(f"recorded: {args.record}")
    if args.json:
        write_json(args.json, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
