"""Training runs: rollout workers, the learner loop, logs, checkpoints and the exported policy
(`python -m trainer.train CONFIG`; its options: trainer.train_config). The defaults, the time
budget, transitions, seeds and checkpoint selection: docs/internals.md, "Training runs"."""
from __future__ import annotations

import contextlib
import csv
import math
import multiprocessing
import os
import shlex
import signal
import subprocess
import sys
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from sim_node.config import ConfigError, load_config, uncontrolled_note
from sim_node.demand import scenario_demand
from sim_node.network import load_network
from sim_node.simulation import SumoRefused
from trainer.cluster import ClusterError, ray_session
from trainer.env import EnvConfig, NetworkEnv
from trainer.stats import paired_difference
from trainer.train_config import TrainConfig, fixed_options, parse, parse_scenario_mix, resolve, resolved_options
from trainer.mappo import (Actor, AgentTransitions, PPOConfig, act, build_models,
                           critic_input, evaluate_values, export_actor, merge_trajectories,
                           numpy_actor, ppo_update, sample_actions)
from tsc_ros.plans import parse_actuation
from tsc_ros.policy import PolicyArtifactError, PolicyMismatchError, write_evaluation
from tsc_ros.rl_decision import policy_expectations

TRAIN_SEED_BASE = 1000
CHECKPOINT_FILE = "checkpoint.pt"
CSV_FILE = "training.csv"
CURVE_FILE = "learning_curve.png"
SELECTION_FILE = "selection.csv"
REPO = Path(__file__).resolve().parent.parent
WARMUP_EPISODE = 9_000      # episode index of the --obs-norm warm-up episodes (seeds 10000+...)
TEACHER_EPISODE = 8_000     # episode index of the --bc-episodes teacher episodes (seeds 9000+...)
DAGGER_EPISODE = 7_000      # episode index of the --bc-dagger episodes (seeds 8000+...)


def episode_seed(run_seed: int, episode: int) -> int:
    """SUMO / turning-ratio seed of training episode `episode` (disjoint from eval seeds 0..999)."""
    return TRAIN_SEED_BASE + 10_000 * int(run_seed) + int(episode)


def sampling_seed(run_seed: int, episode: int) -> int:
    return int(np.random.SeedSequence([int(run_seed), int(episode), 0x5A3]).generate_state(1)[0])


# =============================================================================================
# Rollout: one episode in one process (plumbing around the env; the algorithm is in mappo)
# =============================================================================================

@dataclass
class EpisodeResult:
    """What a worker sends back for one episode."""

    episode: int
    seed: int
    trajectories: list[AgentTransitions]
    metrics: dict            # tripinfo metrics of the episode (trainer.env.metrics)
    episode_return: float    # sum over agents and transitions of the env's rewards
    decisions: int           # agent decisions taken
    sim_s: float             # simulated seconds
    wall_s: float            # wall time of the rollout in the worker


