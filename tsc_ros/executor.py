"""The signal executor: the safety layer between any controller and the signal heads.

Details: docs/internals.md, "Module notes", `tsc_ros/executor.py`."""
from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass

from msgs_py.messages import GreenPlan

from .layout import IntersectionLayout, Step


@dataclass(frozen=True)
class Decision:
    """A decision that fell due: the controller owes a plan for `next_phase_index`.

    `needed_by_s`: the second whose `tick()` takes the plan. Cyclic, that is when the intergreen
    after the ending green is over (`stamp_s` + its length: nothing before reads the plan, and no
    frame shows it); acyclic, `stamp_s` itself, since a plan that keeps the phase extends the
    green at once. A plan submitted any time up to that tick runs exactly as one submitted at
    `stamp_s` (the lockstep sim node waits only then)."""

    intersection: str
    decision_id: int
    next_phase_index: int
    stamp_s: float
    needed_by_s: float


@dataclass(frozen=True)
class SignalStart:
    """How an intersection's signal starts: greens per phase (s) and the offset of phase 0's
    green start after t = 0 (s). Here, not in sim_node.simulation, so that the controller nodes
    (tsc_ros.baselines) can use it without loading libsumo."""

    greens_s: tuple[int, ...]
    offset_s: int = 0


ACTUATIONS = ("gap_out", "skip", "presence")


def check_actuation(values, what: str = "actuation") -> frozenset[str]:
    """`values` (names from ACTUATIONS) as a frozenset; ValueError naming `what` otherwise."""
    values = frozenset(values)
    unknown = sorted(values - set(ACTUATIONS))
    if unknown:
        raise ValueError(f"{what}: unknown {', '.join(map(repr, unknown))}; expected some of {', '.join(ACTUATIONS)}")
    if "presence" in values and "gap_out" not in values:
        raise ValueError(f"{what}: 'presence' sets what holds a green under 'gap_out'; it needs gap_out")
    return values


def round_green(value: float) -> int:
    return int(math.floor(value + 0.5))


