"""Wall time inside SUMO's own step, for the benches that compare two ways of running the same
traffic: SUMO does the same work in both runs of a pair, but the machine's speed moves it by tens
of percent from run to run, so the time outside it is what a way of running adds.

`StepClock` wraps `libsumo.simulationStep` for the runs of this process (the core calls it
through the module); a sim node's report gives its own (`wall_split_s.sumo_step`, from
`Simulation.step_wall_s`). `shared_step_ratio` is a pair's speed ratio with the pair's step time
set to its mean.
"""
from __future__ import annotations

import time

import libsumo


class StepClock:
    """Wall time inside `libsumo.simulationStep` in this process, summed (`inside_s`)."""

    def __init__(self) -> None:
        self.inside_s = 0.0
        self._step = libsumo.simulationStep
        libsumo.simulationStep = self._timed

    def _timed(self, *args):
        began = time.perf_counter()
        try:
            return self._step(*args)
        finally:
            self.inside_s += time.perf_counter() - began


def shared_step_ratio(candidate: tuple[float, float], reference: tuple[float, float]) -> float:
    """Speed of `candidate` over `reference`, each (wall s inside SUMO's step, wall s in all) for
    the same traffic, with both runs' step time set to the pair's mean."""
    step = (candidate[0] + reference[0]) / 2
    return (step + reference[1] - reference[0]) / (step + candidate[1] - candidate[0])
