"""Soak: a day of the corridor through bringup, in lockstep and in realtime at a high rate.

    python bench/soak.py [--config corridor.yaml] [--controller rl|fixed|maxpressure]
        [--scenario day] [--begin HH:MM] [--duration S] [--modes lockstep,realtime] [--rate X]
        [--period S] [--rss-bound-mb MB] [--latency-flat X] [--seed S] [--plan-timeout S] [--out DIR]

Each mode runs ``python -m tsc_ros.bringup CONFIG --scenario day --mode MODE`` (default: the
whole 24-hour profile; realtime at ``--rate`` simulated s per wall s) with a state log and a
report, as a subprocess (bringup puts every node on loopback DDS on an isolated domain,
tsc_ros.ros_environment). The sim node logs one line at the end of every ``--period`` of simulated time
(an hour by default, sim_node.node's ``figures_period_s``); at each such line the bench samples
the resident memory (VmRSS, /proc) of bringup and of every process below it: the sim node, the
controllers (and nothing else: no recorder). At the end it reads the report's
``ros_per_period`` (decisions, missed decisions, decision latency p99 per period) and runs the
invariant checker (sim_node.invariants) on the state log. Checked, per mode:

- lockstep: no missed decision (realtime: reported, not checked: a decision answered after the
  next green began counts as missed, and that depends on the machine's load at a high rate);
- memory: no process's RSS after the end of the first period exceeds its RSS at the end of the
  first period by more than ``--rss-bound-mb`` (default RSS_BOUND_MB);
- latency: every period's p99 is at most ``--latency-flat`` (default LATENCY_FLAT) times the
  median of the periods' p99s (flat across the day);
- the state log has no invariant violation.

It prints the per-period table and each check with its figures and bound; exit status 0 when
every check holds, 1 otherwise, 2 for bad input.
"""
from __future__ import annotations

import argparse
import json
import re
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from sim_node.bringup import descendants
from sim_node.config import ConfigError, load_config
from sim_node.invariants import check_state_log
from sim_node.network import load_network
from tsc_ros.plans import ACYCLIC_CONTROLLERS, NODE_CONTROLLERS
from tsc_ros.ros_environment import ros_environment

REPOSITORY = Path(__file__).resolve().parent.parent
RSS_BOUND_MB = 20.0      # growth allowed after the first period, per process
LATENCY_FLAT = 3.0       # a period's p99 over the median of the periods' p99s
PERIOD_LINE = re.compile(r"\]: period (\d+) \(([^)]*)\) done: (\d+) decisions, (\d+) missed")


def process_name(pid: int) -> str | None:
    """bringup, sim_node or <id>/controller for the processes of a run; None for others."""
    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return None
    args = [a.decode(errors="replace") for a in argv]
    if "tsc_ros.bringup" in args:
        return "bringup"
    if "sim_node" in args:
        return "sim_node"
    if "tsc_ros.controller" in args:
        ns = next((a.split(":=", 1)[1] for a in args if a.startswith("__ns:=")), "?")
        return f"{ns.strip('/')}/controller"
    return None


def rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def sample(root: int) -> dict[str, float]:
    """RSS (MB) of bringup and of every run process below it, by name."""
    out = {}
    for pid in [root, *descendants(root)]:
        name, value = process_name(pid), rss_mb(pid)
        if name is not None and value is not None:
            out[name] = value
    return out


@dataclass
class SoakRun:
    mode: str
    rate: float = 1.0
    code: int = 0
    wall_s: float = 0.0
    samples: list[tuple[int, str, dict[str, float]]] = field(default_factory=list)   # (period, span, RSS)
    report: dict | None = None
    violations: list[str] = field(default_factory=list)
    tail: list[str] = field(default_factory=list)


