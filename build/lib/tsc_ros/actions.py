"""The action sets: the adjustments Delta-t (seconds) an agent may apply to the next phase's
previous green (Exponential Phase Duration Adjustment, the paper's Section 3.2).

green = clip(previous green of the next phase + Delta-t, gmin, gmax); the clip itself belongs
to the signal executor, which applies it to whatever a controller sends.
"""
from __future__ import annotations

from msgs_py.messages import DetectorFrame, GreenPlan

from .executor import round_green

ACTION_SETS: dict[str, tuple[int, ...]] = {
    "exp2": (0, 1, -1, 2, -2, 4, -4, 8, -8),            # {0, ±λ^0..±λ^3}, λ = 2 (default)
    "exp3": (0, 1, -1, 3, -3, 9, -9, 27, -27),          # λ = 3
    "linear-small": (0, 2, -2, 4, -4, 6, -6, 8, -8),
    "linear-large": (0, 5, -5, 10, -10, 15, -15, 20, -20),
}
DEFAULT_ACTION_SET = "exp2"


def action_values(name: str) -> tuple[int, ...]:
    try:
        return ACTION_SETS[name]
    except KeyError:
        raise ValueError(f"action set {name!r}: expected one of {', '.join(ACTION_SETS)}") from None


def plan_from_action(frame: DetectorFrame, delta_s: float, controller: str) -> GreenPlan:
    """The plan answering `frame`'s decision with previous green + delta_s for the next phase."""
    q = frame.next_phase_index
    return GreenPlan(frame.intersection, frame.stamp_s, frame.decision_id, q,
                     frame.green_s[q] + delta_s, float(delta_s), controller)


def action_aliases(previous_s: float, min_s: int, max_s: int, deltas_s) -> tuple[int, ...]:
    """For each action index k, the index of the action the executor runs identically:
    the one of smallest |Delta-t| (first in the set on a tie) that yields the same clipped
    green round(previous + Delta-t) in [min_s, max_s]. At the minimum green, every shortening
    aliases "keep"; at the maximum, every lengthening does. An index that is its own alias is
    a distinct choice; a learner masks the others, so no action earns another's credit."""
    executed = [min(max(round_green(previous_s + d), min_s), max_s) for d in deltas_s]
    order = sorted(range(len(deltas_s)), key=lambda k: abs(deltas_s[k]))
    first: dict[int, int] = {}
    for k in order:
        first.setdefault(executed[k], k)
    return tuple(first[g] for g in executed)


def frame_action_aliases(frame: DetectorFrame, phases, deltas_s) -> tuple[int, ...]:
    """`action_aliases` of the decision `frame` announces; `phases`: the layout's PhaseLayouts."""
    q = frame.next_phase_index
    return action_aliases(frame.green_s[q], phases[q].min_green_s, phases[q].max_green_s, deltas_s)


def frame_action_mask(frame: DetectorFrame, phases, deltas_s) -> tuple[bool, ...]:
    """The actions a masking policy may choose at `frame`'s decision: those that are their own
    alias (`action_aliases`)."""
    return tuple(a == k for k, a in enumerate(frame_action_aliases(frame, phases, deltas_s)))
