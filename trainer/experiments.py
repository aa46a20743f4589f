"""The paper's experiments on the corridor, with one command: tables, figures, seeds.

Details: docs/internals.md, "Module notes", `trainer/experiments.py`."""
from __future__ import annotations

import argparse
import csv
from dataclasses import replace
import json
import shlex
import sys
from pathlib import Path

import numpy as np

from sim_node.closed_loop import run_closed_loop
from sim_node.config import ConfigError, load_config, resolve_policy_dir
from sim_node.episode import EpisodeSpec, prepare_episode
from sim_node.episode import episode_controllers
from sim_node.fixed_time import expected_link_flows
from sim_node.metrics import summarize
from sim_node.network import load_network
from sim_node.simulation import Simulation
from trainer.cluster import (ClusterError, add_backend_options, backend_options_error, check_address, ray_session,
                             require_path, run_tasks)
from trainer.evaluate import evaluate
from trainer.stats import paired_by_seed
from tsc_ros.plans import CONTROLLERS

PARTS = ("baselines", "table2", "table3", "table4", "generalisation", "figures")
BASELINES = tuple(c for c in CONTROLLERS if c != "rl")     # fixed, maxpressure, actuated
SCENARIOS = ("peak", "offpeak")
VOLUME_SCALES = (0.5, 0.7, 0.9, 1.0, 1.1)
TURNING_NOISES = (0.1, 0.3, 0.5)
# trainer.train's defaults before they became the scratch recipe (docs/training.md, "Defaults")
OLD_DEFAULTS = ("--gamma", "0.99", "--lr", "5e-4", "--critic-lr", "5e-4", "--update-epochs", "5",
                "--action-mask", "none", "--actuation", "none")
SCRATCH = ("--gamma", "0.995", "--lr", "3e-4", "--critic-lr", "1e-3", "--update-epochs", "15",
           "--init-keep-prob", "0.5", "--action-mask", "aliases")
RECIPES = {
    # the paper's setting: its plain cyclic signal, greens as decided (no local actuation), with
    # the shipped recipe's learning settings
    "paper": (*SCRATCH, "--actuation", "none"),
    # the shipped policy's recipe (run ZP): the same with local actuation (gap-out, skip, presence)
    "scratch": (*SCRATCH, "--actuation", "gap_out,skip,presence"),
    "bc": ("--gamma", "0.995", "--gae-lambda", "0.95", "--ent-coef", "0.001", "--lr", "2e-4",
           "--episodes-per-update", "2", "--obs-norm", "warmup", "--init-keep-prob", "0",
           "--bc-episodes", "8", "--critic-warmup-updates", "5",
           "--critic-lr", "2e-4", "--update-epochs", "5", "--action-mask", "none", "--actuation", "none"),
    "plain": OLD_DEFAULTS,
}
METRICS = (("att_s", "ATT s"), ("awt_s", "AWT s"), ("ad_s", "AD s"), ("throughput_vph", "VC veh/h"))
RECIPE_WORDS = {"paper": "the paper's plain cyclic signal: no local actuation",
                "scratch": "the shipped policy's: with local actuation gap-out, skip, presence",
                "bc": "a behaviour-cloning warm start", "plain": "trainer.train's former defaults"}
TRAINING_SEED_STEP = 1000      # training seed k of a cell: the cell's seed + k * this


def training_cells() -> list[dict]:
    """Every policy the tables need, each with its own training seed."""
    cells = []
    for scope in ("local", "neighbor", "global"):
        for turning in ("static", "randomized"):
            cells.append({"algo": "mappo", "scope": scope, "turning": turning, "action_set": "exp2"})
    cells.append({"algo": "ippo", "scope": "neighbor", "turning": "randomized", "action_set": "exp2"})
    for action_set in ("exp3", "linear-small", "linear-large"):
        cells.append({"algo": "mappo", "scope": "neighbor", "turning": "randomized", "action_set": action_set})
    for k, cell in enumerate(cells):
        cell["seed"] = 100 + k
        cell["name"] = f"{cell['algo']}_{cell['scope']}_{cell['turning']}_{cell['action_set']}"
    return cells


def recipe_args(recipe: str, algo: str) -> list[str]:
    """trainer.train flags of a recipe for one algorithm (see the module docstring)."""
    extra = ["--critic-time"] if recipe == "bc" and algo == "mappo" else []
    return [*RECIPES[recipe], *extra]


def cell(cells: list[dict], **match) -> dict:
    return next(c for c in cells if all(c[k] == v for k, v in match.items()))


