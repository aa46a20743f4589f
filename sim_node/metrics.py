"""Network metrics from SUMO's tripinfo output, fair to every controller.

Details: docs/internals.md, "Module notes", `sim_node/metrics.py`."""
from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ET
from dataclasses import asdict, dataclass, field
from pathlib import Path

from .config import clock_text

HOUR_KEYS = ("att_s", "awt_s", "ad_s", "throughput_vph", "due", "completed", "unfinished", "backlog")
METRIC_KEYS = ("att_s", "awt_s", "ad_s", "throughput_vph", "completed", "unfinished", "teleported", "backlog")


@dataclass(frozen=True)
class TripMetrics:
    att_s: float
    awt_s: float
    ad_s: float
    throughput_vph: float
    completed: int
    unfinished: int
    teleported: int
    backlog: int
    att_completed_s: float
    awt_completed_s: float
    ad_completed_s: float
    duration_s: int
    per_hour: tuple[dict, ...] = ()
    gridlock: bool = False
    gridlock_s: float | None = None      # when the first vehicle found standing began to stand
    gridlock_lane: str | None = None     # where it stood
    stuck_at_end: int = 0                # vehicles standing that long at the end (0: it cleared)
    # those vehicles by the junction they stand before, ` (unsignalised)` where no signal
    # controls their way through it: where the jam locked
    stuck_at: dict[str, int] = field(default_factory=dict)

    def as_dict(self) -> dict:
        out = asdict(self)
        out["per_hour"] = [dict(h) for h in self.per_hour]
        return out


def _mean(values: list[float]) -> float:
    return float(sum(values) / len(values)) if values else 0.0


