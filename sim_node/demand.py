"""Demand: entry flows and turning ratios become SUMO routes, with Turning Ratio Randomization.

Details: docs/internals.md, "Module notes", `sim_node/demand.py`."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .config import ConfigError, NetworkConfig, ScenarioSpec
from .road_network import Network

Movement = tuple[str, str, str]          # (intersection, approach, turn)
TurningRatios = dict[Movement, float]

RATE_STEP_S = 60           # a profile window's flows: one constant-rate interval per minute
MIN_ROUTE_PROBABILITY = 1e-3   # routes below 0.1 % of an entry's flow are dropped, the rest renormalised
MAX_ROUTE_EDGES = 60


@dataclass(frozen=True)
class Demand:
    """What one episode's traffic is: flows per entry (veh/h) and the turning ratios used."""

    scenario: str
    entry_vph: dict[str, float]       # empty for a route-file net
    turning: TurningRatios            # empty for a route-file net
    duration_s: int
    begin_s: int = 0                  # SUMO time at which the episode's window begins
    scale: float = 1.0                # SUMO's --scale of the route files' traffic (route-file nets)
    # a window of the profile: the total rate's factor on entry_vph (the window's mean flows) per
    # RATE_STEP_S interval from begin_s (empty: constant entry_vph)
    rate_factors: tuple[float, ...] = ()
    clock_s: int | None = None        # time of day at the window's begin (None: not on the profile)

    @property
    def clock_start_s(self) -> int:
        """The time of day at the run's stamp 0, as `clock_start_s(cfg, ...)` gives it from the
        config alone: the profile's clock, else SUMO's begin time (a route-file net's own clock,
        `begin_s` of a route-file demand)."""
        return self.clock_s if self.clock_s is not None else self.begin_s

    def entry_steps(self) -> list[tuple[int, int, float]]:
        """(begin, end, factor on entry_vph) in SUMO time, one per constant-rate interval."""
        end = self.begin_s + self.duration_s
        if not self.rate_factors:
            return [(self.begin_s, end, 1.0)]
        return [(self.begin_s + k * RATE_STEP_S, min(self.begin_s + (k + 1) * RATE_STEP_S, end), f)
                for k, f in enumerate(self.rate_factors)]

    def due_vehicles(self) -> float:
        """Vehicles expected to be due to depart over the window (the Poisson flows' mean)."""
        return sum(self.entry_vph.values()) * sum((b - a) * f for a, b, f in self.entry_steps()) / 3600.0


def profile_rate_vph(profile: tuple[float, ...], t_s) -> "np.ndarray":
    """The total entering rate (veh/h) at time of day `t_s` (s, array-like): piecewise linear,
    continuous, through (profile[h-1] + profile[h]) / 2 at each hour boundary h and through
    (6 profile[h] - profile[h-1] - profile[h+1]) / 4 at each hour's midpoint, so that the mean
    over hour h is profile[h] (a midpoint that would fall below 0 is 0; that hour then runs a
    little above its volume). Periodic over the day."""
    p = np.asarray(profile, dtype=float)
    n = len(p)
    prev, nxt = np.roll(p, 1), np.roll(p, -1)
    edge = (prev + p) / 2.0                                   # at h * 3600
    mid = np.maximum((6.0 * p - prev - nxt) / 4.0, 0.0)       # at h * 3600 + 1800
    xs = np.concatenate([[-1800.0], np.ravel(np.column_stack([np.arange(n) * 3600.0, np.arange(n) * 3600.0 + 1800.0])),
                         [n * 3600.0, n * 3600.0 + 1800.0]])
    ys = np.concatenate([[mid[-1]], np.ravel(np.column_stack([edge, mid])), [edge[0], mid[0]]])
    return np.interp(np.mod(np.asarray(t_s, dtype=float), n * 3600.0), xs, ys)


def window_rates(profile: tuple[float, ...], begin_s: int, duration_s: int) -> np.ndarray:
    """The mean total rate (veh/h) over each RATE_STEP_S interval of the window: the rate at the
    interval's midpoint, exact since the rate is linear within an interval that does not straddle
    a knot (knots every 1800 s; --begin is in whole minutes)."""
    starts = np.arange(begin_s, begin_s + duration_s, RATE_STEP_S, dtype=float)
    ends = np.minimum(starts + RATE_STEP_S, begin_s + duration_s)
    return profile_rate_vph(profile, (starts + ends) / 2.0)


