"""Lockstep ROS speed against the offline core, and decision latency, in one run.

    python bench/ros_speed.py [--controller fixed|maxpressure|rl] [--policy DIR] [--scenario peak]
        [--duration S] [--seed S] [--repeats N] [--recorder] [--controllers-per-process N[,M...]]
        [--frames every_second[,decisions]]

Offline: `trainer.evaluate.run_episode` in this process. ROS: `python -m tsc_ros.bringup ...
--mode lockstep` as a subprocess (sim node + one controller process per intersection, loopback
DDS from tsc_ros.ros_environment on an isolated domain), whose report gives the sim node's simulated
seconds per wall second (wall time from building the episode to closing SUMO, the span
run_episode covers; the wait for the controllers to come up is excluded) and the decision
latency (a frame with a decision due published -> the plan's arrival at the sim node), split into
its stages from the nodes' timing logs (bringup --timing-log; tsc_ros.latency).
Runs alternate (offline, ROS, offline, ROS, ..., offline) so that machine load hits both alike;
each ROS run is compared with the mean of the offline runs either side of it, as measured and
with the pair's time inside SUMO's own step shared (bench/stepclock.py: SUMO does the same work
on both sides, and the machine's speed moves it by tens of percent from run to run; the sim
node's report gives its step time, sim_node.simulation.process_step_wall_s the offline one's).

`--recorder`: each ROS run is followed by the same run with ``--record`` (sim_node.recorder
writing every topic into an MCAP bag), and the recorder's cost is reported as the ratio of the
recorded run's speed to the plain run's beside it (target >= 0.9: at most 10 % slower).

`--controllers-per-process 1,5` and `--frames every_second,decisions` (bringup's options of those
names: the controller nodes of N intersections in one process; frames every second or only at
the seconds a decision is due): each repeat runs one ROS run per combination of the values, each
between two offline runs, so their ratios are measured side by side.

`--controller rl` runs the shipped policy (or `--policy DIR`) with the local actuation it was
trained with, on both sides.

Targets (the speed issue's): ratio ROS / offline >= 0.8, p99 latency <= 2 ms, worst <= 20 ms. Exit status 1 if a ROS run's metrics
differ from the offline ones (the lockstep promise), else 0; the targets are reported, not
enforced, since they depend on the machine.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from sim_node.config import load_config
from sim_node.metrics import METRIC_KEYS
from sim_node.network import load_network
from trainer.evaluate import EpisodeSpec, run_episode
from tsc_ros.latency import STAGES, decision_stages, slowest_decision, stage_summary
from tsc_ros.plans import NODE_CONTROLLERS, run_actuation

from stepclock import StepClock, shared_step_ratio    # bench/ is on sys.path

REPOSITORY = Path(__file__).resolve().parent.parent
RATIO_TARGET = 0.8          # the speed issue's targets: lockstep at 0.8 of the offline core,
P99_TARGET_MS = 2.0         # decision latency p99 <= 2 ms and never above 20 ms
MAX_TARGET_MS = 20.0
RECORDER_TARGET = 0.9


def offline_run(spec: EpisodeSpec, steps: StepClock) -> tuple[dict, tuple[float, float]]:
    """(the metrics, (wall s inside SUMO's step, wall s in all))."""
    inside, start = steps.inside_s, time.perf_counter()
    metrics = run_episode(spec)
    return metrics, (steps.inside_s - inside, time.perf_counter() - start)


def ros_run(spec: EpisodeSpec, policy: str | None, out_dir: Path, k: int, record: bool = False,
            per_process: int = 1, frames: str = "every_second") -> dict:
    name = f"ros_{k}_{per_process}_{frames}{'_rec' if record else ''}"
    report = out_dir / f"{name}.json"
    argv = [sys.executable, "-m", "tsc_ros.bringup", spec.config, "--controller", spec.controller,
            "--scenario", spec.scenario, "--seed", str(spec.seed), "--duration", str(spec.duration_s),
            "--mode", "lockstep", "--report", str(report), "--metrics-period", "0",
            "--controllers-per-process", str(per_process), "--frames", frames]
    if policy:
        argv += ["--policy", policy]
    if record:
        argv += ["--record", str(out_dir / f"{name}.mcap")]
    else:            # where each decision's latency went (tsc_ros.latency)
        timing = out_dir / f"{name}_timing"
        timing.mkdir()
        argv += ["--timing-log", str(timing)]
    log = out_dir / f"{name}.log"
    with open(log, "w") as out:
        code = subprocess.run(argv, cwd=REPOSITORY, stdout=out, stderr=subprocess.STDOUT,
                              timeout=60 + spec.duration_s, env=os.environ.copy()).returncode
    if code != 0:
        sys.exit(f"bringup failed with status {code}; its output:\n{log.read_text()}")
    result = json.loads(report.read_text())
    if not record:
        stages = decision_stages(timing)
        result["stages_ms"], result["staged_decisions"] = stage_summary(stages), stages["total"].size
        result["slowest_ms"] = slowest_decision(stages)
    return result


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python bench/ros_speed.py", description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="corridor.yaml")
    ap.add_argument("--controller", default="fixed", choices=NODE_CONTROLLERS)
    ap.add_argument("--policy", default=None, metavar="DIR", help="rl: the policy (default: the shipped one)")
    ap.add_argument("--scenario", default="peak")
    ap.add_argument("--duration", type=int, default=900, metavar="S")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=2, help="ROS runs (default 2)")
    ap.add_argument("--recorder", action="store_true", help="also measure each ROS run with --record")
    ap.add_argument("--controllers-per-process", default="1", metavar="N[,M...]",
                    help="bringup's option; several values: one ROS run of each per repeat (default 1)")
    ap.add_argument("--frames", default="every_second", metavar="F[,G]",
                    help="bringup's option (every_second, decisions); both: one ROS run of each per repeat")
    args = ap.parse_args(argv)
    frame_modes = args.frames.split(",")
    if not set(frame_modes) <= {"every_second", "decisions"}:
        ap.error(f"--frames {args.frames!r}: expected every_second, decisions or both")
    try:
        per_process = [int(v) for v in args.controllers_per_process.split(",")]
    except ValueError:
        ap.error(f"--controllers-per-process {args.controllers_per_process!r}: expected integers such as 1,5")
    if min(per_process) < 1:
        ap.error(f"--controllers-per-process {args.controllers_per_process!r}: each value must be at least 1")
    cfg = load_config(args.config)
    network = load_network(cfg)    # build once, so neither side pays netconvert
    actuation = ()
    if args.controller == "rl":    # the shipped policy unless --policy; it runs with its training's actuation
        from sim_node.config import DEFAULT_POLICY_DIR
        from tsc_ros.rl_decision import load_policy_for
        args.policy = args.policy or str(DEFAULT_POLICY_DIR)
        actuation = run_actuation("rl", None, load_policy_for(network, args.policy).actuation)
    spec = EpisodeSpec(str(cfg.path), args.controller, args.scenario, args.seed, args.duration, policy=args.policy,
                       actuation=actuation)
    offline, ros, recorded, identical = [], [], [], True     # offline: (step wall s, wall s) per run
    steps = StepClock()
    with tempfile.TemporaryDirectory(prefix="tsc-ros-speed-") as tmp:
        reference, split = offline_run(spec, steps)
        offline.append(split)
        for k, frames in ((k, f) for _ in range(args.repeats) for k in per_process for f in frame_modes):
            report = ros_run(spec, args.policy, Path(tmp), len(ros), per_process=k, frames=frames)
            report["per_process"] = k
            ros.append(report)
            if args.recorder:
                recorded.append(ros_run(spec, args.policy, Path(tmp), len(ros) - 1, record=True, per_process=k,
                                        frames=frames))
                if recorded[-1]["per_seed"][0] != report["per_seed"][0]:
                    identical = False
                    print(f"ROS run {len(ros) - 1} with --record: metrics differ from the run without")
            metrics, split = offline_run(spec, steps)
            offline.append(split)
            differs = {key: (reference[key], report["per_seed"][0][key]) for key in (*METRIC_KEYS, "decisions")
                       if reference[key] != report["per_seed"][0][key]}
            if differs or metrics != reference:
                identical = False
                print(f"ROS run {len(ros) - 1}: metrics differ from offline: {differs}")
    print(f"{args.controller} on {args.scenario}, seed {args.seed}, {args.duration} simulated s; "
          f"offline and lockstep ROS alternating")
    print(f"{'run':<5} {'per proc':>8} {'frames':>12} {'offline sim s/wall s':>21} {'ROS sim s/wall s':>17} {'ratio':>6} "
          f"{'latency median ms':>18} {'p99 ms':>7} {'max ms':>7} {'decisions':>9} {'missed':>6}")
    # each ROS run against the two offline runs either side of it: their mean speed, and their
    # mean (step wall s, wall s)
    base = [(args.duration / a[1] + args.duration / b[1]) / 2 for a, b in zip(offline, offline[1:])]
    around = [((a[0] + b[0]) / 2, (a[1] + b[1]) / 2) for a, b in zip(offline, offline[1:])]
    ratios, shared, p99s, maxes = {}, {}, {}, {}
    for k, report in enumerate(ros):
        ratio = report["sim_s_per_wall_s"] / base[k]
        n = report["per_process"], report["frames"]
        ratios.setdefault(n, []).append(ratio)
        shared.setdefault(n, []).append(shared_step_ratio((report["wall_split_s"]["sumo_step"], report["wall_s"]),
                                                          around[k]))
        p99s.setdefault(n, []).append(report["decision_latency_p99_ms"])
        maxes.setdefault(n, []).append(report["decision_latency_max_ms"])
        print(f"{k:<5} {n[0]:>8} {n[1]:>12} {base[k]:>21.0f} {report['sim_s_per_wall_s']:>17.0f} {ratio:>6.2f} "
              f"{report['decision_latency_median_ms']:>18.2f} {report['decision_latency_p99_ms']:>7.2f} "
              f"{report['decision_latency_max_ms']:>7.2f} {report['decision_latency_count']:>9} "
              f"{report['missed_decisions']:>6}")
    print("where the sim node's wall time went (s):")
    print(f"{'run':<5} {'simulate':>9} {'(SUMO step)':>12} {'publish':>8} {'wait':>7} {'offline episode':>16} "
          f"{'(SUMO step)':>12}")
    for k, report in enumerate(ros):
        split = report["wall_split_s"]
        print(f"{k:<5} {split['simulate']:>9.2f} {split['sumo_step']:>12.2f} {split['publish']:>8.2f} "
              f"{split['wait']:>7.2f} {args.duration / base[k]:>16.2f} {around[k][0]:>12.2f}")
    print("where the decision latency went (ms, median / p99; tsc_ros.latency: deliver = frame out -> "
          "controller callback, answer = the controller's work, take = plan out -> the sim node takes it):")
    print(f"{'run':<5} " + " ".join(f"{stage:>15}" for stage in STAGES) + f" {'decisions':>9}")
    for k, report in enumerate(ros):
        stages = report["stages_ms"]
        print(f"{k:<5} " + " ".join(f"{stages[s][0]:>7.2f} / {stages[s][1]:>5.2f}" if s in stages else f"{'-':>15}"
                                    for s in STAGES) + f" {report['staged_decisions']:>9}")
    print("the slowest decision of each run, by stage (ms):")
    print(f"{'run':<5} " + " ".join(f"{stage:>9}" for stage in STAGES))
    for k, report in enumerate(ros):
        slowest = report["slowest_ms"]
        print(f"{k:<5} " + " ".join(f"{slowest[s]:>9.2f}" if s in slowest else f"{'-':>9}" for s in STAGES))
    if recorded:
        print(f"{'run':<5} {'ROS sim s/wall s':>17} {'with --record':>14} {'ratio':>6}")
        overheads = []
        for k, (plain, rec) in enumerate(zip(ros, recorded)):
            overheads.append(rec["sim_s_per_wall_s"] / plain["sim_s_per_wall_s"])
            print(f"{k:<5} {plain['sim_s_per_wall_s']:>17.0f} {rec['sim_s_per_wall_s']:>14.0f} {overheads[-1]:>6.2f}")
        overhead = statistics.median(overheads)
        print(f"recorder: median ratio with/without --record {overhead:.2f} (target >= {RECORDER_TARGET}: "
              f"{'met' if overhead >= RECORDER_TARGET else 'NOT met'})")
    for n in ((k, f) for k in per_process for f in frame_modes):
        ratio, p99, worst = statistics.median(ratios[n]), statistics.median(p99s[n]), max(maxes[n])
        same = statistics.median(shared[n])
        print(f"{n[0]} controller(s) per process, frames {n[1]}: median ratio {ratio:.2f} (target >= {RATIO_TARGET}: "
              f"{'met' if ratio >= RATIO_TARGET else 'NOT met'}; with each pair's SUMO step time shared "
              f"{same:.2f}: {'met' if same >= RATIO_TARGET else 'NOT met'}); median p99 latency {p99:.2f} ms (target <= "
              f"{P99_TARGET_MS:g} ms: {'met' if p99 <= P99_TARGET_MS else 'NOT met'}); worst latency {worst:.2f} ms "
              f"(target <= {MAX_TARGET_MS:g} ms: {'met' if worst <= MAX_TARGET_MS else 'NOT met'})")
    print(f"metrics {'identical to offline' if identical else 'DIFFER from offline'}")
    return 0 if identical else 1


if __name__ == "__main__":
    sys.exit(main())