def run_mode(args, mode: str, out_dir: Path) -> SoakRun:
    report, state_log = out_dir / f"{mode}.json", out_dir / f"{mode}_states.log"
    argv = [sys.executable, "-m", "tsc_ros.bringup", args.config, "--scenario", args.scenario,
            "--mode", mode, "--seed", str(args.seed), "--report", str(report), "--state-log", str(state_log),
            "--figures-period", str(args.period), "--metrics-period", "0"]
    for option, value in (("--controller", args.controller), ("--begin", args.begin),
                          ("--duration", args.duration), ("--policy", args.policy),
                          ("--plan-timeout", args.plan_timeout)):
        if value is not None:
            argv += [option, str(value)]
    if mode == "realtime":
        argv += ["--rate", f"{args.rate:g}"]
    run = SoakRun(mode, args.rate)
    start = time.monotonic()
    with open(out_dir / f"{mode}.log", "w") as log:
        proc = subprocess.Popen(argv, cwd=REPOSITORY, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                text=True, bufsize=1, env=ros_environment())
        for line in proc.stdout:
            log.write(line)
            run.tail = (run.tail + [line.rstrip()])[-40:]
            match = PERIOD_LINE.search(line)
            if match:
                run.samples.append((int(match.group(1)), match.group(2), sample(proc.pid)))
        run.code = proc.wait()
    run.wall_s = time.monotonic() - start
    if report.is_file():
        run.report = json.loads(report.read_text())
    if state_log.is_file():
        cfg = load_config(args.config)
        network = load_network(cfg)
        kind = run.report["controller"] if run.report else args.controller
        acyclic = network.layouts if kind in ACYCLIC_CONTROLLERS else ()
        skipping = network.layouts if "skip" in (run.report or {}).get("actuation", []) else ()
        run.violations = check_state_log(state_log, network.layouts, acyclic, skipping)
    else:
        run.violations = [f"no state log at {state_log}"]
    return run


def checks(run: SoakRun, rss_bound_mb: float, latency_flat: float) -> list[tuple[bool, str]]:
    """(holds, sentence) of each check of one mode's run."""
    out: list[tuple[bool, str]] = []
    if run.code != 0 or run.report is None:
        return [(False, f"bringup exited with status {run.code}" + ("" if run.report else ", no report"))]
    rep = run.report
    missed = rep["missed_decisions"]
    if run.mode == "lockstep":
        out.append((missed == 0, f"missed decisions {missed} of {rep['decisions']} (bound 0)"))
    else:
        out.append((True, f"missed decisions {missed} of {rep['decisions']} in realtime (reported, not "
                          f"checked); the schedule slipped {rep['realtime_lag_s']:.1f} s (realtime_lag_s)"))
    if len(run.samples) >= 2:
        first = run.samples[0][2]
        growth = {name: max(s[2].get(name, first[name]) for s in run.samples[1:]) - first[name] for name in first}
        worst = max(growth, key=growth.get)
        largest = max(first, key=first.get)
        out.append((growth[worst] <= rss_bound_mb,
                    f"RSS growth after period 0: at most {growth[worst]:+.1f} MB ({worst}; bound {rss_bound_mb:g} MB); "
                    f"largest process {largest} {max(s[2].get(largest, 0.0) for s in run.samples):.0f} MB"))
    else:
        out.append((False, f"RSS: {len(run.samples)} period samples, need 2 or more (a longer run or a shorter --period)"))
    p99 = [r["decision_latency_p99_ms"] for r in rep["ros_per_period"] if r["decision_latency_p99_ms"] is not None]
    if p99:
        median = statistics.median(p99)
        out.append((max(p99) <= latency_flat * median,
                    f"decision latency p99 per period {min(p99):.2f}-{max(p99):.2f} ms, median {median:.2f} ms "
                    f"(bound: every period <= {latency_flat:g} x median = {latency_flat * median:.2f} ms)"))
    else:
        out.append((False, "decision latency: no decision answered"))
    out.append((not run.violations, f"state log: {len(run.violations)} invariant violations"
                + (f" (first: {run.violations[0]})" if run.violations else "")))
    return out