def base_turning_ratios(cfg: NetworkConfig, network: Network) -> TurningRatios:
    """The configured ratio of every movement that exists, renormalised per approach over the
    turns the approach really has (a listed turn that does not exist is a config error)."""
    out: TurningRatios = {}
    for ident, layout in network.layouts.items():
        turns_at: dict[str, set[str]] = {}
        for link in layout.links:
            turns_at.setdefault(link.approach, set()).add(link.turn)
        configured = cfg.demand.turning.get(ident, {})
        for approach, turns in turns_at.items():
            given = configured.get(approach)
            ratios = dict(given) if given is not None else dict(cfg.demand.default_turning)
            if given is not None:
                for turn, ratio in ratios.items():
                    if ratio > 0 and turn not in turns:
                        raise ConfigError(f"{cfg.path}: demand.turning.{ident}.{approach}.{turn} = {ratio}: "
                                          f"approach {approach} of {ident} has no {turn} movement")
            kept = {t: ratios.get(t, 0.0) for t in sorted(turns)}
            total = sum(kept.values())
            if total <= 0:
                kept = {t: 1.0 for t in kept}
                total = float(len(kept))
            for turn, ratio in kept.items():
                out[(ident, approach, turn)] = ratio / total
    return out


def randomize_turning_ratios(ratios: TurningRatios, delta: float, rng: np.random.Generator) -> TurningRatios:
    """The paper's multiplicative perturbation, renormalised over each approach's movements."""
    if not 0.0 <= delta <= 1.0:
        raise ValueError(f"turning noise delta = {delta}: must lie in [0, 1]")
    movements = sorted(ratios)
    eps = rng.uniform(-delta, delta, size=len(movements)) if delta > 0 else np.zeros(len(movements))
    scaled = {m: ratios[m] * (1.0 + e) for m, e in zip(movements, eps)}
    totals: dict[tuple[str, str], float] = {}
    for (ident, approach, _), value in scaled.items():
        totals[(ident, approach)] = totals.get((ident, approach), 0.0) + value
    return {m: (v / totals[m[:2]] if totals[m[:2]] > 0 else ratios[m]) for m, v in scaled.items()}


def profile_clock_s(cfg: NetworkConfig, scenario: str, window_begin: int | None) -> int | None:
    """The time of day (s after 00:00) at which a run of the demand profile begins: a profile
    window's begin, else the hour the scenario fixes; None for a route-file net (not on the profile)."""
    if cfg.route_demand:
        return None
    return window_begin if window_begin is not None else cfg.demand.scenarios[scenario].hour * 3600


def clock_start_s(cfg: NetworkConfig, scenario: str, begin: str | int | None = None,
                  duration_s: int | None = None) -> int:
    """The time of day (s after 00:00) at a run's stamp 0, which every stamp of the run counts
    from, from the config alone (what `scenario_demand(...).clock_start_s` gives): the profile's
    clock (`profile_clock_s`), or a route-file net's begin time (SUMO's clock, in which its
    routes depart)."""
    name = cfg.scenario(scenario)
    window_begin, _ = cfg.window(name, begin, duration_s)
    clock = profile_clock_s(cfg, name, window_begin)
    return cfg.simulation.begin_s if clock is None else clock


