"""The options of a training run as one typed, frozen configuration: `TrainConfig`. The command
line of `python -m trainer.train` is built from its fields (a field `update_epochs` is the option
`--update-epochs`), a typo or a value out of range is one error naming the option, and the
checkpoint and the manifest store the configuration as the run resolved it."""
from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from trainer.cluster import BACKENDS, backend_options_error
from trainer.env import (ACTION_MASKS, CRITIC_STATES, REWARDS, TURNING_STRATEGIES, valid_scenario_mix,
                         valid_volume_range)
from trainer.mappo import ALGOS
from tsc_ros.actions import ACTION_BASES, ACTION_SETS
from tsc_ros.observation import SCOPES
from tsc_ros.plans import parse_actuation

DEFAULT_EPISODES = 650       # the shipped policy's (run ZP)
DEFAULT_EPISODES_PER_UPDATE = 2
DEFAULT_SELECT_EVERY = 50    # with --time-budget (run ZS2's checks)
SELECT_SEED_BASE = 100       # selection seeds: above the report seeds 0..99 (--eval-seeds <= 100)
OBS_NORMS = ("none", "warmup")
TEACHER_RULES = ("queue", "queue-floor")


def option(default: Any, help: str = "", *, type: Callable | None = None, choices=None, metavar=None,
           nargs=None, valid: Callable[[Any], bool] | None = None, on_off: bool = False) -> Any:
    """A field that is a command-line option: `valid` says which values are in range (else one
    error naming the option); `on_off`: a bool given as on|off."""
    meta = {"help": help, "type": type, "choices": choices, "metavar": metavar, "nargs": nargs, "valid": valid,
            "on_off": on_off}
    return field(default=default, metadata={"option": meta})


def derived(default: Any = None) -> Any:
    """A field the run sets from the network config (`resolve`), not an option."""
    return field(default=default, metadata={"derived": True})


