"""Search a net's fixed greens under local actuation: the best cyclic plan whose greens do not
depend on the traffic, and how far it is from the net's own programs.

    python -m trainer.green_search CONFIG [--actuation gap_out,skip,presence] [--group phase|signal]
        [--factors min,0.5,0.75,1.5,2,max] [--passes N] [--seeds N] [--report-seeds N]
        [--metric ad_s|att_s|awt_s] [--workers W] [--json OUT]

A learned cyclic policy picks each phase's green from the state; the best plan that picks the
same greens every cycle is a floor it must beat, and a ceiling of what re-timing alone gives
against an acyclic controller such as MaxPressure. Coordinate descent over the greens of the
start plan (`fixed`, the net's own programs or its Webster plan), each run with the same local
actuation: per variable (`--group phase`: phase k at every signal that has it; `signal`: each
signal's each phase), every candidate of `--factors` (a factor on the start's green, `min` or
`max` for the phase's gmin or gmax, clipped to [gmin, gmax]) on the selection seeds 100..
(never report seeds), a candidate kept when its mean is lower; up to `--passes` passes, until
one changes nothing. Then the start and the best plan on report seeds 0..N-1, paired.
"""
from __future__ import annotations

import argparse
import math
import shlex
import sys
from dataclasses import dataclass

from sim_node.config import ConfigError, load_config
from sim_node.episode import EpisodeSpec
from sim_node.network import load_network
from sim_node.metrics import write_json
from trainer.evaluate import evaluate
from trainer.stats import paired_difference
from tsc_ros.plans import parse_actuation

SELECT_SEED_BASE = 100        # trainer.train's selection seeds: never a report seed
DEFAULT_FACTORS = "min,0.5,0.75,1.5,2,max"
METRICS = ("ad_s", "att_s", "awt_s")


@dataclass(frozen=True)
class Variable:
    """One green the search sets: phase `phase` at the signals `signals` (None: every phase of
    every signal at once, which moves the cycle as a whole: greens interact, and one phase at a
    time misses a cycle that is better only when every green is longer)."""
    phase: int | None
    signals: tuple[str, ...]

    @property
    def name(self) -> str:
        if self.phase is None:
            return "every green"
        return f"phase {self.phase}" + ("" if len(self.signals) > 1 else f" of {self.signals[0]}")


def parse_factors(text: str) -> tuple[str, ...]:
    """`min,0.5,...,max` as its tokens; ConfigError naming --factors otherwise."""
    tokens = tuple(t.strip() for t in text.split(",") if t.strip())
    for t in tokens:
        if t in ("min", "max"):
            continue
        try:
            ok = math.isfinite(float(t)) and float(t) > 0
        except ValueError:
            ok = False
        if not ok:
            raise ConfigError(f"--factors {text!r}: {t!r} is neither min, max nor a factor > 0")
    if not tokens:
        raise ConfigError(f"--factors {text!r}: no candidate")
    return tokens


def variables(layouts, group: str) -> list[Variable]:
    """Every green at once first, then one variable per phase (`phase`) or per signal's phase."""
    every = Variable(None, tuple(layouts))
    if group == "signal":
        return [every, *(Variable(k, (ident,)) for ident, layout in layouts.items() for k in range(len(layout.phases)))]
    most = max(len(layout.phases) for layout in layouts.values())
    return [every, *(Variable(k, tuple(i for i, layout in layouts.items() if len(layout.phases) > k))
                     for k in range(most))]


def green_of(phase, start_s: int, token: str) -> int:
    """The green a candidate token gives a phase whose start green is `start_s`."""
    if token == "min":
        return phase.min_green_s
    if token == "max":
        return phase.max_green_s
    return min(max(int(round(start_s * float(token))), phase.min_green_s), phase.max_green_s)


