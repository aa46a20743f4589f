"""Train and evaluate on the benchmark's suite of networks (trainer.benchmark_nets), none of them
the corridor, each judged against its own untrained start.

    python -m trainer.benchmark [--nets NAME,...] [--seeds N] [--time-budget MIN] [--out DIR] [--workers W]

Per net, over evaluation seeds 0..N-1 (training uses 1000 + e, selection 100-104: never these):
the net's own programs (`fixed`), the same with the local actuation the learned policy runs
(`fixed --actuation gap_out,skip,presence`: the policy's untrained start), MaxPressure, SUMO's
actuated control, and the policy `trainer.train` trains with its defaults for MIN minutes of
wall time. Each cell gives mean AD and ATT and its gridlocked seeds; the policy's paired
difference against its start, per seed, with its standard error. Writes `DIR/benchmark.json`
(everything, the per-seed records included) and `DIR/benchmark.md` (the table).

Resumable: a cell's result is kept under a key of the net (its config hash and the bytes of its
files), the controller, the seeds and, for the policy, the budget; a cell with a result is not
run again, and a training run that finished is not repeated.
"""
from __future__ import annotations

import argparse
import contextlib
import hashlib
import io
import json
import math
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

from sim_node.config import ConfigError, load_config, net_content
from sim_node.metrics import gridlock_lines
from trainer.stats import paired_by_seed
from trainer.benchmark_nets import SUITE, BenchNet, build, describe, suite_nets
from sim_node.repeatability import main as repeatability_main
from trainer.evaluate import main as evaluate_main

ACTUATION = "gap_out,skip,presence"       # trainer.train's default, what the learned policy runs with
TRAIN_SEED = 0
MAX_SEEDS = 100                           # seeds 100.. are the selection checks'
# (cell, label, trainer.evaluate options); the policy's cell adds --policy
CELLS = (("fixed", "own program", ("--controller", "fixed")),
         ("start", "own program + actuation (untrained start)", ("--controller", "fixed", "--actuation", ACTUATION)),
         ("maxpressure", "MaxPressure", ("--controller", "maxpressure")),
         ("actuated", "SUMO actuated", ("--controller", "actuated")),
         ("learned", "learned policy", ("--controller", "rl")))


class BenchmarkError(Exception):
    pass


def _digest(*parts) -> str:
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:12]


def content_digest(path: Path) -> str:
    """The sha256 of what a net's file holds (sim_node.config.net_content: without the XML
    comments SUMO's tools stamp with the time they ran), so a net rebuilt from the same recipe
    on another day keeps its cells."""
    return hashlib.sha256(net_content(Path(path))).hexdigest()


def net_key(yaml_path: Path) -> str:
    """Of what a run on the net depends on: the config's hash and the content of every file the
    run loads."""
    cfg = load_config(yaml_path)
    files = [cfg.network.net_file, *cfg.network.route_files, *getattr(cfg.network, "additional_files", ())]
    return _digest(cfg.config_hash, cfg.text_hash, [content_digest(Path(f)) for f in files])


def _train(net: BenchNet, yaml_path: Path, key: str, budget_min: float, workers: int, out: Path) -> dict:
    """The policy of the net (trained unless a finished run is there) and how it was trained."""
    run = out / "training" / f"{net.name}-{_digest(key, budget_min, TRAIN_SEED, workers)}"
    done = run / "benchmark_training.json"
    if done.is_file():
        return json.loads(done.read_text()) | {"cached": True}
    if run.exists():                          # an interrupted run: its budget was not spent whole, start over
        shutil.rmtree(run)
    command = [sys.executable, "-m", "trainer.train", str(yaml_path), "--time-budget", f"{budget_min:g}",
               "--out", str(run), "--seed", str(TRAIN_SEED), "--workers", str(workers), "--eval-seeds", "0"]
    print(f"[{net.name}] training: {shlex.join(command[1:])}", flush=True)
    started = time.perf_counter()
    finished = subprocess.run(command, capture_output=True, text=True)
    wall_s = time.perf_counter() - started
    if finished.returncode:
        tail = (finished.stderr.strip() or finished.stdout.strip()).splitlines()[-5:]
        raise BenchmarkError(f"{net.name}: training exited {finished.returncode}: {' | '.join(tail)}")
    manifest = json.loads((run / "manifest.json").read_text())
    record = {"command": "python " + shlex.join(command[1:]), "policy": str(run), "wall_s": round(wall_s, 1),
              "stop": manifest.get("training", {}).get("stop"), "budget_min": budget_min}
    done.write_text(json.dumps(record, indent=2) + "\n")
    return record | {"cached": False}