def replicas(c: dict, training_seeds: int) -> list[dict]:
    """A training cell trained `training_seeds` times: the first is the cell itself (its name,
    run directory and seed), training seed k > 0 is `<name>__t<k>` with seed + k * 1000."""
    return [c] + [{**c, "name": f"{c['name']}__t{k}", "seed": c["seed"] + k * TRAINING_SEED_STEP, "base": c["name"]}
                  for k in range(1, training_seeds)]


def merged(results: list[dict]) -> dict:
    """One evaluation cell's results over its training seeds: per evaluation seed the mean of
    the training seeds' values, and mean ± std of those over the evaluation seeds; the training
    seeds' own results under `replicas` (the claims pair them)."""
    if len(results) == 1:
        return results[0]
    seeds = sorted(set.intersection(*({r["seed"] for r in res["per_seed"]} for res in results)))
    by = [{r["seed"]: r for r in res["per_seed"]} for res in results]
    out = {k: v for k, v in results[0].items() if k not in ("per_seed", "seeds")}
    out["per_seed"] = [{"seed": s, **{key: float(np.mean([b[s][key] for b in by])) for key, _ in METRICS}}
                       for s in seeds]
    for key, _ in METRICS:
        values = np.array([r[key] for r in out["per_seed"]])
        out[key], out[f"{key}_std"] = float(values.mean()), float(values.std())
    out["training_seeds"], out["replicas"] = len(results), results
    return out


# the generalisation table's columns: (volume scale, turning noise)
GENERALISATION = [(v, 0.0) for v in VOLUME_SCALES] + [(1.0, n) for n in TURNING_NOISES]


def part_policies(part: str, cells: list[dict]) -> list[dict]:
    """The training cells a part of the set shows, in its table's order."""
    if part == "table2":
        return [cell(cells, algo="mappo", scope=sc, turning=t, action_set="exp2")
                for t in ("static", "randomized") for sc in ("local", "neighbor", "global")]
    if part == "table3":
        return [cell(cells, algo=a, scope="neighbor", turning="randomized", action_set="exp2") for a in ("ippo", "mappo")]
    if part == "table4":
        return [cell(cells, algo="mappo", scope="neighbor", turning="randomized", action_set=a)
                for a in ("exp2", "exp3", "linear-small", "linear-large")]
    if part == "generalisation":
        return [cell(cells, algo="mappo", scope="neighbor", turning=t, action_set="exp2") for t in ("randomized", "static")]
    if part == "figures":
        return [cell(cells, algo="mappo", scope="neighbor", turning="randomized", action_set="exp2")]
    return []


def generalisation_methods(cells: list[dict]) -> list[tuple[str, str, dict | None]]:
    """(label, controller, training cell or None) of the generalisation table's rows."""
    return [(c, c, None) for c in ("fixed", "maxpressure")] + \
        [(c["name"], "rl", c) for c in part_policies("generalisation", cells)]


def part_evaluations(part: str, cells: list[dict]) -> list[tuple[str, str, str, dict | None, float, float]]:
    """The evaluation cells a part shows: (label, controller, scenario, training cell or None,
    volume scale, turning noise)."""
    if part == "baselines":
        return [(c, c, s, None, 1.0, 0.0) for c in BASELINES for s in SCENARIOS]
    if part in ("table2", "table3", "table4"):
        return [(c["name"], "rl", s, c, 1.0, 0.0) for c in part_policies(part, cells) for s in SCENARIOS]
    if part == "generalisation":
        return [(label, controller, "peak", c, v, n) for label, controller, c in generalisation_methods(cells)
                for v, n in GENERALISATION]
    return []


def needs_baselines(parts: set[str]) -> bool:
    return bool(parts & {"baselines", "table2", "table3", "table4", "generalisation"})


# -- the cells' work (a call here, or a Ray task with --backend ray) ----------------------------

def train_cell(argv: list[str]) -> None:
    """One training cell: trainer.train with `argv` (on this machine's worker processes), with
    --resume when its run directory holds the checkpoint of an interrupted attempt."""
    from trainer.train import CHECKPOINT_FILE, main as train_main

    run = Path(argv[argv.index("--out") + 1])
    if train_main(argv + (["--resume"] if (run / CHECKPOINT_FILE).exists() else [])) != 0:
        raise RuntimeError(f"training failed: python -m trainer.train {' '.join(shlex.quote(a) for a in argv)}")


