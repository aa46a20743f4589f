"""Wall time inside SUMO's own step, for the benches that compare two ways of running the same
traffic: SUMO does the same work in both runs of a pair, but the machine's speed moves it by tens
of percent from run to run, so the time outside it is what a way of running adds.

The core times its step itself: `sim_node.simulation.process_step_wall_s()` for the runs of this
process (`StepClock` takes differences of it), a sim node's report for its own
(`wall_split_s.sumo_step`). `shared_step_ratio` is a pair's speed ratio with the pair's step time
set to its mean.
"""
from __future__ import annotations

from sim_node.simulation import process_step_wall_s


class StepClock:
    """Wall time inside SUMO's step in this process since this clock was made (`inside_s`)."""

    def __init__(self) -> None:
        self._start = process_step_wall_s()

    @property
    def inside_s(self) -> float:
        return process_step_wall_s() - self._start


def shared_step_ratio(candidate: tuple[float, float], reference: tuple[float, float]) -> float:
    """Speed of `candidate` over `reference`, each (wall s inside SUMO's step, wall s in all) for
    the same traffic, with both runs' step time set to the pair's mean."""
    step = (candidate[0] + reference[0]) / 2
    return (step + reference[1] - reference[0]) / (step + candidate[1] - candidate[0])
