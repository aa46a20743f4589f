"""The action sets: the adjustments Delta-t (seconds) an agent may apply to the next phase's
green (Exponential Phase Duration Adjustment, the paper's Section 3.2), and what they adjust.

green = clip(base + Delta-t, gmin, gmax), where the base (`ACTION_BASES`) is the previous green of
the next phase (`previous`, the paper's) or that phase's green in the fixed-time plan in force at
the decision (`program`: the engineer's plan, time-of-day periods included). With `previous`
every adjustment carries over to all later greens, so an exploring policy's greens drift as a
random walk away from the plan; with `program` each adjustment holds for one green, and "keep"
is the plan. The clip itself belongs to the signal executor, which applies it to whatever a
controller sends.
"""
from __future__ import annotations

from collections.abc import Sequence

from msgs_py.messages import DetectorFrame, GreenPlan

from .executor import SignalStart, round_green
from .plans import in_force

ACTION_SETS: dict[str, tuple[int, ...]] = {
    "exp2": (0, 1, -1, 2, -2, 4, -4, 8, -8),            # {0, ±λ^0..±λ^3}, λ = 2 (default)
    "exp3": (0, 1, -1, 3, -3, 9, -9, 27, -27),          # λ = 3
    "linear-small": (0, 2, -2, 4, -4, 6, -6, 8, -8),
    "linear-large": (0, 5, -5, 10, -10, 15, -15, 20, -20),
}
DEFAULT_ACTION_SET = "exp2"

ACTION_BASES = ("previous", "program")
DEFAULT_ACTION_BASE = "previous"


def action_values(name: str) -> tuple[int, ...]:
    try:
        return ACTION_SETS[name]
    except KeyError:
        raise ValueError(f"action set {name!r}: expected one of {', '.join(ACTION_SETS)}") from None


class GreenBase:
    """What an intersection's Delta-t adjusts: `base` one of ACTION_BASES; `periods` the
    time-of-day plans ((begin stamp, SignalStart) in order, the first at 0) of the run, which
    `program` reads (the plan in force at a decision's stamp)."""

    def __init__(self, base: str, periods: Sequence[tuple[float, SignalStart]] = ()):
        if base not in ACTION_BASES:
            raise ValueError(f"action base {base!r}: expected one of {', '.join(ACTION_BASES)}")
        if base == "program" and not periods:
            raise ValueError("action base 'program' needs the run's fixed-time plans")
        self.base = base
        self.periods = tuple((float(b), start) for b, start in periods)

    def green_s(self, frame: DetectorFrame) -> float:
        """The green that Delta-t = 0 runs for `frame`'s next phase."""
        q = frame.next_phase_index
        if self.base == "previous":
            return float(frame.green_s[q])
        _, start = self.periods[in_force([b for b, _ in self.periods], frame.stamp_s)]
        return float(start.greens_s[q])


PREVIOUS = GreenBase("previous")
"""The paper's base: the next phase's previous green."""


def plan_from_action(frame: DetectorFrame, delta_s: float, controller: str, base: GreenBase = PREVIOUS) -> GreenPlan:
    """The plan answering `frame`'s decision with base + delta_s for the next phase."""
    q = frame.next_phase_index
    return GreenPlan(frame.intersection, frame.stamp_s, frame.decision_id, q,
                     base.green_s(frame) + delta_s, float(delta_s), controller)


def action_aliases(previous_s: float, min_s: int, max_s: int, deltas_s) -> tuple[int, ...]:
    """For each action index k, the index of the action the executor runs identically:
    the one of smallest |Delta-t| (first in the set on a tie) that yields the same clipped
    green round(base + Delta-t) in [min_s, max_s] (`previous_s`: the base). At the minimum
    green, every shortening aliases "keep"; at the maximum, every lengthening does. An index
    that is its own alias is a distinct choice; a learner masks the others, so no action earns
    another's credit."""
    executed = [min(max(round_green(previous_s + d), min_s), max_s) for d in deltas_s]
    order = sorted(range(len(deltas_s)), key=lambda k: abs(deltas_s[k]))
    first: dict[int, int] = {}
    for k in order:
        first.setdefault(executed[k], k)
    return tuple(first[g] for g in executed)


def frame_action_aliases(frame: DetectorFrame, phases, deltas_s, base: GreenBase = PREVIOUS) -> tuple[int, ...]:
    """`action_aliases` of the decision `frame` announces; `phases`: the layout's PhaseLayouts."""
    q = frame.next_phase_index
    return action_aliases(base.green_s(frame), phases[q].min_green_s, phases[q].max_green_s, deltas_s)


def frame_action_mask(frame: DetectorFrame, phases, deltas_s, base: GreenBase = PREVIOUS) -> tuple[bool, ...]:
    """The actions a masking policy may choose at `frame`'s decision: those that are their own
    alias (`action_aliases`)."""
    return tuple(a == k for k, a in enumerate(frame_action_aliases(frame, phases, deltas_s, base)))
