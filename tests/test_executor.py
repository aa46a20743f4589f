"""The signal executor keeps the safety invariants whatever controllers send."""
from __future__ import annotations

import math
import random

import pytest

from msgs_py.messages import GreenPlan
from sim_node.invariants import check_segments, segments_from_seconds
from tsc_ros.executor import SignalExecutor
from tsc_ros.layout import IntersectionLayout, Link, PhaseLayout, standard_transition

pytestmark = pytest.mark.unit

YELLOW, ALL_RED = 3, 2


def three_phase_layout() -> IntersectionLayout:
    links = tuple(Link(k, f"in{k}", f"out{k}", f"e{k}", f"o{k}", "WENS"[k % 4], "TLR"[k % 3]) for k in range(6))
    phases = tuple(PhaseLayout(name, state, gmin, gmax, g0, served, standard_transition(state, YELLOW, ALL_RED))
                   for name, state, gmin, gmax, g0, served in (("through", "GGrrrr", 15, 60, 30, (0, 1)),
                                                               ("left", "rrGgrr", 5, 20, 8, (2, 3)),
                                                               ("cross", "rrrrGG", 10, 40, 20, (4, 5))))
    return IntersectionLayout("x1", links, tuple(l.in_lane for l in links), tuple(l.out_lane for l in links),
                              {}, phases, ())


def run(executor: SignalExecutor, seconds: int, answer) -> list[tuple[int, str, str]]:
    """Drive the executor for `seconds`, calling answer(decision, now) -> plan or None."""
    executed = []
    for t in range(seconds):
        decision = executor.poll(float(t))
        if decision is not None:
            plan = answer(decision, t)
            if plan is not None:
                executor.submit(plan)
        state = executor.tick()
        executed.append((executor.phase_index, executor.interval, state))
    return executed


def plan(decision, green, phase=None, ident="x1", decision_id=None):
    return GreenPlan(ident, decision.stamp_s, decision.decision_id if decision_id is None else decision_id,
                     decision.next_phase_index if phase is None else phase, green)


def test_executor_runs_the_requested_green_clipped_to_bounds():
    ex = SignalExecutor(three_phase_layout())
    requests = iter([12.0, 100.0, 3.0])     # left: 12 ok; cross: 100 -> 40; through: 3 -> 15
    executed = run(ex, 30 + 5 + 12 + 5 + 40 + 5 + 15, lambda d, t: plan(d, next(requests)))
    segs = segments_from_seconds(executed)
    greens = [(s.phase_index, s.end_s - s.start_s) for s in segs if s.interval == "green"]
    assert greens[:4] == [(0, 30), (1, 12), (2, 40), (0, 15)]
    assert ex.clipped == 2 and ex.misses == 0


def test_executor_never_shortens_yellow_or_all_red():
    ex = SignalExecutor(three_phase_layout())
    segs = segments_from_seconds(run(ex, 400, lambda d, t: plan(d, 0.0)))
    assert {s.end_s - s.start_s for s in segs[:-1] if s.interval == "yellow"} == {YELLOW}
    assert {s.end_s - s.start_s for s in segs[:-1] if s.interval == "all_red"} == {ALL_RED}


def test_missing_plan_keeps_previous_green_and_counts_a_miss():
    ex = SignalExecutor(three_phase_layout(), greens_s=(30, 9, 25))
    segs = segments_from_seconds(run(ex, 200, lambda d, t: None))
    greens = [s.end_s - s.start_s for s in segs[:-1] if s.interval == "green"]
    assert greens[:4] == [30, 9, 25, 30]
    assert ex.misses == ex.decisions >= 4


@pytest.mark.parametrize("bad, kind", [
    (dict(ident="x2"), "wrong_intersection"),
    (dict(decision_id=99), "wrong_decision"),
    (dict(phase=2), "out_of_order"),
    (dict(green=math.nan), "non_finite"),
    (dict(green=math.inf), "non_finite"),
])
def test_invalid_plans_are_rejected_by_kind(bad, kind):
    ex = SignalExecutor(three_phase_layout())
    for _ in range(30):
        ex.tick()
    decision = ex.poll(30.0)
    assert decision is not None and decision.next_phase_index == 1
    args = dict(green=10.0) | bad
    assert ex.submit(plan(decision, **args)) == kind
    assert ex.submit(plan(decision, 10.0)) is None          # a valid plan is still taken
    assert ex.submit(plan(decision, 11.0)) == "duplicate"   # the first valid plan wins


def test_offset_starts_phase_zero_green_at_the_offset():
    ex = SignalExecutor(three_phase_layout(), offset_s=17)
    executed = run(ex, 200, lambda d, t: plan(d, d and ex.greens_s[d.next_phase_index]))
    starts = [s.start_s for s in segments_from_seconds(executed) if s.interval == "green" and s.phase_index == 0]
    cycle = 30 + 8 + 20 + 3 * (YELLOW + ALL_RED)
    assert starts[0] == 17 and starts[1] == 17 + cycle