@dataclass(frozen=True)
class TrainConfig:
    """Every option of a training run. None where the default depends on the network config or
    another option: `parse` and `resolve` set it."""

    config: str = field(default="", metadata={"positional": "the config YAML (a bare name resolves to the shipped "
                                                            "params/)"})
    # -- what is learnt ---------------------------------------------------------------------
    algo: str = option("mappo", "MAPPO (centralised critic) or IPPO", choices=ALGOS)
    scope: str = option("neighbor", "what an actor observes", choices=SCOPES)
    turning: str | None = option(None, "default: randomized where the config draws its own routes (the paper's "
                                       "Turning Ratio Randomization), static on a route-file net (its routes fix every "
                                       "vehicle's turns)", choices=TURNING_STRATEGIES)
    action_set: str = option("exp2", "the Delta-t values of the next green", choices=sorted(ACTION_SETS))
    action_base: str = option("previous", "what Delta-t adjusts: previous, the next phase's previous green (the "
                                          "paper's: adjustments carry over to every later green); program, that "
                                          "phase's green in the fixed-time plan in force (each adjustment holds for "
                                          "one green; keep runs the plan)", choices=ACTION_BASES)
    actuation: str = option("gap_out,skip,presence",
                            "the signal's local actuation during training and in deployment (recorded in the "
                            "manifest): gap_out ends a green past gmin when its lanes are empty and another phase has "
                            "a call; skip passes over phases without a call; presence (with gap_out): only a vehicle in "
                            "the stop-bar zone (detectors.presence_m) or halting in range holds a green (default "
                            "gap_out,skip,presence; none: the paper's plain cyclic signal)",
                            metavar="gap_out,skip,presence")
    action_mask: str = option("aliases", "aliases: mask every action that the clip to [gmin, gmax] makes identical "
                                         "to one of smaller |Delta-t| (at rollout, update and in the deployed actor; "
                                         "none: the paper's)", choices=ACTION_MASKS)
    reward: str = option("detector", "detector: the actor's own detector frames (the paper's); approach: travel "
                                     "time and waiting on the whole approaches, entry backlog included (privileged, "
                                     "training only)", choices=REWARDS)
    critic_state: str = option("frames", "MAPPO critic input: every intersection's frame features, or those plus "
                                         "every approach's vehicles, halting and backlog end to end (privileged, "
                                         "training only)", choices=CRITIC_STATES)
    critic_time: bool = option(False, "MAPPO: the critic also sees the elapsed fraction of the episode")
    # -- how long, where, with what -----------------------------------------------------------
    episodes: int | None = option(None, f"training episodes in total (default {DEFAULT_EPISODES}, the shipped "
                                        "policy's; with --time-budget: until the budget is spent)", type=int,
                                  valid=lambda v: v is None or v >= 1)
    time_budget: float | None = option(None, "stop at the first update that ends after MIN minutes of wall time "
                                             "(training only: the selection check at the stop and the final "
                                             "evaluation come on top), and export the best selection check's actor "
                                             f"(--select-every defaults to {DEFAULT_SELECT_EVERY} episodes)",
                                       type=float, metavar="MIN", valid=lambda v: v is None or 0 < v < math.inf)
    out: str | None = option(None, "run directory (logs, checkpoint, policy; default runs/<config name>)",
                             metavar="DIR")
    seed: int = option(0, "run seed (default 0)")
    resume: bool = option(False, "continue the run in --out from its checkpoint")
    volume_range: tuple[float, float] | None = option(
        None, "draw each training episode's volume scale from U(LO, HI) (demand randomization, an extension of the "
              "paper; default: the scenario's volume in every episode)", type=float, nargs=2, metavar=("LO", "HI"),
        valid=valid_volume_range)
    scenario_mix: str | None = option(None, "run this share of the training episodes in other scenarios of the "
                                            "config, drawn per episode from its seed (e.g. offpeak=0.25; the rest: "
                                            "the config's first scenario, the paper's peak hour)",
                                      metavar="SCENARIO=SHARE[,...]")
    duration: int | None = option(None, "episode length, simulated s (default: the config's window, "
                                        "simulation.end_s - begin_s, else 3600)", type=int, metavar="S",
                                  valid=lambda v: v is None or v >= 60)
    workers: int = option(2, "rollout workers, one simulation each (default 2; with --backend local at most 2, 1 "
                             "runs the rollouts in this process)")
    backend: str = option("local", "local: this machine's worker processes; ray: the rollout workers are Ray "
                                   "actors, the learner stays in this process (docs/cluster.md; default local)",
                          choices=BACKENDS)
    ray_address: str | None = option(None, "with --backend ray: join the cluster at ADDR (auto, or the head's "
                                           "HOST:PORT); default: start a local Ray with this machine's cores for "
                                           "the run", metavar="ADDR")
    # -- PPO ----------------------------------------------------------------------------------
    episodes_per_update: int | None = option(None, "episodes per PPO update (default: 2, or --workers when "
                                                   "more: the recipe's batch whatever the cores)", type=int,
                                             metavar="K", valid=lambda v: v is None or v >= 1)
    lr: float = option(3e-4, "Adam learning rate of the actor (default 3e-4)", valid=lambda v: v > 0)
    critic_lr: float = option(1e-3, "Adam learning rate of the critic (default 1e-3)", valid=lambda v: v > 0)
    critic_epochs: int | None = option(None, "critic passes over each batch (default: --update-epochs)", type=int,
                                       metavar="K", valid=lambda v: v is None or 1 <= v <= 1000)
    ent_coef: float = option(0.01, "entropy bonus")
    update_epochs: int = option(15, "passes over each batch", valid=lambda v: v >= 1)
    minibatches: int = option(4, "minibatches per pass")
    hidden: tuple[int, ...] = option((64, 64), "hidden layer widths", nargs="+")
    gamma: float = option(0.995, "discount per simulated second (default 0.995)", valid=lambda v: 0 < v <= 1)
    gae_lambda: float = option(0.95, "GAE lambda")
    reward_scale: float = option(0.01, "reward multiplier", valid=lambda v: v > 0)
    reward_centering: bool = option(True, "subtract each agent's mean reward per second of the batch (default on)",
                                    on_off=True)
    critic_warmup_updates: int = option(0, "first K updates train only the critic (actor learning rate 0)",
                                        metavar="K")
    init_keep_prob: float = option(0.5, "initial probability of Delta-t = 0 (default 0.5; 0: the plain uniform init)",
                                   metavar="P", valid=lambda v: v == 0 or 1 / 9 < v < 1)
    obs_norm: str = option("none", "warmup: per-agent feature mean/std from one initial episode per worker",
                           choices=OBS_NORMS)
    # -- warm starts ----------------------------------------------------------------------------
    bc_episodes: int = option(0, "warm-start the actor by cloning --bc-rule on N teacher episodes (default 0: off)",
                              metavar="N")
    bc_rule: str = option("queue", "the teacher (tsc_ros.baselines.DeltaRule; default queue)", choices=TEACHER_RULES)
    bc_smoothing: float = option(0.2, "label smoothing of the behaviour-cloning fit (default 0.2: the clone still "
                                      "explores)", metavar="EPS", valid=lambda v: 0 <= v < 1)
    bc_volume_range: tuple[float, float] | None = option(
        None, "draw each teacher episode's volume scale from U(LO, HI) (default: as the training episodes); PPO "
              "still trains on the training episodes only", type=float, nargs=2, metavar=("LO", "HI"),
        valid=valid_volume_range)
    bc_epochs: int = option(30, "behaviour-cloning epochs")
    bc_coef: float = option(0.0, "PPO's actor loss adds C x the cross-entropy towards --bc-rule's actions on the "
                                 "rollout's states (a behaviour-cloning anchor; default 0: plain PPO)", metavar="C",
                            valid=lambda v: 0 <= v <= 100)
    bc_dagger: int = option(0, "after the clone, R DAgger rounds: --workers episodes driven by the clone's greedy "
                               "actions and labelled by --bc-rule, then a refit on all labels (default 0)",
                            metavar="R", valid=lambda v: 0 <= v <= 100)
    # -- evaluation and checkpoint selection ----------------------------------------------------
    eval_duration: int | None = option(None, "simulated s of each final evaluation episode (default: as "
                                             "--duration's default, the config's window)", type=int, metavar="S",
                                       valid=lambda v: v is None or v >= 1)
    eval_seeds: int = option(5, "final greedy evaluation seeds 0..K-1 per scenario (0: none)",
                             valid=lambda v: 0 <= v <= 100)
    select_every: int | None = option(None, "before the first update, every K training episodes (a multiple of "
                                            "--episodes-per-update) and at the end, evaluate the greedy policy on the selection seeds in every "
                                            "scenario of the config, and export the best (lowest mean ATT over the "
                                            "scenarios) instead of the last (default: off)", type=int, metavar="K",
                                      valid=lambda v: v is None or v >= 1)
    select_margin: float = option(2.0, "a selection check is kept over the untrained start (the check before the "
                                       "first update) only when it beats it on the selection seeds by more than K "
                                       "standard errors of the paired per-seed ATT differences, so a policy no "
                                       "better than its start beyond the noise of 5 seeds is not exported (0: the "
                                       "lowest mean wins)", type=float, metavar="K", valid=lambda v: 0 <= v <= 10)
    select_scenarios: str | None = option(None, "with --select-every: the scenarios the checks run (default: every "
                                                "scenario of the config, as the final evaluation)", metavar="A,B")
    select_seeds: int | None = option(None, f"with --select-every: selection seeds {SELECT_SEED_BASE}.."
                                            f"{SELECT_SEED_BASE}+N-1, never a report seed (default 5)", type=int,
                                      metavar="N", valid=lambda v: v is None or 1 <= v <= 100)
    # -- set from the network config (resolve) ------------------------------------------------
    config_path: Path | None = derived()
    train_scenario: str | None = derived()
    eval_scenarios: tuple[str, ...] = derived(())
    select_scenario_names: tuple[str, ...] = derived(())

    def selection_seeds(self) -> list[int]:
        return list(range(SELECT_SEED_BASE, SELECT_SEED_BASE + (self.select_seeds or 5)))


