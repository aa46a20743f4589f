"""An episode before SUMO starts, and its metrics once it ends.

The offline evaluator (`trainer.evaluate`) and the ROS sim node (`sim_node.node`) both build their
run with `prepare_episode`, so the network, the demand, the start plan and the acyclic set of a
lockstep ROS run are exactly those of the offline run with the same spec. Its controllers come
from its bundle (`episode_bundle`), the one the controller nodes of such a run read.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import libsumo

from msgs_py.messages import NetworkMetrics
from tsc_ros.bundle import Bundle, build_controllers
from tsc_ros.decision import Controller
from tsc_ros.executor import check_actuation
from tsc_ros.plans import ACYCLIC_CONTROLLERS, CONTROLLERS, CYCLIC_CONTROLLERS, FixedTimePlan, PlanPeriod, check_controller

from .bundle import network_bundle
from .config import clock_text, load_config, resolve_policy_dir
from .demand import Demand, clock_start_s, scenario_demand
from .fixed_time import time_of_day_plans
from .network import load_network
from .road_network import Network
from .simulation import Simulation, SimulationOptions


@dataclass(frozen=True)
class EpisodeSpec:
    config: str
    controller: str
    scenario: str
    seed: int
    duration_s: int = 3600            # 0: the config's window (simulation.end_s - begin_s)
    volume_scale: float = 1.0
    turning_noise: float = 0.0
    policy: str | None = None
    state_log: str | None = None
    fcd_output: str | None = None      # SUMO's floating car data (vehicle positions every second)
    actuation: tuple[str, ...] = ()    # local actuation of cyclic signals (tsc_ros.executor.ACTUATIONS)
    begin: str | None = None           # a profile window's begin HH:MM (None: the scenario's)
    # the start plan's greens of some signals, replacing every period's (s per phase, each within
    # the phase's [gmin, gmax]): a searched fixed plan (trainer.green_search); () the plan as built
    greens: tuple[tuple[str, tuple[int, ...]], ...] = ()


@dataclass
class Episode:
    """Everything an episode needs before SUMO starts."""

    spec: EpisodeSpec
    network: Network
    demand: Demand
    plan: FixedTimePlan
    options: SimulationOptions
    periods: tuple[PlanPeriod, ...] = ()     # the time-of-day plans of the run (the first: `plan`)

    @property
    def actuated(self) -> bool:
        return self.spec.controller == "actuated"


def prepare_episode(spec: EpisodeSpec) -> Episode:
    """Config, network, demand, the start plan and the simulation options (acyclic for a
    controller kind the executor runs acyclic, SUMO's own for actuated) of `spec`."""
    check_controller(spec.controller, "controller", CONTROLLERS)
    cfg = load_config(spec.config)
    network = load_network(cfg)
    scenario = cfg.scenario(spec.scenario or None, "scenario")
    demand = scenario_demand(cfg, network, scenario, duration_s=spec.duration_s or None, begin=spec.begin,
                             volume_scale=spec.volume_scale, turning_noise=spec.turning_noise, seed=spec.seed)
    periods = with_greens(time_of_day_plans(network, scenario, spec.begin, demand.duration_s), network, spec.greens)
    plan = periods[0].plan      # start_plan: every controller starts from it
    acyclic = frozenset(network.layouts) if spec.controller in ACYCLIC_CONTROLLERS else frozenset()
    actuation = check_actuation(spec.actuation)
    if actuation and spec.controller not in CYCLIC_CONTROLLERS:
        raise ValueError(f"local actuation ({', '.join(sorted(actuation))}) is for the cyclic controllers; "
                         f"{spec.controller} runs its own phase logic")
    options = SimulationOptions(seed=spec.seed, start=plan.starts, acyclic=acyclic, actuation=actuation,
                                actuated=spec.controller == "actuated",
                                state_log=Path(spec.state_log) if spec.state_log else None,
                                fcd_output=Path(spec.fcd_output) if spec.fcd_output else None)
    return Episode(spec, network, demand, plan, options, periods)


def with_greens(periods: tuple[PlanPeriod, ...], network: Network,
                greens: tuple[tuple[str, tuple[int, ...]], ...]) -> tuple[PlanPeriod, ...]:
    """`periods` with the greens of the signals `greens` names in every period's plan (offsets
    kept); ValueError naming the signal for an unknown one, a count that is not its phases' or a
    green outside a phase's [gmin, gmax]."""
    if not greens:
        return periods
    for ident, values in greens:
        layout = network.layouts.get(ident)
        if layout is None:
            raise ValueError(f"greens: signal {ident!r} is not controlled here (have {', '.join(network.layouts)})")
        if len(values) != len(layout.phases):
            raise ValueError(f"greens of {ident}: {len(values)} values for {len(layout.phases)} phases")
        for phase, value in zip(layout.phases, values):
            if not phase.min_green_s <= value <= phase.max_green_s:
                raise ValueError(f"greens of {ident}: {phase.name} = {value} s outside "
                                 f"[{phase.min_green_s}, {phase.max_green_s}]")
    table = dict(greens)

    def changed(plan: FixedTimePlan) -> FixedTimePlan:
        starts = {i: (replace(start, greens_s=tuple(table[i])) if i in table else start)
                  for i, start in plan.starts.items()}
        cycles = [sum(start.greens_s) + sum(p.transition_s for p in network.layouts[i].phases)
                  for i, start in starts.items()]
        return replace(plan, starts=starts, cycle_s=max(cycles))

    return tuple(replace(period, plan=changed(period.plan)) for period in periods)


def episode_bundle(episode: Episode) -> Bundle:
    """What the controllers of `episode` are built from: the bundle a controller node of the
    same run reads (sim_node.bundle writes it)."""
    spec = episode.spec
    policy = resolve_policy_dir(spec.policy, episode.network.config) if spec.controller == "rl" else None
    return network_bundle(episode.network, spec.scenario, spec.begin, actuation=tuple(spec.actuation),
                          policy_dir=policy, periods=episode.periods)


def episode_controllers(episode: Episode) -> dict[str, Controller]:
    """One controller per intersection for `episode` run offline, built from its bundle as the
    controller nodes build theirs (none for SUMO's actuated reference, which runs inside SUMO)."""
    if episode.actuated:
        return {}
    bundle = episode_bundle(episode)
    return build_controllers(bundle, episode.spec.controller)


def episode_metrics(sim: Simulation, episode: Episode) -> dict:
    """Close `sim` and return its trip metrics, control counters and seed as one dict (the
    per-seed record of the JSON output)."""
    metrics = sim.close().as_dict()
    executors = sim.executors.values()
    metrics["decisions"] = sum(e.decisions for e in executors)
    metrics["missed_decisions"] = 0 if episode.actuated else sum(e.misses for e in executors)
    metrics["clipped_plans"] = sum(e.clipped for e in executors)
    if episode.options.actuation:     # what local actuation did: greens ended early, phases passed over
        metrics["gap_outs"] = sum(e.gap_outs for e in executors)
        metrics["skips"] = sum(e.skips for e in executors)
    metrics["seed"] = episode.spec.seed
    return metrics


def running_metrics(sim: Simulation, arrived: int) -> NetworkMetrics:
    """The running corridor figures at `sim`'s current second (what /network/metrics carries):
    `arrived` (vehicles arrived so far, summed by the caller from getArrivedNumber after each
    step), running, backlog (due to depart but not inserted), decisions and missed_decisions."""
    executors = sim.executors.values()
    return NetworkMetrics(sim.now_s, {
        "arrived": float(arrived), "running": float(libsumo.vehicle.getIDCount()),
        "backlog": float(len(libsumo.simulation.getPendingVehicles())),
        "decisions": float(sum(e.decisions for e in executors)),
        "missed_decisions": float(sum(e.misses for e in executors))})


def run_info(spec: EpisodeSpec, mode: str) -> dict[str, str]:
    """What a bag records of the run it holds (its metadata record ``tsc_ros``, which replay and
    plot read): config, controller, policy, scenario, seed, duration_s, actuation, mode, and the
    scenario's clock at stamp 0 (`clock_start_s`, seconds after 00:00, and `clock_start`,
    HH:MM:SS): a header stamp of t s is the scenario's time of day clock_start_s + t."""
    start = clock_start_s(load_config(spec.config), spec.scenario or None, spec.begin, spec.duration_s or None)
    return {"config": str(spec.config), "controller": spec.controller, "policy": spec.policy or "",
            "scenario": spec.scenario, "seed": str(spec.seed), "duration_s": str(spec.duration_s),
            "actuation": ",".join(spec.actuation), "mode": mode, "begin": spec.begin or "",
            "clock_start_s": str(start),
            "clock_start": clock_text(start, with_seconds=True)}