def evaluate_cell(label: str, controller: str, scenario: str, specs: list[EpisodeSpec], workers: int) -> dict:
    """One evaluation cell: every seed's episode (on `workers` processes), summarised."""
    for path in {s.config for s in specs} | {s.policy for s in specs if s.policy}:
        require_path(path, "input")
    if controller == "rl":
        from tsc_ros.rl_decision import load_policy_for
        network = load_network(load_config(specs[0].config))
        trained = {s.policy: load_policy_for(network, resolve_policy_dir(s.policy, network.config)).actuation
                   for s in specs}
        specs = [replace(s, actuation=trained[s.policy]) for s in specs]
    result = summarize(controller, scenario, evaluate(specs, workers))
    result["label"] = label
    if specs[0].actuation:
        result["actuation"] = list(specs[0].actuation)
    return result


class Runner:
    def __init__(self, args):
        self.args = args
        self.out = Path(args.out)
        self.config = str(load_config(args.config).path)
        self.commands: list[str] = []
        self.results: dict[tuple[str, str, float, float], dict] = {}   # (label, scenario, volume, noise)

    # -- training ------------------------------------------------------------------------
    def run_dir(self, c: dict) -> Path:
        return self.out / "runs" / c["name"]

    def train_argv(self, c: dict) -> list[str]:
        """trainer.train's arguments of a training cell."""
        run = self.run_dir(c)
        return [self.args.config, "--algo", c["algo"], "--scope", c["scope"], "--turning", c["turning"],
                "--action-set", c["action_set"], "--episodes", str(self.args.episodes), "--out", str(run),
                "--seed", str(c["seed"]), "--duration", str(self.args.duration), "--workers",
                str(self.args.workers), "--eval-seeds", "0", *recipe_args(self.args.recipe, c["algo"]),
                *self.args.train_args]

    def policy(self, c: dict) -> Path:
        run = self.run_dir(c)
        argv = self.train_argv(c)
        self.commands.append("python -m trainer.train " + " ".join(shlex.quote(a) for a in argv))
        if (run / "manifest.json").exists():
            check_trained_with(run, argv)
        else:
            train_cell(argv)
        return run

    def replicas(self, c: dict) -> list[dict]:
        return replicas(c, self.args.train_seeds)

    def evaluated_rl(self, c: dict, scenario: str, volume_scale: float = 1.0, turning_noise: float = 0.0) -> dict:
        """A training cell's evaluation over every one of its training seeds (`merged`)."""
        out = merged([self.evaluated(k["name"], "rl", scenario, self.policy(k), volume_scale, turning_noise)
                      for k in self.replicas(c)])
        self.results[(c["name"], scenario, volume_scale, turning_noise)] = out
        return out

    # -- evaluation ----------------------------------------------------------------------
    def eval_path(self, label: str, scenario: str, volume_scale: float, turning_noise: float) -> Path:
        return self.out / "eval" / f"{label}_{scenario}_v{volume_scale:g}_n{turning_noise:g}.json"

    def eval_specs(self, controller: str, scenario: str, policy: Path | None, volume_scale: float,
                   turning_noise: float) -> list[EpisodeSpec]:
        """Every evaluation seed's episode; an rl policy runs with the local actuation it was
        trained with, read from its manifest when the episodes start (the policy may not exist
        yet when a Ray run plans its cells)."""
        return [EpisodeSpec(self.config, controller, scenario, k, self.args.duration, volume_scale, turning_noise,
                            str(policy) if policy else None) for k in range(self.args.seeds)]

    def store(self, path: Path, result: dict) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(result, indent=2) + "\n")

    def evaluated(self, label: str, controller: str, scenario: str, policy: Path | None = None,
                  volume_scale: float = 1.0, turning_noise: float = 0.0) -> dict:
        path = self.eval_path(label, scenario, volume_scale, turning_noise)
        extra = "" if policy is None else f" --policy {policy}"
        self.commands.append(f"python -m trainer.evaluate {self.args.config} --controller {controller}{extra} "
                             f"--scenario {scenario} --seeds {self.args.seeds} --volume-scale {volume_scale:g} "
                             f"--turning-noise {turning_noise:g} --duration {self.args.duration}")
        if path.exists():
            result = json.loads(path.read_text())
        else:
            result = evaluate_cell(label, controller, scenario,
                                   self.eval_specs(controller, scenario, policy, volume_scale, turning_noise),
                                   self.args.workers)
            self.store(path, result)
        self.results[(label, scenario, volume_scale, turning_noise)] = result
        return result

    # -- every cell at once (--backend ray) ------------------------------------------------
    def compute_on_ray(self, parts: set[str]) -> None:
        """Every training and evaluation cell of `parts` that is not on disk yet, each as a Ray
        task of --workers CPUs, an evaluation of a policy after its training; the results land
        where a local run puts them, so the pass that writes the README finds every cell done.
        Starts Ray only when there is something to compute."""
        cells = training_cells()
        wanted = [p for p in PARTS if p in parts or (p == "baselines" and needs_baselines(parts))]
        calls, training_index, evaluations = [], {}, {}
        for c in (k for p in wanted for c in part_policies(p, cells) for k in self.replicas(c)):
            if c["name"] in training_index:
                continue
            if (self.run_dir(c) / "manifest.json").exists():
                check_trained_with(self.run_dir(c), self.train_argv(c))
            else:
                training_index[c["name"]] = len(calls)
                calls.append((train_cell, (self.train_argv(c),), []))
        for label, controller, scenario, c, v, n in (e for p in wanted for e in part_evaluations(p, cells)):
            for label, c in ([(label, None)] if c is None else [(k["name"], k) for k in self.replicas(c)]):
                path = self.eval_path(label, scenario, v, n)
                if path in evaluations or path.exists():
                    continue
                evaluations[path] = len(calls)
                specs = self.eval_specs(controller, scenario, None if c is None else self.run_dir(c), v, n)
                after = [training_index[c["name"]]] if c is not None and c["name"] in training_index else []
                calls.append((evaluate_cell, (label, controller, scenario, specs, self.args.workers), after))
        if not calls:
            return
        paths = {k: path for path, k in evaluations.items()}

        def finished(k: int, result) -> None:
            if k in paths:                    # an evaluation (a training cell wrote its own run directory)
                self.store(paths[k], result)

        with ray_session(self.args.ray_address):
            run_tasks(calls, self.args.workers, finished)


