"""Signal plans and controller kinds, as a signal's computer knows them.

`FixedTimePlan` (a cycle and each intersection's greens and offset) and `PlanPeriod` (one
time-of-day plan of a run) are what the simulator computes (sim_node.fixed_time) and a bundle
carries; the controller kinds say which decision logic can run an intersection, which of them a
controller node answers, which the executor runs acyclic and which read their neighbours.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from .errors import ConfigError
from .executor import ACTUATIONS, SignalStart, check_actuation

CONTROLLERS = ("fixed", "maxpressure", "actuated", "rl")
NODE_CONTROLLERS = ("fixed", "maxpressure", "rl")
ACYCLIC_CONTROLLERS = frozenset({"maxpressure"})
# the kinds whose decisions read the neighbours' frames (the paper's neighbour-level
# observation); fixed time and MaxPressure decide from their own frame alone, so their nodes
# subscribe to no other intersection and the sim node sends them no other frame
NEIGHBOUR_READERS = frozenset({"rl"})
# the kinds a cyclic executor runs, the ones local actuation (sim_node.executor) applies to
CYCLIC_CONTROLLERS = tuple(k for k in NODE_CONTROLLERS if k not in ACYCLIC_CONTROLLERS)


def parse_actuation(text: str, where: str) -> tuple[str, ...]:
    """`gap_out,skip`-style text (or `none`/empty) as the local actuation's names, in
    ACTUATIONS order; ConfigError naming `where` for anything else."""
    names = [] if text.strip() in ("", "none") else [t.strip() for t in text.split(",")]
    try:
        chosen = check_actuation(names, f"{where}={text!r}")
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    return tuple(a for a in ACTUATIONS if a in chosen)


def run_actuation(controller: str, requested: str | None, trained: tuple[str, ...] = (),
                  where: str = "--actuation") -> tuple[str, ...]:
    """The local actuation a run of `controller` uses: `requested` (text, None: not given), which
    for rl must be what the policy was `trained` with (its default), and which only the cyclic
    controllers take. ConfigError naming `where` otherwise."""
    actuation = None if requested is None else parse_actuation(requested, where)
    if controller == "rl":
        if actuation is not None and actuation != tuple(trained):
            raise ConfigError(f"{where}={requested!r}: the policy was trained with actuation "
                              f"{','.join(trained) or 'none'}, and runs only so")
        actuation = tuple(trained)
    actuation = actuation or ()
    if actuation and controller not in CYCLIC_CONTROLLERS:
        raise ConfigError(f"{where}={requested!r}: local actuation is for the cyclic controllers "
                          f"({', '.join(CYCLIC_CONTROLLERS)}), not {controller}")
    return actuation


def check_controller(kind: str, where: str, allowed: tuple[str, ...] = CONTROLLERS) -> str:
    """`kind` if it is one of `allowed`, else a ConfigError naming `where` (a parameter, an option)."""
    if kind not in allowed:
        raise ConfigError(f"{where}={kind!r}: expected one of {', '.join(allowed)}")
    return kind


@dataclass(frozen=True)
class FixedTimePlan:
    cycle_s: int
    starts: dict[str, SignalStart]
    critical_ratio: dict[str, float]      # Y per intersection


@dataclass(frozen=True)
class PlanPeriod:
    """One time-of-day plan: `plan` runs from stamp `begin_s` (s after the window's begin) to
    the next period's begin."""

    name: str
    begin_s: int
    clock_s: int | None          # its begin as a time of day (None: a scenario that fixes its hour)
    design_vph: float            # the entering volume its plan is designed for
    plan: FixedTimePlan


def in_force(begins_s: Sequence[float], stamp_s: float) -> int:
    """The index of the time-of-day plan in force at `stamp_s`, of plans beginning at `begins_s`
    (in order; the first is in force from the start, whatever its begin)."""
    return max([0] + [k for k, b in enumerate(begins_s) if b <= stamp_s])
