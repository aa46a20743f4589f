"""The reference controllers: fixed time, MaxPressure and the reference Delta-t rules.

Details: docs/internals.md, "Module notes", `tsc_ros/baselines.py`."""
from __future__ import annotations

from collections.abc import Sequence
import math
from dataclasses import dataclass

import numpy as np

from msgs_py.messages import DetectorFrame, GreenPlan

from .actions import ACTION_SETS, plan_from_action
from .executor import SignalStart
from .layout import IntersectionLayout
from .plans import ACYCLIC_CONTROLLERS, NEIGHBOUR_READERS, in_force

MAXPRESSURE_QUEUES = ("vehicles", "halting")


@dataclass(frozen=True)
class MaxPressureSpec:
    """The MaxPressure baseline's settings (MaxPressureController)."""

    queue: str = "vehicles"      # a lane's queue: vehicles within detector range, or only the halting ones
    extension_s: int = 5         # keeping the phase extends its green by this much
    max_wait_s: int = 120        # a phase with a halting vehicle red this long is served next
    # an outgoing lane holding this share of what its detected stretch stores at jam spacing is
    # full: the links into it get no pressure (their vehicles cannot leave); 0: never full
    exit_full_share: float = 0.9
    jam_spacing_m: float = 7.5   # length + gap of a queued car: metres of lane per stored vehicle
    # a change gives the new phase the green its queue needs, this many seconds per vehicle of
    # its longest queue (2 s: 1800 veh/h per lane), at least its minimum green; 0: the minimum green
    discharge_headway_s: float = 2.0


RULES = ("zero", "min", "max", "queue", "queue-floor")


MAX_OFFSET_STEP = 0.2      # share of the cycle by which one green may be stretched or cut


@dataclass(frozen=True)
class _TimedPlan:
    """One plan of a fixed-time controller as the executor runs it."""

    begin_s: float                 # stamp from which it is in force
    start: SignalStart
    greens_s: tuple[int, ...]      # clipped into [gmin, gmax] as the executor clips them
    cycle_s: int
    phase_starts_s: tuple[int, ...]    # each phase's green begin within the cycle, phase 0 at 0
    lengthen_s: int                # how much longer / shorter the greens may run in one cycle
    shorten_s: int


class FixedTimeController:
    """Answers every decision with the plan's green for the next phase: one plan, or the
    time-of-day plans `periods` ((begin stamp, SignalStart) in order, the first at 0), switching
    at each period's begin and then seeking its offset."""

    name = "fixed"
    reads_neighbours = name in NEIGHBOUR_READERS     # its own frame alone

    def __init__(self, layout: IntersectionLayout, start: SignalStart,
                 periods: Sequence[tuple[float, SignalStart]] = ()):
        self.layout, self.greens_s = layout, start.greens_s
        self.periods = tuple(self._timed(b, st) for b, st in (tuple(periods) or ((0.0, start),)))

    def _timed(self, begin_s: float, start: SignalStart) -> _TimedPlan:
        phases = self.layout.phases
        greens = tuple(min(max(int(g), p.min_green_s), p.max_green_s) for g, p in zip(start.greens_s, phases))
        starts, t = [], 0
        for g, p in zip(greens, phases):
            starts.append(t)
            t += g + p.transition_s
        return _TimedPlan(begin_s, start, greens, t, tuple(starts),
                          sum(p.max_green_s - g for g, p in zip(greens, phases)),
                          sum(g - p.min_green_s for g, p in zip(greens, phases)))

    def period_at(self, stamp_s: float) -> _TimedPlan:
        """The plan in force at `stamp_s`."""
        return self.periods[in_force([p.begin_s for p in self.periods], stamp_s)]

    def plan(self, frame: DetectorFrame, neighbours: dict[str, DetectorFrame] | None = None) -> GreenPlan:
        q = frame.next_phase_index
        timed = self.period_at(frame.stamp_s)
        self.greens_s = timed.start.greens_s
        green = float(timed.start.greens_s[q])
        if len(self.periods) > 1:
            green += self.offset_correction(frame, timed)
        return GreenPlan(frame.intersection, frame.stamp_s, frame.decision_id, q, green,
                         green - frame.green_s[q], self.name)

    def offset_correction(self, frame: DetectorFrame, timed: _TimedPlan) -> float:
        """Seconds to add to the green of the phase due, which begins after the ending phase's
        intergreen, so that the next phase begins where `timed` (its offset, greens and
        intergreens) has it: the way round (longer or shorter greens) that the plan's room to
        [gmin, gmax] closes in fewer cycles, at most MAX_OFFSET_STEP of the cycle per green."""
        q, cycle = frame.next_phase_index, timed.cycle_s
        begins = frame.stamp_s + self.layout.phases[frame.phase_index].transition_s
        late = (begins - timed.start.offset_s - timed.phase_starts_s[q]) % cycle
        if late == 0:
            return 0.0
        early = cycle - late
        shorter = late / timed.shorten_s if timed.shorten_s else float("inf")
        longer = early / timed.lengthen_s if timed.lengthen_s else float("inf")
        delta = -late if shorter <= longer else early
        bound = MAX_OFFSET_STEP * cycle
        delta = min(max(delta, -bound), bound)
        phase, green = self.layout.phases[q], timed.greens_s[q]
        return float(min(max(green + delta, phase.min_green_s), phase.max_green_s) - green)