_RUN_ONLY = ("--out", "--workers")       # where and on how many processes: not what is trained


def _what_is_trained(argv: list[str]) -> list[str]:
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
        elif a in _RUN_ONLY:
            skip = True
        elif a != "--resume":
            out.append(a)
    return out


def check_trained_with(run: Path, argv: list[str]) -> None:
    """A run directory holding a trained policy is reused only for the training it holds: its
    manifest's training command (its last part, the resumed one) must have `argv`'s options but
    for --out, --workers and --resume; a ValueError naming both otherwise (another recipe or
    setting in the same --out would silently reuse the wrong policies)."""
    manifest = json.loads((run / "manifest.json").read_text())
    command = manifest.get("training_command", "").split("&&")[-1]
    held = shlex.split(command)[3:] if command.strip() else []      # after "python -m trainer.train"
    if _what_is_trained(held) != _what_is_trained(argv):
        raise ValueError(f"{run}: holds a policy trained with `{' '.join(_what_is_trained(held))}`, not this "
                         f"cell's `{' '.join(_what_is_trained(argv))}`; give another --out (each recipe and "
                         "setting in its own)")


def table(rows: list[tuple[str, dict, dict]]) -> list[str]:
    """Markdown: one row per method, peak and off-peak metrics as mean ± std."""
    head = "| method | " + " | ".join(f"peak {n}" for _, n in METRICS) + " | " + \
        " | ".join(f"off-peak {n}" for _, n in METRICS) + " |"
    lines = [head, "|" + " --- |" * (1 + 2 * len(METRICS))]
    for name, peak, off in rows:
        cells = [f"{r[k]:.1f} ± {r[k + '_std']:.1f}" if k != "throughput_vph" else f"{r[k]:.0f} ± {r[k + '_std']:.0f}"
                 for r in (peak, off) for k, _ in METRICS]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return lines