def greens_of(layouts, start: dict[str, tuple[int, ...]], chosen: dict[Variable, str]) -> dict[str, tuple[int, ...]]:
    """The greens of `chosen` tokens: every green's first, then each phase's on top of it."""
    out = {i: list(g) for i, g in start.items()}
    for var, token in sorted(chosen.items(), key=lambda vt: vt[0].phase is not None):
        for ident in var.signals:
            phases = range(len(out[ident])) if var.phase is None else (var.phase,)
            for k in phases:
                out[ident][k] = green_of(layouts[ident].phases[k], out[ident][k], token)
    return {i: tuple(g) for i, g in out.items()}


def _values(greens: dict[str, tuple[int, ...]], var: Variable) -> tuple:
    """What `var` sets in `greens`: its phase's green at each of its signals (every green: all)."""
    if var.phase is None:
        return tuple(sorted(greens.items()))
    return tuple(greens[i][var.phase] for i in var.signals)


def _shown(value: tuple) -> str:
    if value and isinstance(value[0], int):
        return ", ".join(f"{v} s" for v in dict.fromkeys(value))
    return "; ".join(f"{i}: {', '.join(map(str, g))}" for i, g in value)


def paired(a: list[float], b: list[float]) -> tuple[float, float | None]:
    """Mean of b - a per seed and its standard error (None on one seed)."""
    return paired_difference(b, a)


class Search:
    def __init__(self, config: str, scenario: str, actuation: tuple[str, ...], metric: str, workers: int):
        self.config, self.scenario, self.actuation = config, scenario, actuation
        self.metric, self.workers = metric, workers
        self.cache: dict[tuple, list[dict]] = {}

    def run(self, greens: dict[str, tuple[int, ...]], seeds: range) -> list[dict]:
        key = (tuple(sorted(greens.items())), tuple(seeds))
        if key not in self.cache:
            specs = [EpisodeSpec(self.config, "fixed", self.scenario, s, 0, actuation=self.actuation,
                                 greens=tuple(sorted(greens.items()))) for s in seeds]
            self.cache[key] = evaluate(specs, self.workers)
        return self.cache[key]

    def score(self, greens, seeds) -> tuple[float, int]:
        rows = self.run(greens, seeds)
        return sum(float(r[self.metric]) for r in rows) / len(rows), sum(bool(r.get("gridlock")) for r in rows)


