"""The coordinated fixed-time signal plan every run starts from.

Details: docs/internals.md, "Module notes", `sim_node/fixed_time.py`."""
from __future__ import annotations

from collections.abc import Mapping

from tsc_ros.executor import SignalStart
from tsc_ros.layout import IntersectionLayout
from tsc_ros.plans import FixedTimePlan, PlanPeriod

from .config import NetworkConfig, FixedTimeSpec
from .demand import base_turning_ratios, enumerate_routes
from .road_network import Network

def expected_link_flows(network: Network, scenario: str, total_vph: float | None = None) -> dict[tuple[str, int], float]:
    """Expected veh/h on every (intersection, link index) for the scenario's configured ratios
    (`total_vph`: that entering volume instead of the scenario hour's)."""
    cfg: NetworkConfig = network.config
    spec = cfg.demand.scenarios[scenario]
    total = total_vph if total_vph is not None else (
        cfg.demand.profile_vph[spec.hour] if cfg.demand.profile_vph and spec.hour is not None else 0.0)
    turning = base_turning_ratios(cfg, network)
    link_of: dict[tuple[str, str], list[tuple[str, int]]] = {}
    for ident, layout in network.layouts.items():
        for link in layout.links:
            link_of.setdefault((link.in_edge, link.out_edge), []).append((ident, link.index))
    flows: dict[tuple[str, int], float] = {}
    for name, share in network.source_shares().items():
        for edges, p in enumerate_routes(network, turning, network.sources[name]):
            vph = total * share * p
            for pair in zip(edges, edges[1:]):
                links = link_of.get(pair, ())
                for key in links:          # parallel lane links of one movement share its flow
                    flows[key] = flows.get(key, 0.0) + vph / len(links)
    return flows


def program_plan(network: Network) -> FixedTimePlan:
    """The net's own programs, as plain SUMO runs them: their greens, intergreens (the layouts'
    transitions) and offsets, shifted to the simulated window's begin."""
    begin = network.config.simulation.begin_s
    starts, cycles = {}, {}
    for ident, layout in network.layouts.items():
        greens = tuple(p.initial_green_s for p in layout.phases)
        cycle = sum(greens) + sum(p.transition_s for p in layout.phases)
        starts[ident] = SignalStart(greens, (layout.program_start_s - begin) % cycle)
        cycles[ident] = cycle
    return FixedTimePlan(max(cycles.values()), starts, {i: float("nan") for i in network.layouts})


def fixed_time_plan(network: Network, scenario: str = "peak", begin: str | int | None = None) -> FixedTimePlan:
    """Webster's plan of the scenario's expected flows with a green wave (a window of the
    profile: the plan of the period in force at its begin); for a net whose traffic comes from
    route files (no demand.sources: no flows to plan for), the net's own programs."""
    return time_of_day_plans(network, scenario, begin)[0].plan


