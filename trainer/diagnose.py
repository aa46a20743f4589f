"""What a controller does with its greens, and what the training reward says about it.

Details: docs/internals.md, "Module notes", `trainer/diagnose.py`."""
from __future__ import annotations

import argparse
import collections
import sys

import numpy as np

from sim_node.closed_loop import run_closed_loop
from sim_node.episode import EpisodeSpec, prepare_episode
from sim_node.episode import episode_controllers
from sim_node.simulation import Simulation
from tsc_ros.baselines import RULES, DeltaRule
from tsc_ros.observation import reward, reward_terms

WINDOW_S = 600      # reward sums are also printed per window of this many simulated seconds


def diagnose(config: str, controller: str, policy: str | None, scenario: str, seed: int, duration_s: int,
             floors: dict[str, float] | None = None, floor_s: float | None = None) -> dict:
    """One episode's diagnostics. rule:queue-floor only: `floor_s` is every intersection's
    arterial floor (default DeltaRule's), `floors` (intersection id -> s) overrides it per id."""
    rule = controller.split(":", 1)[1] if controller.startswith("rule:") else None
    if rule is not None and rule not in RULES:
        raise ValueError(f"--controller rule:{rule}: expected one of {', '.join('rule:' + r for r in RULES)}")
    floors = floors or {}
    if (floors or floor_s is not None) and rule != "queue-floor":
        raise ValueError(f"--floor / --floor-at: only for rule:queue-floor, not {controller}")
    episode = prepare_episode(EpisodeSpec(config, "fixed" if rule else controller, scenario, seed, duration_s,
                                          policy=policy))
    network = episode.network
    controllers = episode_controllers(episode)
    unknown = sorted(set(floors) - set(network.layouts))
    if unknown:
        raise ValueError(f"--floor-at {unknown[0]}: not an intersection of {network.config.path} "
                         f"(have {', '.join(network.layouts)})")
    if rule:
        default = {} if floor_s is None else {"floor_s": floor_s}
        controllers = {i: DeltaRule(network.layouts[i], rule, **({"floor_s": floors[i]} if i in floors else default))
                       for i in network.layouts}
    cfg = network.config
    speed_limit = network.speed_limit_mps
    greens = collections.defaultdict(list)
    deltas: collections.Counter = collections.Counter()
    terms = np.zeros(4)
    total_reward = 0.0
    per_window = np.zeros(-(-duration_s // WINDOW_S))
    with Simulation(network, episode.demand, episode.options) as sim:
        start_s = sim.now_s

        def observe(frames) -> None:
            nonlocal total_reward, terms
            if sim.now_s == start_s:        # the terms of each second the signals ran
                return
            for ident, frame in frames.items():
                if frame.decision_due:
                    greens[(ident, frame.phase_index)].append(frame.green_s[frame.phase_index])
                vehicles, halting, mean_speed, departures = reward_terms(frame, speed_limit)
                terms += (vehicles, halting, mean_speed / speed_limit, departures)
                r = reward(frame, cfg.reward, speed_limit)
                total_reward += r
                per_window[int(sim.now_s - 1) // WINDOW_S] += r

        run_closed_loop(sim, controllers, network.layouts, observe=observe,
                        on_plan=lambda plan, _: deltas.update((plan.delta_s,)))
        metrics = sim.close().as_dict()
    return {"metrics": metrics, "greens": {i: [float(np.mean(greens[(i, k)])) if greens[(i, k)] else float("nan")
                                               for k in range(len(lay.phases))] for i, lay in network.layouts.items()},
            "deltas": dict(sorted(deltas.items())), "terms": dict(zip(("vehicles", "halting", "speed_ratio", "departures"),
                                                                     terms.tolist())),
            "reward": total_reward, "reward_per_window": per_window.tolist()}


def _floor_at(item: str) -> tuple[str, float]:
    """`--floor-at ID=S` -> (ID, S), S > 0."""
    ident, _, value = item.partition("=")
    try:
        seconds = float(value)
    except ValueError:
        seconds = float("nan")
    if not seconds > 0:
        raise ValueError(f"--floor-at {item!r}: expected ID=S with S > 0 seconds")
    return ident, seconds


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m trainer.diagnose", description=__doc__.split("\n\n")[0])
    ap.add_argument("config")
    ap.add_argument("--controller", default="rl")
    ap.add_argument("--policy", default=None)
    ap.add_argument("--scenario", default="peak")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--duration", type=int, default=3600)
    ap.add_argument("--floor", type=float, default=None, metavar="S",
                    help="rule:queue-floor: the arterial floor of every intersection (default 25 s)")
    ap.add_argument("--floor-at", action="append", default=[], metavar="ID=S",
                    help="rule:queue-floor: the arterial floor of one intersection (repeatable)")
    args = ap.parse_args(argv)
    try:
        floors = dict(_floor_at(item) for item in args.floor_at)
        if args.floor is not None and not args.floor > 0:
            raise ValueError(f"--floor {args.floor}: expected S > 0 seconds")
        out = diagnose(args.config, args.controller, args.policy, args.scenario, args.seed, args.duration,
                       floors, args.floor)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    m = out["metrics"]
    print(f"{args.controller} {args.scenario} seed {args.seed} {args.duration} s: ATT {m['att_s']:.1f} s, "
          f"AWT {m['awt_s']:.1f} s, backlog {m['backlog']}, unfinished {m['unfinished']}")
    print("mean green per phase (s): " + "; ".join(f"{i} " + "/".join(f"{g:.1f}" for g in gs)
                                                     for i, gs in out["greens"].items()))
    print("Delta-t chosen (s: count): " + ", ".join(f"{d:+g}: {n}" for d, n in out["deltas"].items()))
    t = out["terms"]
    print(f"episode sums over intersections: vehicles {t['vehicles']:.0f}, halting {t['halting']:.0f}, "
          f"speed ratio {t['speed_ratio']:.0f}, departures {t['departures']:.0f}; reward {out['reward']:.0f}")
    print(f"reward per {WINDOW_S} s: " + ", ".join(f"{r:.0f}" for r in out["reward_per_window"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
