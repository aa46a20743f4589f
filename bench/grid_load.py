"""Load test: the 5 x 5 grid (params/grid5x5.yaml, 25 signals) in lockstep through ROS.

    python bench/grid_load.py [--duration 3600] [--controller fixed|maxpressure] [--no-pin]
        [--plan-timeout S] [--controllers-per-process N] [--frames every_second|decisions] [--json PATH|-]

Runs `python -m tsc_ros.bringup grid5x5.yaml --mode lockstep` as a subprocess: the sim node plus
25 controller processes, 27 DDS participants on one loopback domain (bringup is one: it drives the
controllers' lifecycle) (tsc_ros.ros_environment; bringup
picks an isolated domain). `--controllers-per-process N` is bringup's option: the 25 controller
nodes in ceil(25 / N) processes, one DDS participant each; `--frames decisions` is bringup's too
(frames only at the seconds a decision is due). Then checks the sim node's state log with the invariant checker and
prints: simulated seconds per wall second (the sim node's figure: simulated time over the wall
time from building the episode to closing SUMO, handshake excluded; and end to end: over the
whole bringup run, start-up included), decisions and missed decisions, plan timeouts, decision
latency and its stages (bringup --timing-log, tsc_ros.latency), invariant violations, and the participant count against the Fast DDS profile's
maxInitialPeersRange (a participant only announces itself to that many participant ids).

Beside it, in the same run, the offline core (`trainer.evaluate.run_episode`) simulates the same
grid, controller, scenario, seed and duration, once before bringup and once after (the median
of the two); printed: the sim node's simulated s per wall s over the core's, against the speed
issue's target of 0.5 (also with the time inside SUMO's own step shared: bench/stepclock.py), and the decision latency p99 against its target of 5 ms (the targets are
reported, not enforced). `--no-offline` skips the core's runs.

Exit status 0 when bringup exits 0 with no missed decision and no invariant violation, else 1.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ElementTree
from pathlib import Path

REPOSITORY = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPOSITORY))

from sim_node.config import load_config            # noqa: E402
from sim_node.invariants import check_state_log    # noqa: E402
from sim_node.network import load_network          # noqa: E402
from sim_node.metrics import write_json  # noqa: E402
from trainer.evaluate import EpisodeSpec, run_episode   # noqa: E402
from tsc_ros.latency import decision_stages, slowest_decision, stage_summary# noqa: E402
from tsc_ros.plans import NODE_CONTROLLERS# noqa: E402
from tsc_ros.ros_environment import FASTDDS_PROFILE# noqa: E402

from stepclock import StepClock, shared_step_ratio    # noqa: E402  (bench/ is on sys.path)

RATIO_TARGET = 0.5       # the speed issue's: lockstep through ROS at half the offline core's pace
P99_TARGET_MS = 5.0


def peers_range() -> int:
    ns = {"dds": "http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"}
    node = ElementTree.parse(FASTDDS_PROFILE).getroot().find(".//dds:maxInitialPeersRange", ns)
    return int(node.text) if node is not None else 4      # Fast DDS default


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python bench/grid_load.py", description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="grid5x5.yaml")
    ap.add_argument("--controller", default="fixed", choices=[c for c in NODE_CONTROLLERS if c != "rl"])   # no policy for the grid
    ap.add_argument("--scenario", default="peak")
    ap.add_argument("--duration", type=int, default=3600, metavar="S", help="simulated seconds (default 3600)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--plan-timeout", type=float, default=2.0, metavar="S")
    ap.add_argument("--pin", action=argparse.BooleanOptionalAction, default=True,
                    help="passed to bringup (sim node on a CPU of its own)")
    ap.add_argument("--controllers-per-process", type=int, default=1, metavar="N",
                    help="passed to bringup (controller nodes per process; default 1)")
    ap.add_argument("--frames", default="every_second", choices=("every_second", "decisions"),
                    help="passed to bringup (default every_second)")
    ap.add_argument("--keep", default=None, metavar="DIR", help="keep the log, report and state log here")
    ap.add_argument("--json", default=None, metavar="PATH|-", help="also write the figures as JSON")
    ap.add_argument("--offline", action=argparse.BooleanOptionalAction, default=True,
                    help="run the offline core on the same grid before and after bringup (default on)")
    args = ap.parse_args(argv)

    cfg = load_config(args.config)
    network = load_network(cfg)                 # build once, so no node pays netgenerate
    n_signals = len(network.layouts)
    if args.controllers_per_process < 1:
        ap.error(f"--controllers-per-process {args.controllers_per_process}: must be at least 1")
    # the controller processes, the sim node and bringup (their lifecycle manager)
    participants = -(-n_signals // args.controllers_per_process) + 2
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="tsc-grid-load-"))
    work.mkdir(parents=True, exist_ok=True)
    report_path, state_log, log_path = work / "report.json", work / "state.log", work / "bringup.log"
    timing = work / "timing"        # where each decision's latency went (tsc_ros.latency)
    timing.mkdir(exist_ok=True)
    argv_bringup = [sys.executable, "-m", "tsc_ros.bringup", str(cfg.path), "--controller", args.controller,
                    "--scenario", args.scenario, "--seed", str(args.seed), "--duration", str(args.duration),
                    "--mode", "lockstep", "--plan-timeout", str(args.plan_timeout), "--metrics-period", "0",
                    "--handshake-timeout", "120", "--report", str(report_path), "--state-log", str(state_log),
                    "--pin" if args.pin else "--no-pin", "--controllers-per-process", str(args.controllers_per_process),
                    "--frames", args.frames, "--timing-log", str(timing)]
    spec = EpisodeSpec(str(cfg.path), args.controller, args.scenario, args.seed, args.duration)

    steps = StepClock()
    offline_split = []        # (wall s inside SUMO's step, wall s) per offline run

    def offline_run() -> None:
        inside, began = steps.inside_s, time.perf_counter()
        run_episode(spec)
        offline_split.append((steps.inside_s - inside, time.perf_counter() - began))

    if args.offline:
        offline_run()
    start = time.perf_counter()
    with open(log_path, "w") as log:
        try:
            code = subprocess.run(argv_bringup, cwd=REPOSITORY, stdout=log, stderr=subprocess.STDOUT,
                                  stdin=subprocess.DEVNULL, timeout=180 + 2 * args.duration,
                                  env=os.environ.copy()).returncode
        except subprocess.TimeoutExpired:
            code = None
    wall_s = time.perf_counter() - start
    if code != 0 or not report_path.is_file():
        print(f"bringup {'timed out' if code is None else f'exited with status {code}'}; its output "
              f"({log_path}):\n{log_path.read_text()[-4000:]}", file=sys.stderr)
        return 1
    report = json.loads(report_path.read_text())
    if args.offline:
        offline_run()
    offline = [args.duration / wall for _, wall in offline_split]
    violations = check_state_log(state_log, network.layouts)
    started = "started sim_node and 25" in log_path.read_text() if n_signals == 25 else None
    figures = {
        "config": str(cfg.path), "signals": n_signals, "processes": participants - 1,
        "dds_participants": participants, "max_initial_peers_range": peers_range(),
        "controller": args.controller, "duration_s": args.duration, "pin": args.pin,
        "controllers_per_process": args.controllers_per_process, "frames": args.frames,
        "frames_published": report["frames_published"],
        "sim_s_per_wall_s": report["sim_s_per_wall_s"], "sim_node_wall_s": report["wall_s"],
        "handshake_s": report["handshake_s"],
        "end_to_end_sim_s_per_wall_s": args.duration / wall_s, "bringup_wall_s": wall_s,
        "decisions": report["decisions"], "missed_decisions": report["missed_decisions"],
        "plan_timeouts": report["plan_timeouts"], "rejected_plans": report["rejected_plans"],
        "decision_latency_median_ms": report["decision_latency_median_ms"],
        "decision_latency_p99_ms": report["decision_latency_p99_ms"],
        "decision_latency_max_ms": report["decision_latency_max_ms"],
        "invariant_violations": len(violations), "completed": report["completed"],
        "att_s": report["att_s"], "work_dir": str(work),
    }
    if offline:
        core = sorted(offline)[len(offline) // 2] if len(offline) % 2 else sum(offline) / len(offline)
        reference = tuple(sum(v) / len(offline_split) for v in zip(*offline_split))
        figures.update({"offline_sim_s_per_wall_s": core, "offline_runs": offline,
                        "ratio_sim_node_to_offline": report["sim_s_per_wall_s"] / core,
                        "ratio_with_sumo_step_shared": shared_step_ratio(
                            (report["wall_split_s"]["sumo_step"], report["wall_s"]), reference)})
    print(f"{cfg.name}: {n_signals} signals, {participants - 1} node processes and bringup: {participants} DDS participants (the profile "
          f"announces to {figures['max_initial_peers_range']} participant ids), {args.controller}, lockstep, "
          f"{args.duration} simulated s, pin {'on' if args.pin else 'off'}, "
          f"{args.controllers_per_process} controller node(s) per process, frames {args.frames} "
          f"({report['frames_published']} published)")
    print(f"simulated s per wall s: {report['sim_s_per_wall_s']:.1f} (sim node, handshake excluded; "
          f"{report['wall_s']:.1f} wall s), {args.duration / wall_s:.1f} end to end ({wall_s:.1f} wall s incl. "
          f"start-up and a {report['handshake_s']:.1f} s handshake)")
    print(f"decisions {report['decisions']}, missed {report['missed_decisions']}, plan timeouts "
          f"{report['plan_timeouts']}, decision latency median {report['decision_latency_median_ms']:.2f} ms, "
          f"p99 {report['decision_latency_p99_ms']:.2f} ms, max {report['decision_latency_max_ms']:.2f} ms")
    per_decision = decision_stages(timing)
    stages = stage_summary(per_decision)
    figures["latency_stages_ms"] = {stage: {"median": median, "p99": p99} for stage, (median, p99) in stages.items()}
    figures["slowest_decision_ms"] = slowest = slowest_decision(per_decision)
    print("where the decision latency went (tsc_ros.latency), median / p99 ms: " + ", ".join(
        f"{stage} {median:.2f} / {p99:.2f}" for stage, (median, p99) in stages.items()))
    print("the slowest decision, by stage (ms): " + ", ".join(f"{stage} {v:.2f}" for stage, v in slowest.items()))
    p99 = report["decision_latency_p99_ms"]
    if offline:
        ratio = figures["ratio_sim_node_to_offline"]
        print(f"offline core on the same grid: {figures['offline_sim_s_per_wall_s']:.1f} simulated s per wall s "
              f"(before and after bringup: {', '.join(f'{v:.1f}' for v in offline)}); sim node / offline core "
              f"{ratio:.2f} (target >= {RATIO_TARGET:g}: {'met' if ratio >= RATIO_TARGET else 'NOT met'}); with the "
              f"SUMO step time shared with the offline runs' mean {figures['ratio_with_sumo_step_shared']:.2f}")
    print(f"decision latency p99 {p99:.2f} ms (target <= {P99_TARGET_MS:g} ms: "
          f"{'met' if p99 <= P99_TARGET_MS else 'NOT met'})")
    print(f"invariant violations: {len(violations)}")
    for line in violations[:20]:
        print(f"  {line}")
    if args.json:
        write_json(args.json, figures)
    ok = (report["missed_decisions"] == 0 and not violations and started is not False
          and participants <= figures["max_initial_peers_range"])
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
