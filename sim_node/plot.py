"""Pictures of a run: signal timing, queues and the time-space diagram of the arterial.

Details: docs/internals.md, "Module notes", `sim_node/plot.py`."""
from __future__ import annotations

import argparse
import bisect
import json
import math
import sys
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Patch, Polygon  # noqa: E402
from matplotlib.ticker import FixedLocator, FuncFormatter  # noqa: E402

from sim_node.config import OPPOSITE, clock_text  # noqa: E402
from sim_node.invariants import STATE_LOG_COLUMNS  # noqa: E402

COLORS = {"green": "#2ca02c", "yellow": "#f2c200", "all_red": "#d62728", "red": "#d62728", "waiting": "#f0a8a8"}
LABELS = {"green": "green", "yellow": "yellow", "all_red": "all-red", "red": "red", "waiting": "red (not served)"}
WINDOW_S = 600          # the timing and queue figures' default window; the time-space diagram's is the run
BAND_COLOR = "#7fc97f"
DECIDED_COLOR = "#145a14"
JAM_SPACING_M = 7.5     # a stopped passenger car and its gap (SUMO's defaults: 5 m + 2.5 m)
_TURN_WORDS = {"L": "left", "T": "through", "R": "right"}


class PlotError(ValueError):
    """Bad input (the message names file, option or value)."""


@dataclass(frozen=True)
class Interval:
    phase: int
    kind: str        # green, yellow, all_red
    start_s: float
    end_s: float


@dataclass
class RunTimeline:
    """What the timing diagrams need of a run, per intersection."""

    end_s: float
    intervals: dict[str, list[Interval]]
    decided: dict[str, list[tuple[float, int, float, float]]]    # (stamp, phase, green_s, delta_s)
    queues: dict[str, dict[str, list[tuple[float, int]]]]        # id -> lane -> (t, halting)
    run_info: dict[str, str]
    # the scenario's time of day (s after 00:00) at stamp 0, when the source says (a bag's run
    # info, a state log's header); None: the axes count simulated seconds
    clock_start_s: float | None = None
    acyclic: frozenset[str] = frozenset()       # intersections run acyclic (their order is free)


