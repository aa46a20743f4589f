"""Controllers by name, and the one rule for answering decisions from detector frames.

The offline evaluator, the RL environment's evaluation and the ROS controller node all build
their controllers here and hand them the same frames, so a controller behaves identically on
every path.
"""
from __future__ import annotations

from typing import Mapping, Protocol

from msgs_py.messages import DetectorFrame, GreenPlan
from sim_node.network import IntersectionLayout, Network

from .baselines import FixedTimeController, FixedTimePlan, MaxPressureController, fixed_time_plan

CONTROLLERS = ("fixed", "maxpressure", "actuated", "rl")


class Controller(Protocol):
    """`plan` answers a due decision from the intersection's frame and the frames of `watched`
    intersections. A controller that reads intersections beyond the layout's neighbours names
    them in a `reads` attribute (an RL policy of `global` scope: every other intersection)."""

    name: str

    def plan(self, frame: DetectorFrame, neighbours: Mapping[str, DetectorFrame]) -> GreenPlan | None:
        """Answer the decision `frame` says is due."""


def start_plan(network: Network, scenario: str) -> FixedTimePlan:
    """Every controller starts from the coordinated fixed-time plan of the scenario (greens and
    green-wave offsets), as a field controller would take over from the running plan."""
    return fixed_time_plan(network, scenario)


def make_controller(kind: str, layout: IntersectionLayout, plan: FixedTimePlan, policy=None) -> Controller:
    if kind == "fixed":
        return FixedTimeController(layout, plan.starts[layout.id])
    if kind == "maxpressure":
        return MaxPressureController(layout)
    if kind == "rl":
        from .rl_controller import RLController   # numpy only; no torch
        return RLController(layout, policy)
    raise ValueError(f"controller {kind!r}: expected one of fixed, maxpressure, rl")


def watched(layout: IntersectionLayout, controller: Controller) -> tuple[str, ...]:
    """The other intersections whose frames `controller` is given: the layout's neighbours, then
    any more it reads. The ROS controller node subscribes to exactly these."""
    return tuple(dict.fromkeys((*layout.neighbours, *getattr(controller, "reads", ()))))


def given_frames(layout: IntersectionLayout, controller: Controller,
                 frames: Mapping[str, DetectorFrame]) -> dict[str, DetectorFrame]:
    """The frames of `watched` intersections at hand, in that order: what `controller.plan` gets."""
    return {n: frames[n] for n in watched(layout, controller) if n in frames}


def answer_due(controllers: Mapping[str, Controller], layouts: Mapping[str, IntersectionLayout],
               frames: Mapping[str, DetectorFrame]) -> list[GreenPlan]:
    """The plans for every decision that is due in `frames`."""
    plans = []
    for ident, controller in controllers.items():
        frame = frames[ident]
        if frame.decision_due:
            plan = controller.plan(frame, given_frames(layouts[ident], controller, frames))
            if plan is not None:
                plans.append(plan)
    return plans
