"""Corridor metrics from SUMO's tripinfo output, fair to every controller.

SUMO writes one tripinfo per vehicle: `duration` (travel time), `waitingTime` (time at speed
< 0.1 m/s), `timeLoss` (time lost against free flow) and `departDelay` (time spent waiting to
enter). With `--tripinfo-output.write-unfinished` and `--tripinfo-output.write-undeparted` it also
writes the vehicles still driving at the end (their times so far) and those never inserted.

A controller must not look better by keeping vehicles out or stuck, so the headline figures
average over **every vehicle due to depart before the end** and add each vehicle's insertion
delay to its times:

- `att_s` = mean(duration + departDelay)  (undeparted vehicles: time since their scheduled depart)
- `awt_s` = mean(waitingTime + departDelay)
- `ad_s`  = mean(timeLoss + departDelay)
- `throughput_vph` = vehicles arrived per hour of simulated time (the paper's VC)
- `completed`, `unfinished` (inserted, still driving), `backlog` (never inserted), `teleported`

`att_completed_s` etc. give SUMO's plain means over completed trips for comparison.

`summarize` turns per-seed records into the mean ± std report every evaluation writes, and
`format_table` prints such reports as the metrics table.
"""
from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import asdict, dataclass
from pathlib import Path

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

    def as_dict(self) -> dict:
        return asdict(self)


def _mean(values: list[float]) -> float:
    return float(sum(values) / len(values)) if values else 0.0


def read_tripinfo(path: Path, duration_s: int, teleported: int) -> TripMetrics:
    """Aggregate a tripinfo file written with unfinished and undeparted vehicles."""
    att, awt, ad, att_c, awt_c, ad_c = [], [], [], [], [], []
    completed = unfinished = backlog = 0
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
        elif float(elem.get("arrival", "-1")) < 0:
            unfinished += 1
        else:
            completed += 1
            att_c.append(duration)
            awt_c.append(waiting)
            ad_c.append(loss)
        att.append(duration + delay)
        awt.append(waiting + delay)
        ad.append(loss + delay)
        elem.clear()
    hours = duration_s / 3600.0
    return TripMetrics(
        att_s=_mean(att), awt_s=_mean(awt), ad_s=_mean(ad),
        throughput_vph=completed / hours if hours > 0 else math.nan,
        completed=completed, unfinished=unfinished, teleported=teleported, backlog=backlog,
        att_completed_s=_mean(att_c), awt_completed_s=_mean(awt_c), ad_completed_s=_mean(ad_c),
        duration_s=int(duration_s))


def summarize(controller: str, scenario: str, per_seed: list[dict]) -> dict:
    """Mean and (population) std over seeds of every metric, with the per-seed records."""
    out = {"scenario": scenario, "controller": controller, "seeds": [r["seed"] for r in per_seed]}
    for key in METRIC_KEYS:
        values = [float(r[key]) for r in per_seed]
        mean = sum(values) / len(values)
        out[key] = mean
        out[f"{key}_std"] = math.sqrt(sum((v - mean) ** 2 for v in values) / len(values))
    out["per_seed"] = per_seed
    return out


def format_table(rows: list[dict]) -> str:
    """The metrics table of `summarize` reports, one row each."""
    head = f"{'controller':<12} {'scenario':<9} {'ATT s':>14} {'AWT s':>14} {'AD s':>14} {'VC veh/h':>15} {'unfinished':>10} {'backlog':>8}"
    lines = [head, "-" * len(head)]
    for r in rows:
        cell = lambda k, w, f=".1f": f"{r[k]:{f}} ± {r[k + '_std']:{f}}".rjust(w)
        lines.append(f"{r['controller']:<12} {r['scenario']:<9} {cell('att_s', 14)} {cell('awt_s', 14)} "
                     f"{cell('ad_s', 14)} {cell('throughput_vph', 15, '.0f')} {r['unfinished']:>10.1f} {r['backlog']:>8.1f}")
    return "\n".join(lines)
