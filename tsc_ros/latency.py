"""Where a decision's latency goes: per-decision timing logs of the sim node and the controllers.

Details: docs/internals.md, "Module notes", `tsc_ros/latency.py`."""
from __future__ import annotations

from pathlib import Path
from typing import TextIO

import numpy as np

SIM_COLUMNS = ("intersection", "decision_id", "sent_s", "taken_s")
CONTROLLER_COLUMNS = ("intersection", "decision_id", "received_s", "published_s")
STAGES = ("deliver", "answer", "take", "total")


def open_timing_log(path: str | Path, columns: tuple[str, ...]) -> TextIO:
    """A new timing log at `path`, the node's `timing_log` parameter (its directory must exist),
    headed by its columns, written a line at a time (a killed node leaves every decision it
    logged); ValueError naming the parameter if it cannot be created."""
    try:
        out = open(path, "w", buffering=1)
    except OSError as error:
        raise ValueError(f"parameter timing_log={str(path)!r}: {error.strerror}") from None
    out.write("# " + " ".join(columns) + " (CLOCK_MONOTONIC s)\n")
    return out


def log_line(out: TextIO, ident: str, decision_id: int, first_s: float, second_s: float) -> None:
    out.write(f"{ident} {decision_id} {first_s:.6f} {second_s:.6f}\n")


def read_timing_log(path: str | Path) -> dict[tuple[str, int], tuple[float, float]]:
    """(intersection, decision id) -> the line's two times; ValueError naming the file and line
    for anything else."""
    out = {}
    for number, line in enumerate(Path(path).read_text().splitlines(), 1):
        if not line.strip() or line.startswith("#"):
            continue
        fields = line.split()
        try:
            if len(fields) != 4:
                raise ValueError
            out[(fields[0], int(fields[1]))] = (float(fields[2]), float(fields[3]))
        except ValueError:
            raise ValueError(f"{path}, line {number}: expected 'intersection decision_id time time', "
                             f"got {line!r}") from None
    return out


def decision_stages(directory: str | Path) -> dict[str, np.ndarray]:
    """Per decision found in both the sim node's log (sim_node.txt) and a controller's
    (controller_*.txt) in `directory`: the stages of the module docstring and their total, in ms."""
    directory = Path(directory)
    sim = read_timing_log(directory / "sim_node.txt")
    rows = []
    for path in sorted(directory.glob("controller_*.txt")):
        for key, (received, published) in read_timing_log(path).items():
            if key in sim:
                sent, taken = sim[key]
                rows.append((received - sent, published - received, taken - published, taken - sent))
    values = np.asarray(rows, dtype=float).reshape(-1, len(STAGES)) * 1e3
    return {stage: values[:, k] for k, stage in enumerate(STAGES)}


def stage_summary(stages: dict[str, np.ndarray]) -> dict[str, tuple[float, float]]:
    """Each stage of `decision_stages` with decisions in it: (median, p99) in ms."""
    return {stage: (float(np.median(v)), float(np.percentile(v, 99))) for stage, v in stages.items() if v.size}


def slowest_decision(stages: dict[str, np.ndarray]) -> dict[str, float]:
    """The stages of `decision_stages`'s slowest decision (the largest total), in ms: where an
    outlier's time went. Empty when there is no decision."""
    if not stages["total"].size:
        return {}
    k = int(np.argmax(stages["total"]))
    return {stage: float(v[k]) for stage, v in stages.items()}