# The paper's claims, each as "method A has a lower metric than method B" in one condition:
# (claim, scenario, metric, A, B, paper's A, paper's B, volume scale, turning noise). Cell labels
# are training_cells() names; the paper's figures are its Tables 2-4 (Vissim, its own corridor).
M = "mappo_{}_{}_exp2"
CLAIMS = (
    ("MAPPO (neighbour, randomized) beats MaxPressure at peak", "peak", "att_s",
     M.format("neighbor", "randomized"), "maxpressure", 230.58, 265.79, 1.0, 0.0),
    ("... and off-peak, a volume never trained on", "offpeak", "att_s",
     M.format("neighbor", "randomized"), "maxpressure", 124.37, 126.57, 1.0, 0.0),
    *[(f"randomized beats static training, {sc} observation, {scen}", scen, "att_s",
       M.format(sc, "randomized"), M.format(sc, "static"), *paper, 1.0, 0.0)
      for scen, pairs in (("peak", {"local": (242.96, 266.07), "neighbor": (230.58, 249.54),
                                    "global": (256.39, 262.24)}),
                          ("offpeak", {"local": (129.37, 132.20), "neighbor": (124.37, 130.27),
                                       "global": (119.32, 135.71)}))
      for sc, paper in pairs.items()],
    ("randomization cuts off-peak waiting time (AWT) of the neighbour policy by over 10 %", "offpeak", "awt_s",
     M.format("neighbor", "randomized"), M.format("neighbor", "static"), 44.09, 50.02, 1.0, 0.0),
    ("static training falls behind MaxPressure off-peak (neighbour)", "offpeak", "att_s",
     "maxpressure", M.format("neighbor", "static"), 126.57, 130.27, 1.0, 0.0),
    *[(f"neighbour observation beats {other} at peak ({t})", "peak", "att_s",
       M.format("neighbor", t), M.format(other, t), *paper, 1.0, 0.0)
      for t, others in (("static", {"local": (249.54, 266.07), "global": (249.54, 262.24)}),
                        ("randomized", {"local": (230.58, 242.96), "global": (230.58, 256.39)}))
      for other, paper in others.items()],
    ("global observation is best off-peak (randomized), ahead of neighbour", "offpeak", "att_s",
     M.format("global", "randomized"), M.format("neighbor", "randomized"), 119.32, 124.37, 1.0, 0.0),
    *[(f"MAPPO (centralised critic) beats IPPO, {scen}", scen, "att_s", M.format("neighbor", "randomized"),
       "ippo_neighbor_randomized_exp2", *paper, 1.0, 0.0)
      for scen, paper in (("peak", (230.58, 298.43)), ("offpeak", (124.37, 134.20)))],
    *[(f"exponential {a} beats {b}, {scen}", scen, "att_s", f"mappo_neighbor_randomized_{a}",
       f"mappo_neighbor_randomized_{b}", table[a], table[b], 1.0, 0.0)
      for scen, table in (("peak", {"exp2": 230.58, "exp3": 234.36, "linear-small": 263.11, "linear-large": 283.56}),
                          ("offpeak", {"exp2": 124.37, "exp3": 125.98, "linear-small": 158.10, "linear-large": 144.96}))
      for a in ("exp2", "exp3") for b in ("linear-small", "linear-large")],
    *[(f"MAPPO (neighbour, randomized) beats MaxPressure at peak volume x{v:g}", "peak", "att_s",
       M.format("neighbor", "randomized"), "maxpressure", None, None, v, 0.0) for v in (0.7, 0.9)],
    ("randomized beats static training under unseen turning noise delta=0.5 (neighbour)", "peak", "att_s",
     M.format("neighbor", "randomized"), M.format("neighbor", "static"), None, None, 1.0, 0.5),
)


def paired_over_training(a: dict, b: dict, metric: str) -> tuple[float, float, int, int]:
    """Mean and standard error of a - b over evaluation and training seeds: per training seed
    k the paired mean over the evaluation seeds (a baseline, trained never, pairs with each),
    then their mean; its standard error is the larger of the training seeds' spread
    (std / sqrt(n)) and the evaluation seeds' (pooled), so two training seeds that happen to
    agree do not make a difference look certain. Returns (mean, se, evaluation seeds, training
    seeds)."""
    reps_a, reps_b = a.get("replicas", [a]), b.get("replicas", [b])
    n = max(len(reps_a), len(reps_b))
    pairs = list(zip(reps_a * (n if len(reps_a) == 1 else 1), reps_b * (n if len(reps_b) == 1 else 1)))
    parts = [paired(x, y, metric) for x, y in pairs]
    d = np.array([m for m, _, _ in parts])
    if len(d) == 1:
        return parts[0][0], parts[0][1], parts[0][2], 1
    se_eval = float(np.sqrt(np.mean([se ** 2 for _, se, _ in parts]) / len(d)))
    se_train = float(d.std(ddof=1) / np.sqrt(len(d)))
    return float(d.mean()), max(se_eval, se_train), min(k for _, _, k in parts), len(d)


def paired(a: dict, b: dict, metric: str) -> tuple[float, float, int]:
    """Mean and standard error of a - b over the seeds both were evaluated on."""
    mean, se, n = paired_by_seed(a["per_seed"], b["per_seed"], metric)
    return mean, float("inf") if se is None else se, n