# options that may differ between a run and its --resume (everything else must match)
RESUMABLE = frozenset({"episodes", "time_budget", "resume", "workers", "eval_seeds", "eval_duration", "out",
                       "backend", "ray_address"})
DERIVED = frozenset(f.name for f in fields(TrainConfig) if f.metadata.get("derived"))


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def parser(prog: str = "python -m trainer.train", description: str = "") -> argparse.ArgumentParser:
    """The command line, one option per field of TrainConfig."""
    ap = argparse.ArgumentParser(prog=prog, description=description)
    for f in fields(TrainConfig):
        if "positional" in f.metadata:
            ap.add_argument(f.name, help=f.metadata["positional"])
            continue
        meta = f.metadata.get("option")
        if meta is None:
            continue
        if meta["on_off"]:
            ap.add_argument(_flag(f.name), choices=("on", "off"), default="on" if f.default else "off",
                            help=meta["help"])
        elif isinstance(f.default, bool):
            ap.add_argument(_flag(f.name), action="store_true", help=meta["help"])
        else:
            kind = meta["type"] or (type(f.default[0]) if isinstance(f.default, tuple)
                                    else str if f.default is None else type(f.default))
            extra = {k: meta[k] for k in ("choices", "metavar", "nargs") if meta[k] is not None}
            if kind is not str:
                extra["type"] = kind
            ap.add_argument(_flag(f.name), default=f.default, help=meta["help"], **extra)
    return ap