def decision_inputs(env: NetworkEnv, algo: str, obs: dict, agents: list[str], critic_time: bool = False
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """(observations (B, obs_dim), agent indices (B,), the MAPPO critic's state or None for
    IPPO) of `agents` at the current step. With `critic_time` the state ends with the elapsed
    fraction of the episode (the critic may see more than the actors: the return left depends
    on the time left)."""
    index = np.array([env.possible_agents.index(a) for a in agents], dtype=np.int64)
    observations = np.stack([obs[a] for a in agents]).astype(np.float32)
    state = None
    if algo == "mappo":
        state = env.state().astype(np.float32)
        if critic_time:
            state = np.append(state, np.float32(env.sim.now_s / env.env_config.duration_s))
    return observations, index, state


def decision_masks(env: NetworkEnv, agents: list[str]) -> np.ndarray | None:
    """(B, n_actions) allowed actions of `agents` at their due decisions, or None (no masking)."""
    masks = [env.action_mask(a) for a in agents]
    return None if masks and masks[0] is None else np.stack(masks)


def teacher_label(env: NetworkEnv, rule, agent: str) -> int:
    """The action index of `rule`'s plan for `agent`'s due decision; with action masking, the
    allowed action the executor runs identically (a masked label could never be learnt)."""
    index = list(env.deltas_s).index(rule.plan(env.frames[agent]).delta_s)
    aliases = env.action_aliases(agent)
    return index if aliases is None else aliases[index]


def greedy_actions(env: NetworkEnv, actor: Actor, obs: dict, infos: dict) -> dict[str, int]:
    """The torch actor's greedy action of every agent whose decision is due."""
    due = [a for a in env.agents if infos[a]["decision_due"]]
    if not due:
        return {}
    observations, index, _ = decision_inputs(env, "ippo", obs, due)
    actions, _ = act(actor, observations, index, greedy=True, generator=None, mask=decision_masks(env, due))
    return dict(zip(due, (int(x) for x in actions)))


def run_rollout(env: NetworkEnv, actor: Actor, critic, algo: str, episode: int, seed: int,
                rng: np.random.Generator | None, greedy: bool = False, critic_time: bool = False,
                teacher: dict | None = None) -> EpisodeResult:
    """One episode with the given networks; each agent's decisions become one trajectory.
    Actions are sampled from `rng` on the numpy actor the controllers run (`numpy_actor`); the
    critic's values of every decision and of the episode's end are computed in one batch after
    the episode (the same networks throughout, so the same values as per decision).
    `teacher` (agent -> tsc_ros.baselines.DeltaRule): each decision also records the rule's
    action for its state (the behaviour-cloning anchor of `--bc-coef`)."""
    started = time.perf_counter()
    policy = numpy_actor(actor)
    obs, infos = env.reset(seed=seed)
    agents = list(env.possible_agents)
    rows = {a: {k: [] for k in ("obs", "state", "action", "log_prob", "critic_in", "reward", "duration",
                                "teacher_action", "mask")} for a in agents}
    open_reward: dict[str, float | None] = {a: None for a in agents}   # None: no open transition
    total_return, decisions = 0.0, 0
    while env.agents:
        due = [a for a in env.agents if infos[a]["decision_due"]]
        actions = {}
        if due:
            observations, index, state = decision_inputs(env, algo, obs, due, critic_time)
            masks = decision_masks(env, due)
            chosen, log_prob = sample_actions(policy, observations, index, greedy, rng, mask=masks)
            inputs = critic_input(algo, observations, None if state is None else
                                  np.tile(state, (len(due), 1)))
            for k, a in enumerate(due):
                r = rows[a]
                r["obs"].append(observations[k])
                if state is not None:
                    r["state"].append(state)
                r["action"].append(int(chosen[k]))
                if teacher is not None:
                    r["teacher_action"].append(teacher_label(env, teacher[a], a))
                if masks is not None:
                    r["mask"].append(masks[k])
                r["log_prob"].append(float(log_prob[k]))
                r["critic_in"].append(inputs[k])
                open_reward[a] = 0.0
                actions[a] = int(chosen[k])
            decisions += len(due)
        obs, rewards, _terms, truncs, infos = env.step(actions)
        for a in agents:
            if open_reward[a] is not None:
                open_reward[a] += float(rewards[a])
                if infos[a]["decision_due"] or truncs.get(a, False):
                    rows[a]["reward"].append(open_reward[a])
                    rows[a]["duration"].append(float(infos[a]["tau_s"]))
                    total_return += open_reward[a]
                    open_reward[a] = None
    sim_s = float(env.sim.now_s)
    # bootstrap: V of the observation after each agent's last transition (the episode's end)
    end_obs, end_index, end_state = decision_inputs(env, algo, obs, agents, critic_time)
    end_inputs = critic_input(algo, end_obs, None if end_state is None else
                              np.tile(end_state, (len(agents), 1)))
    counts = [len(rows[a]["critic_in"]) for a in agents]
    all_values = evaluate_values(
        critic, np.concatenate([np.stack(rows[a]["critic_in"]) for a, n in zip(agents, counts) if n] + [end_inputs]),
        np.concatenate([np.full(n, k, dtype=np.int64) for k, n in enumerate(counts) if n] + [end_index]))
    bounds = np.cumsum([0] + counts)
    last_values = all_values[bounds[-1]:]
    metrics = env.metrics()
    trajectories = []
    for k, a in enumerate(agents):
        r = rows[a]
        if not r["action"]:
            continue
        n = len(r["action"])
        done = np.zeros(n)
        if critic_time:
            # the critic knows the time left: at the hour's end the return left is 0, so the last
            # (partial) interval is terminal rather than bootstrapped from a state at time 1.0
            # that no transition ever trained V on
            done[-1] = 1.0
        trajectories.append(AgentTransitions(
            agent_index=k, obs=np.stack(r["obs"]), action=np.array(r["action"]),
            log_prob=np.array(r["log_prob"]), value=all_values[bounds[k]:bounds[k + 1]],
            reward=np.array(r["reward"]), duration=np.array(r["duration"]),
            done=done, last_value=float(last_values[k]),
            state=np.stack(r["state"]) if r["state"] else None,
            teacher_action=np.array(r["teacher_action"]) if teacher is not None else None,
            mask=np.stack(r["mask"]) if r["mask"] else None))
    return EpisodeResult(episode, seed, trajectories, metrics, total_return, decisions, sim_s,
                         time.perf_counter() - started)


def center_rewards(trajectories: list[AgentTransitions], gamma: float) -> dict[int, float]:
    """Reward centering for the semi-MDP: subtract from every second each agent's mean reward
    per second in this batch, c = sum_k r_k / sum_k w_k, i.e. r_k - c * w_k with
    w_k = sum_{i < tau_k} gamma**i = (1 - gamma**tau_k) / (1 - gamma).

    Why: the action sets the length tau of the agent's own next interval, so with uncentred
    (all negative) rewards a shorter interval looks better by its missing seconds of cost and
    worse by gamma**tau times a large negative value; the two nearly cancel and the critic's
    error decides, which drove the default run to minimum greens everywhere. An episode has a
    fixed length, so a constant per second changes every policy's return by the same amount
    from any state and time: the optimal policy is unchanged. Modifies the trajectories in
    place; returns c per agent index (reward units per second, for the logs)."""
    weights = {id(t): (1.0 - gamma ** t.duration) / (1.0 - gamma) if gamma < 1 else t.duration
               for t in trajectories}
    centres = {}
    for agent in sorted({t.agent_index for t in trajectories}):
        mine = [t for t in trajectories if t.agent_index == agent]
        centres[agent] = float(sum(t.reward.sum() for t in mine) / sum(weights[id(t)].sum() for t in mine))
        for t in mine:
            t.reward = t.reward - centres[agent] * weights[id(t)]
    return centres


# -- worker processes -------------------------------------------------------------------------
_WORKER: dict = {}


def teacher_rules(env: NetworkEnv, rule: str) -> dict:
    """agent -> the reference Delta-t rule `rule` (tsc_ros.baselines.DeltaRule) of its layout."""
    from tsc_ros.baselines import DeltaRule

    return {a: DeltaRule(env.layouts[a], rule, action_set=env.env_config.action_set) for a in env.possible_agents}


def _init_worker(env_config: EnvConfig, ppo: PPOConfig, critic_time: bool = False, rule: str = "queue") -> None:
    torch.set_num_threads(1)
    env = NetworkEnv(env_config)
    actor, critic, _ = build_models(ppo, env.spec.obs_dim, env.state_dim + int(critic_time),
                                    len(env.possible_agents), len(env.deltas_s))
    _WORKER.update(env=env, actor=actor, critic=critic, ppo=ppo, critic_time=critic_time,
                   teacher=teacher_rules(env, rule) if ppo.bc_coef > 0 else None)


class InProcessRollouts:
    """`--workers 1`: the rollouts run in this process (no pool to start); same interface as the
    pool's `map`, same worker state, so results are identical to a one-worker pool."""

    def __init__(self, env_config: EnvConfig, ppo: PPOConfig, critic_time: bool = False,
                 rule: str = "queue") -> None:
        _init_worker(env_config, ppo, critic_time, rule)

    def map(self, fn, tasks, chunksize: int = 1) -> list:
        return [fn(task) for task in tasks]

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        _WORKER.pop("env").close()
        _WORKER.clear()


def rollout_pool(backend: str, workers: int, init_args: tuple):
    """The run's rollout workers, one interface (`map(fn, tasks)` in task order, a context
    manager) on either backend: local, a pool of spawned processes (`--workers 1`: this
    process); ray, Ray actors (trainer.cluster, inside a trainer.cluster.ray_session). Every
    worker holds the state `_init_worker(*init_args)` builds and runs the same task functions."""
    if backend == "ray":
        from trainer.cluster import RayRollouts

        return RayRollouts(workers, _init_worker, init_args)
    if workers == 1:
        return InProcessRollouts(*init_args)
    return multiprocessing.get_context("spawn").Pool(workers, initializer=_init_worker, initargs=init_args)


def teacher_rollout(env: NetworkEnv, rule: str, seed: int, volume_range: tuple[float, float] | None = None,
                    student: Actor | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """One episode labelled by a reference Delta-t rule (tsc_ros.baselines.DeltaRule): every due
    agent's (observation, agent index, the rule's action index), and the episode's metrics.
    Without `student` the rule also acts; with one, the student's greedy action is taken and the
    rule only labels the states the student leads to (DAgger: the clone learns to recover from
    its own mistakes, which cloning the teacher's states alone never shows it).
    `volume_range`: the episode's volume is drawn from it (default: as the training episodes)."""
    rules = teacher_rules(env, rule)
    obs, infos = env.reset(seed=seed, options={"volume_range": volume_range} if volume_range else None)
    seen_obs, seen_agent, seen_action = [], [], []
    while env.agents:
        due = [a for a in env.agents if infos[a]["decision_due"]]
        labels = {a: teacher_label(env, rules[a], a) for a in due}
        for a in due:
            seen_obs.append(obs[a])
            seen_agent.append(env.possible_agents.index(a))
            seen_action.append(labels[a])
        actions = labels if student is None else greedy_actions(env, student, obs, infos)
        obs, _, _, _, infos = env.step(actions)
    return (np.stack(seen_obs).astype(np.float32), np.array(seen_agent), np.array(seen_action), env.metrics())


def _worker_teacher(task: tuple):
    episode, run_seed, rule, volume_range, actor_state = task
    student = None
    if actor_state is not None:
        student = _WORKER["actor"]
        student.load_state_dict(actor_state)
    return teacher_rollout(_WORKER["env"], rule, episode_seed(run_seed, episode), volume_range, student)


def behaviour_clone(actor: Actor, data: list, epochs: int, smoothing: float, seed: int) -> dict:
    """Fit the actor to the teacher's actions: cross-entropy with label smoothing (so the
    cloned policy still explores), Adam, minibatches of 256; returns the final loss/accuracy."""
    obs = torch.as_tensor(np.concatenate([d[0] for d in data]))
    agent = torch.as_tensor(np.concatenate([d[1] for d in data]), dtype=torch.int64)
    action = torch.as_tensor(np.concatenate([d[2] for d in data]), dtype=torch.int64)
    optimiser = torch.optim.Adam(actor.parameters(), lr=1e-3)
    shuffle = torch.Generator().manual_seed(seed + 7)
    for _ in range(epochs):
        order = torch.randperm(len(obs), generator=shuffle)
        for start in range(0, len(obs), 256):
            mb = order[start:start + 256]
            loss = torch.nn.functional.cross_entropy(actor(obs[mb], agent[mb]), action[mb],
                                                     label_smoothing=smoothing)
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
    with torch.no_grad():
        logits = actor(obs, agent)
        accuracy = float((logits.argmax(-1) == action).float().mean())
        loss = float(torch.nn.functional.cross_entropy(logits, action, label_smoothing=smoothing))
    return {"bc/samples": len(obs), "bc/loss": loss, "bc/accuracy": accuracy}


def _worker_rollout(task: tuple) -> EpisodeResult:
    episode, run_seed, actor_state, critic_state = task
    w = _WORKER
    w["actor"].load_state_dict(actor_state)
    w["critic"].load_state_dict(critic_state)
    rng = np.random.default_rng(sampling_seed(run_seed, episode))
    return run_rollout(w["env"], w["actor"], w["critic"], w["ppo"].algo, episode,
                       episode_seed(run_seed, episode), rng, critic_time=w["critic_time"],
                       teacher=w["teacher"])


# =============================================================================================
# Command line
# =============================================================================================

def git_revision() -> str:
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True,
                              text=True, timeout=10)
        if head.returncode != 0:
            return "unknown"
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=REPO,
                               capture_output=True, text=True, timeout=10)
        return head.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def configs_of(args) -> tuple[EnvConfig, PPOConfig]:
    env_config = EnvConfig(config=str(args.config_path), scenario=args.train_scenario, scope=args.scope,
                           action_set=args.action_set, action_base=args.action_base, turning=args.turning,
                           volume_range=tuple(args.volume_range) if args.volume_range else None,
                           duration_s=args.duration, gamma=args.gamma, reward_scale=args.reward_scale,
                           reward=args.reward, critic_state=args.critic_state, action_mask=args.action_mask,
                           actuation=parse_actuation(args.actuation, "--actuation"),
                           scenario_mix=parse_scenario_mix(args.scenario_mix))
    ppo = PPOConfig(algo=args.algo, gamma=args.gamma, gae_lambda=args.gae_lambda,
                    ent_coef=args.ent_coef, lr_actor=args.lr,
                    lr_critic=args.critic_lr,
                    update_epochs=args.update_epochs, critic_epochs=args.critic_epochs,
                    num_minibatches=args.minibatches,
                    hidden_sizes=tuple(args.hidden), seed=args.seed, bc_coef=args.bc_coef)
    return env_config, ppo