def _run_cached(path: Path, program: str, program_main, argv: list[str], what: str) -> dict:
    """The JSON result of `python -m program ARGV --json PATH`, kept at `path` and read back when
    it is there (`cached`); with its command (without --json) and wall time."""
    if path.is_file():
        return json.loads(path.read_text()) | {"cached": True}
    path.parent.mkdir(parents=True, exist_ok=True)
    part = Path(str(path) + ".part")
    started = time.perf_counter()
    errors = io.StringIO()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(errors):
        code = program_main([*argv, "--json", str(part)])
    if code:
        raise BenchmarkError(f"{what}: {program} {shlex.join(argv[1:])} exited {code}: {errors.getvalue().strip()}")
    result = json.loads(part.read_text())
    result["command"] = f"python -m {program} " + shlex.join(argv)
    result["wall_s"] = round(time.perf_counter() - started, 1)
    path.write_text(json.dumps(result, indent=2) + "\n")
    part.unlink()
    return result | {"cached": False}


def _evaluate(net: BenchNet, yaml_path: Path, key: str, cell: str, options: tuple[str, ...], seeds: int,
              workers: int, out: Path, budget_min: float | None = None, policy: str | None = None) -> dict:
    path = out / "cells" / net.name / f"{cell}-{_digest(key, cell, options, seeds, budget_min, policy)}.json"
    argv = [str(yaml_path), *options, "--seeds", str(seeds), "--workers", str(workers),
            *(["--policy", policy] if policy else [])]
    result = _run_cached(path, "trainer.evaluate", evaluate_main, argv, f"{net.name}: {cell}")
    if not result["cached"]:
        print(f"[{net.name}] {cell}: AD {result['ad_s']:.1f} s, ATT {result['att_s']:.1f} s, "
              f"gridlock {result['gridlocked_seeds']}/{seeds}", flush=True)
    return result


REPEAT_RUNS = 3


def _repeatability(net: BenchNet, yaml_path: Path, key: str, seeds: int, out: Path) -> dict:
    """Whether SUMO repeats the untrained start's runs on the net (sim_node.repeatability: the
    evaluation seeds, three runs each, the memory laid out otherwise before each): where it does
    not, a paired difference carries SUMO's own variation besides the controllers'. A check, not
    a proof: on fkk_in one seed in three to ten failed to repeat, depending on the process."""
    path = out / "cells" / net.name / f"repeat-{_digest(key, seeds, REPEAT_RUNS, ACTUATION)}.json"
    argv = [str(yaml_path), "--actuation", ACTUATION, "--seeds", str(seeds), "--runs", str(REPEAT_RUNS)]
    result = _run_cached(path, "sim_node.repeatability", repeatability_main, argv, net.name)
    if not result["cached"]:
        print(f"[{net.name}] SUMO repeats {result['repeated_seeds']} of {len(result['seeds'])} seeds", flush=True)
    return result


def paired(learned: dict, start: dict, metric: str) -> dict:
    """Mean of the per-seed differences learned - start and its standard error (None on one seed)."""
    mean, se, n = paired_by_seed(learned["per_seed"], start["per_seed"], metric)
    return {"mean": mean, "se": se, "n": n}


def run_net(net: BenchNet, seeds: int, budget_min: float, workers: int, out: Path) -> dict:
    yaml_path = build(net, out / "nets")
    key = net_key(yaml_path)
    row = {"net": net.name, "about": net.about, "load": net.load, "config": str(yaml_path), "key": key,
           **describe(yaml_path), "cells": {}}
    row["repeatability"] = _repeatability(net, yaml_path, key, seeds, out)
    for cell, _, options in CELLS:
        if cell == "learned":
            row["training"] = _train(net, yaml_path, key, budget_min, workers, out)
            row["cells"][cell] = _evaluate(net, yaml_path, key, cell, options, seeds, workers, out, budget_min,
                                           row["training"]["policy"])
        else:
            row["cells"][cell] = _evaluate(net, yaml_path, key, cell, options, seeds, workers, out)
    row["learned_minus_start"] = {m: paired(row["cells"]["learned"], row["cells"]["start"], m)
                                  for m in ("ad_s", "att_s")}
    return row


def _cell_text(result: dict) -> str:
    seeds = len(result["seeds"])
    text = f"{result['ad_s']:.1f} / {result['att_s']:.1f}"
    locked = [r["seed"] for r in result["per_seed"] if r.get("gridlock")]
    if locked:
        return f"**{text} GRIDLOCK {len(locked)}/{seeds} (seed {', '.join(map(str, locked))})**"
    return f"{text} (gl 0/{seeds})"


def _diff_text(d: dict) -> str:
    return f"{d['mean']:+.1f} ± {d['se']:.1f}" if d["se"] is not None else f"{d['mean']:+.1f} (1 seed, no SE)"


def _repeat_text(result: dict) -> str:
    text = f"{result['repeated_seeds']}/{len(result['seeds'])}"
    return text if result["repeated_seeds"] == len(result["seeds"]) else f"**{text}**"