def parse(argv: list[str] | None) -> TrainConfig:
    """The configuration a command line asks for, its option-derived defaults set (episodes,
    episodes per update, selection with a budget); exits 2 with one line naming the option for
    anything out of range or inconsistent."""
    ap = parser(description="Train the controllers of a network's signals (MAPPO or IPPO) and export the actor the "
                                    "controller nodes run.")
    given = vars(ap.parse_args(argv))
    values = {}
    for f in fields(TrainConfig):
        if f.name not in given:
            continue
        value = given[f.name]
        meta = f.metadata.get("option") or {}
        if meta.get("on_off"):
            value = value == "on"
        elif isinstance(value, list):
            value = tuple(value)
        if meta.get("valid") is not None and not meta["valid"](value):
            ap.error(f"{_flag(f.name)} = {given[f.name]}: out of range")
        values[f.name] = value
    args = TrainConfig(**values)
    if args.workers < 1 or args.workers > (2 if args.backend == "local" else 4096):
        ap.error(f"--workers = {args.workers}: out of range")
    if error := backend_options_error(args):
        ap.error(error)
    if args.bc_dagger and not args.bc_episodes:
        ap.error(f"--bc-dagger {args.bc_dagger} needs --bc-episodes (the clone the DAgger rounds refine)")
    if args.bc_episodes and args.action_base != "previous":
        ap.error(f"--bc-episodes {args.bc_episodes} needs --action-base previous (the teacher rules adjust the "
                 "previous green)")
    if args.critic_time and args.algo != "mappo":
        ap.error("--critic-time needs --algo mappo (the IPPO critic sees the actor's observation)")
    if args.critic_state != "frames" and args.algo != "mappo":
        ap.error(f"--critic-state {args.critic_state} needs --algo mappo (the IPPO critic sees the actor's observation)")
    # the recipe's batch (ZP: 2 workers, 2 episodes) on one core too; more workers, one episode each
    per_update = args.episodes_per_update or max(DEFAULT_EPISODES_PER_UPDATE, args.workers)
    episodes = DEFAULT_EPISODES if args.episodes is None and args.time_budget is None else args.episodes
    select_every = args.select_every
    if args.time_budget is not None and select_every is None:
        # a budget stops anywhere: the export is the best check's, never the last update's by chance
        select_every = math.ceil(DEFAULT_SELECT_EVERY / per_update) * per_update
    for name in ("select_seeds", "select_scenarios"):
        if getattr(args, name) is not None and select_every is None:
            ap.error(f"{_flag(name)} needs --select-every (when to check)")
    if select_every is not None and select_every % per_update:
        ap.error(f"--select-every {select_every}: not a multiple of --episodes-per-update {per_update} "
                 "(checks run between updates)")
    return replace(args, episodes_per_update=per_update, episodes=episodes, select_every=select_every)


def resolve(args: TrainConfig, cfg) -> TrainConfig:
    """`args` with the defaults that depend on the network config `cfg` set: --turning
    (randomized where the config draws its routes, static where route files fix them), --out,
    the training, evaluation and selection scenarios (a route-file net: `routes`) and the episode
    lengths (the config's window); ValueError naming an option the config cannot honour."""
    parse_actuation(args.actuation, "--actuation")
    parse_scenario_mix(args.scenario_mix)
    window = cfg.simulation.window_s
    scenarios = tuple(cfg.demand.scenarios)
    selected = scenarios
    if args.select_scenarios is not None:
        selected = tuple(n.strip() for n in args.select_scenarios.split(","))
        unknown = [n for n in selected if n not in cfg.demand.scenarios]
        if unknown or not selected:
            raise ValueError(f"--select-scenarios={args.select_scenarios!r}: expected scenarios of {cfg.path} "
                             f"({', '.join(cfg.demand.scenarios)})")
    return replace(args, turning=args.turning or ("static" if cfg.route_demand else "randomized"),
                   out=args.out or str(Path("runs") / cfg.path.stem), config_path=cfg.path,
                   train_scenario=cfg.default_scenario, eval_scenarios=scenarios, select_scenario_names=selected,
                   duration=window if args.duration is None else args.duration,
                   eval_duration=window if args.eval_duration is None else args.eval_duration)


def parse_scenario_mix(text: str | None) -> tuple[tuple[str, float], ...]:
    """`offpeak=0.25,...` as ((scenario, share), ...); ValueError naming --scenario-mix otherwise."""
    if not text:
        return ()
    mix = []
    for part in text.split(","):
        name, _, share = part.partition("=")
        try:
            value = float(share)
        except ValueError:
            value = float("nan")
        if not name.strip() or not math.isfinite(value):
            raise ValueError(f"--scenario-mix={text!r}: expected SCENARIO=SHARE[,...], found {part!r}")
        mix.append((name.strip(), value))
    mix = tuple(mix)
    if not valid_scenario_mix(mix):
        raise ValueError(f"--scenario-mix={text!r}: shares must be > 0 and sum to less than 1, "
                         "each scenario named once")
    return mix


def _plain(value: Any) -> Any:
    if isinstance(value, (tuple, list)):
        return [_plain(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    return value


def resolved_options(args: TrainConfig) -> dict[str, Any]:
    """Every option of the run as it was used (defaults and values derived from the config
    included), JSON-ready: what the manifest's `training.options` records."""
    return {k: _plain(v) for k, v in sorted(asdict(args).items()) if k != "resume"}


def fixed_options(args: TrainConfig) -> dict[str, Any]:
    """The options a --resume must repeat (the checkpoint stores them)."""
    return {k: v for k, v in asdict(args).items() if k not in RESUMABLE and k not in DERIVED}

