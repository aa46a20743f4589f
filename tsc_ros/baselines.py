"""The reference controllers: a coordinated fixed-time plan and MaxPressure.

Both answer decisions from `DetectorFrame`s alone, so the same objects run offline
(`trainer.evaluate`) and inside the ROS controller node.

Fixed time (`fixed_time_plan`): expected lane flows of the scenario's peak demand (entry flows
times exact route probabilities), Webster's optimum cycle C = (1.5 L + 5) / (1 - Y) over the
critical lane flow ratios, one common cycle (the longest) so that offsets hold, effective green
split in proportion to each phase's critical ratio and clipped to [gmin, gmax] (lane flows in
through-car equivalents: permissive left turns and right turns weigh more), and a one-way
green wave: phase 0 of each intersection starts (x - x_west) / v_progression after the first.

MaxPressure (Varaiya 2013): at each decision, the phase whose served incoming lanes have the
largest sum of (queue on the lane - mean vehicles on the outgoing lanes it feeds), queues being
the halting vehicles within detector range (Varaiya's x(l, m); counting moving vehicles too was
measurably worse on the corridor: peak ATT 141.1 vs 128.4 s over seeds 0-4).
Keeping the phase extends its green by `extension_s`; changing it runs yellow and all-red and
gives the new phase its minimum green, after which it decides again (acyclic mode).
"""
from __future__ import annotations

from dataclasses import dataclass

from msgs_py.messages import DetectorFrame, GreenPlan
from sim_node.config import CorridorConfig
from sim_node.demand import base_turning_ratios, enumerate_routes
from sim_node.network import IntersectionLayout, Network
from sim_node.executor import SignalStart


@dataclass(frozen=True)
class FixedTimePlan:
    cycle_s: int
    starts: dict[str, SignalStart]
    critical_ratio: dict[str, float]      # Y per intersection


def expected_link_flows(network: Network, scenario: str) -> dict[tuple[str, int], float]:
    """Expected veh/h on every (intersection, link index) for the scenario's configured ratios."""
    cfg: CorridorConfig = network.config
    spec = cfg.demand.scenarios[scenario]
    total = cfg.demand.profile_vph[spec.hour] if cfg.demand.profile_vph else 0.0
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


def fixed_time_plan(network: Network, scenario: str = "peak") -> FixedTimePlan:
    cfg = network.config
    ft = cfg.fixed_time
    lost_s = ft.lost_time_per_phase_s
    inter_s = cfg.signal.yellow_s + cfg.signal.all_red_s
    flows = expected_link_flows(network, scenario) if cfg.demand.sources else {}
    ratios: dict[str, list[float]] = {}
    cycles = {}
    for ident, layout in network.layouts.items():
        y = []
        for phase in layout.phases:
            # lane flows in through-car equivalents while this phase runs: a left turn that
            # yields (g) to opposing traffic costs permissive_left_pcu, a right turn right_turn_pcu
            lane_flow: dict[str, float] = {}
            for k in phase.served_links:
                link = layout.links[k]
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
    xs = {i: l.position_m[0] for i, l in network.layouts.items()}
    west = min(xs.values())
    v = ft.progression_speed_kmh / 3.6
    for ident, layout in network.layouts.items():
        greens = _split(layout, ratios[ident], cycle - inter_s * len(layout.phases))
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


class FixedTimeController:
    """Answers every decision with the plan's green for the next phase (no adjustment)."""

    name = "fixed"

    def __init__(self, layout: IntersectionLayout, start: SignalStart):
        self.layout, self.greens_s = layout, start.greens_s

    def plan(self, frame: DetectorFrame, neighbours: dict[str, DetectorFrame] | None = None) -> GreenPlan:
        q = frame.next_phase_index
        green = float(self.greens_s[q])
        return GreenPlan(frame.intersection, frame.stamp_s, frame.decision_id, q, green,
                         green - frame.green_s[q], self.name)


class MaxPressureController:
    name = "maxpressure"
    acyclic = True

    def __init__(self, layout: IntersectionLayout, extension_s: int = 5):
        self.layout, self.extension_s = layout, int(extension_s)
        in_pos = {lane: k for k, lane in enumerate(layout.in_lanes)}
        out_pos = {lane: k for k, lane in enumerate(layout.out_lanes)}
        # per phase: (incoming lane, the outgoing lanes its served links feed); a lane counts
        # once however many of its links the phase serves
        self._lanes = []
        for phase in layout.phases:
            feeds: dict[int, list[int]] = {}
            for k in phase.served_links:
                link = layout.links[k]
                feeds.setdefault(in_pos[link.in_lane], []).append(out_pos[link.out_lane])
            self._lanes.append(sorted(feeds.items()))

    def pressures(self, frame: DetectorFrame) -> list[float]:
        """Per phase: sum over served incoming lanes of (halting vehicles on the lane - mean
        vehicles on the outgoing lanes it feeds)."""
        c, o = frame.halting, frame.out_counts
        return [float(sum(c[i] - sum(o[j] for j in outs) / len(outs) for i, outs in lanes))
                for lanes in self._lanes]

    def plan(self, frame: DetectorFrame, neighbours: dict[str, DetectorFrame] | None = None) -> GreenPlan:
        pressure = self.pressures(frame)
        current = frame.phase_index
        best = max(range(len(pressure)), key=lambda k: (pressure[k], k == current, -k))
        if best == current:
            green = float(self.extension_s)
        else:
            green = float(self.layout.phases[best].min_green_s)
        return GreenPlan(frame.intersection, frame.stamp_s, frame.decision_id, best, green, 0.0, self.name)