def parse_args(argv):
    ap = argparse.ArgumentParser(prog="python -m trainer.green_search", description=__doc__.split("\n\n")[0])
    ap.add_argument("config")
    ap.add_argument("--scenario", default=None, help="a scenario of the config (default: its first)")
    ap.add_argument("--actuation", default="gap_out,skip,presence",
                    help="the local actuation every plan runs with (default gap_out,skip,presence: trainer.train's; none)")
    ap.add_argument("--group", choices=("phase", "signal"), default="signal",
                    help="signal: each signal's each phase is a variable (default); phase: phase k at every signal")
    ap.add_argument("--factors", default=DEFAULT_FACTORS,
                    help=f"candidates: factors on the start's green, min, max (default {DEFAULT_FACTORS})")
    ap.add_argument("--passes", type=int, default=2, help="at most this many passes over the variables (default 2)")
    ap.add_argument("--seeds", type=int, default=5, help=f"selection seeds {SELECT_SEED_BASE}.. (default 5)")
    ap.add_argument("--report-seeds", type=int, default=10, help="report seeds 0..N-1 (default 10; 0: none)")
    ap.add_argument("--metric", choices=METRICS, default="ad_s", help="what the search lowers (default ad_s)")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--json", default=None, metavar="PATH|-")
    args = ap.parse_args(argv)
    for name, low in (("passes", 1), ("seeds", 1), ("report_seeds", 0), ("workers", 1)):
        if getattr(args, name) < low:
            raise ConfigError(f"--{name.replace('_', '-')} = {getattr(args, name)}: out of range (at least {low})")
    if args.seeds + SELECT_SEED_BASE > 1000:
        raise ConfigError(f"--seeds = {args.seeds}: the selection seeds would reach the training seeds (1000..)")
    if args.report_seeds > SELECT_SEED_BASE:
        raise ConfigError(f"--report-seeds = {args.report_seeds}: at most {SELECT_SEED_BASE} (then the selection seeds)")
    args.factor_tokens = parse_factors(args.factors)
    args.actuation_set = parse_actuation(args.actuation, "--actuation")
    return args


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        args = parse_args(argv)
        cfg = load_config(args.config)
        scenario = cfg.scenario(args.scenario)
        network = load_network(cfg)
    except (ConfigError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    from sim_node.fixed_time import time_of_day_plans
    plan = time_of_day_plans(network, scenario)[0].plan
    layouts = network.layouts
    start = {i: tuple(plan.starts[i].greens_s) for i in layouts}
    search = Search(str(cfg.path), scenario, args.actuation_set, args.metric, args.workers)
    selection = range(SELECT_SEED_BASE, SELECT_SEED_BASE + args.seeds)
    chosen = {var: "1" for var in variables(layouts, args.group)}
    best, gridlocked = search.score(start, selection)
    print(f"start: {args.metric} {best:.2f} s on selection seeds {selection.start}-{selection.stop - 1}"
          f"{f', {gridlocked} gridlocked' if gridlocked else ''}; greens {start}", flush=True)
    trials = [{"pass": 0, "variable": None, "candidate": None, "score": best, "gridlocked": gridlocked, "kept": True}]
    for n in range(1, args.passes + 1):
        changed = False
        for var in chosen:
            tried = {_values(greens_of(layouts, start, chosen), var)}
            for token in args.factor_tokens:
                candidate = {**chosen, var: token}
                greens = greens_of(layouts, start, candidate)
                value = _values(greens, var)
                if value in tried:
                    continue
                tried.add(value)
                score, locked = search.score(greens, selection)
                kept = score < best and not locked
                trials.append({"pass": n, "variable": var.name, "candidate": token, "greens": greens,
                               "score": score, "gridlocked": locked, "kept": kept})
                print(f"pass {n} {var.name}: {token} ({_shown(value)}) {args.metric} {score:.2f} s"
                      f"{f', {locked} gridlocked' if locked else ''}{'  kept' if kept else ''}", flush=True)
                if kept:
                    best, chosen, changed = score, candidate, True
        if not changed:
            break
    found = greens_of(layouts, start, chosen)
    result = {"command": "python -m trainer.green_search " + shlex.join(argv), "config": str(cfg.path),
              "scenario": scenario, "actuation": list(args.actuation_set), "metric": args.metric,
              "selection_seeds": list(selection), "start_greens": start, "best_greens": found,
              "start_score": trials[0]["score"], "best_score": best, "trials": trials}
    print(f"best: {args.metric} {best:.2f} s on the selection seeds (start {trials[0]['score']:.2f}); greens {found}")
    if args.report_seeds:
        report = range(args.report_seeds)
        a = [float(r[args.metric]) for r in search.run(start, report)]
        b = [float(r[args.metric]) for r in search.run(found, report)]
        mean, se = paired(a, b)
        locked = [sum(bool(r.get("gridlock")) for r in search.run(g, report)) for g in (start, found)]
        result["report"] = {"seeds": list(report), "start": a, "best": b, "best_minus_start": mean, "se": se,
                            "start_mean": sum(a) / len(a), "best_mean": sum(b) / len(b),
                            "gridlocked_seeds": {"start": locked[0], "best": locked[1]}}
        print(f"report seeds 0-{report.stop - 1}: start {sum(a) / len(a):.2f} s, best {sum(b) / len(b):.2f} s, "
              f"best - start {mean:+.2f}" + (f" +- {se:.2f}" if se is not None else "") + f" s {args.metric}; "
              f"gridlocked {locked[0]} / {locked[1]}")
    if args.json:
        write_json(args.json, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