def markdown(report: dict) -> str:
    """The table: per net, AD / ATT (s) of every cell with its gridlocked seeds, the policy's
    paired difference against its untrained start, then the training commands and gridlocks."""
    o = report["options"]
    lines = [f"Evaluation seeds 0..{o['seeds'] - 1}, training budget {o['time_budget_min']:g} min (train seed "
             f"{TRAIN_SEED}), workers {o['workers']}: `{report['command']}`", "",
             "Each cell: mean AD / mean ATT in s over the seeds; `gl k/N`: k of N seeds gridlocked (a vehicle stood "
             "still for `simulation.gridlock_s`, 300 s); a gridlocked cell is bold and names its seeds. "
             "Δ: learned policy − untrained start, mean of the per-seed differences ± its standard error. "
             "SUMO repeats: of the untrained start's seeds, those whose three runs in one process, the memory "
             "laid out otherwise before each, gave the same trips (`python -m sim_node.repeatability`); where "
             "SUMO does not repeat a net, Δ carries SUMO's own variation too.", "",
             "| net | load | signals | SUMO repeats | " + " | ".join(label for _, label, _ in CELLS)
             + " | Δ AD s | Δ ATT s | training |",
             "|" + " --- |" * (len(CELLS) + 7)]
    for row in report["nets"]:
        stop = row["training"].get("stop") or {}
        training = f"{stop.get('episodes', '?')} episodes, {row['training']['wall_s']:.0f} s wall"
        lines.append(f"| {row['net']} | {row['load']} | {row['controlled']}"
                     + (f" (+{row['uncontrolled']} one-green)" if row["uncontrolled"] else "") + " | "
                     + _repeat_text(row["repeatability"]) + " | "
                     + " | ".join(_cell_text(row["cells"][c]) for c, _, _ in CELLS) + " | "
                     + f"{_diff_text(row['learned_minus_start']['ad_s'])} | "
                     + f"{_diff_text(row['learned_minus_start']['att_s'])} | {training} |")
    lines += ["", "Training commands (trainer.train's defaults with `--time-budget`; `--eval-seeds 0`: the benchmark "
              "evaluates the policy itself):", ""]
    lines += [f"- {row['net']}: `{row['training']['command']}` ({row['training']['wall_s']:.0f} s wall, "
              f"stopped: {(row['training'].get('stop') or {}).get('reason', '?')})" for row in report["nets"]]
    locked = [f"- {row['net']}: {line}" for row in report["nets"] for c, _, _ in CELLS
              for line in gridlock_lines(row["cells"][c] | {"controller": c})]
    lines += ["", "Gridlocked seeds:", "", *(locked or ["- none"])]
    lines += ["", "Nets:", ""] + [f"- {row['net']}: {row['about']}; {row['window_s']} s; `{row['config']}`"
                                  for row in report["nets"]]
    return "\n".join(lines) + "\n"


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="python -m trainer.benchmark", description=__doc__.split("\n\n")[0])
    ap.add_argument("--nets", default=None, metavar="NAME,...", help=f"default: all ({', '.join(SUITE)})")
    ap.add_argument("--seeds", type=int, default=10, help="evaluation seeds 0..N-1 (default 10, at most 100)")
    ap.add_argument("--time-budget", type=float, default=30.0, metavar="MIN",
                    help="wall-clock training budget per net (default 30)")
    ap.add_argument("--out", default="runs/benchmark", metavar="DIR")
    ap.add_argument("--workers", type=int, default=1, help="of training's rollouts and of evaluation (1 or 2)")
    args = ap.parse_args(argv)
    if not 1 <= args.seeds <= MAX_SEEDS:
        raise ConfigError(f"--seeds {args.seeds}: out of range 1..{MAX_SEEDS} (seeds {MAX_SEEDS}.. are selection's)")
    if not (0 < args.time_budget < math.inf):
        raise ConfigError(f"--time-budget {args.time_budget:g}: must be a positive number of minutes")
    if args.workers not in (1, 2):
        raise ConfigError(f"--workers {args.workers}: must be 1 or 2")
    args.net_list = suite_nets(args.nets)
    return args


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        args = parse_args(argv)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    report = {"command": "python -m trainer.benchmark " + shlex.join(argv),
              "options": {"nets": [n.name for n in args.net_list], "seeds": args.seeds,
                          "time_budget_min": args.time_budget, "workers": args.workers}, "nets": []}
    try:
        for net in args.net_list:
            report["nets"].append(run_net(net, args.seeds, args.time_budget, args.workers, out))
    except (BenchmarkError, ConfigError, RuntimeError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    (out / "benchmark.json").write_text(json.dumps(report, indent=2) + "\n")
    table = markdown(report)
    (out / "benchmark.md").write_text(table)
    print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