def _time_axis(ax, clock_start_s: float | None, window: tuple[float, float]) -> None:
    """The x axis in the scenario's time of day where the run says when it starts."""
    if clock_start_s is None:
        ax.set_xlabel("simulated time (s)")
        return
    span = window[1] - window[0]
    step = next((s for s in (30, 60, 120, 300, 600, 900, 1800, 3600, 7200) if span / s <= 10), 14400)
    first = math.ceil((clock_start_s + window[0]) / step) * step - clock_start_s
    ax.xaxis.set_major_locator(FixedLocator([first + k * step for k in range(int((window[1] - first) // step) + 1)]))
    ax.xaxis.set_major_formatter(FuncFormatter(lambda x, _: clock_text(clock_start_s + x, step < 60)))
    ax.set_xlabel("time of day (the scenario's clock)")


def _intervals(seconds: list[tuple[float, int, str]]) -> list[Interval]:
    """(t, phase, interval) per second, in time order -> intervals [t, t')."""
    out: list[Interval] = []
    for t, phase, kind in seconds:
        if out and out[-1].phase == phase and out[-1].kind == kind and out[-1].end_s == t:
            out[-1] = Interval(phase, kind, out[-1].start_s, t + 1.0)
        else:
            out.append(Interval(phase, kind, t, t + 1.0))
    return out


def timeline_from_bag(path: Path) -> RunTimeline:
    from msgs_py.bag import Bag
    from .replay import recorded_frames, recorded_plans

    bag = Bag(path)
    seconds = recorded_frames(bag)
    per: dict[str, list[tuple[float, int, str]]] = defaultdict(list)
    queues: dict[str, dict[str, list[tuple[float, int]]]] = defaultdict(lambda: defaultdict(list))
    for t in sorted(seconds):
        for ident, frame in seconds[t].items():
            # a frame of second t reports the interval that runs from t on
            per[ident].append((t, frame.phase_index, frame.interval))
            for lane, halting in zip(frame.lane_ids, frame.halting):
                queues[ident][lane].append((t, halting))
    decided: dict[str, list] = defaultdict(list)
    for (ident, _), plan in sorted(recorded_plans(bag).items(), key=lambda kv: kv[1].stamp_s):
        decided[ident].append((plan.stamp_s, plan.phase_index, plan.green_s, plan.delta_s))
    if not per:
        raise PlotError(f"{path}: no detector frames in this bag")
    info = bag.run_info
    clock = float(info["clock_start_s"]) if info.get("clock_start_s") else None
    acyclic = frozenset(per) if info.get("controller") == "maxpressure" else frozenset()
    return RunTimeline(max(seconds) + 1.0, {i: _intervals(s) for i, s in per.items()}, dict(decided),
                       {i: dict(q) for i, q in queues.items()}, info, clock, acyclic)


def timeline_from_state_log(path: Path) -> RunTimeline:
    from sim_node.invariants import read_state_log, read_state_log_header
    try:
        per, end_s = read_state_log(path)
        header = read_state_log_header(path)
    except (ValueError, IndexError) as error:
        raise PlotError(f"{path}: not a state log ({error})") from None
    intervals = {i: [Interval(s.phase_index, s.interval, float(s.start_s), float(s.end_s)) for s in segs]
                 for i, segs in per.items()}
    decided: dict[str, list] = defaultdict(list)
    for line in path.read_text().splitlines():
        parts = line.split()
        if len(parts) == 6 and parts[3] == "green" and not line.startswith("#"):
            decided[parts[1]].append((float(parts[0]), int(parts[2]), float(parts[4]), math.nan))
    clock = float(header["clock_start_s"]) if header.get("clock_start_s") else None
    acyclic = frozenset(i for i in header.get("acyclic", "").split(",") if i)
    return RunTimeline(float(end_s), intervals, dict(decided), {}, {"config": header.get("config", "")}, clock,
                       acyclic)


# ---------------------------------------------------------------------------------------------
# Figures
# ---------------------------------------------------------------------------------------------

def _legend_handles(kinds=("green", "yellow", "all_red")):
    return [Patch(color=COLORS[k], label=LABELS[k]) for k in kinds]


@dataclass(frozen=True)
class GreenRun:
    """One green as it ran, with the plan that decided it (None: no plan, as at the start)."""
    phase: int
    start_s: float
    end_s: float
    decided_s: float | None
    delta_s: float

    @property
    def ran_s(self) -> float:
        return self.end_s - self.start_s

    @property
    def cut(self) -> bool:
        """Ended before its decided green (local actuation's gap-out; greens are whole seconds)."""
        return self.decided_s is not None and self.ran_s < self.decided_s - 0.5


def green_runs(intervals: list[Interval], decided: list) -> list[GreenRun]:
    """The greens of `intervals` in time order, each with the latest plan for its phase made
    at most 10 s before it began (a plan answers the decision at the end of the green before)."""
    out = []
    for iv in intervals:
        if iv.kind != "green":
            continue
        plans = [d for d in decided if d[1] == iv.phase and iv.start_s - 10 <= d[0] <= iv.start_s]
        _, _, green_s, delta_s = plans[-1] if plans else (None, None, None, math.nan)
        out.append(GreenRun(iv.phase, iv.start_s, iv.end_s, green_s, delta_s))
    return out


def skipped_phases(runs: list[GreenRun], n_phases: int) -> list[tuple[float, int]]:
    """(time, phase) of every phase a cyclic signal passed over: between two greens in a row
    the phases of the cycle between them (local actuation's skip: no call), at the start of the
    second green."""
    out = []
    for a, b in zip(runs, runs[1:]):
        k = (a.phase + 1) % n_phases
        while k != b.phase and k != a.phase:
            out.append((b.start_s, k))
            k = (k + 1) % n_phases
    return out


def _fits(ax, text: str, width_s: float, fontsize: float) -> bool:
    """Whether `text` (its longest line) fits in `width_s` of the axes' x range."""
    fig = ax.figure
    axes_px = ax.get_window_extent().width or fig.get_figwidth() * fig.dpi * 0.8
    lo, hi = ax.get_xlim()
    text_px = max(len(line) for line in text.split("\n")) * fontsize * 0.72 * fig.dpi / 72     # bold
    return width_s * axes_px / (hi - lo) >= text_px + 4


def timing_figure(ident: str, intervals: list[Interval], decided: list, window: tuple[float, float],
                  phase_names: list[str] | None, out: Path, clock_start_s: float | None = None,
                  cyclic: bool = True) -> Path:
    """One row per phase: its greens as they ran (labelled with their length, and with the
    decided green where local actuation ended one before it: a bracket over the bar), its yellow and
    all-red, red while another phase is served, and the phases a cyclic signal skipped."""
    runs = green_runs(intervals, decided)
    n_phases = max([iv.phase for iv in intervals] + [len(phase_names or []) - 1]) + 1
    fig, ax = plt.subplots(figsize=(12, 1.6 + 0.8 * n_phases))
    lo, hi = window
    for k in range(n_phases):      # red unless served: the row's background
        ax.barh(k, hi - lo, left=lo, height=0.6, color=COLORS["waiting"], linewidth=0)
    for iv in intervals:
        if iv.end_s <= lo or iv.start_s >= hi:
            continue
        ax.barh(iv.phase, iv.end_s - iv.start_s, left=iv.start_s, height=0.6, color=COLORS[iv.kind],
                edgecolor="black", linewidth=0.3)
    visible = [run for run in runs if run.end_s > lo and run.start_s < hi]
    for run in visible:
        if run.cut:     # the decided green, as a bracket over the bar: where the gap-out cut it
            y = run.phase - 0.38
            ax.plot([run.start_s, run.start_s + run.decided_s], [y, y], color=DECIDED_COLOR, linewidth=1.2,
                    solid_capstyle="butt")
            ax.plot([run.start_s + run.decided_s] * 2, [y - 0.06, y + 0.06], color=DECIDED_COLOR, linewidth=1.2)
    skips = [(t, k) for t, k in skipped_phases(runs, n_phases) if lo <= t <= hi] if cyclic else []
    for t, k in skips:
        ax.plot([t], [k], marker="X", color="black", markersize=6, linestyle="none")
    names = phase_names or [f"phase {k}" for k in range(n_phases)]
    ax.set_yticks(range(n_phases), [f"{k}: {names[k]}" if k < len(names) else f"phase {k}" for k in range(n_phases)])
    ax.set_ylim(n_phases - 0.5, -0.5)
    ax.set_xlim(lo, hi)
    _time_axis(ax, clock_start_s, window)
    ax.set_title(f"{ident}: signal timing as it ran (labels: the green's length, s; its Δt)")
    handles = _legend_handles(("green", "yellow", "all_red", "waiting"))
    if any(run.cut for run in visible):
        handles.append(Line2D([], [], color=DECIDED_COLOR, linewidth=1.2,
                              label="decided green, where a gap-out ended it early"))
    if skips:
        handles.append(Line2D([], [], marker="X", color="black", linestyle="none", label="skipped (no call)"))
    ax.legend(handles=handles, loc="upper left", fontsize=8, bbox_to_anchor=(1.0, 1.0))
    ax.grid(axis="x", alpha=0.3)
    fig.tight_layout()
    for run in visible:     # labels last, measured against the axes as laid out
        shown_lo, shown_hi = max(run.start_s, lo), min(run.end_s, hi)
        label = f"{run.ran_s:g} s" + (f" of {run.decided_s:g}" if run.cut else "")
        delta = "" if math.isnan(run.delta_s) else f"\nΔt {run.delta_s:+g}"
        for text in (label + delta, label, f"{run.ran_s:g} s", f"{run.ran_s:g}"):
            if _fits(ax, text, shown_hi - shown_lo, 7):
                ax.text((shown_lo + shown_hi) / 2, run.phase, text, ha="center", va="center", fontsize=7,
                        color="white", fontweight="bold", clip_on=True)
                break
    path = out / f"timing_{ident}.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


@dataclass(frozen=True)
class LaneGroup:
    """Incoming lanes of one approach with the same movements (a left-turn pocket, the through
    lanes), the signal index whose colour they follow, and how many stopped vehicles their
    detectors can hold."""
    name: str
    lanes: tuple[str, ...]
    signal_index: int
    capacity_veh: int


def lane_groups(layout, range_m: float) -> list[LaneGroup]:
    """`layout`'s incoming lanes grouped per approach into its left-turn lanes (pockets: lanes
    whose links all turn left), its right-turn lanes, and its through lanes (every lane with a
    through movement, shared ones too), in approach order; each group follows its through
    link's signal (else its left's, else its right's) and holds what its detectors cover (the
    lanes' detector stretches, else `range_m` of each lane) at JAM_SPACING_M per stopped vehicle."""
    groups: dict[tuple[str, str], list[str]] = defaultdict(list)
    links_of: dict[str, list] = defaultdict(list)
    for link in layout.links:
        links_of[link.in_lane].append(link)
    for lane in layout.in_lanes:
        links = links_of.get(lane)
        if not links:
            continue
        turns = {l.turn for l in links}
        kind = "L" if turns == {"L"} else "R" if turns == {"R"} else "T"
        groups[(links[0].approach, kind)].append(lane)
    out = []
    for (approach, kind), lanes in sorted(groups.items(), key=lambda kv: ("NESW".index(kv[0][0]), "LTR".index(kv[0][1]))):
        links = [l for lane in lanes for l in links_of[lane]]
        lead = next(l for t in "TLR" for l in links if l.turn == t)
        covered = 0.0
        for lane in lanes:
            pieces = layout.detector_stretch.get(lane)
            covered += (sum(b - a for _, a, b in pieces) if pieces
                        else min(range_m, layout.lane_lengths_m.get(lane, range_m)))
        shared = sorted({l.turn for l in links} - {kind}, key="LTR".index)
        extra = f", shared {'/'.join(_TURN_WORDS[t] for t in shared)}" if shared else ""
        out.append(LaneGroup(f"{approach} {_TURN_WORDS[kind]} ({len(lanes)} lane{'s' if len(lanes) > 1 else ''}{extra})",
                             tuple(lanes), lead.index, int(covered // JAM_SPACING_M)))
    return out


def _signal_spans(layout, intervals: list[Interval], index: int, window: tuple[float, float]
                  ) -> dict[str, list[tuple[float, float]]]:
    """Per colour (green, yellow, red), the (start, length) spans signal `index` shows."""
    spans: dict[str, list[tuple[float, float]]] = defaultdict(list)
    lo, hi = window
    for iv in intervals:
        if iv.end_s <= lo or iv.start_s >= hi:
            continue
        char = _signal_state(layout, iv)[index]
        kind = "green" if char in "Gg" else "yellow" if char in "yYuU" else "red"
        spans[kind].append((iv.start_s, iv.end_s - iv.start_s))
    return spans


def queue_figure(ident: str, lanes: dict[str, list[tuple[float, int]]], layout, intervals: list[Interval],
                 range_m: float, window: tuple[float, float], out: Path, clock_start_s: float | None = None) -> Path:
    """Per approach, the stopped vehicles of each lane group within its detectors, the most
    its detectors can hold (dashed: a queue beyond them is not seen), and the group's signal
    under it."""
    groups = [g for g in lane_groups(layout, range_m) if any(lane in lanes for lane in g.lanes)]
    approaches = list(dict.fromkeys(g.name.split()[0] for g in groups))
    fig, axes = plt.subplots(len(approaches), 1, figsize=(12, 1.0 + 2.1 * len(approaches)), sharex=True,
                             squeeze=False)
    lo, hi = window
    for ax, approach in zip(axes[:, 0], approaches):
        mine = [g for g in groups if g.name.split()[0] == approach]
        top = max([g.capacity_veh for g in mine] + [1]) * 1.15
        strip = top * 0.07
        for j, group in enumerate(mine):
            total: dict[float, int] = defaultdict(int)
            for lane in group.lanes:
                for t, halting in lanes.get(lane, ()):
                    if lo <= t <= hi:
                        total[t] += halting
            points = sorted(total.items())
            line, = ax.step([t for t, _ in points], [q for _, q in points], where="post", linewidth=1.2,
                            label=group.name)
            ax.axhline(group.capacity_veh, color=line.get_color(), linestyle="--", linewidth=0.8)
            for kind, spans in _signal_spans(layout, intervals, group.signal_index, window).items():
                ax.broken_barh(spans, (-(j + 1) * strip * 1.25, strip), color=COLORS[kind], linewidth=0)
            ax.text(lo, -(j + 0.5) * strip * 1.25, f"{group.name.split(' (')[0]} ", fontsize=6, va="center",
                    ha="right", clip_on=False)
        ax.set_ylim(-(len(mine)) * strip * 1.25 - strip * 0.3, top)
        ax.set_yticks([t for t in ax.get_yticks() if 0 <= t <= top])
        ax.set_ylabel(f"{approach}: stopped (veh)", fontsize=8)
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlim(lo, hi)
    _time_axis(axes[-1, 0], clock_start_s, window)
    fig.suptitle(f"{ident}: stopped vehicles per lane group within its detectors ({range_m:g} m from the stop line),\n"
                 "dashed: the most they hold (a longer queue is not seen); below each: the group's signal", fontsize=11)
    fig.tight_layout()
    path = out / f"queues_{ident}.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _signal_state(layout, iv: Interval) -> str:
    if iv.kind == "green":
        return layout.phases[iv.phase].green_state
    return layout.yellow_state(iv.phase) if iv.kind == "yellow" else layout.all_red_state()


_BOUND = {"E": "eastbound", "W": "westbound", "N": "northbound", "S": "southbound"}


def arterial_of(network, text: str | None) -> tuple[str, ...]:
    """The intersections a time-space diagram runs along, in order: `text` (``--arterial``,
    comma-separated ids) or, when None, every intersection in the config's order; PlotError
    unless each is next to the one before (a neighbour), so that they are one road."""
    layouts = network.layouts
    if text is None:
        ids, where = tuple(layouts), f"{network.config.path.name}: its intersections in the config's order:"
    else:
        ids, where = tuple(t.strip() for t in text.split(",") if t.strip()), f"--arterial {text!r}:"
        unknown = [i for i in ids if i not in layouts]
        if unknown:
            raise PlotError(f"{where} {', '.join(unknown)} is no intersection of {network.config.path.name} "
                            f"(it has {', '.join(layouts)})")
        if len(ids) < 2 or len(set(ids)) != len(ids):
            raise PlotError(f"{where} name two or more intersections along one road, each once")
    for a, b in zip(ids, ids[1:]):
        if b not in layouts[a].neighbours:
            raise PlotError(f"{where} {a} and {b} are not neighbours, so not one road; name the road's "
                            "intersections in order with --arterial ID,ID,...")
    return ids


def _green_spans(layout, intervals: list[Interval], index: int) -> tuple[list[float], list[float]]:
    """The (starts, ends) of the greens signal `index` shows, in time order."""
    starts, ends = [], []
    for iv in intervals:
        if _signal_state(layout, iv)[index] in "Gg":
            if ends and ends[-1] == iv.start_s:
                ends[-1] = iv.end_s
            else:
                starts.append(iv.start_s)
                ends.append(iv.end_s)
    return starts, ends


def through_bands(stops: list[tuple[float, tuple[list[float], list[float]]]], speed_mps: float,
                  window: tuple[float, float], step_s: float = 1.0) -> list[tuple[float, float]]:
    """The progression bands of one direction: the (first, last) times at its first stop line
    from which a vehicle at `speed_mps`, without stopping, meets green at every stop line after;
    `stops` are (distance from the first stop line, that signal's green spans) in the order of
    travel, the first at distance 0."""
    def green(spans, t: float) -> bool:
        starts, ends = spans
        k = bisect.bisect_right(starts, t) - 1
        return k >= 0 and t < ends[k]

    lo, hi = window
    bands: list[tuple[float, float]] = []
    t = lo
    while t < hi:
        if all(green(spans, t + d / speed_mps) for d, spans in stops):
            if bands and abs(bands[-1][1] - t) < 1e-9:
                bands[-1] = (bands[-1][0], t + step_s)
            else:
                bands.append((t, t + step_s))
        t += step_s
    return bands


def time_space_figure(network, timeline: RunTimeline, fcd: Path, window: tuple[float, float], out: Path,
                      arterial: tuple[str, ...] | None = None) -> Path:
    """Trajectories along the arterial (`arterial_of`'s intersections), the through signal at
    each stop line, and the progression bands at the design speed (the arterial's speed limit),
    per direction of travel, on one distance axis from the first intersection."""
    import sumolib

    net = sumolib.net.readNet(str(network.net_file))
    layouts = [network.layouts[i] for i in (arterial or arterial_of(network, None))]
    (x0, y0), (x1, y1) = layouts[0].position_m, layouts[-1].position_m
    length = math.hypot(x1 - x0, y1 - y0)
    ux, uy = ((x1 - x0) / length, (y1 - y0) / length) if length else (1.0, 0.0)

    def along(x: float, y: float) -> float:
        return (x - x0) * ux + (y - y0) * uy

    # the way from the first intersection to the last, by its larger component (E on the corridor)
    ahead = ("E" if ux > 0 else "W") if abs(ux) >= abs(uy) else ("N" if uy > 0 else "S")
    # travel direction -> the approach it comes from
    directions = {_BOUND[ahead]: OPPOSITE[ahead], _BOUND[OPPOSITE[ahead]]: ahead}
    back = _BOUND[OPPOSITE[ahead]]
    edges, stops, speeds = {}, {}, {}
    for name, approach in directions.items():
        through = [l for lay in layouts for l in lay.links if l.approach == approach and l.turn == "T"]
        edges[name] = {l.in_edge for l in through} | {l.out_edge for l in through}
        stops[name] = []
        for lay in layouts:
            link = next((l for l in lay.links if l.approach == approach and l.turn == "T"), None)
            if link is not None:
                x, y = net.getLane(link.in_lane).getShape()[-1]
                stops[name].append((lay, link.index, along(x, y)))
        limits = sorted(net.getLane(l.in_lane).getSpeed() for l in through)
        speeds[name] = limits[len(limits) // 2] if limits else 13.89
    lo, hi = window
    tracks: dict[str, dict[str, list[tuple[float, float]]]] = {name: defaultdict(list) for name in directions}
    try:
        for step, vehicle in sumolib.xml.parse_fast_nested(str(fcd), "timestep", ["time"], "vehicle",
                                                          ["id", "x", "y", "lane"]):
            t = float(step.time)
            if t < lo or t > hi:
                continue
            edge = vehicle.lane.rsplit("_", 1)[0]
            for name in directions:
                if edge in edges[name] or (edge.startswith(":") and tracks[name].get(vehicle.id)):
                    tracks[name][vehicle.id].append((t, along(float(vehicle.x), float(vehicle.y))))
    except Exception as error:    # sumolib raises whatever the XML parser does
        raise PlotError(f"{fcd}: not SUMO floating car data ({type(error).__name__}: {error})") from None
    width = min(48.0, max(12.0, 12.0 * (hi - lo) / 900.0))     # about 75 s per inch, at most 48 in
    fig, axes = plt.subplots(2, 1, figsize=(width, 9), sharex=True)
    for ax, name in zip(axes, directions):
        # the progression bands: from the first stop line in the direction of travel
        travel = sorted(stops[name], key=lambda s: s[2], reverse=(name == back))
        if len(travel) >= 2:
            first, v = travel[0][2], speeds[name]
            spans = [(abs(pos - first), _green_spans(lay, timeline.intervals.get(lay.id, []), index))
                     for lay, index, pos in travel]
            last = travel[-1][2]
            reach = abs(last - first) / v
            for a, b in through_bands(spans, v, (lo - reach, hi)):
                ax.add_patch(Polygon([(a, first), (b, first), (b + reach, last), (a + reach, last)],
                                     closed=True, facecolor=BAND_COLOR, alpha=0.35, edgecolor="none", zorder=0))
        for points in tracks[name].values():
            # a vehicle that leaves the arterial and comes back is drawn as separate pieces
            piece: list[tuple[float, float]] = []
            for p in points:
                if piece and p[0] - piece[-1][0] > 1.5:
                    ax.plot(*zip(*piece), color="#1f4e9c", linewidth=0.5, alpha=0.6)
                    piece = []
                piece.append(p)
            if piece:
                ax.plot(*zip(*piece), color="#1f4e9c", linewidth=0.5, alpha=0.6)
        for lay, index, pos in stops[name]:
            for iv in timeline.intervals.get(lay.id, []):
                if iv.end_s <= lo or iv.start_s >= hi:
                    continue
                char = _signal_state(lay, iv)[index]
                kind = "green" if char in "Gg" else "yellow" if char == "y" else "red"
                ax.plot([max(iv.start_s, lo), min(iv.end_s, hi)], [pos, pos], color=COLORS[kind],
                        linewidth=4, solid_capstyle="butt")
            ax.text(lo, pos, f" {lay.id}", va="bottom", fontsize=8)
        ax.set_ylabel("distance along the arterial (m)")
        ax.set_title(f"{name}: vehicle trajectories, the through signal at each stop line, and the "
                     f"progression band at the design speed ({speeds[name] * 3.6:.0f} km/h)")
        ax.grid(alpha=0.3)
        if name == back:
            ax.invert_yaxis()     # travel goes up the page in both panels
    axes[-1].set_xlim(lo, hi)
    _time_axis(axes[-1], timeline.clock_start_s, window)
    axes[0].legend(handles=[*_legend_handles(("green", "yellow", "red")),
                            Line2D([], [], color="#1f4e9c", label="vehicle"),
                            Patch(color=BAND_COLOR, alpha=0.35, label="progression band")],
                   loc="upper right", fontsize=8, ncol=5)
    fig.tight_layout()
    path = out / "time_space.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def metrics_figure(report: dict, source: Path, out: Path) -> Path:
    rows = report.get("per_seed")
    if not isinstance(rows, list) or not rows:
        raise PlotError(f"{source}: not a tsc-ros report (no per_seed records)")
    keys = [("att_s", "ATT"), ("awt_s", "AWT"), ("ad_s", "AD")]
    fig, ax = plt.subplots(figsize=(8, 4))
    width = 0.8 / len(rows)
    for k, row in enumerate(rows):
        ax.bar([i + k * width for i in range(len(keys))], [row[key] for key, _ in keys], width,
               label=f"seed {row.get('seed', k)}")
    ax.set_xticks([i + 0.4 - width / 2 for i in range(len(keys))], [f"{label} (s)" for _, label in keys])
    ax.set_ylabel("seconds per vehicle")
    ax.set_title(f"{report.get('controller', '?')} on {report.get('scenario', '?')}: travel time (ATT), "
                 "waiting time (AWT), delay (AD)")
    ax.legend(fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    path = out / "metrics.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def hours_figure(reports: list[tuple[Path, dict]], out: Path) -> Path:
    """ATT per simulated hour of each report, one line each, labelled by its controller."""
    fig, ax = plt.subplots(figsize=(10, 4.5))
    labels = None
    for source, report in reports:
        hours = report.get("per_hour")
        if not isinstance(hours, list) or len(hours) < 2:
            raise PlotError(f"{source}: no per-hour metrics (a run of more than an hour has per_hour)")
        x = [h["begin_s"] / 3600.0 for h in hours]
        y = [h["att_s"] for h in hours]
        std = [h.get("att_s_std", 0.0) for h in hours]
        seeds = report.get("seeds", [])
        line, = ax.plot(x, y, marker="o", markersize=3,
                        label=f"{report.get('controller', '?')}"
                              f"{' + ' + ','.join(report['actuation']) if report.get('actuation') else ''}"
                              f" ({len(seeds)} seed{'s' if len(seeds) != 1 else ''})")
        ax.fill_between(x, [a - b for a, b in zip(y, std)], [a + b for a, b in zip(y, std)],
                        color=line.get_color(), alpha=0.15)
        labels = labels or [h["clock"] or f"+{h['begin_s'] // 3600} h" for h in hours]
    ax.set_xticks([h for h in range(len(labels))][::2], labels[::2], rotation=45, fontsize=8)
    ax.set_xlabel("simulated hour (vehicles by scheduled departure)")
    ax.set_ylabel("ATT, s per vehicle")
    first = reports[0][1]
    ax.set_title(f"Average travel time per hour on {first.get('scenario', '?')}")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    path = out / "att_per_hour.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _read_report(source: Path) -> dict:
    try:
        return json.loads(source.read_text())
    except json.JSONDecodeError as error:
        raise PlotError(f"{source}: not JSON ({error})") from None


# ---------------------------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------------------------

def _window(text: str | None, end_s: float, default_s: float = WINDOW_S) -> tuple[float, float]:
    """`--window START:END`, else `default_s` in the middle of the run."""
    if text is None:
        start = max(0.0, (end_s - default_s) / 2)
        return start, min(end_s, start + default_s)
    try:
        lo, hi = (float(v) for v in text.split(":"))
    except ValueError:
        raise PlotError(f"--window {text!r}: expected START:END in simulated seconds") from None
    if not 0 <= lo < hi:
        raise PlotError(f"--window {text!r}: needs 0 <= START < END")
    return lo, hi


def _kind(path: Path) -> str:
    if not path.is_file():
        raise PlotError(f"{path}: no such file")
    head = path.open("rb").read(4096)
    if head.startswith(b"\x89MCAP"):
        return "bag"
    if head.lstrip().startswith(b"{"):
        return "report"
    if head.startswith(b"# ") and STATE_LOG_COLUMNS.encode() in head:
        return "state_log"
    raise PlotError(f"{path}: neither an MCAP bag, a JSON report nor a state log")


def plot(source: Path, out: Path, fcd: Path | None = None, window: str | None = None,
         config: str | None = None, arterial: str | None = None) -> list[Path]:
    """Every figure `source` gives, written into `out`; returns their paths."""
    kind = _kind(source)
    if arterial is not None and fcd is None:
        raise PlotError(f"--arterial {arterial!r}: names the road of the time-space diagram, which needs --fcd")
    out.mkdir(parents=True, exist_ok=True)
    if kind == "report":
        report = _read_report(source)
        paths = [metrics_figure(report, source, out)]
        if len(report.get("per_hour") or ()) > 1:
            paths.append(hours_figure([(source, report)], out))
        return paths
    timeline = timeline_from_bag(source) if kind == "bag" else timeline_from_state_log(source)
    lo, hi = _window(window, timeline.end_s)
    whole = _window(window, timeline.end_s, default_s=timeline.end_s)     # the time-space diagram's
    network = None
    config = config or timeline.run_info.get("config")
    if config:
        from sim_node.config import ConfigError, load_config
        from sim_node.network import load_network
        try:
            network = load_network(load_config(config))
        except (ConfigError, ValueError) as error:
            raise PlotError(str(error)) from None
    if fcd is not None and network is None:
        raise PlotError(f"--fcd {fcd}: the time-space diagram needs the network: give --config")
    if fcd is not None and not fcd.is_file():
        raise PlotError(f"--fcd {fcd}: no such file")
    road = arterial_of(network, arterial) if fcd is not None else None     # refused before any figure
    paths = []
    for ident in sorted(timeline.intervals):
        layout = network.layouts.get(ident) if network else None
        names = [p.name for p in layout.phases] if layout else None
        paths.append(timing_figure(ident, timeline.intervals[ident], timeline.decided.get(ident, []), (lo, hi),
                                   names, out, timeline.clock_start_s, cyclic=ident not in timeline.acyclic))
        if ident in timeline.queues and layout is not None:
            paths.append(queue_figure(ident, timeline.queues[ident], layout, timeline.intervals[ident],
                                      network.config.detectors.range_m, (lo, hi), out, timeline.clock_start_s))
    if fcd is not None:
        paths.append(time_space_figure(network, timeline, fcd, whole, out, road))
    return paths


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sim_node.plot", description=__doc__.split("\n\n")[0])
    ap.add_argument("source", nargs="+", help="an MCAP bag, a state log or a JSON report of a run (several "
                                              "reports: their ATT per hour in one figure)")
    ap.add_argument("--out", required=True, metavar="DIR", help="directory for the PNG files")
    ap.add_argument("--fcd", default=None, metavar="FCD.xml", help="SUMO floating car data: the time-space diagram")
    ap.add_argument("--window", default=None, metavar="START:END",
                    help=f"simulated seconds to show (default: {WINDOW_S} s in the middle of the run for the timing "
                         "and queue figures, the whole run for the time-space diagram)")
    ap.add_argument("--config", default=None, help="corridor YAML (default: the bag's)")
    ap.add_argument("--arterial", default=None, metavar="ID,ID,...",
                    help="the time-space diagram's road: its intersections in order, each next to the one "
                         "before (default: the config's, which must be one road)")
    args = ap.parse_args(argv)
    from msgs_py.bag import BagError
    from .replay import ReplayError
    try:
        if len(args.source) > 1:
            sources = [Path(s) for s in args.source]
            bad = [s for s in sources if _kind(s) != "report"]
            if bad:
                raise PlotError(f"{bad[0]}: several sources must all be JSON reports")
            Path(args.out).mkdir(parents=True, exist_ok=True)
            paths = [hours_figure([(s, _read_report(s)) for s in sources], Path(args.out))]
        else:
            paths = plot(Path(args.source[0]), Path(args.out), Path(args.fcd) if args.fcd else None, args.window,
                         args.config, args.arterial)
    except (PlotError, BagError, ReplayError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    for path in paths:
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