class SignalExecutor:
    def __init__(self, layout: IntersectionLayout, *, greens_s: tuple[int, ...] | None = None,
                 offset_s: int = 0, acyclic: bool = False, actuation=frozenset()):
        for k, phase in enumerate(layout.phases):
            if not phase.transition or any(step.duration_s < 1 for step in phase.transition):
                raise ValueError(f"{layout.id}: phase {k} ({phase.name}): its intergreen must have a step "
                                 f"and every step last 1 s or more (got {phase.transition})")
        self.layout = layout
        self.id = layout.id
        self.acyclic = acyclic
        self.actuation = check_actuation(actuation, f"{layout.id}: actuation")
        if acyclic and self.actuation:
            raise ValueError(f"{layout.id}: local actuation ({', '.join(sorted(self.actuation))}) is for cyclic "
                             "control; an acyclic controller chooses its phases itself")
        self._skip = "skip" in self.actuation and len(layout.phases) >= 3
        self._gap_out = "gap_out" in self.actuation
        self._presence = "presence" in self.actuation
        phases = layout.phases
        greens = greens_s if greens_s is not None else tuple(p.initial_green_s for p in phases)
        if len(greens) != len(phases):
            raise ValueError(f"{self.id}: {len(greens)} greens for {len(phases)} phases")
        self.greens_s = [self._clip(k, g) for k, g in enumerate(greens)]
        # the intergreen run after each phase's green towards its successor: its own, or the
        # one between the two when acyclic
        self._transitions: list[tuple[Step, ...]] = [
            layout.intergreen(k, (k + 1) % len(phases), own_program=not acyclic) for k in range(len(phases))]
        self.phase_index = 0
        self.interval = "green"
        self._step = -1               # index into the running intergreen (-1: green)
        self._intergreen: tuple[Step, ...] = ()     # the intergreen running or next
        self._target = 1 % len(phases)               # the phase the running intergreen leads to
        self.remaining_s = self.greens_s[0]
        self.elapsed_s = 0            # since the current phase's green began
        self.decision_id = 0
        self._due: Decision | None = None       # decision owed, plan not yet taken
        self._plan: GreenPlan | None = None     # accepted plan for the owed decision
        self.misses = 0
        self.decisions = 0
        self.rejections: Counter[str] = Counter()
        self.clipped = 0
        self.gap_outs = 0
        self.skips = 0
        self.now_s = 0.0
        self._skip_into_cycle(int(offset_s))

    @property
    def skipping(self) -> bool:
        """Whether local actuation's skip runs here (a signal of two phases never skips)."""
        return self._skip

    # -- setup ---------------------------------------------------------------------------
    def _clip(self, phase_index: int, green_s: int) -> int:
        p = self.layout.phases[phase_index]
        return min(max(int(green_s), p.min_green_s), p.max_green_s)

    @property
    def cycle_s(self) -> int:
        return sum(self.greens_s) + sum(sum(s.duration_s for s in t) for t in self._transitions)

    def _skip_into_cycle(self, offset_s: int) -> None:
        """Start so that phase 0's green begins `offset_s` seconds after t = 0 (mod the cycle)."""
        position = (-offset_s) % self.cycle_s
        for k, green in enumerate(self.greens_s):
            into = 0                  # seconds of this phase (green and intergreen) before the interval
            for step, (interval, length) in enumerate(
                    [("green", green)] + [(s.interval, s.duration_s) for s in self._transitions[k]]):
                if position < length:
                    self.phase_index, self.interval, self._step = k, interval, step - 1
                    self._intergreen = self._transitions[k]
                    self._target = (k + 1) % len(self.greens_s)
                    self.remaining_s = length - position
                    self.elapsed_s = into + position
                    return
                position -= length
                into += length

    # -- the per-second protocol ---------------------------------------------------------
    @property
    def needs_hold(self) -> bool:
        """Whether `poll` at this second needs `hold` (presence gap-out may end the green now)."""
        return (self._presence and self.interval == "green" and self._due is None and self.remaining_s > 0
                and self.elapsed_s >= self.layout.phases[self.phase_index].min_green_s)

    @property
    def needs_calls(self) -> bool:
        """Whether `poll` at this second reads the phases' calls: under local actuation, in a
        green with no decision owed, past its minimum (gap-out) or at its end (skip)."""
        if not self.actuation or self.interval != "green" or self._due is not None:
            return False
        if self.remaining_s == 0:
            return self._skip
        return self._gap_out and self.elapsed_s >= self.layout.phases[self.phase_index].min_green_s

    def poll(self, now_s: float, calls: tuple[bool, ...] | None = None, hold: bool | None = None) -> Decision | None:
        """At time `now_s`: returns the decision that falls due now, if any (once). `calls`:
        per phase, whether a vehicle is in detector range on a lane it serves (needed, and
        only read, with local actuation when `needs_calls`). `hold`: with `presence`, whether
        the current green has a vehicle in its presence zone or halting in range (needed when
        `needs_hold`)."""
        self.now_s = now_s
        if calls is None and self.needs_calls:
            raise ValueError(f"{self.id}: local actuation needs the phases' calls at this second")
        if self.interval != "green" or self._due is not None:
            return None
        p = self.phase_index
        if (self._gap_out and self.remaining_s > 0 and self.elapsed_s >= self.layout.phases[p].min_green_s
                and any(c for k, c in enumerate(calls) if k != p)):
            if self._presence and hold is None:
                raise ValueError(f"{self.id}: presence gap-out needs the green's hold every second")
            if not (hold if self._presence else calls[p]):
                self.remaining_s = 0        # gap out: nothing holds this green, another phase waits
                self.gap_outs += 1
        if self.remaining_s == 0:
            self.decision_id += 1
            self.decisions += 1
            n = len(self.greens_s)
            nxt = (p + 1) % n
            if self._skip:
                nxt = next(((p + j) % n for j in range(1, n) if calls[(p + j) % n]), nxt)
                self.skips += (nxt - p - 1) % n
            needed_by = now_s if self.acyclic else now_s + sum(s.duration_s for s in self._intergreen_after(p, nxt))
            self._due = Decision(self.id, self.decision_id, nxt, now_s, needed_by)
            self._plan = None
            return self._due
        return None

    @property
    def due(self) -> Decision | None:
        return self._due

    def submit(self, plan: GreenPlan) -> str | None:
        """Offer a plan. Returns None when it is taken, else the kind of rejection."""
        reason = self._reject_reason(plan)
        if reason is not None:
            self.rejections[reason] += 1
            return reason
        self._plan = plan
        return None

    def _reject_reason(self, plan: GreenPlan) -> str | None:
        if plan.intersection != self.id:
            return "wrong_intersection"
        if self._due is None or plan.decision_id != self._due.decision_id:
            return "wrong_decision"
        if self._plan is not None:
            return "duplicate"
        if not isinstance(plan.phase_index, int) or isinstance(plan.phase_index, bool):
            return "bad_phase"
        if self.acyclic:
            if not 0 <= plan.phase_index < len(self.greens_s):
                return "bad_phase"
            if self.interval != "green" and plan.phase_index != self._target:
                return "out_of_order"       # the intergreen under way leads to another phase
        elif plan.phase_index != self._due.next_phase_index:
            return "out_of_order"
        try:
            green = float(plan.green_s)
        except (TypeError, ValueError):
            return "non_finite"
        if not math.isfinite(green):
            return "non_finite"
        return None

    def tick(self) -> str:
        """Advance into the next second; returns the SUMO state string for it."""
        while self.remaining_s <= 0:
            self._next_interval()
        self.remaining_s -= 1
        self.elapsed_s += 1
        return self.state

    @property
    def state(self) -> str:
        """The state string of the interval in force."""
        if self._step < 0:
            return self.layout.phases[self.phase_index].green_state
        return self._intergreen[self._step].state

    @staticmethod
    def _requested_s(plan: GreenPlan) -> int:
        """The plan's green as whole seconds, saturated so that huge values stay integers."""
        return round_green(max(-1e9, min(1e9, float(plan.green_s))))

    def _start_green(self, phase_index: int) -> None:
        """Begin `phase_index`'s green with the owed decision's plan, else its previous green."""
        plan, green = self._plan, self.greens_s[phase_index]
        if self._due is not None:
            if plan is None:
                self.misses += 1
            else:
                requested = self._requested_s(plan)
                green = self._clip(phase_index, requested)
                self.clipped += green != requested
        self._due, self._plan = None, None
        self.greens_s[phase_index] = green
        self.phase_index, self.interval, self._step = phase_index, "green", -1
        self.remaining_s, self.elapsed_s = green, 0

    def _intergreen_after(self, phase_index: int, next_phase_index: int) -> tuple[Step, ...]:
        """The intergreen that runs from `phase_index`'s green towards `next_phase_index`."""
        return self.layout.intergreen(phase_index, next_phase_index, own_program=not self.acyclic)

    def _next_interval(self) -> None:
        if self.interval == "green":
            plan = self._plan
            if self.acyclic and plan is not None and plan.phase_index == self.phase_index:
                # MaxPressure keeps the phase: extend the running green, never past its gmax
                requested = max(self._requested_s(plan), 1)
                extra = min(requested, self.layout.phases[self.phase_index].max_green_s - self.elapsed_s)
                self.clipped += extra != requested
                self._due, self._plan = None, None
                if extra > 0:
                    self.remaining_s = extra
                    return
                # at gmax the phase must change: the decision is answered, the cycle goes on
            p = self.phase_index
            if self.acyclic and self._plan is not None:
                self._target = self._plan.phase_index
            elif self._due is not None:
                self._target = self._due.next_phase_index     # the successor, or the phase a skip leads to
            else:
                self._target = (p + 1) % len(self.greens_s)
            self._intergreen = self._intergreen_after(p, self._target)
        steps = self._intergreen
        if self._step + 1 < len(steps):
            self._step += 1
            self.interval, self.remaining_s = steps[self._step].interval, steps[self._step].duration_s
        else:
            self._start_green(self._target)

    # -- reporting -----------------------------------------------------------------------
    @property
    def leads_to(self) -> int:
        """The phase the running intergreen leads to (during a green: its default successor)."""
        return self._target if self.interval != "green" else (self.phase_index + 1) % len(self.greens_s)

    @property
    def next_phase_index(self) -> int:
        if self._due is not None:
            return self._due.next_phase_index
        return (self.phase_index + 1) % len(self.greens_s)
