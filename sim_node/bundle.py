"""Controller bundles of a config: what each intersection's computer gets (tsc_ros.bundle).

    python -m sim_node.bundle corridor.yaml --out DIR [--policy DIR] [--scenario S] [--begin HH:MM]
        [--actuation gap_out,skip,presence]

then, on the intersection's computer, with the base distribution alone (rclpy, numpy):

    python -m tsc_ros.controller --bundle DIR --intersection int3 [--ros-args ...]

The plans are the time-of-day plans of the scenario's window from `--begin` to the day's end (one
plan for a scenario that fixes its hour, the net's own programs for a route-file net). With a
policy the signals' local actuation is the one it was trained with.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from tsc_ros.bundle import Bundle, write_bundle
from tsc_ros.plans import PlanPeriod, run_actuation
from tsc_ros.rl_decision import load_policy_for

from .config import load_config
from .fixed_time import time_of_day_plans
from .road_network import Network


def network_bundle(network: Network, scenario: str, begin: str | None = None, duration_s: int | None = None,
                   actuation: tuple[str, ...] = (), policy_dir: str | Path | None = None,
                   periods: tuple[PlanPeriod, ...] | None = None) -> Bundle:
    """The bundle of `network` for a run of `scenario` (from `begin`, for `duration_s`; None:
    to the day's end) whose signals run `actuation`, with the policy in `policy_dir` if any;
    `periods`: the run's time-of-day plans when already computed (an episode's)."""
    cfg = network.config
    if periods is None:
        periods = time_of_day_plans(network, scenario, begin, duration_s)
    return Bundle(cfg.config_hash, dict(network.layouts), cfg.detectors.range_m, cfg.detectors.presence_m,
                  periods, cfg.maxpressure, tuple(actuation),
                  Path(policy_dir) if policy_dir else None,
                  {"config": str(cfg.path), "scenario": scenario, "begin": begin or ""})


def export_bundle(config: str | Path, out: str | Path, scenario: str | None = None, begin: str | None = None,
                  policy: str | Path | None = None, actuation: str | None = None) -> tuple[Path, Network]:
    """Write the bundle of `config` into `out` (the options as the command's); returns the folder
    and the network. ConfigError (or a policy's ValueError) naming what is wrong, nothing written."""
    from .network import load_network       # SUMO: network_bundle alone needs none
    cfg = load_config(config)
    scenario = cfg.scenario(scenario, "--scenario")
    cfg.window(scenario, begin, None, ("--begin", "--duration"))
    network = load_network(cfg)
    trained = load_policy_for(network, policy).actuation if policy else ()
    signals = run_actuation("rl" if policy else "fixed", actuation, trained)
    return write_bundle(network_bundle(network, scenario, begin, None, signals, policy), out), network


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sim_node.bundle", description=__doc__.split("\n\n")[0])
    ap.add_argument("config", help="the config YAML (a bare name resolves to the shipped params/)")
    ap.add_argument("--out", required=True, help="the bundle's folder (made, or replaced if it is a bundle)")
    ap.add_argument("--policy", help="a policy artifact to bundle (default: none)")
    ap.add_argument("--scenario", help="the scenario whose plans the controllers run (default: the config's first)")
    ap.add_argument("--begin", metavar="HH:MM", help="a window of the profile: its begin (default: the scenario's)")
    ap.add_argument("--actuation", help="the signals' local actuation (default: none; with a policy, its own)")
    args = ap.parse_args(argv)
    try:
        out, network = export_bundle(args.config, args.out, args.scenario, args.begin, args.policy, args.actuation)
    except (ValueError, OSError) as error:       # ConfigError and a policy's errors included
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(f"bundle of {len(network.layouts)} intersections ({', '.join(network.layouts)}) in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