# =============================================================================================
# Logs
# =============================================================================================

CSV_COLUMNS = ("episode", "update", "seed", "return", "att_s", "awt_s", "ad_s", "throughput_vph",
               "unfinished", "backlog", "gridlock_s", "decisions", "sim_s", "rollout_wall_s", "elapsed_s", "volume_scale",
               "scenario",
               "losses/policy_loss", "losses/value_loss", "losses/entropy", "losses/approx_kl",
               "losses/clipfrac", "losses/explained_variance", "losses/explained_variance_fitted")


def write_csv(path: Path, rows: list[dict], columns: tuple[str, ...] = CSV_COLUMNS) -> None:
    """`rows` as CSV with `columns` (others ignored), floats to 6 significant digits, atomically."""
    tmp = path.with_suffix(".csv.tmp")
    with open(tmp, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=columns, extrasaction="ignore")
        writer.writeheader()
        for row in rows:
            writer.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})
    os.replace(tmp, path)


def plot_learning_curve(rows: list[dict], path: Path, title: str, scenario: str = "peak") -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    episodes = np.array([r["episode"] for r in rows])
    fig, axes = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    for ax, key, label in ((axes[0], "att_s", "ATT of the training episode (s)"),
                           (axes[1], "return", "episode return (sum over agents)")):
        values = np.array([r[key] for r in rows], dtype=float)
        ax.plot(episodes, values, ".", alpha=0.4, label="episode")
        window = max(1, min(10, len(values) // 5))
        if len(values) >= window > 1:
            smooth = np.convolve(values, np.ones(window) / window, mode="valid")
            ax.plot(episodes[window - 1:], smooth, "-", label=f"mean of {window}")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.legend(loc="best")
    axes[1].set_xlabel(f"training episode (stochastic policy, {scenario}, training seeds)")
    axes[0].set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# =============================================================================================
# The run
# =============================================================================================

def set_keep_prior(actor: Actor, keep_index: int, keep_prob: float) -> None:
    """Bias the actor's output so that the untrained policy keeps the previous green (Delta-t =
    0) with probability `keep_prob` and picks each other adjustment with equal probability.

    Why: with a uniform initial policy the greens random-walk to anywhere in [gmin, gmax]
    within a few cycles, far from any sensible plan, and what the first updates learn is mostly
    "shorten" (runs A-C of docs/training.md then collapsed to minimum greens). Starting near
    the coordinated fixed-time plan (every controller's start plan) explores around it instead.
    """
    n = actor.n_actions
    if not 0.0 < keep_prob < 1.0:
        raise ValueError(f"keep probability {keep_prob} outside (0, 1)")
    with torch.no_grad():
        bias = actor.layers[-1].bias
        bias.zero_()
        bias[keep_index] = math.log(keep_prob * (n - 1) / (1.0 - keep_prob))


def observation_statistics(obs: np.ndarray, agent_index: np.ndarray, n_agents: int, obs_dim: int
                           ) -> tuple[np.ndarray, np.ndarray]:
    """Per agent and feature mean/std of decision observations obs (N, obs_dim) with their
    agent_index (N,); constant features (e.g. a lane an intersection does not have) get mean 0,
    std 1 so they stay as they are."""
    mean, std = np.zeros((n_agents, obs_dim)), np.ones((n_agents, obs_dim))
    for k in range(n_agents):
        data = obs[agent_index == k].astype(np.float64)
        if not len(data):
            continue
        m, s = data.mean(0), data.std(0)
        varying = s > 1e-3
        mean[k, varying], std[k, varying] = m[varying], s[varying]
    return mean, std


def state_statistics(results: list[EpisodeResult], dim: int, use_obs: bool) -> tuple[np.ndarray, np.ndarray]:
    data = np.concatenate([t.obs if use_obs else t.state for r in results for t in r.trajectories]
                          ).astype(np.float64)
    m, s = data.mean(0), data.std(0)
    varying = s > 1e-3
    mean, std = np.zeros(dim), np.ones(dim)
    mean[varying], std[varying] = m[varying], s[varying]
    return mean, std


def command_line(argv: list[str]) -> str:
    return "python -m trainer.train " + " ".join(shlex.quote(a) for a in argv)


def manifest_for(args, env: NetworkEnv, command: str, stopped: dict | None = None) -> dict:
    """`command`: how the policy was trained (a resumed run: the first command && the resume);
    `stopped`: why and where the run ended (the final export; a selection check has none)."""
    expect = policy_expectations(env.network, env.spec)
    return {
        "config_hash": expect["config_hash"], "algo": args.algo,
        "intersections": expect["intersections"], "neighbours": expect["neighbours"],
        "scope": args.scope, "observation_layout": expect["observation_layout"],
        "action_set": {"name": args.action_set, "values_s": [float(v) for v in env.deltas_s],
                       "masking": args.action_mask, "base": args.action_base,
                       **({"actuation": list(env.env_config.actuation)} if env.env_config.actuation else {}),
                       **({"presence_m": float(env.cfg.detectors.presence_m)}
                          if "presence" in env.env_config.actuation else {})},
        "training_command": command,
        "seed": int(args.seed), "git_revision": git_revision(), "evaluation": {},
        "training": {"options": resolved_options(args), **({"stop": stopped} if stopped else {})},
    }


def greedy_episodes(args, policy: Path, scenario: str, seeds: Iterable[int]) -> list[dict]:
    """The exported artifact in `policy` run greedily by trainer.evaluate (the controllers' numpy
    actor, the run's local actuation) on `seeds` of `scenario`: one metrics dict per seed."""
    from sim_node.episode import EpisodeSpec
    from trainer.evaluate import evaluate

    actuation = parse_actuation(args.actuation, "--actuation")
    return evaluate([EpisodeSpec(str(args.config_path), "rl", scenario, k, args.eval_duration, policy=str(policy),
                                 actuation=actuation) for k in seeds], args.workers)


def final_evaluation(args, out: Path) -> dict:
    """Greedy evaluation of the exported artifact with trainer.evaluate (seeds 0..K-1)."""
    from sim_node.metrics import summarize

    result = {"seeds": list(range(args.eval_seeds)), "duration_s": args.eval_duration,
              "command": f"python -m trainer.evaluate {args.config} --controller rl --policy {out} "
                         f"--scenario SCENARIO --seeds {args.eval_seeds} --duration {args.eval_duration}"}
    for scenario in args.eval_scenarios:
        summary = summarize("rl", scenario, greedy_episodes(args, out, scenario, range(args.eval_seeds)))
        result[scenario] = {k: summary[k] for k in summary if k not in ("per_seed", "controller")}
    return result


def selection_check(args, actor: Actor, env: NetworkEnv, command: str, out: Path) -> dict:
    """The greedy policy of `actor` now, exported as the controllers load it (into
    out/selection/) and run on the selection seeds in each selection scenario:
    {"<scenario>_att_s": mean ATT, ..., "score_att_s": their mean, "<scenario>_gridlocked_seeds":
    how many of its seeds gridlocked, ...}."""
    candidate = out / "selection"
    export_actor(actor, candidate, manifest_for(args, env, command))
    runs = {scenario: greedy_episodes(args, candidate, scenario, args.selection_seeds())
            for scenario in args.select_scenario_names}
    row = {f"{scenario}_att_s": float(np.mean([r["att_s"] for r in records])) for scenario, records in runs.items()}
    return {**row, "score_att_s": float(np.mean(list(row.values()))),
            **{f"{scenario}_gridlocked_seeds": sum(bool(r["gridlock"]) for r in records)
               for scenario, records in runs.items()},
            # per (scenario, seed), for the paired comparison with the untrained start
            "per_seed_att_s": [float(r["att_s"]) for records in runs.values() for r in records]}


def paired_against(check: dict, start: dict) -> tuple[float, float]:
    """(mean, standard error) of `check`'s per-seed ATT minus `start`'s, seed by seed."""
    mean, se = paired_difference(check["per_seed_att_s"], start["per_seed_att_s"])
    return mean, 0.0 if se is None else se


def beats_start(check: dict, start: dict | None, margin: float) -> bool:
    """Whether `check` may replace the untrained start: it is the start, there is none to
    compare with, or its paired gain on the selection seeds exceeds `margin` standard errors
    (margin 0: any gain)."""
    if start is None or check is start or "per_seed_att_s" not in start:
        return True
    mean, se = paired_against(check, start)
    return mean < 0 and mean < -margin * se


class TrainingError(Exception):
    """A run that cannot start or go on as asked (main prints it and exits 2)."""


@dataclass
class Progress:
    """Where a run stands: what a checkpoint holds besides the weights and optimisers."""

    command: str                       # how the policy was trained (a resumed run: first && resume)
    rows: list[dict]                   # training.csv, one row per episode
    checks: list[dict]                 # --select-every: every check so far
    best: dict | None = None           # the best check's episode, score and actor
    update: int = 0
    elapsed_before_s: float = 0.0      # wall time of the run before this process started


def check_against_network(args: TrainConfig) -> TrainConfig:
    """The configuration resolved against its network (built once here: the workers find it
    cached), with everything the demand cannot honour refused now, before any worker starts."""
    cfg = load_config(args.config)
    if note := uncontrolled_note(cfg):
        print(f"note: {note}", file=sys.stderr)
    network = load_network(cfg)
    args = resolve(args, cfg)
    noise = cfg.demand.randomization_delta if args.turning == "randomized" else 0.0
    scenario_demand(cfg, network, args.train_scenario, duration_s=args.duration, turning_noise=noise)
    for name, _ in parse_scenario_mix(args.scenario_mix):
        if name == args.train_scenario or name not in cfg.demand.scenarios:
            others = [n for n in cfg.demand.scenarios if n != args.train_scenario]
            raise ValueError(f"--scenario-mix={args.scenario_mix!r}: {name!r} is not another scenario of "
                             f"{cfg.path} (training runs {args.train_scenario}; others: {', '.join(others) or 'none'})")
        scenario_demand(cfg, network, name, duration_s=args.duration, turning_noise=noise)
    return args


def start_or_resume(args: TrainConfig, models, argv: list[str]) -> Progress:
    """A new run's progress, or a resumed one's with the models restored from the checkpoint
    (which must have been made with the same fixed options)."""
    actor, critic, optimisers = models
    checkpoint_path = Path(args.out) / CHECKPOINT_FILE
    if not args.resume:
        if checkpoint_path.exists():
            raise TrainingError(f"{args.out} already holds a run (use --resume, or another --out)")
        return Progress(command_line(argv), [], [])
    if not checkpoint_path.is_file():
        raise TrainingError(f"--resume: no checkpoint at {checkpoint_path}")
    ck = torch.load(checkpoint_path, weights_only=False)
    differing = {k: (ck["config"].get(k), v) for k, v in fixed_options(args).items() if ck["config"].get(k) != v}
    if differing:
        raise TrainingError(f"--resume with other settings than the checkpoint: {differing}")
    actor.load_state_dict(ck["actor"])
    critic.load_state_dict(ck["critic"])
    optimisers.actor.load_state_dict(ck["actor_optim"])
    optimisers.critic.load_state_dict(ck["critic_optim"])
    optimisers.shuffle.set_state(ck["shuffle"])
    return Progress(ck.get("command", "(first command not recorded)") + " && " + command_line(argv),
                    ck["rows"], ck.get("selection", []), ck.get("best"), ck["update"], ck["elapsed_s"])


def save_checkpoint(args: TrainConfig, models, progress: Progress, elapsed_s: float) -> None:
    """After every update, atomically: --resume continues exactly from here."""
    actor, critic, optimisers = models
    out = Path(args.out)
    ck = {"config": fixed_options(args), "actor": actor.state_dict(), "critic": critic.state_dict(),
          "actor_optim": optimisers.actor.state_dict(), "critic_optim": optimisers.critic.state_dict(),
          "shuffle": optimisers.shuffle.get_state(), "rows": progress.rows, "update": progress.update,
          "elapsed_s": elapsed_s, "command": progress.command, "selection": progress.checks, "best": progress.best}
    torch.save(ck, out / (CHECKPOINT_FILE + ".tmp"))
    os.replace(out / (CHECKPOINT_FILE + ".tmp"), out / CHECKPOINT_FILE)


def warm_start(args: TrainConfig, pool, actor: Actor, critic, n_agents: int, obs_dim: int, writer) -> None:
    """Before the first update of a new run: --bc-episodes (clone the teacher rule on its own
    episodes, then --bc-dagger rounds) and --obs-norm warmup (input statistics from one episode
    per worker with the initial policy, not trained on)."""
    if args.bc_episodes:
        bc_range = tuple(args.bc_volume_range) if args.bc_volume_range else None
        teacher = pool.map(_worker_teacher, [(TEACHER_EPISODE + j, args.seed, args.bc_rule, bc_range, None)
                                             for j in range(args.bc_episodes)])
        if args.obs_norm == "warmup":
            actor.set_input_normalisation(*observation_statistics(
                np.concatenate([d[0] for d in teacher]), np.concatenate([d[1] for d in teacher]),
                n_agents, obs_dim))
        bc_stats = behaviour_clone(actor, teacher, args.bc_epochs, args.bc_smoothing, args.seed)
        bc_stats["bc/teacher_att_s"] = float(np.mean([d[3]["att_s"] for d in teacher]))
        for round_ in range(args.bc_dagger):
            # DAgger: the clone drives, the teacher labels, the clone is refitted on everything
            student = pool.map(_worker_teacher, [
                (DAGGER_EPISODE + round_ * args.workers + j, args.seed, args.bc_rule, bc_range,
                 actor.state_dict()) for j in range(args.workers)])
            bc_stats[f"bc/dagger{round_ + 1}_student_att_s"] = float(np.mean([d[3]["att_s"] for d in student]))
            teacher += student
            bc_stats.update(behaviour_clone(actor, teacher, args.bc_epochs, args.bc_smoothing, args.seed + round_ + 1))
        print("behaviour cloning: " + ", ".join(f"{k} {v:.4g}" for k, v in bc_stats.items()), file=sys.stderr)
        for key, value in bc_stats.items():
            writer.add_scalar(key, value, 0)
    if args.obs_norm == "warmup":
        warm = pool.map(_worker_rollout, [(WARMUP_EPISODE + j, args.seed, actor.state_dict(), critic.state_dict())
                                          for j in range(args.workers)])
        if not args.bc_episodes:    # a cloned actor keeps the normalisation it was fitted with
            actor.set_input_normalisation(*observation_statistics(
                np.concatenate([t.obs for r in warm for t in r.trajectories]),
                np.concatenate([np.full(len(t), t.agent_index) for r in warm for t in r.trajectories]),
                n_agents, obs_dim))
        critic.set_input_normalisation(*state_statistics(warm, critic.input_dim, args.algo == "ippo"))


def log_update(writer, env: NetworkEnv, progress: Progress, results: list[EpisodeResult], stats: dict,
               centres: dict, elapsed_s: float) -> None:
    """training.csv rows and TensorBoard scalars of the update just made."""
    for r in results:
        m = r.metrics
        row = {"episode": r.episode, "update": progress.update, "seed": r.seed, "return": r.episode_return,
               **{k: float(m[k]) for k in ("att_s", "awt_s", "ad_s", "throughput_vph")},
               "unfinished": m["unfinished"], "backlog": m["backlog"], "decisions": r.decisions,
               "gridlock_s": "" if m["gridlock_s"] is None else m["gridlock_s"],
               "volume_scale": float(m["volume_scale"]), "scenario": m["scenario"],
               "sim_s": r.sim_s, "rollout_wall_s": r.wall_s, "elapsed_s": elapsed_s, **stats}
        progress.rows.append(row)
        for key in ("return", "att_s", "awt_s", "throughput_vph"):
            writer.add_scalar(f"charts/{key}", row[key], r.episode)
        writer.add_scalar("charts/sim_s_per_wall_s", r.sim_s / r.wall_s, r.episode)
        writer.add_scalar("charts/decisions_per_s", r.decisions / r.wall_s, r.episode)
    for key, value in stats.items():
        writer.add_scalar(key, value, progress.update)
    for agent, centre in centres.items():
        writer.add_scalar(f"charts/reward_centre_per_s/{env.possible_agents[agent]}", centre, progress.update)


def select(args: TrainConfig, actor: Actor, env: NetworkEnv, progress: Progress, writer) -> None:
    """A checkpoint-selection check of the actor now; keeps the best one's weights."""
    out = Path(args.out)
    episode = len(progress.rows)
    check = {"episode": episode, **selection_check(args, actor, env, progress.command, out)}
    progress.checks.append(check)
    first = progress.checks[0]
    start = first if first["episode"] == 0 and "per_seed_att_s" in first else None
    check["vs_start_att_s"], check["vs_start_se_s"] = paired_against(check, start) if start else (0.0, 0.0)
    check["beats_start"] = beats_start(check, start, args.select_margin)
    if check["beats_start"] and (progress.best is None or check["score_att_s"] < progress.best["score_att_s"]):
        progress.best = {"episode": episode, "score_att_s": check["score_att_s"],
                         "actor": {k: v.clone() for k, v in actor.state_dict().items()}}
    columns = tuple(k for k in check if k != "per_seed_att_s")
    write_csv(out / SELECTION_FILE, progress.checks, columns)
    for key, value in check.items():
        if key not in ("episode", "per_seed_att_s"):
            writer.add_scalar(f"selection/{key}", float(value), episode)


def finish(args: TrainConfig, actor: Actor, env: NetworkEnv, progress: Progress, stop: str,
           train_wall_s: float) -> None:
    """The learning curve, the exported policy (the best selection check's actor if any, else the
    last), and its final greedy evaluation in the manifest."""
    out, rows = Path(args.out), progress.rows
    plot_learning_curve(rows, out / CURVE_FILE,
                        f"{args.algo} {args.scope} {args.turning} {args.action_set}, seed {args.seed}, "
                        f"{len(rows)} episodes of {args.duration} s, {train_wall_s / 60:.1f} min",
                        args.train_scenario + (f" + {args.scenario_mix}" if args.scenario_mix else ""))
    evaluation = {"train_wall_s": round(train_wall_s, 1), "train_episodes": len(rows),
                  "train_seeds": [rows[0]["seed"], rows[-1]["seed"]]}
    stopped = {"reason": stop, "episodes": len(rows), "updates": progress.update, "wall_s": round(train_wall_s, 1),
               "time_budget_min": args.time_budget}
    best = progress.best
    if best is not None:      # --select-every: the best check's actor, not the last
        actor.load_state_dict(best["actor"])
        evaluation["selection"] = {
            "seeds": args.selection_seeds(), "scenarios": list(args.select_scenario_names),
            "every_episodes": args.select_every, "checks": len(progress.checks), "episode": best["episode"],
            "score_att_s": round(best["score_att_s"], 3), "file": SELECTION_FILE, "margin_se": args.select_margin,
            "checks_beating_start": sum(bool(c.get("beats_start", True)) for c in progress.checks[1:])}
        kept = next(c for c in progress.checks if c["episode"] == best["episode"])
        print(f"selection: the actor of episode {best['episode']} (mean ATT {best['score_att_s']:.1f} s on the "
              f"selection seeds, best of {len(progress.checks)} checks"
              + (", none beating the untrained start by more than its noise: the start is exported"
                 if best["episode"] == 0 and len(progress.checks) > 1 else
                 f", {kept.get('vs_start_att_s', 0.0):+.1f} ± {kept.get('vs_start_se_s', 0.0):.1f} s against the "
                 "untrained start" if best["episode"] else "") + ")")
    export_actor(actor, out, manifest_for(args, env, progress.command, stopped))
    why = (f"the time budget of {args.time_budget:g} min was spent" if stop == "time_budget"
           else f"{args.episodes} episodes")
    print(f"trained {len(rows)} episodes in {train_wall_s / 60:.1f} min (stopped: {why}); policy in {out}")
    if args.eval_seeds:
        evaluation.update(final_evaluation(args, out))
        for scenario in args.eval_scenarios:
            e = evaluation[scenario]
            gridlocked = f", GRIDLOCK on {e['gridlocked_seeds']} of {args.eval_seeds} seeds" if e["gridlocked_seeds"] else ""
            print(f"greedy rl {scenario:<8} ATT {e['att_s']:.1f} ± {e['att_s_std']:.1f} s "
                  f"(seeds 0..{args.eval_seeds - 1}, {args.eval_duration} s){gridlocked}")
    write_evaluation(out, evaluation)


def train(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parse(argv)
    try:
        args = check_against_network(args)
    except (ConfigError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    torch.set_num_threads(1)
    env_config, ppo = configs_of(args)
    env = NetworkEnv(env_config)        # the learner's copy: spaces, spec, manifest (no SUMO)
    n_agents, obs_dim, state_dim = len(env.possible_agents), env.spec.obs_dim, env.state_dim
    models = build_models(ppo, obs_dim, state_dim + int(args.critic_time), n_agents, len(env.deltas_s))
    actor, critic, optimisers = models
    if args.init_keep_prob > 0:
        set_keep_prior(actor, list(env.deltas_s).index(0), args.init_keep_prob)
    progress = start_or_resume(args, models, argv)
    workers = contextlib.ExitStack()      # the rollout workers (and the Ray session they run in)
    try:
        if args.backend == "ray":
            workers.enter_context(ray_session(args.ray_address))
        pool = workers.enter_context(rollout_pool(args.backend, args.workers,
                                                  (env_config, ppo, args.critic_time, args.bc_rule)))
    except ClusterError as exc:
        workers.close()
        raise TrainingError(str(exc)) from None
    out.mkdir(parents=True, exist_ok=True)

    from torch.utils.tensorboard import SummaryWriter
    from tqdm import tqdm

    writer = SummaryWriter(str(out / "tb"), purge_step=len(progress.rows) if progress.rows else None)
    epu = args.episodes_per_update
    n_updates = math.inf if args.episodes is None else math.ceil(args.episodes / epu)
    started = time.perf_counter()
    bar = tqdm(total=None if args.episodes is None else n_updates * epu, initial=len(progress.rows), unit="ep",
               dynamic_ncols=True, desc=f"{args.algo}/{args.scope}/{args.turning}")

    def elapsed_s() -> float:
        return progress.elapsed_before_s + time.perf_counter() - started

    def stop_reason() -> str | None:
        """Why training ends after the update just finished (checked between updates only: an
        update's episodes are always learnt from), or None to go on."""
        if progress.update >= n_updates:
            return "episodes"
        if args.time_budget is not None and elapsed_s() >= 60 * args.time_budget:
            return "time_budget"
        return None

    with workers:
        if progress.update == 0 and not args.resume:
            warm_start(args, pool, actor, critic, n_agents, obs_dim, writer)
        if args.select_every and not progress.checks:
            # the untrained start is a candidate too: a run never exports worse than it began on the
            # selection seeds, however short its budget
            select(args, actor, env, progress, writer)
        stop = stop_reason()      # a resumed run may have nothing left to do
        while stop is None:
            # -- rollouts: epu episodes with the current weights, one per worker task
            update = progress.update
            for group in optimisers.actor.param_groups:     # --critic-warmup-updates: actor frozen
                group["lr"] = 0.0 if update < args.critic_warmup_updates else args.lr
            actor_state, critic_state = actor.state_dict(), critic.state_dict()
            results = pool.map(_worker_rollout, [(e, args.seed, actor_state, critic_state)
                                                 for e in range(update * epu, (update + 1) * epu)], chunksize=1)
            # -- the PPO update on their semi-MDP transitions
            trajectories = [t for r in results for t in r.trajectories]
            centres = center_rewards(trajectories, ppo.gamma) if args.reward_centering else {}
            stats = ppo_update(actor, critic, optimisers, merge_trajectories(trajectories, ppo), ppo)
            progress.update += 1
            # -- logs, selection, checkpoint
            elapsed = elapsed_s()
            log_update(writer, env, progress, results, stats, centres, elapsed)
            bar.update(len(results))
            bar.set_postfix_str(f"ep {progress.rows[-1]['episode']} "
                                f"return {np.mean([r.episode_return for r in results]):.1f} "
                                f"ATT {np.mean([r.metrics['att_s'] for r in results]):.1f}s "
                                f"elapsed {elapsed / 60:.1f}min")
            write_csv(out / CSV_FILE, progress.rows)
            stop = stop_reason()
            if args.select_every and (len(progress.rows) % args.select_every == 0 or stop is not None):
                select(args, actor, env, progress, writer)
            save_checkpoint(args, models, progress, elapsed)
    bar.close()
    writer.close()
    finish(args, actor, env, progress, stop, elapsed_s())
    return 0


def main(argv: list[str] | None = None) -> int:
    # a SIGTERM unwinds like an exception, so the worker pool is terminated with the learner
    # (the checkpoint of the last finished update stays; --resume continues from it)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    try:
        return train(argv)
    except TrainingError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except (PolicyArtifactError, PolicyMismatchError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except SumoRefused as exc:          # a user's route or additional file, found mid-run
        print(f"error: {exc} (the checkpoint of the last finished update stays)", file=sys.stderr)
        return 2


if __name__ == "__main__":
    # the importable module's main: the functions the rollout workers run are then pickled as
    # references to trainer.train (Ray would copy __main__'s, each with its own module state)
    from trainer.train import main as importable_main

    sys.exit(importable_main())