def claims_table(results: dict) -> list[str]:
    """Which of the paper's claims hold here: each compares A and B on the same evaluation
    seeds; a claim holds when A's metric is lower, clearly when the paired difference is more
    than two standard errors from zero."""
    lines = ["| claim | paper A vs B | ours A vs B (s) | paired A − B over seeds (s) | verdict |",
             "| --- | --- | --- | --- | --- |"]
    for text, scen, metric, a, b, pa, pb, v, n in CLAIMS:
        ra, rb = results.get((a, scen, v, n)), results.get((b, scen, v, n))
        if ra is None or rb is None:
            continue
        d, se, k, trained = paired_over_training(ra, rb, metric)
        if d < 0:
            verdict = "holds" if -d > 2 * se else "holds, within noise"
        else:
            verdict = "does not hold" if d > 2 * se else "does not hold, within noise"
        paper = f"{pa:.1f} vs {pb:.1f}" if pa is not None else "–"
        name = metric.split("_")[0].upper()
        lines.append(f"| {text} (A = {a}, B = {b}; {name}) | {paper} | {ra[metric]:.1f} vs {rb[metric]:.1f} | "
                     f"{d:+.1f} ± {se:.1f} ({k} seeds{f' x {trained} training seeds' if trained > 1 else ''}) | {verdict} |")
    return lines


def green_vs_demand(config: str, policy: Path, duration_s: int, seed: int) -> dict:
    """One greedy RL peak episode: the busiest intersection's primary phase (phase 0) green at each
    of its decisions, and the vehicles on its critical lane at that moment."""
    from tsc_ros.rl_decision import load_policy_for
    network = load_network(load_config(config))
    trained = load_policy_for(network, str(policy)).actuation   # the signals run as the policy was trained
    episode = prepare_episode(EpisodeSpec(config, "rl", "peak", seed, duration_s, policy=str(policy),
                                          actuation=trained))
    flows = expected_link_flows(network, "peak")
    busiest = max(network.layouts, key=lambda i: sum(v for (j, _), v in flows.items() if j == i))
    layout = network.layouts[busiest]
    lane_flow: dict[str, float] = {}
    for k in layout.phases[0].served_links:
        lane = layout.link(k).in_lane
        lane_flow[lane] = lane_flow.get(lane, 0.0) + flows.get((busiest, k), 0.0)
    critical = max(lane_flow, key=lane_flow.get)
    lane_index = layout.in_lanes.index(critical)
    controllers = episode_controllers(episode)
    times, greens, counts = [], [], []
    with Simulation(network, episode.demand, episode.options) as sim:
        def on_plan(plan, frames) -> None:
            if plan.intersection == busiest and plan.phase_index == 0:
                times.append(frames[busiest].stamp_s)
                counts.append(frames[busiest].counts[lane_index])

        def observe(_) -> None:       # the green phase 0 got, once it runs
            executor = sim.executors[busiest]
            if executor.phase_index == 0 and executor.interval == "green" and executor.elapsed_s == 1 and times \
                    and len(greens) < len(times):
                greens.append(executor.greens_s[0])

        run_closed_loop(sim, controllers, network.layouts, observe=observe, on_plan=on_plan)
    n = min(len(times), len(greens))
    p0 = layout.phases[0]
    return {"intersection": busiest, "critical_lane": critical, "time_s": times[:n], "green_s": greens[:n],
            "count": counts[:n], "fixed_green_s": episode.plan.starts[busiest].greens_s[0],
            "min_green_s": p0.min_green_s, "max_green_s": p0.max_green_s, "seed": seed}


