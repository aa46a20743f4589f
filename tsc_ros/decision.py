"""Controllers by name, and the one rule for answering decisions from detector frames.

The offline evaluator, the RL environment's evaluation and the ROS controller node all build
their controllers here and hand them the same frames, so a controller behaves identically on
every path. The decision logic is here and in the controllers themselves (tsc_ros.baselines;
tsc_ros.rl_decision, a trained policy as a controller); tsc_ros.controller is the ROS node
that runs one of them at an intersection.
"""
from __future__ import annotations

from typing import Mapping, Protocol, Sequence

from msgs_py.messages import DetectorFrame, GreenPlan

from .baselines import FixedTimeController, MaxPressureController
from .baselines import MaxPressureSpec
from .executor import SignalStart
from .layout import IntersectionLayout
from .plans import NODE_CONTROLLERS, FixedTimePlan, PlanPeriod, check_controller


class Controller(Protocol):
    """`plan` answers a due decision from the intersection's frame and the frames of `watched`
    intersections: the layout's neighbours, unless a `reads_neighbours` attribute says False
    (fixed time, MaxPressure: their own frame alone), and any intersections named in a `reads`
    attribute (an RL policy of `global` scope: every other intersection)."""

    name: str

    def plan(self, frame: DetectorFrame, neighbours: Mapping[str, DetectorFrame]) -> GreenPlan | None:
        """Answer the decision `frame` says is due."""


def make_controller(kind: str, layout: IntersectionLayout, plan: FixedTimePlan, policy=None,
                    maxpressure: MaxPressureSpec | None = None,
                    periods: Sequence[PlanPeriod] = (), detector_range_m: float = 50.0) -> Controller:
    """The controller of kind `kind` (one of NODE_CONTROLLERS) for `layout`; `policy` is the
    loaded policy for rl (tsc_ros.rl_decision.load_policy_for), `maxpressure` the config's
    settings of MaxPressure (default: MaxPressureSpec()), `periods` the time-of-day plans fixed
    time runs (sim_node.fixed_time.time_of_day_plans; empty: `plan` throughout),
    `detector_range_m` the detectors' range (MaxPressure: when an outgoing lane is full)."""
    check_controller(kind, "controller", NODE_CONTROLLERS)
    if kind == "fixed":
        return FixedTimeController(layout, plan.starts[layout.id], plan_periods(layout, plan, periods))
    if kind == "maxpressure":
        return MaxPressureController(layout, maxpressure or MaxPressureSpec(), detector_range_m)
    from .rl_decision import RLController   # numpy only; no torch
    return RLController(layout, policy, plan_periods(layout, plan, periods))


def plan_periods(layout: IntersectionLayout, plan: FixedTimePlan,
                 periods: Sequence[PlanPeriod] = ()) -> tuple[tuple[float, SignalStart], ...]:
    """(begin stamp, SignalStart) of `layout`'s intersection in each time-of-day plan (`periods`;
    empty: `plan` throughout): what fixed time runs, and what a `program` policy adjusts."""
    return tuple((p.begin_s, p.plan.starts[layout.id]) for p in periods) or ((0.0, plan.starts[layout.id]),)


def watched(layout: IntersectionLayout, controller: Controller) -> tuple[str, ...]:
    """The other intersections whose frames `controller` is given: the layout's neighbours if
    it reads them (`reads_neighbours`, default True), then any more it reads. The ROS controller
    node subscribes to exactly these and waits for nothing else; the sim node, told them
    (its `reads` parameter), sends nothing else at decisions."""
    neighbours = layout.neighbours if getattr(controller, "reads_neighbours", True) else ()
    return tuple(dict.fromkeys((*neighbours, *getattr(controller, "reads", ()))))


def given_frames(layout: IntersectionLayout, controller: Controller,
                 frames: Mapping[str, DetectorFrame]) -> dict[str, DetectorFrame]:
    """The frames of `watched` intersections at hand, in that order: what `controller.plan` gets."""
    return {n: frames[n] for n in watched(layout, controller) if n in frames}


def answer_due(controllers: Mapping[str, Controller], layouts: Mapping[str, IntersectionLayout],
               frames: Mapping[str, DetectorFrame]) -> list[GreenPlan]:
    """The plans for every decision that is due in `frames`."""
    plans = []
    due = getattr(frames, "decision_due", None)     # sim_node.simulation.Frames: no frame built to ask
    for ident, controller in controllers.items():
        if due(ident) if due is not None else frames[ident].decision_due:
            frame = frames[ident]
            plan = controller.plan(frame, given_frames(layouts[ident], controller, frames))
            if plan is not None:
                plans.append(plan)
    return plans