def time_of_day_plans(network: Network, scenario: str, begin: str | int | None = None,
                      duration_s: int | None = None) -> tuple[PlanPeriod, ...]:
    """The fixed-time plans of a run, in order: one for a scenario that fixes its hour (its
    hour's plan) or a route-file net (its programs); for a window of the profile (from `begin`,
    default the scenario's; `duration_s` None: to the window's end) one per period of
    `fixed_time.periods` it overlaps, each Webster's plan of the busiest profile hour of its
    period (the first one from the window's begin, stamp 0)."""
    cfg = network.config
    if cfg.route_demand:
        return (PlanPeriod(scenario, 0, None, float("nan"), program_plan(network)),)
    clock, duration_s = cfg.window(scenario, begin, duration_s)
    if clock is None:
        hour = cfg.demand.scenarios[scenario].hour
        return (PlanPeriod(scenario, 0, None, cfg.demand.profile_vph[hour],
                           webster_plan(network.layouts, expected_link_flows(network, scenario), cfg.fixed_time)),)
    periods = cfg.fixed_time.periods
    out = []
    for k, period in enumerate(periods):
        end = periods[k + 1].begin_s if k + 1 < len(periods) else periods[0].begin_s + 86400
        # the period's hours, wrapping past midnight (the last period runs until the first's begin)
        hours = {(h // 3600) % 24 for h in range(period.begin_s, end, 3600)} | {((end - 1) // 3600) % 24}
        design = max(cfg.demand.profile_vph[h] for h in hours)
        # the times of day it runs within [0, 24 h): [begin, end), and [0, end - 24 h) when it wraps
        for lo, hi in ((period.begin_s, min(end, 86400)), (0, end - 86400)):
            a, b = max(lo, clock), min(hi, clock + duration_s)
            if a < b:
                plan = webster_plan(network.layouts, expected_link_flows(network, scenario, design), cfg.fixed_time)
                out.append(PlanPeriod(period.name, a - clock, a, design, plan))
    out.sort(key=lambda p: p.begin_s)
    return tuple(out)


def webster_plan(layouts: Mapping[str, IntersectionLayout], flows: Mapping[tuple[str, int], float],
                 ft: FixedTimeSpec) -> FixedTimePlan:
    """Webster's plan for veh/h `flows` on (intersection, link index): per phase the critical
    lane flow ratio y (lane flows in through-car equivalents over the saturation flow), per
    intersection C = (1.5 L + 5) / (1 - Y) clipped to [min_cycle_s, max_cycle_s], the longest
    of them for all, greens split in proportion to y, and a green wave at progression speed."""
    lost_s = ft.lost_time_per_phase_s
    ratios: dict[str, list[float]] = {}
    cycles = {}
    for ident, layout in layouts.items():
        y = []
        for phase in layout.phases:
            # lane flows in through-car equivalents while this phase runs: a left turn that
            # yields (g) to opposing traffic costs permissive_left_pcu, a right turn right_turn_pcu
            lane_flow: dict[str, float] = {}
            for k in phase.served_links:
                link = layout.link(k)
                pcu = ft.permissive_left_pcu if phase.green_state[k] == "g" else \
                    ft.right_turn_pcu if link.turn == "R" else 1.0
                lane_flow[link.in_lane] = lane_flow.get(link.in_lane, 0.0) + pcu * flows.get((ident, k), 0.0)
            y.append(max(lane_flow.values(), default=0.0) / ft.saturation_flow_vphpl)
        ratios[ident] = y
        big_y = sum(y)
        lost = lost_s * len(layout.phases)
        c0 = (1.5 * lost + 5.0) / (1.0 - big_y) if big_y < 0.95 else float(ft.max_cycle_s)
        cycles[ident] = min(max(c0, ft.min_cycle_s), ft.max_cycle_s)
    cycle = int(round(max(cycles.values())))
    starts = {}
    xs = {i: l.position_m[0] for i, l in layouts.items()}
    west = min(xs.values())
    v = ft.progression_speed_kmh / 3.6
    for ident, layout in layouts.items():
        greens = _split(layout, ratios[ident], cycle - sum(p.transition_s for p in layout.phases))
        offset = int(round((xs[ident] - west) / v)) % cycle
        starts[ident] = SignalStart(tuple(greens), offset)
    return FixedTimePlan(cycle, starts, {i: sum(r) for i, r in ratios.items()})


def _split(layout: IntersectionLayout, y: list[float], green_total_s: int) -> list[int]:
    """Integer greens in proportion to y, within [gmin, gmax], summing to green_total_s when
    the bounds allow (the remainder goes to phase 0, the main street)."""
    phases = layout.phases
    weights = [max(v, 1e-3) for v in y]
    raw = [green_total_s * w / sum(weights) for w in weights]
    greens = [min(max(int(round(g)), p.min_green_s), p.max_green_s) for g, p in zip(raw, phases)]
    for k in [0, *range(1, len(phases))]:
        gap = green_total_s - sum(greens)
        if gap == 0:
            break
        p = phases[k]
        greens[k] = min(max(greens[k] + gap, p.min_green_s), p.max_green_s)
    return greens


def start_plan(network: Network, scenario: str, begin: str | int | None = None) -> FixedTimePlan:
    """Every controller starts from the coordinated fixed-time plan of the scenario (greens and
    green-wave offsets; a window of the profile: its first period's), as a field controller would
    take over from the running plan."""
    return fixed_time_plan(network, scenario, begin)
