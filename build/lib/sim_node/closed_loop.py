"""The offline closed loop: detector frames to controllers, their plans to the signal executors,
one simulated second on, until the run ends; what a lockstep ROS run does across processes.

Every offline path runs it (trainer.evaluate, trainer.diagnose, trainer.experiments, the benches,
the tests), each watching what it needs through two hooks.
"""
from __future__ import annotations

from collections.abc import Callable, Mapping

from msgs_py.messages import GreenPlan
from tsc_ros.decision import Controller, answer_due
from tsc_ros.layout import IntersectionLayout

from .simulation import Frames, Simulation


def run_closed_loop(sim: Simulation, controllers: Mapping[str, Controller],
                    layouts: Mapping[str, IntersectionLayout], *,
                    observe: Callable[[Frames], None] | None = None,
                    on_plan: Callable[[GreenPlan, Frames], None] | None = None) -> Frames:
    """Run `sim` to its end under `controllers`. `observe(frames)` sees every second's frames
    (the start's included) before their decisions are answered; `on_plan(plan, frames)` each plan
    as it is submitted, with the frames it answered. Returns the last second's frames, whose
    decisions nobody answered (the run ends there)."""
    frames = sim.observe()
    while True:
        if observe is not None:
            observe(frames)
        if sim.done:
            return frames
        for plan in answer_due(controllers, layouts, frames):
            sim.submit(plan)
            if on_plan is not None:
                on_plan(plan, frames)
        frames = sim.advance()
