"""The reference controllers: fixed time and MaxPressure.

Both answer decisions from `DetectorFrame`s alone, so the same objects run offline
(`trainer.evaluate`) and inside the ROS controller node.

Fixed time: the greens of the coordinated fixed-time plan (`sim_node.timing.fixed_time_plan`:
Webster's cycle and splits, a green wave), never adjusted.

MaxPressure (Varaiya 2013): at each decision, the phase whose served incoming lanes have the
largest sum of (queue on the lane - mean vehicles on the outgoing lanes it feeds), queues being
the halting vehicles within detector range (Varaiya's x(l, m); counting moving vehicles too was
measurably worse on the corridor: peak ATT 141.1 vs 128.4 s over seeds 0-4).
Keeping the phase extends its green by `extension_s`; changing it runs yellow and all-red and
gives the new phase its minimum green, after which it decides again (acyclic mode).
"""
from __future__ import annotations

from msgs_py.messages import DetectorFrame, GreenPlan
from sim_node.executor import SignalStart
from sim_node.layout import IntersectionLayout
from sim_node.timing import ACYCLIC_CONTROLLERS


class FixedTimeController:
    """Answers every decision with the plan's green for the next phase (no adjustment)."""

    name = "fixed"

    def __init__(self, layout: IntersectionLayout, start: SignalStart):
        self.layout, self.greens_s = layout, start.greens_s

    def plan(self, frame: DetectorFrame, neighbours: dict[str, DetectorFrame] | None = None) -> GreenPlan:
        q = frame.next_phase_index
        green = float(self.greens_s[q])
        return GreenPlan(frame.intersection, frame.stamp_s, frame.decision_id, q, green,
                         green - frame.green_s[q], self.name)


class MaxPressureController:
    name = "maxpressure"
    acyclic = name in ACYCLIC_CONTROLLERS

    def __init__(self, layout: IntersectionLayout, extension_s: int = 5):
        self.layout, self.extension_s = layout, int(extension_s)
        in_pos = {lane: k for k, lane in enumerate(layout.in_lanes)}
        out_pos = {lane: k for k, lane in enumerate(layout.out_lanes)}
        # per phase: (incoming lane, the outgoing lanes its served links feed); a lane counts
        # once however many of its links the phase serves
        self._lanes = []
        for phase in layout.phases:
            feeds: dict[int, list[int]] = {}
            for k in phase.served_links:
                link = layout.links[k]
                feeds.setdefault(in_pos[link.in_lane], []).append(out_pos[link.out_lane])
            self._lanes.append(sorted(feeds.items()))

    def pressures(self, frame: DetectorFrame) -> list[float]:
        """Per phase: sum over served incoming lanes of (halting vehicles on the lane - mean
        vehicles on the outgoing lanes it feeds)."""
        c, o = frame.halting, frame.out_counts
        return [float(sum(c[i] - sum(o[j] for j in outs) / len(outs) for i, outs in lanes))
                for lanes in self._lanes]

    def plan(self, frame: DetectorFrame, neighbours: dict[str, DetectorFrame] | None = None) -> GreenPlan:
        pressure = self.pressures(frame)
        current = frame.phase_index
        best = max(range(len(pressure)), key=lambda k: (pressure[k], k == current, -k))
        if best == current:
            green = float(self.extension_s)
        else:
            green = float(self.layout.phases[best].min_green_s)
        return GreenPlan(frame.intersection, frame.stamp_s, frame.decision_id, best, green, 0.0, self.name)
