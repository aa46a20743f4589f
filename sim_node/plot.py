"""Pictures of a run: signal timing, queues and the time-space diagram of the arterial.

Details: docs/internals.md, "Module notes", `sim_node/plot.py`."""
from __future__ import annotations

import argparse
import json
import math
import sys
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402

from sim_node.config import OPPOSITE  # noqa: E402
from sim_node.invariants import STATE_LOG_COLUMNS  # noqa: E402

COLORS = {"green": "#2ca02c", "yellow": "#f2c200", "all_red": "#d62728", "red": "#d62728"}
LABELS = {"green": "green", "yellow": "yellow", "all_red": "all-red", "red": "red"}
WINDOW_S = 600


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
    return RunTimeline(max(seconds) + 1.0, {i: _intervals(s) for i, s in per.items()}, dict(decided),
                       {i: dict(q) for i, q in queues.items()}, bag.run_info)


def timeline_from_state_log(path: Path) -> RunTimeline:
    from sim_node.invariants import read_state_log
    try:
        per, end_s = read_state_log(path)
    except (ValueError, IndexError) as error:
        raise PlotError(f"{path}: not a state log ({error})") from None
    intervals = {i: [Interval(s.phase_index, s.interval, float(s.start_s), float(s.end_s)) for s in segs]
                 for i, segs in per.items()}
    decided: dict[str, list] = defaultdict(list)
    for line in path.read_text().splitlines():
        parts = line.split()
        if len(parts) == 6 and parts[3] == "green" and not line.startswith("#"):
            decided[parts[1]].append((float(parts[0]), int(parts[2]), float(parts[4]), math.nan))
    return RunTimeline(float(end_s), intervals, dict(decided), {}, {})


# ---------------------------------------------------------------------------------------------
# Figures
# ---------------------------------------------------------------------------------------------

def _legend_handles(kinds=("green", "yellow", "all_red")):
    return [Patch(color=COLORS[k], label=LABELS[k]) for k in kinds]


def timing_figure(ident: str, intervals: list[Interval], decided: list, window: tuple[float, float],
                  phase_names: list[str] | None, out: Path) -> Path:
    n_phases = max([iv.phase for iv in intervals] + [len(phase_names or []) - 1]) + 1
    fig, ax = plt.subplots(figsize=(12, 1.2 + 0.8 * n_phases))
    lo, hi = window
    for iv in intervals:
        if iv.end_s <= lo or iv.start_s >= hi:
            continue
        ax.barh(iv.phase, iv.end_s - iv.start_s, left=iv.start_s, height=0.6, color=COLORS[iv.kind],
                edgecolor="black", linewidth=0.3)
        if iv.kind == "green" and iv.end_s - iv.start_s >= 6:
            # the decision for this green: the latest plan for its phase made before it began
            plans = [d for d in decided if d[1] == iv.phase and d[0] <= iv.start_s]
            if plans and (plans[-1][0] >= iv.start_s - 10):
                _, _, green_s, delta_s = plans[-1]
                wide = iv.end_s - iv.start_s >= 0.02 * (hi - lo)
                text = f"{green_s:g} s" + ("" if math.isnan(delta_s) or not wide else f"\nΔt {delta_s:+g}")
            else:
                text = f"{iv.end_s - iv.start_s:g} s"
            ax.text((max(iv.start_s, lo) + min(iv.end_s, hi)) / 2, iv.phase, text, ha="center",
                    va="center", fontsize=7, color="white", fontweight="bold")
    names = phase_names or [f"phase {k}" for k in range(n_phases)]
    ax.set_yticks(range(n_phases), [f"{k}: {names[k]}" if k < len(names) else f"phase {k}" for k in range(n_phases)])
    ax.set_ylim(n_phases - 0.5, -0.5)
    ax.set_xlim(lo, hi)
    ax.set_xlabel("simulated time (s)")
    ax.set_title(f"{ident}: signal timing (labels: the decided green, s, and its Δt, s)")
    ax.legend(handles=_legend_handles(), loc="upper left", fontsize=8, bbox_to_anchor=(1.0, 1.0))
    ax.grid(axis="x", alpha=0.3)
    fig.tight_layout()
    path = out / f"timing_{ident}.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def queue_figure(ident: str, lanes: dict[str, list[tuple[float, int]]], approach_of: dict[str, str],
                 window: tuple[float, float], out: Path) -> Path:
    by_approach: dict[str, dict[float, int]] = defaultdict(lambda: defaultdict(int))
    for lane, series in lanes.items():
        name = approach_of.get(lane, lane.rsplit("_", 1)[0])
        for t, halting in series:
            by_approach[name][t] += halting
    fig, ax = plt.subplots(figsize=(12, 4))
    lo, hi = window
    for name in sorted(by_approach):
        points = sorted((t, q) for t, q in by_approach[name].items() if lo <= t <= hi)
        ax.step([t for t, _ in points], [q for _, q in points], where="post", label=name, linewidth=1.2)
    ax.set_xlim(lo, hi)
    ax.set_ylim(bottom=0)
    ax.set_xlabel("simulated time (s)")
    ax.set_ylabel("halting vehicles (veh)")
    ax.set_title(f"{ident}: queue per approach (vehicles stopped within detector range)")
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    ax.grid(alpha=0.3)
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


