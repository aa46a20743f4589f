"""Training rollout speed beside the bare simulation core, or per backend and worker count,
measured in the same run.

    python bench/train_speed.py [--duration S] [--repeats N] [--scope neighbor] [--algo mappo]
        [--reward detector|approach] [--critic-state frames|approach] [--action-mask none|aliases]
        [--critic-time] [--actuation gap_out,skip,presence] [--traffic same|sampled]
    python bench/train_speed.py --backend local ray --workers 1 2 [--episodes-per-worker K] [...]

A training rollout is `trainer.train.run_rollout`: the PettingZoo env over the core, every
agent's observation and the critic state built at each decision, torch sampling and values,
transitions recorded. The bare core is `trainer.evaluate.run_episode` with the fixed-time
controller on the same scenario, with the same local actuation (`--actuation`, the shipped
recipe's is gap_out,skip,presence; default none). With `--traffic same` (default) both simulate
the same traffic, so the ratio is the rollout's own overhead: the env runs static turning ratios
and the actor, untrained with the keep prior of `--init-keep-prob 0.5`, acts greedily (every
decision keeps the green, as fixed time does); the trips printed for both must match. With
`--traffic sampled` the rollout samples its actions and trains on randomized turning ratios, as a
training run's first episodes do (its random greens congest the corridor, so SUMO simulates more
vehicles than the core). Runs alternate (rollout, core, rollout, core, ...) in this one
process, so machine load hits both alike. Printed: agent decisions per wall second and
simulated seconds per wall second (median over repeats), and the rollout / core ratio (the median
of each repeat's rollout over the core run right after it) against the target of 0.85, in wall
time and in this process's CPU time (which machine load from other processes does not inflate);
then the wall time each run spent outside SUMO's step (the core times its step:
sim_node.simulation.process_step_wall_s) and, with `--traffic same`, the ratio with each pair's step time set to the pair's mean:
SUMO does the same work in both runs of a pair, so this takes out the machine's speed changes
between them and leaves what the rollout adds.

With --backend: rollout throughput of trainer.train's rollout workers (`trainer.train.rollout_pool`,
the pool a training run uses) per backend and worker count. Each measurement is one `map` of
K episodes per worker with the same weights, timed from submission to the last result, on a pool
built beforehand (its start-up is not in the figure); the measurements alternate (every worker
count and backend once per repeat) so machine load hits all alike, and the same episode seeds
run on every backend, whose results must be identical. The local Ray (this machine's cores) is
started once; its start-up is printed apart. Printed: simulated s per wall s (median over
repeats), the Ray backend's overhead against local at each worker count, and each backend's
scaling from the fewest to the most workers.
"""
from __future__ import annotations

import argparse
import contextlib
import os
import statistics
import time

import numpy as np
import torch

from sim_node.config import load_config
from trainer.cluster import BACKENDS, ray_session
from trainer.env import ACTION_MASKS, CRITIC_STATES, REWARDS, NetworkEnv, EnvConfig
from trainer.evaluate import EpisodeSpec, run_episode
from trainer.mappo import PPOConfig, build_models
from trainer.train import _worker_rollout, episode_seed, rollout_pool, run_rollout, set_keep_prior
from tsc_ros.plans import parse_actuation

from stepclock import StepClock, shared_step_ratio    # bench/ is on sys.path


ROLLOUT_TARGET = 0.85     # the speed issue's: a rollout at 0.85 of the offline core or better


def _pid_after(seconds: float) -> int:
    time.sleep(seconds)
    return os.getpid()


def wait_for_workers(pool, workers: int) -> None:
    """Until every worker has started and built its simulation (a process pool's workers start in
    the background; Ray actors are ready when the pool returns): tasks that each hold a worker
    for a moment, until they have run in `workers` different processes."""
    seen: set[int] = set()
    for _ in range(600):
        seen |= set(pool.map(_pid_after, [0.1] * workers))
        if len(seen) >= workers:
            return
    raise RuntimeError(f"only {len(seen)} of {workers} workers started")


