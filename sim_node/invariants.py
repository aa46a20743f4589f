"""The signal's safety invariants, checked on what was executed.

Details: docs/internals.md, "Module notes", `sim_node/invariants.py`."""
from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Mapping

from tsc_ros.layout import IntersectionLayout, Step


STATE_LOG_COLUMNS = "# t_s intersection phase_index interval green_s state"   # after the header's lines


@dataclass(frozen=True)
class Segment:
    phase_index: int
    interval: str
    state: str
    start_s: int
    end_s: int


def segments_from_seconds(seconds: Iterable[tuple[int, str, str]]) -> list[Segment]:
    """(phase_index, interval, state) per consecutive second from t = 0 -> segments."""
    out: list[Segment] = []
    t = -1
    for t, (phase, interval, state) in enumerate(seconds):
        if out and out[-1].phase_index == phase and out[-1].interval == interval and out[-1].state == state:
            last = out[-1]
            out[-1] = Segment(phase, interval, state, last.start_s, t + 1)
        else:
            out.append(Segment(phase, interval, state, t, t + 1))
    return out


def read_state_log(path: Path) -> tuple[dict[str, list[Segment]], int]:
    """Segments per intersection from a simulation state log, and the run's end second."""
    changes: dict[str, list[tuple[int, int, str, str]]] = {}
    end_s = None
    for line in Path(path).read_text().splitlines():
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if parts[0] == "END":
            end_s = int(float(parts[1]))
            continue
        t, ident, phase, interval, _green, state = parts
        changes.setdefault(ident, []).append((int(float(t)), int(phase), interval, state))
    if end_s is None:
        raise ValueError(f"{path}: no END line: the run did not finish writing its log")
    out = {}
    for ident, rows in changes.items():
        segs = []
        for k, (t, phase, interval, state) in enumerate(rows):
            stop = rows[k + 1][0] if k + 1 < len(rows) else end_s
            segs.append(Segment(phase, interval, state, t, stop))
        out[ident] = segs
    return out, end_s


def _intergreen_seen(layout: IntersectionLayout, segments: list[Segment], k: int, acyclic: bool,
                     skipping: bool) -> tuple[tuple[Step, ...], int | None]:
    """The intergreen expected after the green of segments[k]'s phase p (or the one segments[k],
    cut by the start of the run, is a step of) and the phase q it leads to (None: not known)."""
    p, n = segments[k].phase_index, len(layout.phases)
    own = not acyclic
    if own and not skipping:
        return layout.intergreen(p, (p + 1) % n, own_program=True), (p + 1) % n
    # the intergreen's segments up to the next green (indices, not slices: a day's log is long)
    j = k + (segments[k].interval == "green")
    seen = []
    while j < len(segments) and segments[j].interval != "green":
        seen.append((segments[j].interval, segments[j].state))
        j += 1
    ahead = segments[j] if j < len(segments) else None
    if ahead is not None and ahead.phase_index != p and 0 <= ahead.phase_index < n:
        return layout.intergreen(p, ahead.phase_index, own_program=own), ahead.phase_index
    # cut by the end of the run (or leading nowhere valid): the change whose steps the segments match
    for q in sorted((q for q in range(n) if q != p), key=lambda q: (q - p) % n):
        steps = layout.intergreen(p, q, own_program=own)
        shown = [(st.interval, st.state) for st in steps]
        if any(shown[j:j + len(seen)] == seen for j in range(len(shown) - len(seen) + 1)):
            return steps, None
    return layout.intergreen(p, (p + 1) % n, own_program=own), None


def read_state_log_header(path: Path) -> dict[str, str]:
    """The `# key: value` lines at the head of a state log (empty for a log without them)."""
    header = {}
    with open(path) as log:
        for line in log:
            if not line.startswith("#"):
                break
            key, colon, value = line[1:].strip().partition(":")
            if colon:
                header[key.strip()] = value.strip()
    return header