def time_space_figure(network, timeline: RunTimeline, fcd: Path, window: tuple[float, float], out: Path,
                      arterial: tuple[str, ...] | None = None) -> Path:
    """Trajectories along the arterial (`arterial_of`'s intersections) and the through signal at
    each stop line, per direction of travel."""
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
    edges, stops = {}, {}
    for name, approach in directions.items():
        through = [l for lay in layouts for l in lay.links if l.approach == approach and l.turn == "T"]
        edges[name] = {l.in_edge for l in through} | {l.out_edge for l in through}
        stops[name] = []
        for lay in layouts:
            link = next((l for l in lay.links if l.approach == approach and l.turn == "T"), None)
            if link is not None:
                x, y = net.getLane(link.in_lane).getShape()[-1]
                stops[name].append((lay, link.index, along(x, y)))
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
    fig, axes = plt.subplots(2, 1, figsize=(12, 9), sharex=True)
    for ax, name in zip(axes, directions):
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
        ax.set_title(f"{name}: vehicle trajectories and the through signal at each stop line")
        ax.grid(alpha=0.3)
        if name == back:
            ax.invert_yaxis()     # travel goes up the page in both panels
    axes[-1].set_xlabel("simulated time (s)")
    axes[-1].set_xlim(lo, hi)
    axes[0].legend(handles=[*_legend_handles(("green", "yellow", "red")),
                            plt.Line2D([], [], color="#1f4e9c", label="vehicle")],
                   loc="upper right", fontsize=8, ncol=4)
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

def _window(text: str | None, end_s: float) -> tuple[float, float]:
    if text is None:
        start = max(0.0, (end_s - WINDOW_S) / 2)
        return start, min(end_s, start + WINDOW_S)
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
                                   names, out))
        if ident in timeline.queues:
            approach_of = ({l.in_lane: f"{l.approach} approach ({l.in_edge})" for l in layout.links}
                           if layout else {})
            paths.append(queue_figure(ident, timeline.queues[ident], approach_of, (lo, hi), out))
    if fcd is not None:
        paths.append(time_space_figure(network, timeline, fcd, (lo, hi), out, road))
    return paths


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sim_node.plot", description=__doc__.split("\n\n")[0])
    ap.add_argument("source", nargs="+", help="an MCAP bag, a state log or a JSON report of a run (several "
                                              "reports: their ATT per hour in one figure)")
    ap.add_argument("--out", required=True, metavar="DIR", help="directory for the PNG files")
    ap.add_argument("--fcd", default=None, metavar="FCD.xml", help="SUMO floating car data: the time-space diagram")
    ap.add_argument("--window", default=None, metavar="START:END", help="simulated seconds to show")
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