def compare_backends(args, env_config: EnvConfig, ppo: PPOConfig, actor, critic) -> None:
    weights = (actor.state_dict(), critic.state_dict())
    speed = {(b, w): [] for b in args.backend for w in args.workers}
    ray_start_s = None
    with contextlib.ExitStack() as stack:
        if "ray" in args.backend:
            started = time.perf_counter()
            stack.enter_context(ray_session())
            ray_start_s = time.perf_counter() - started
        for k in range(args.repeats):
            for w in args.workers:
                episodes = range(1000 * k + 100 * w, 1000 * k + 100 * w + w * args.episodes_per_worker)
                tasks = [(e, 0, *weights) for e in episodes]
                returns = {}
                for backend in args.backend:
                    with rollout_pool(backend, w, (env_config, ppo, args.critic_time, "queue")) as pool:
                        wait_for_workers(pool, w)
                        started = time.perf_counter()
                        results = pool.map(_worker_rollout, tasks)
                        wall = time.perf_counter() - started
                    speed[backend, w].append(sum(r.sim_s for r in results) / wall)
                    returns[backend] = [r.episode_return for r in results]
                    print(f"repeat {k}: {backend:<5} {w} worker(s), {len(tasks)} episodes in {wall:6.1f} s: "
                          f"{speed[backend, w][-1]:6.0f} sim-s/s", flush=True)
                assert len({tuple(v) for v in returns.values()}) == 1, f"backends disagree: {returns}"
    median = {key: statistics.median(v) for key, v in speed.items()}
    print(f"\nrollout throughput, simulated s per wall s (median of {args.repeats}), {args.duration} s peak episodes, "
          f"{args.episodes_per_worker} per worker per measurement, {ppo.algo}/{args.scope}; same results on every "
          f"backend")
    print(f"{'workers':>7}  " + "  ".join(f"{b:>8}" for b in args.backend)
          + ("   ray overhead vs local" if set(BACKENDS) <= set(args.backend) else ""))
    for w in args.workers:
        line = f"{w:>7}  " + "  ".join(f"{median[b, w]:8.0f}" for b in args.backend)
        if set(BACKENDS) <= set(args.backend):
            line += f"   {100 * (median['local', w] / median['ray', w] - 1):+6.1f} % wall time"
        print(line)
    lo, hi = min(args.workers), max(args.workers)
    if hi > lo:
        print(f"scaling {lo} -> {hi} workers: " + ", ".join(f"{b} x{median[b, hi] / median[b, lo]:.2f}"
                                                          for b in args.backend))
    if ray_start_s is not None:
        print(f"local Ray start-up (not in the figures): {ray_start_s:.1f} s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("config", nargs="?", default="corridor.yaml")
    ap.add_argument("--duration", type=int, default=3600, metavar="S")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--scope", default="neighbor")
    ap.add_argument("--algo", default="mappo")
    ap.add_argument("--reward", choices=REWARDS, default="detector")
    ap.add_argument("--critic-state", choices=CRITIC_STATES, default="frames")
    ap.add_argument("--action-mask", choices=ACTION_MASKS, default="none")
    ap.add_argument("--critic-time", action="store_true")
    ap.add_argument("--traffic", choices=("same", "sampled"), default="same",
                    help="same: the rollout keeps every green, the core's traffic (default); sampled: "
                         "sampled actions on randomized turning ratios")
    ap.add_argument("--actuation", default="", metavar="gap_out,skip,presence",
                    help="local actuation of the signals, in the rollout and the core alike (default none)")
    ap.add_argument("--backend", nargs="+", choices=BACKENDS, default=None,
                    help="compare trainer.train's rollout workers on these backends (instead of rollout vs core)")
    ap.add_argument("--workers", nargs="+", type=int, default=[1, 2], help="with --backend: worker counts (default 1 2)")
    ap.add_argument("--episodes-per-worker", type=int, default=2, metavar="K")
    args = ap.parse_args()
    torch.set_num_threads(1)
    cfg = load_config(args.config)
    same = args.traffic == "same"
    env_config = EnvConfig(config=str(cfg.path), scenario=cfg.default_scenario, scope=args.scope,
                           turning="static" if same else "randomized", duration_s=args.duration, reward=args.reward,
                           critic_state=args.critic_state, action_mask=args.action_mask,
                           actuation=parse_actuation(args.actuation, "--actuation"))
    env = NetworkEnv(env_config)
    ppo = PPOConfig(algo=args.algo)
    actor, critic, _ = build_models(ppo, env.spec.obs_dim, env.state_dim + int(args.critic_time),
                                    len(env.possible_agents), len(env.deltas_s))
    if args.backend:
        compare_backends(args, env_config, ppo, actor, critic)
        return
    if same:
        set_keep_prior(actor, list(env.deltas_s).index(0), 0.5)
    # simulated s per wall s and per CPU s of this process, each run timed around its call
    speed = {("rollout", "wall"): [], ("rollout", "CPU"): [], ("core", "wall"): [], ("core", "CPU"): []}
    split = {"rollout": [], "core": []}       # (wall s inside SUMO's step, outside it) per run
    steps = StepClock()
    rollout_decisions = []
    for k in range(args.repeats):
        seed = episode_seed(0, k)
        wall, cpu, inside = time.perf_counter(), time.process_time(), steps.inside_s
        result = run_rollout(env, actor, critic, ppo.algo, k, seed, np.random.default_rng(k), greedy=same,
                             critic_time=args.critic_time)
        wall, cpu, inside = time.perf_counter() - wall, time.process_time() - cpu, steps.inside_s - inside
        speed["rollout", "wall"].append(result.sim_s / wall)
        speed["rollout", "CPU"].append(result.sim_s / cpu)
        split["rollout"].append((inside, wall - inside))
        rollout_decisions.append(result.decisions / wall)
        wall, cpu, inside = time.perf_counter(), time.process_time(), steps.inside_s
        core = run_episode(EpisodeSpec(str(env.cfg.path), "fixed", cfg.default_scenario, seed, args.duration,
                                       actuation=env_config.actuation))
        wall, inside = time.perf_counter() - wall, steps.inside_s - inside
        speed["core", "wall"].append(args.duration / wall)
        speed["core", "CPU"].append(args.duration / (time.process_time() - cpu))
        split["core"].append((inside, wall - inside))
        trips = (result.metrics["completed"], core["completed"])
        print(f"repeat {k}: rollout {speed['rollout', 'wall'][-1]:.0f} sim-s/s, {rollout_decisions[-1]:.1f} "
              f"decisions/s ({result.decisions} decisions, {trips[0]} trips); core (fixed) "
              f"{speed['core', 'wall'][-1]:.0f} sim-s/s ({trips[1]} trips)", flush=True)
        if same and trips[0] != trips[1]:
            raise SystemExit(f"--traffic same: the rollout moved {trips[0]} trips, the core {trips[1]}")
    print(f"\n{args.duration} s peak episodes, {args.repeats} repeats, {args.algo}/{args.scope}, reward {args.reward}, "
          f"critic state {args.critic_state}{' + time' if args.critic_time else ''}, mask {args.action_mask}, "
          f"actuation {args.actuation or 'none'}, traffic {args.traffic}, one process")
    print(f"training rollout : {statistics.median(speed['rollout', 'wall']):8.0f} simulated s per wall s   "
          f"{statistics.median(rollout_decisions):7.1f} agent decisions per wall s")
    print(f"bare core (fixed): {statistics.median(speed['core', 'wall']):8.0f} simulated s per wall s")
    # wall time counts what other processes take from this one on a shared machine; CPU time
    # (the process's own, as bench/sim_speed.py's) does not, so the two ratios bracket the figure
    for unit in ("wall", "CPU"):
        pairs = [a / b for a, b in zip(speed["rollout", unit], speed["core", unit])]
        print(f"rollout / core ({unit:>4}): {statistics.median(pairs):5.2f}  (median of the paired repeats: "
              f"{', '.join(f'{x:.2f}' for x in pairs)}; target >= {ROLLOUT_TARGET})")
    # SUMO's step is the same work in both runs of a pair (--traffic same: the same trips), but the
    # machine's speed moves it by tens of percent from run to run; the time outside it is what
    # the rollout adds, and with the pair's step time shared the ratio loses that noise
    per_hour = 3600.0 / args.duration
    outside = {name: statistics.median(o for _, o in v) * per_hour for name, v in split.items()}
    print(f"outside SUMO's step, wall s per simulated hour (median): rollout {outside['rollout']:.3f}, "
          f"core {outside['core']:.3f}")
    if same:
        shared = [shared_step_ratio((ri, ri + ro), (ci, ci + co))
                  for (ri, ro), (ci, co) in zip(split["rollout"], split["core"])]
        print(f"rollout / core with each pair's SUMO step time shared: {statistics.median(shared):5.2f}  (paired: "
              f"{', '.join(f'{x:.2f}' for x in shared)}; target >= {ROLLOUT_TARGET})")


if __name__ == "__main__":
    main()