def print_run(run: SoakRun) -> None:
    rep = run.report or {}
    rate = f" at {run.rate:g}x" if run.mode == "realtime" else ""
    print(f"\n{run.mode}{rate}: {rep.get('controller', '?')} on {rep.get('scenario', '?')}, seed {rep.get('per_seed', [{}])[0].get('seed', '?')}, "
          f"{rep.get('duration_s', '?')} simulated s in {run.wall_s:.0f} wall s "
          f"({rep.get('sim_s_per_wall_s', float('nan')):.0f} simulated s per wall s in the sim node)")
    names = sorted({n for _, _, s in run.samples for n in s}, key=lambda n: (n != "bringup", n != "sim_node", n))
    periods = {r["period"]: r for r in rep.get("ros_per_period", [])}
    head = f"{'period':<14} {'decisions':>9} {'missed':>6} {'p99 ms':>7} " + " ".join(f"{n.split('/')[0]:>8}" for n in names)
    print(head + "   (RSS MB)")
    print("-" * len(head))
    for k, span, rss in run.samples:
        r = periods.get(k, {})
        p99 = r.get("decision_latency_p99_ms")
        print(f"{span:<14} {r.get('decisions', 0):>9} {r.get('missed_decisions', 0):>6} "
              f"{'n/a' if p99 is None else f'{p99:.2f}':>7} " + " ".join(f"{rss.get(n, float('nan')):>8.1f}" for n in names))
    if rep:
        print(f"total: {rep['decisions']} decisions, {rep['missed_decisions']} missed, latency median "
              f"{rep['decision_latency_median_ms']:.2f} ms, p99 {rep['decision_latency_p99_ms']:.2f} ms, "
              f"{rep['per_seed'][0]['completed']} trips completed, ATT {rep['att_s']:.1f} s")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python bench/soak.py", description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="corridor.yaml")
    ap.add_argument("--controller", default=None, choices=NODE_CONTROLLERS,
                    help="default: bringup's (the shipped policy)")
    ap.add_argument("--policy", default=None, metavar="DIR")
    ap.add_argument("--scenario", default="day")
    ap.add_argument("--begin", default=None, metavar="HH:MM")
    ap.add_argument("--duration", type=int, default=None, metavar="S", help="default: the scenario's window")
    ap.add_argument("--modes", default="lockstep,realtime", help="comma-separated: lockstep, realtime")
    ap.add_argument("--rate", type=float, default=100.0, help="realtime: simulated s per wall s (default 100)")
    ap.add_argument("--period", type=int, default=3600, metavar="S",
                    help="simulated s between samples (default 3600: per hour)")
    ap.add_argument("--rss-bound-mb", type=float, default=RSS_BOUND_MB)
    ap.add_argument("--latency-flat", type=float, default=LATENCY_FLAT)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--plan-timeout", type=float, default=None, metavar="S",
                    help="bringup's --plan-timeout (lockstep: wall s before a due plan counts as missed)")
    ap.add_argument("--out", default=None, metavar="DIR", help="keep reports, logs and state logs here")
    args = ap.parse_args(argv)
    modes = [m for m in args.modes.split(",") if m]
    try:
        bad = [m for m in modes if m not in ("lockstep", "realtime")]
        if bad or not modes:
            raise ConfigError(f"--modes {args.modes!r}: expected lockstep and/or realtime, comma-separated")
        for name, value, ok in (("--rate", args.rate, args.rate > 0), ("--period", args.period, args.period >= 1),
                                ("--rss-bound-mb", args.rss_bound_mb, args.rss_bound_mb >= 0),
                                ("--latency-flat", args.latency_flat, args.latency_flat >= 1)):
            if not ok:
                raise ConfigError(f"{name} = {value}: out of range")
        cfg = load_config(args.config)
        cfg.window(cfg.scenario(args.scenario), args.begin, args.duration)
        load_network(cfg)          # build once before the runs
    except ConfigError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="tsc-soak-"))
    out.mkdir(parents=True, exist_ok=True)
    ok = True
    for mode in modes:
        run = run_mode(args, mode, out)
        print_run(run)
        for holds, text in checks(run, args.rss_bound_mb, args.latency_flat):
            ok &= holds
            print(f"  [{'ok' if holds else 'FAIL'}] {text}")
        if run.code != 0:
            print("\n".join(run.tail))
    print(f"\nsoak {'passed' if ok else 'FAILED'}; reports, logs and state logs in {out}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