class MaxPressureController:
    name = "maxpressure"
    acyclic = name in ACYCLIC_CONTROLLERS
    reads_neighbours = name in NEIGHBOUR_READERS     # its own frame alone

    def __init__(self, layout: IntersectionLayout, spec: MaxPressureSpec = MaxPressureSpec(),
                 detector_range_m: float = 50.0):
        """`spec`: the config's `maxpressure` settings (checked when the config is read);
        `detector_range_m`: how far from the junction the outgoing lanes' detectors reach (the
        config's `detectors.range_m`, whose default is 50 m)."""
        self.layout, self.extension_s, self.max_wait_s = layout, int(spec.extension_s), float(spec.max_wait_s)
        self.queue, self.headway_s = spec.queue, float(spec.discharge_headway_s)
        # vehicles at which each outgoing lane counts as full: its detected stretch (the lane's
        # first detector_range_m metres, all of it when shorter) at jam spacing
        self._exit_full = [math.inf if spec.exit_full_share <= 0 else
                           spec.exit_full_share * min(detector_range_m, layout.lane_lengths_m.get(lane, detector_range_m))
                           / spec.jam_spacing_m for lane in layout.out_lanes]
        in_pos = {lane: k for k, lane in enumerate(layout.in_lanes)}
        out_pos = {lane: k for k, lane in enumerate(layout.out_lanes)}
        fan_out: dict[str, int] = {}
        for link in layout.links:
            fan_out[link.in_lane] = fan_out.get(link.in_lane, 0) + 1
        # per phase: (incoming lane, outgoing lane, 1 / n(incoming lane)) of every served link,
        # and the incoming lanes it serves (where its waiting vehicles are)
        self._links = [[(in_pos[layout.link(k).in_lane], out_pos[layout.link(k).out_lane],
                         1.0 / fan_out[layout.link(k).in_lane]) for k in phase.served_links]
                       for phase in layout.phases]
        self._served_lanes = [layout.served_in_lanes(k) for k in range(len(layout.phases))]
        self._green_ended_s = [0.0] * len(layout.phases)    # when each phase was last green

    def pressures(self, frame: DetectorFrame) -> list[float]:
        """Per phase: sum over its served links of (queue on the incoming lane - vehicles on the
        outgoing lane) / links fed by the incoming lane, a link into a full outgoing lane
        counting 0: green on it moves nobody (its vehicles would only block the junction), so
        it must not win a phase its green (spillback)."""
        c, o, full = (frame.counts if self.queue == "vehicles" else frame.halting), frame.out_counts, self._exit_full
        return [float(sum((c[i] - o[j]) * share for i, j, share in links if o[j] < full[j])) for links in self._links]

    def starved(self, frame: DetectorFrame) -> list[int]:
        """Phases other than the current one with a halting vehicle, red for max_wait_s or more,
        the longest-waiting first."""
        waits = [(frame.stamp_s - ended, k) for k, ended in enumerate(self._green_ended_s)
                 if k != frame.phase_index and frame.stamp_s - ended >= self.max_wait_s
                 and any(frame.halting[i] > 0 for i in self._served_lanes[k])]
        return [k for _, k in sorted(waits, key=lambda wk: (-wk[0], wk[1]))]

    def plan(self, frame: DetectorFrame, neighbours: dict[str, DetectorFrame] | None = None) -> GreenPlan:
        current = frame.phase_index
        self._green_ended_s[current] = frame.stamp_s       # green until now
        starved = self.starved(frame)
        if starved:
            best = starved[0]
        else:
            pressure = self.pressures(frame)
            best = max(range(len(pressure)), key=lambda k: (pressure[k], k == current, -k))
        if best == current:
            green = float(self.extension_s)
        else:
            # a change costs its yellow and all-red: the new green discharges the queue it was
            # changed for, not a minimum green's share of it after which the served phase, its
            # lanes refilling, loses the next decision again
            queue = frame.counts if self.queue == "vehicles" else frame.halting
            need_s = self.headway_s * max((queue[i] for i in self._served_lanes[best]), default=0)
            phase = self.layout.phases[best]
            green = float(min(max(phase.min_green_s, need_s), phase.max_green_s))
        return GreenPlan(frame.intersection, frame.stamp_s, frame.decision_id, best, green, 0.0, self.name)


class DeltaRule:
    """A reference Delta-t rule over an action set (exp2 by default; trainer.diagnose describes each)."""

    acyclic = False
    reads_neighbours = False       # its own frame alone

    def __init__(self, layout: IntersectionLayout, rule: str, base_s: float = 4.0, per_vehicle_s: float = 2.0,
                 action_set: str = "exp2", floor_s: float = 25.0, floor_queue: int = 3):
        self.layout, self.rule, self.name = layout, rule, f"rule:{rule}"
        self.base_s, self.per_vehicle_s = base_s, per_vehicle_s
        self.floor_s, self.floor_queue = floor_s, floor_queue
        self.values = np.array(ACTION_SETS[action_set], dtype=float)
        self.lanes = [sorted({layout.link(k).in_lane for k in p.served_links}) for p in layout.phases]

    def plan(self, frame: DetectorFrame, neighbours=None) -> GreenPlan:
        q = frame.next_phase_index
        if self.rule in ("zero", "min", "max"):
            delta = {"zero": 0.0, "min": float(self.values.min()), "max": float(self.values.max())}[self.rule]
        else:
            index = {lane: k for k, lane in enumerate(frame.lane_ids)}
            queues = [max(frame.counts[index[lane]] for lane in lanes) for lanes in self.lanes]
            phase = self.layout.phases[q]
            target = self.base_s + self.per_vehicle_s * queues[q]
            if self.rule == "queue-floor" and q != 0:
                target = self.per_vehicle_s * queues[q]
            elif self.rule == "queue-floor" and max(queues[1:], default=0) <= self.floor_queue:
                target = max(target, self.floor_s)
            target = min(max(target, phase.min_green_s), phase.max_green_s)
            delta = float(self.values[np.argmin(np.abs(self.values - (target - frame.green_s[q])))])
        return plan_from_action(frame, delta, self.name)
