"""The action sets: the adjustments Delta-t (seconds) an agent may apply to the next phase's
previous green (Exponential Phase Duration Adjustment, the paper's Section 3.2).

green = clip(previous green of the next phase + Delta-t, gmin, gmax); the clip itself belongs
to the signal executor, which applies it to whatever a controller sends.
"""
from __future__ import annotations

from msgs_py.messages import DetectorFrame, GreenPlan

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