def test_acyclic_extension_stops_at_max_green():
    ex = SignalExecutor(three_phase_layout(), acyclic=True)
    segs = segments_from_seconds(run(ex, 300, lambda d, t: GreenPlan("x1", t, d.decision_id, ex.phase_index, 7.0)))
    first = segs[0]
    assert first.interval == "green" and first.end_s - first.start_s == 60   # 30 then 7-s steps, capped
    assert check_segments(three_phase_layout(), segs, acyclic=True) == []


def rogue_value(rng: random.Random) -> float:
    return rng.choice([math.nan, math.inf, -math.inf, -1e12, 1e12, -5.0, 0.0, 0.4, 1e308, -0.0,
                       rng.uniform(-100, 200), float(rng.randint(-50, 100))])


@pytest.mark.parametrize("acyclic", [False, True])
def test_fuzzed_plans_never_break_the_invariants(acyclic):
    """10,000+ decisions answered with NaN, ±inf, negative, huge, out-of-order, wrong-id,
    duplicate and missing plans: the executed states always satisfy the invariants."""
    rng = random.Random(20261213 + acyclic)
    layout = three_phase_layout()
    ex = SignalExecutor(layout, offset_s=11, acyclic=acyclic)
    executed = []
    t = 0
    while ex.decisions < 10_000:
        decision = ex.poll(float(t))
        if decision is not None or rng.random() < 0.05:      # also plans at random times
            for _ in range(rng.randint(0, 3)):
                d_id = ex.decision_id + rng.choice([0, 0, 0, -1, 1, 7])
                phase = rng.choice([ex.next_phase_index, ex.next_phase_index, ex.phase_index, -1, 3, 99])
                ex.submit(GreenPlan(rng.choice(["x1", "x1", "x1", "other"]), float(t), d_id, phase,
                                    rogue_value(rng)))
        state = ex.tick()
        executed.append((ex.phase_index, ex.interval, state))
        t += 1
    violations = check_segments(layout, segments_from_seconds(executed), acyclic=acyclic)
    assert violations == []
    assert ex.rejections and ex.clipped > 0 and ex.misses > 0


def test_checker_detects_a_shortened_yellow():
    layout = three_phase_layout()
    ex = SignalExecutor(layout)
    executed = run(ex, 200, lambda d, t: None)
    k = next(i for i, (_, interval, _) in enumerate(executed) if interval == "yellow")
    tampered = executed[:k] + executed[k + 1:]        # one yellow second removed
    assert any("yellow of 2 s" in v for v in check_segments(layout, segments_from_seconds(tampered)))


@pytest.mark.parametrize("acyclic, actuation", [(False, frozenset()), (False, frozenset({"gap_out", "skip"})),
                                                (True, frozenset())])
def test_a_plan_submitted_up_to_needed_by_runs_as_one_submitted_when_due(acyclic, actuation):
    """What lets the lockstep sim node simulate on while a plan is owed: a plan submitted at any
    second up to the decision's `needed_by_s` (before that second's tick) runs exactly like one
    submitted when the decision fell due, and one second later it is too late (cyclic: a miss;
    acyclic: the phase it would have kept has ended)."""
    layout = three_phase_layout()
    rng = random.Random(7 + acyclic + len(actuation))
    calls = [tuple(rng.random() < 0.6 for _ in layout.phases) for _ in range(3000)]
    greens = [rng.uniform(0, 70) for _ in range(500)]
    phases = [rng.randrange(len(layout.phases)) for _ in range(500)]

    def drive(delay):
        """Run 3000 s, submitting each decision's plan `delay(decision)` seconds after it fell due."""
        ex = SignalExecutor(layout, offset_s=7, acyclic=acyclic, actuation=actuation)
        pending, executed, lead = {}, [], set()
        for t in range(3000):
            decision = ex.poll(float(t), calls[t] if actuation else None)
            if decision is not None:
                lead.add(decision.needed_by_s - decision.stamp_s)
                k = decision.decision_id
                phase = phases[k] if acyclic else decision.next_phase_index
                pending.setdefault(t + delay(decision), []).append(
                    GreenPlan("x1", decision.stamp_s, k, phase, greens[k]))
            for p in pending.pop(t, []):
                ex.submit(p)
            executed.append((ex.phase_index, ex.interval, ex.tick()))
        return executed, ex, lead

    at_due, ex_due, lead = drive(lambda d: 0)
    assert ex_due.decisions > 50 and ex_due.misses == 0
    assert lead == ({0.0} if acyclic else {float(YELLOW + ALL_RED)})
    at_needed, ex_needed, _ = drive(lambda d: int(d.needed_by_s - d.stamp_s))
    assert at_needed == at_due and ex_needed.misses == 0 and ex_needed.clipped == ex_due.clipped
    too_late, ex_late, _ = drive(lambda d: int(d.needed_by_s - d.stamp_s) + 1)
    assert too_late != at_due and (acyclic or ex_late.misses > 0)