def read_tripinfo(path: Path, duration_s: int, teleported: int, begin_s: int = 0,
                  clock_s: int | None = None) -> TripMetrics:
    """Aggregate a tripinfo file written with unfinished and undeparted vehicles, in total and
    per hour of the window (SUMO time `begin_s` to `begin_s + duration_s`; `clock_s`: its begin's
    time of day, for the hours' labels)."""
    att, awt, ad, att_c, awt_c, ad_c = [], [], [], [], [], []
    completed = unfinished = backlog = 0
    n_hours = max(1, math.ceil(duration_s / 3600))
    end_s = begin_s + duration_s
    hourly = [{"att": [], "awt": [], "ad": [], "arrived": 0, "unfinished": 0, "backlog": 0} for _ in range(n_hours)]

    def hour_of(t: float) -> dict:
        return hourly[min(max(int((t - begin_s) // 3600), 0), n_hours - 1)]

    for _, elem in ET.iterparse(path, events=("end",)):
        if elem.tag != "tripinfo":
            continue
        depart = float(elem.get("depart", "-1"))
        delay = float(elem.get("departDelay", "0"))
        duration = float(elem.get("duration", "0"))
        waiting = float(elem.get("waitingTime", "0"))
        loss = float(elem.get("timeLoss", "0"))
        if depart < 0:             # never inserted: it waited from its scheduled depart to the end
            backlog += 1
            delay = max(delay, 0.0)
            duration = waiting = loss = 0.0
            due = hour_of(end_s - delay)
            due["backlog"] += 1
        else:
            due = hour_of(depart - delay)
            arrival = float(elem.get("arrival", "-1"))
            if arrival < 0:
                unfinished += 1
                due["unfinished"] += 1
            else:
                completed += 1
                att_c.append(duration)
                awt_c.append(waiting)
                ad_c.append(loss)
                hour_of(arrival)["arrived"] += 1
        att.append(duration + delay)
        awt.append(waiting + delay)
        ad.append(loss + delay)
        due["att"].append(duration + delay)
        due["awt"].append(waiting + delay)
        due["ad"].append(loss + delay)
        elem.clear()
    per_hour = []
    for k, h in enumerate(hourly):
        length = min(3600, duration_s - 3600 * k)
        per_hour.append({"hour": k, "clock": None if clock_s is None else clock_text(clock_s + 3600 * k),
                         "begin_s": 3600 * k, "duration_s": length, "due": len(h["att"]),
                         "att_s": _mean(h["att"]), "awt_s": _mean(h["awt"]), "ad_s": _mean(h["ad"]),
                         "throughput_vph": h["arrived"] * 3600.0 / length if length > 0 else math.nan,
                         "completed": h["arrived"], "unfinished": h["unfinished"], "backlog": h["backlog"]})
    hours = duration_s / 3600.0
    return TripMetrics(
        att_s=_mean(att), awt_s=_mean(awt), ad_s=_mean(ad),
        throughput_vph=completed / hours if hours > 0 else math.nan,
        completed=completed, unfinished=unfinished, teleported=teleported, backlog=backlog,
        att_completed_s=_mean(att_c), awt_completed_s=_mean(awt_c), ad_completed_s=_mean(ad_c),
        duration_s=int(duration_s), per_hour=tuple(per_hour))


def summarize(controller: str, scenario: str, per_seed: list[dict]) -> dict:
    """Mean and (population) std over seeds of every metric, with the per-seed records."""
    out = {"scenario": scenario, "controller": controller, "seeds": [r["seed"] for r in per_seed]}
    for key in METRIC_KEYS:
        values = [float(r[key]) for r in per_seed]
        mean = sum(values) / len(values)
        out[key] = mean
        out[f"{key}_std"] = math.sqrt(sum((v - mean) ** 2 for v in values) / len(values))
    hours = [r.get("per_hour") or [] for r in per_seed]
    if hours and all(len(h) == len(hours[0]) for h in hours):
        out["per_hour"] = []
        for k, first in enumerate(hours[0]):
            row = {"hour": first["hour"], "clock": first["clock"], "begin_s": first["begin_s"],
                   "duration_s": first["duration_s"]}
            for key in HOUR_KEYS:
                values = [float(h[k][key]) for h in hours]
                mean = sum(values) / len(values)
                row[key] = mean
                row[f"{key}_std"] = math.sqrt(sum((v - mean) ** 2 for v in values) / len(values))
            out["per_hour"].append(row)
    out["gridlocked_seeds"] = sum(bool(r.get("gridlock")) for r in per_seed)
    out["per_seed"] = per_seed
    return out


def _where(stuck_at: dict[str, int]) -> str:
    """` (n before junction, ...)`: the three junctions most vehicles stand before."""
    return " (" + ", ".join(f"{n} before {j}" for j, n in list(stuck_at.items())[:3]) + ")" if stuck_at else ""


def gridlock_lines(report: dict) -> list[str]:
    """One line per gridlocked seed of a `summarize` report: seed, the second and the lane."""
    return [f"GRIDLOCK {report['controller']} {report['scenario']} seed {r['seed']}: a vehicle stood still from "
            f"t = {r['gridlock_s']:.0f} s on lane {r['gridlock_lane']}; "
            + (f"{r['stuck_at_end']} vehicles still standing at the end" + _where(r.get("stuck_at", {}))
               if r.get("stuck_at_end") else "cleared by the end")
            for r in report.get("per_seed", ()) if r.get("gridlock")]


def format_table(rows: list[dict]) -> str:
    """The metrics table of `summarize` reports, one row each."""
    """The metrics table of `summarize` reports, one row each; `gridlock` is gridlocked seeds of
    seeds, and each gridlocked seed gets a line below the table."""
    head = (f"{'controller':<12} {'scenario':<9} {'ATT s':>14} {'AWT s':>14} {'AD s':>14} {'VC veh/h':>15} "
            f"{'unfinished':>10} {'backlog':>8} {'gridlock':>8}")
    lines = [head, "-" * len(head)]
    for r in rows:
        cell = lambda k, w, f=".1f": f"{r[k]:{f}} ± {r[k + '_std']:{f}}".rjust(w)
        gridlocked = f"{r.get('gridlocked_seeds', 0)}/{len(r['seeds'])}"
        lines.append(f"{r['controller']:<12} {r['scenario']:<9} {cell('att_s', 14)} {cell('awt_s', 14)} "
                     f"{cell('ad_s', 14)} {cell('throughput_vph', 15, '.0f')} {r['unfinished']:>10.1f} {r['backlog']:>8.1f} "
                     f"{gridlocked:>8}")
    lines += [line for r in rows for line in gridlock_lines(r)]
    return "\n".join(lines)


def format_hours(report: dict, ros: list[dict] | None = None) -> str:
    """The per-hour table of one `summarize` report (mean ± std over its seeds); `ros`: a ROS
    run's hourly `ros_per_period` (sim_node.node), whose decisions, misses and latency p99 join
    each row."""
    head = (f"{'hour':<11} {'due':>7} {'ATT s':>14} {'AWT s':>14} {'AD s':>14} {'VC veh/h':>15} "
            f"{'unfinished':>10} {'backlog':>8}")
    if ros:
        head += f" {'decisions':>9} {'missed':>6} {'p99 ms':>7}"
    lines = [f"{report['controller']} on {report['scenario']}, per simulated hour "
             f"(seeds {', '.join(map(str, report['seeds']))})", head, "-" * len(head)]
    by_hour = {r["period"]: r for r in ros or ()}
    for r in report.get("per_hour", []):
        label = f"{r['clock']}" if r["clock"] is not None else f"+{r['begin_s'] // 3600:d} h"
        if r["duration_s"] < 3600:
            label += f" ({r['duration_s']} s)"
        cell = lambda k, w, f=".1f": f"{r[k]:{f}} ± {r[k + '_std']:{f}}".rjust(w)
        line = (f"{label:<11} {r['due']:>7.0f} {cell('att_s', 14)} {cell('awt_s', 14)} {cell('ad_s', 14)} "
                f"{cell('throughput_vph', 15, '.0f')} {r['unfinished']:>10.1f} {r['backlog']:>8.1f}")
        if ros:
            h = by_hour.get(r["hour"], {})
            p99 = h.get("decision_latency_p99_ms")
            line += (f" {h.get('decisions', 0):>9} {h.get('missed_decisions', 0):>6} "
                     f"{'n/a' if p99 is None else f'{p99:.2f}':>7}")
        lines.append(line)
    return "\n".join(lines)


def write_json(target: str, data) -> None:
    """`--json PATH|-` of the CLIs that report runs: the data, indented, to a file or to stdout."""
    text = json.dumps(data, indent=2)
    if target == "-":
        print(text)
    else:
        Path(target).write_text(text + "\n")