def check_segments(layout: IntersectionLayout, segments: list[Segment], *, acyclic: bool = False,
                   skipping: bool = False, end_s: int | None = None) -> list[str]:
    """Violations of the invariants, as readable sentences (empty: all hold)."""
    bad: list[str] = []
    n = len(layout.phases)
    end_s = end_s if end_s is not None else (segments[-1].end_s if segments else 0)
    step = -1                  # the intergreen step index of the segment (-1: green)
    steps: tuple[Step, ...] = ()
    target = None              # the phase the intergreen leads to
    for k, seg in enumerate(segments):
        where = f"{layout.id} t={seg.start_s}-{seg.end_s}s phase {seg.phase_index} {seg.interval}"
        if not 0 <= seg.phase_index < n:
            bad.append(f"{where}: no such phase")
            step = None
            continue
        if seg.interval == "green" or k == 0 or step is None:
            steps, target = _intergreen_seen(layout, segments, k, acyclic, skipping)
        if seg.interval == "green":
            step, want = -1, layout.phases[seg.phase_index].green_state
        else:
            if k == 0 or step is None:     # cut by the start: whichever step it matches
                step = next((i for i, st in enumerate(steps) if (st.interval, st.state) == (seg.interval, seg.state)), 0)
            want = steps[step].state if 0 <= step < len(steps) else None
        if seg.state != want:
            bad.append(f"{where}: state {seg.state} is not the configured {want}")
            own_change = not acyclic and target == (seg.phase_index + 1) % n
            if seg.interval != "green" and target is not None and not own_change:
                stopped = [i for i in layout.continuing_links(seg.phase_index, target) if seg.state[i] not in "Gg"]
                if stopped:
                    bad.append(f"{where}: signal link{'s' * (len(stopped) > 1)} {', '.join(map(str, stopped))} "
                               f"green in phase {seg.phase_index} and in phase {target} after it show "
                               f"{''.join(seg.state[i] for i in stopped)} between them (a movement green on "
                               "both sides of a change keeps its green)")
        complete = k > 0 and seg.end_s < end_s
        length = seg.end_s - seg.start_s
        if complete:
            if seg.interval == "green":
                p = layout.phases[seg.phase_index]
                if not p.min_green_s <= length <= p.max_green_s:
                    bad.append(f"{where}: green of {length} s outside [{p.min_green_s}, {p.max_green_s}]")
            elif 0 <= step < len(steps) and length != steps[step].duration_s:
                name = seg.interval.replace("_", "-")
                bad.append(f"{where}: {name} of {length} s, configured {steps[step].duration_s} s")
        if k + 1 < len(segments):
            nxt = segments[k + 1]
            if step + 1 < len(steps):           # the next step of this phase's intergreen
                expected = steps[step + 1].interval
                if nxt.interval != expected or nxt.phase_index != seg.phase_index:
                    bad.append(f"{where}: followed by {nxt.interval} of phase {nxt.phase_index} "
                               f"(expected {expected} of phase {seg.phase_index})")
                    step = None
                    continue
                step += 1
            elif nxt.interval != "green":
                bad.append(f"{where}: followed by {nxt.interval} (expected green)")
                step = None
            elif (acyclic or skipping) and nxt.phase_index == seg.phase_index:
                bad.append(f"{where}: next green is the same phase {nxt.phase_index} (a change leads to another)")
            elif not acyclic and not skipping and nxt.phase_index != (seg.phase_index + 1) % n:
                bad.append(f"{where}: next green is phase {nxt.phase_index}, the cycle says "
                           f"{(seg.phase_index + 1) % n}")
    return bad


def check_state_log(path: Path, layouts: Mapping[str, IntersectionLayout],
                    acyclic: Iterable[str] = (), skipping: Iterable[str] = ()) -> list[str]:
    per, end_s = read_state_log(path)
    acyclic, skipping = set(acyclic), set(skipping)
    bad = []
    for ident, layout in layouts.items():
        if ident not in per:
            bad.append(f"{ident}: no executed states in {path}")
            continue
        bad += check_segments(layout, per[ident], acyclic=ident in acyclic, skipping=ident in skipping,
                              end_s=end_s)
    return bad


def _ids(text: str) -> list[str]:
    return [i for i in text.split(",") if i]


def main(argv=None) -> int:
    from .config import ConfigError, load_config
    from .network import load_network
    ap = argparse.ArgumentParser(prog="python -m sim_node.invariants", description="Check a state log.")
    ap.add_argument("state_log")
    ap.add_argument("--config", help="the run's config (default: the log's header, else corridor.yaml)")
    ap.add_argument("--acyclic", help="comma-separated intersections run acyclic (MaxPressure); default: the log's header")
    ap.add_argument("--skipping", help="comma-separated intersections run with local actuation's skip; "
                                       "default: the log's header")
    args = ap.parse_args(argv)
    path = Path(args.state_log)
    try:
        header = read_state_log_header(path)
        if header.get("signals") == "sumo_actuated":
            raise ValueError(f"{path}: signals = sumo_actuated: SUMO's own actuated programs ran, "
                             "the log holds no executed states to check")
        cfg = load_config(args.config or header.get("config") or "corridor.yaml")
        logged_hash = header.get("config_hash")
        if logged_hash is not None and logged_hash != cfg.config_hash:
            raise ValueError(f"{path}: config_hash = {logged_hash}: the run was of another network than "
                             f"{cfg.path} (config_hash {cfg.config_hash})")
        network = load_network(cfg)
        acyclic = _ids(args.acyclic if args.acyclic is not None else header.get("acyclic", ""))
        skipping = _ids(args.skipping if args.skipping is not None else header.get("skipping", ""))
        bad = check_state_log(path, network.layouts, acyclic, skipping)
    except (ConfigError, ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for line in bad:
        print(line)
    print(f"{len(bad)} violations")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