def plot_figure8(data: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 4))
    t = np.asarray(data["time_s"]) / 60.0
    ax2 = ax.twinx()
    ax2.bar(t, data["count"], width=0.6, color="tab:green", alpha=0.4, label="vehicles on critical lane")
    ax.axhspan(data["min_green_s"], data["max_green_s"], color="tab:blue", alpha=0.08, label="[gmin, gmax]")
    ax.axhline(data["fixed_green_s"], color="k", ls="--", lw=1, label="fixed-time green")
    ax.plot(t, data["green_s"], color="tab:blue", marker=".", label="RL green")
    ax.set_xlabel("simulated minute of the peak hour")
    ax.set_ylabel("primary-phase green (s)")
    ax2.set_ylabel("vehicles within detector range")
    ax.set_zorder(ax2.get_zorder() + 1)
    ax.patch.set_visible(False)
    ax.set_title(f"{data['intersection']} phase 0, critical lane {data['critical_lane']} (seed {data['seed']})")
    handles = ax.get_legend_handles_labels()
    handles2 = ax2.get_legend_handles_labels()
    ax.legend(handles[0] + handles2[0], handles[1] + handles2[1], loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_learning_curves(runs: dict[str, Path], path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 5))
    for name, run in runs.items():
        csv_path = run / "training.csv"
        if not csv_path.exists():
            continue
        with open(csv_path) as f:
            rows = list(csv.DictReader(f))
        att = np.array([float(r["att_s"]) for r in rows])
        k = max(1, len(att) // 10)
        smooth = np.convolve(att, np.ones(k) / k, mode="valid")
        ax.plot(np.arange(len(smooth)) + k, smooth, label=name, lw=1)
    ax.set_xlabel("training episode")
    ax.set_ylabel("peak ATT of the training episode (s), moving mean")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run(args) -> int:
    r = Runner(args)
    out = r.out
    out.mkdir(parents=True, exist_ok=True)
    parts = set(args.only.split(",")) if args.only else set(PARTS)
    unknown = parts - set(PARTS)
    if unknown:
        print(f"error: --only {','.join(sorted(unknown))}: expected some of {','.join(PARTS)}", file=sys.stderr)
        return 2
    cells = training_cells()
    doc = ["# Experiments on the corridor", "",
           f"Produced by `python -m trainer.experiments {' '.join(shlex.quote(a) for a in args.argv)}`. "
           f"Evaluation seeds 0..{args.seeds - 1}, {args.duration} simulated s per episode, mean ± std over "
           + (f"seeds; every training cell is trained {args.train_seeds} times (training seeds: the cell's seed, "
              "listed with its command below, then + 1000 each; a policy's row is the mean over them) on the "
              if args.train_seeds > 1 else
              "seeds; every training cell is trained once, with its own seed (listed with its command below), on the ")
           + f"peak scenario only, for {args.episodes} episodes, with the `{args.recipe}` recipe "
           f"({RECIPE_WORDS.get(args.recipe, 'trainer.experiments')}; the commands below are complete).", ""]
    if args.backend == "ray":
        r.compute_on_ray(parts)
    base = {}
    if needs_baselines(parts):
        for c in BASELINES:
            base[c] = {s: r.evaluated(c, c, s) for s in SCENARIOS}
        doc += ["## Baselines", ""] + table([(c, base[c]["peak"], base[c]["offpeak"]) for c in BASELINES]) + [""]
    policies: dict[str, Path] = {}

    def rl_row(c: dict) -> tuple[str, dict, dict]:
        policies[c["name"]] = r.policy(c)
        return (c["name"], *[r.evaluated_rl(c, s) for s in SCENARIOS])

    if "table2" in parts:
        rows = [rl_row(c) for c in part_policies("table2", cells)]
        doc += ["## Overall comparison (the paper's Table 2)", ""] + \
            table([(c, base[c]["peak"], base[c]["offpeak"]) for c in BASELINES] + rows) + [""]
    if "table3" in parts:
        rows = [rl_row(c) for c in part_policies("table3", cells)]
        doc += ["## CTDE (MAPPO) vs non-CTDE (IPPO), neighbour observation, randomized (Table 3)", ""] + table(rows) + [""]
    if "table4" in parts:
        rows = [rl_row(c) for c in part_policies("table4", cells)]
        doc += ["## Action sets, MAPPO neighbour randomized (Table 4)", ""] + table(rows) + [""]
    if "generalisation" in parts:
        methods = []
        for label, controller, c in generalisation_methods(cells):
            if c is not None:
                policies[c["name"]] = r.policy(c)
            methods.append((label, controller, c))
        doc += ["## Generalisation: peak ATT s under unseen volume and turning noise", "",
                "| method | " + " | ".join(f"volume ×{v:g}" for v in VOLUME_SCALES) + " | " +
                " | ".join(f"noise δ={n:g}" for n in TURNING_NOISES) + " |",
                "|" + " --- |" * (1 + len(VOLUME_SCALES) + len(TURNING_NOISES))]
        for label, controller, c in methods:
            vals = [r.evaluated(label, controller, "peak", volume_scale=v, turning_noise=n) if c is None
                    else r.evaluated_rl(c, "peak", v, n) for v, n in GENERALISATION]
            doc.append(f"| {label} | " + " | ".join(f"{x['att_s']:.1f} ± {x['att_s_std']:.1f}" for x in vals) + " |")
        doc.append("")
    if "figures" in parts:
        [c] = part_policies("figures", cells)
        policies.setdefault(c["name"], r.policy(c))
        plot_learning_curves(policies, out / "learning_curves.png")
        data = green_vs_demand(r.config, policies[c["name"]], args.duration, seed=0)
        (out / "figure8.json").write_text(json.dumps(data, indent=2) + "\n")
        plot_figure8(data, out / "figure8.png")
        doc += ["## Figures", "", "Learning curves (peak ATT of each training episode, moving mean):", "",
                "![learning curves](learning_curves.png)", "",
                f"Green of {data['intersection']}'s primary phase at each of its decisions against the vehicles "
                f"on its critical lane {data['critical_lane']} (peak, seed 0, {c['name']}); dashed: the "
                f"fixed-time green; shaded: [gmin, gmax] (the paper's Figure 8):", "", "![figure 8](figure8.png)", ""]
    claims = claims_table(r.results)
    if len(claims) > 2:
        doc += ["## The paper's claims on this corridor", "",
                "Each row compares method A with method B on the same evaluation seeds (the paper: its "
                "Tables 2–4, Vissim, its own corridor, a single run each). The verdict is computed from "
                "the per-seed results above: a claim holds when A's mean is lower, clearly so when the "
                "paired difference is more than two standard errors from zero"
                + (f"; with {args.train_seeds} training seeds per cell the differences are paired per training "
                   "seed and the standard error is the larger of the training seeds' spread and the "
                   "evaluation seeds'." if args.train_seeds > 1 else "") + " Read it with care: "
                + ("each policy is one training run (one training seed), so the spread is over evaluation "
                   "seeds only and a difference between two policies also contains training-seed luck"
                   if args.train_seeds == 1 else f"{args.train_seeds} training seeds measure training-seed luck "
                   "only roughly")
                + ("; and every cell starts from the same behaviour-cloning warm start (the recipe above), "
                   "which on this corridor accounts for most of a policy's performance (docs/training.md, "
                   "runs I and J), so the cells differ less than policies trained from scratch would."
                   if args.recipe == "bc" else ". The shipped recipe's three training seeds give an idea "
                   "of that luck (docs/training.md)." if args.recipe == "scratch" else "."), ""] + claims + [""]
    doc += ["## Commands", "", "```"] + list(dict.fromkeys(r.commands)) + ["```", ""]
    (out / "README.md").write_text("\n".join(doc))
    print(f"wrote {out / 'README.md'}")
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    ap = argparse.ArgumentParser(prog="python -m trainer.experiments", description=__doc__.split("\n\n")[0])
    ap.add_argument("config")
    ap.add_argument("--out", default="docs/results/paper",
                    help="where the cells, tables and figures go (default docs/results/paper; one per recipe and "
                         "setting: a run directory is reused only for the training it holds)")
    ap.add_argument("--seeds", type=int, default=5, help="evaluation seeds per cell (default 5)")
    ap.add_argument("--episodes", type=int, default=650,
                    help="training episodes per policy (default 650, as the shipped policy)")
    ap.add_argument("--duration", type=int, default=3600, help="simulated s per episode (default 3600)")
    ap.add_argument("--workers", type=int, default=2,
                    help="worker processes of each training and evaluation cell (default 2)")
    add_backend_options(ap, "every cell still to do is a Ray task of --workers CPUs, as many at once as the "
                            "cluster holds (local: one cell after another)")
    ap.add_argument("--only", default="", help=f"comma-separated parts: {','.join(PARTS)}")
    ap.add_argument("--recipe", choices=sorted(RECIPES), default="paper",
                    help="training recipe of every cell (default paper: the paper's plain cyclic signal, no local "
                         "actuation, with the shipped policy's learning settings; scratch: the shipped policy's "
                         "own, run ZP's, with local actuation; peak volume only)")
    ap.add_argument("--train-seeds", type=int, default=2,
                    help="training runs per cell, each with its own seed (default 2); the tables give their mean, "
                         "the claims pair them")
    ap.add_argument("--train-arg", action="append", default=[], dest="train_args", metavar="ARG",
                    help="extra argument passed to every trainer.train run (repeatable)")
    args = ap.parse_args(argv)
    args.argv = argv
    if args.seeds < 1 or args.episodes < 1 or args.duration < 1 or args.train_seeds < 1:
        print("error: --seeds, --episodes, --duration and --train-seeds must be >= 1", file=sys.stderr)
        return 2
    if not 1 <= args.workers <= 4096:
        print(f"error: --workers = {args.workers}: out of range", file=sys.stderr)
        return 2
    if backend_options_error(args):
        print(f"error: {backend_options_error(args)}", file=sys.stderr)
        return 2
    try:
        load_network(load_config(args.config))
        if args.ray_address is not None:
            check_address(args.ray_address)
    except (ConfigError, ValueError, ClusterError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:
        return run(args)
    except (ClusterError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    # the importable module's main: the cells' functions are then pickled as references to
    # trainer.experiments (Ray would copy __main__'s)
    from trainer.experiments import main as importable_main

    sys.exit(importable_main())