def scenario_demand(cfg: NetworkConfig, network: Network, scenario: str, *, duration_s: int | None = 3600,
                    volume_scale: float = 1.0, turning_noise: float = 0.0, seed: int = 0,
                    begin: str | int | None = None) -> Demand:
    """The demand of one episode: the scenario hour's entry flows (a window of the profile: its
    rate interval by interval, from `begin`, default the scenario's; `duration_s` None: the
    scenario's window), scaled, with turning ratios drawn with `turning_noise` (delta) from a
    generator seeded by `seed`.

    A route-file net keeps its own routes: `volume_scale` becomes SUMO's `--scale` (vehicles
    duplicated or dropped at random), and turning-ratio noise is refused, since its vehicles'
    routes are fixed in the files (a ConfigError, never silently ignored)."""
    scenario = cfg.scenario(scenario)
    if not volume_scale > 0:
        raise ValueError(f"volume scale = {volume_scale}: must be > 0")
    window_begin, duration_s = cfg.window(scenario, begin, duration_s)
    begin = cfg.simulation.begin_s
    if cfg.route_demand:
        if turning_noise > 0:
            raise ConfigError(f"{cfg.path}: turning-ratio randomization (delta = {turning_noise:g}) needs "
                              "demand.sources: this net's traffic comes from its route files, whose "
                              "routes are fixed; run with turning noise 0 (--turning static)")
        return Demand(scenario, {}, {}, int(duration_s), begin, float(volume_scale))
    spec: ScenarioSpec = cfg.demand.scenarios[scenario]
    base = base_turning_ratios(cfg, network)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x7A11]))
    turning = randomize_turning_ratios(base, turning_noise, rng)
    if window_begin is None:
        total = cfg.demand.profile_vph[spec.hour] * volume_scale
        entry = {name: share * total for name, share in network.source_shares().items()}
        return Demand(scenario, entry, turning, int(duration_s), begin, clock_s=profile_clock_s(cfg, scenario, None))
    rates = window_rates(cfg.demand.profile_vph, window_begin, duration_s)
    steps = np.minimum(RATE_STEP_S, window_begin + duration_s - (window_begin + RATE_STEP_S * np.arange(len(rates))))
    mean = float(np.sum(rates * steps) / duration_s)
    total = mean * volume_scale
    entry = {name: share * total for name, share in network.source_shares().items()}
    factors = tuple(float(r / mean) if mean > 0 else 0.0 for r in rates)
    return Demand(scenario, entry, turning, int(duration_s), window_begin, rate_factors=factors,
                  clock_s=profile_clock_s(cfg, scenario, window_begin))


def enumerate_routes(network: Network, turning: TurningRatios, start_edge: str) -> list[tuple[tuple[str, ...], float]]:
    """Every route from `start_edge` to where the network ends, with its probability."""
    approach_of = network.approach_edges()
    out_edge: dict[Movement, str] = {}
    for ident, layout in network.layouts.items():
        for link in layout.links:
            out_edge[(ident, link.approach, link.turn)] = link.out_edge
    routes: list[tuple[tuple[str, ...], float]] = []
    stack = [((start_edge,), 1.0)]
    while stack:
        path, prob = stack.pop()
        edge = path[-1]
        if edge in approach_of:
            ident, approach = approach_of[edge]
            options = [(out_edge[m], turning[m]) for m in sorted(turning) if m[0] == ident and m[1] == approach]
        else:
            nxt = network.successors.get(edge, ())
            options = [(e, 1.0 / len(nxt)) for e in nxt]
        if not options:
            routes.append((path, prob))
            continue
        for e, p in options:
            q = prob * p
            if q < MIN_ROUTE_PROBABILITY or e in path or len(path) >= MAX_ROUTE_EDGES:
                continue   # negligible, looping or endless: dropped, the rest renormalised
            stack.append(((*path, e), q))
    total = sum(p for _, p in routes)
    if total <= 0:
        raise ConfigError(f"{network.config.path}: no route leaves entry edge {start_edge}")
    return sorted(((r, p / total) for r, p in routes), key=lambda rp: rp[0])


def write_routes(network: Network, demand: Demand, path: Path) -> Path:
    """A SUMO route file: one routeDistribution per entry point, then its Poisson flows (one, or
    one per constant-rate interval of a profile window), sorted by begin as SUMO reads them."""
    rows = ['<routes>',
            '  <vType id="car" vClass="passenger" length="5" minGap="2.5" accel="2.6" decel="4.5" sigma="0.5"/>']
    flows = []
    steps = demand.entry_steps()
    for name in sorted(demand.entry_vph):
        vph = demand.entry_vph[name]
        if vph <= 0:
            continue
        routes = enumerate_routes(network, demand.turning, network.sources[name])
        dist = f"from_{name}"
        rows.append(f'  <routeDistribution id="{dist}">')
        for k, (edges, p) in enumerate(routes):
            rows.append(f'    <route id="{dist}_{k}" edges="{" ".join(edges)}" probability="{p:.9f}"/>')
        rows.append('  </routeDistribution>')
        for k, (begin, end, factor) in enumerate(steps):
            if factor > 0:
                flow = name if len(steps) == 1 else f"{name}.{k}"
                flows.append((begin, name, f'  <flow id="{flow}" type="car" route="{dist}" begin="{begin}" end="{end}" '
                                           f'period="exp({vph * factor / 3600.0:.9f})" departLane="best" departSpeed="max"/>'))
    rows += [row for _, _, row in sorted(flows)]
    rows.append('</routes>')
    path.write_text("\n".join(rows) + "\n")
    return path
