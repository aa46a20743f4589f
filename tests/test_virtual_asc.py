"""The virtual ASC runs its signal as an actuated controller would, through the executor's
safety model: Force-Off never before min green nor shortening the intergreen, Hold up to max
green and no further, Omit skips a phase, backup mode when commands stop; and a fuzz of random
Hold/Force-Off/Omit/VehCall sequences leaves 0 violations in what it executed."""
import random

import pytest

from sim_node.invariants import check_segments, segments_from_seconds
from sim_node.virtual_asc import VirtualAsc, WriteRefused, asc_start
from test_executor import three_phase_layout
from test_field_ntcip import split_phased_layout
from tsc_ros.executor import SignalExecutor
from tsc_ros.field import ntcip

pytestmark = pytest.mark.unit

HOLD, FORCE_OFF, OMIT, CALL = ntcip.CONTROL_HOLD, ntcip.CONTROL_FORCE_OFF, ntcip.CONTROL_OMIT, ntcip.CONTROL_VEH_CALL


def make_asc(layout=None, backup_time_s=5, lines=None):
    layout = layout or three_phase_layout()
    start = asc_start(layout)
    executor = SignalExecutor(layout, greens_s=start.greens_s, acyclic=True)
    return VirtualAsc(executor, ntcip.default_mapping(layout), backup_time_s=backup_time_s,
                      log=(lines.append if lines is not None else lambda _: None))


def control(col, nema_phases):
    return [(ntcip.column(ntcip.PHASE_CONTROL_ENTRY, col, 1), ntcip.groups_of(nema_phases).get(1, 0))]


def run(asc, seconds, commands=lambda t, asc: None, counts=None):
    """Run the ASC alone; commands(t, asc) may write. Returns (phase, interval, state) per second."""
    executed = []
    n = len(asc.layout.in_lanes)
    for t in range(seconds):
        asc.executor.poll(float(t))
        lanes = counts(t) if counts else [0] * n
        asc.sense(t, lanes, [0] * n, [0.0] * n, [0] * n, [0.0] * n, [0] * len(asc.layout.out_lanes))
        commands(t, asc)
        asc.step()
        state = asc.executor.tick()
        executed.append((asc.executor.phase_index, asc.executor.interval, state))
    return executed


def greens(executed):
    return [(s.phase_index, s.end_s - s.start_s) for s in segments_from_seconds(executed)[:-1] if s.interval == "green"]


def test_hold_keeps_the_green_up_to_its_max_and_no_further():
    asc = make_asc()
    nema0 = asc.mapping.nema[0]
    executed = run(asc, 200, lambda t, a: a.write(control(HOLD, nema0) + control(CALL, [2, 6])))
    gmax = asc.layout.phases[0].max_green_s
    assert greens(executed)[0] == (0, gmax)


def test_force_off_never_ends_a_green_before_its_min_and_never_shortens_the_intergreen():
    asc = make_asc()
    executed = run(asc, 300, lambda t, a: a.write(control(FORCE_OFF, [1, 2, 3, 5, 6, 7]) + control(CALL, [1, 2, 3, 5, 6, 7])))
    mins = [p.min_green_s for p in asc.layout.phases]
    assert greens(executed)[:4] == [(0, mins[0]), (1, mins[1]), (2, mins[2]), (0, mins[0])]
    assert check_segments(asc.layout, segments_from_seconds(executed), acyclic=True) == []


def test_omit_skips_a_phase_even_with_a_call():
    asc = make_asc()
    executed = run(asc, 300, lambda t, a: a.write(control(OMIT, [2, 6]) + control(CALL, [1, 2, 3, 5, 6, 7])))
    assert {k for k, _ in greens(executed)} == {0, 2}


def test_without_commands_for_longer_than_the_backup_time_it_returns_to_its_own_plan_and_says_so():
    lines = []
    asc = make_asc(backup_time_s=4, lines=lines)
    run(asc, 10, lambda t, a: a.write(control(HOLD, [1, 5])) if t < 3 else None)
    assert asc.read(ntcip.UNIT_CONTROL_STATUS) == ntcip.CONTROL_STATUS_BACKUP and asc.backup_entries == 1
    assert asc.read(ntcip.column(ntcip.PHASE_CONTROL_ENTRY, HOLD, 1)) == 0      # control objects reset
    assert len(lines) == 1 and "backup mode at t = 7 s" in lines[0] and "own plan" in lines[0]
    asc.write(control(HOLD, [1, 5]))
    assert asc.read(ntcip.UNIT_CONTROL_STATUS) == ntcip.CONTROL_STATUS_SYSTEM


@pytest.mark.parametrize("pairs, kind", [
    (control(HOLD, [1]) + [(ntcip.column(ntcip.PHASE_CONTROL_ENTRY, OMIT, 1), 256)], "wrongValue"),
    (control(HOLD, [1]) + [(ntcip.UNIT_CONTROL_STATUS, 2)], "notWritable"),
    (control(HOLD, [1]) + [(ntcip.column(ntcip.PHASE_CONTROL_ENTRY, HOLD, 3), 1)], "noCreation"),
    (control(HOLD, [1]) + [(ntcip.UNIT_BACKUP_TIME, "5")], "wrongType"),
])
def test_a_set_is_applied_whole_or_not_at_all(pairs, kind):
    asc = make_asc()
    with pytest.raises(WriteRefused) as caught:
        asc.write(pairs)
    assert caught.value.kind == kind and caught.value.index == 1
    assert asc.read(ntcip.column(ntcip.PHASE_CONTROL_ENTRY, HOLD, 1)) == 0 and asc.sets == 0


def test_free_actuated_gaps_out_and_serves_only_phases_with_demand():
    asc = make_asc()
    layout = asc.layout
    # vehicles only on the lanes of phase 2 (cross); phase 0 is on recall
    served = set(layout.served_in_lanes(2))
    executed = run(asc, 400, counts=lambda t: [1 if i in served else 0 for i in range(len(layout.in_lanes))])
    seen = greens(executed)
    assert {k for k, _ in seen} == {0, 2}
    assert all(g == layout.phases[0].min_green_s for k, g in seen if k == 0)      # gap-out at its min
    assert all(g == layout.phases[2].max_green_s for k, g in seen if k == 2)      # max-out under its call


@pytest.mark.parametrize("layout", [three_phase_layout(), split_phased_layout()], ids=["dual_ring", "single_ring"])
@pytest.mark.parametrize("seed", range(6))
def test_random_hold_force_off_omit_sequences_leave_no_violation(layout, seed):
    rng = random.Random(seed)
    asc = make_asc(layout, backup_time_s=rng.randint(2, 8))
    used = list(asc.mapping.used)

    def commands(t, a):
        if rng.random() < 0.15:           # silences long enough for backup mode
            return
        pick = lambda p: [n for n in used if rng.random() < p]
        a.write(control(HOLD, pick(0.3)) + control(FORCE_OFF, pick(0.3)) + control(OMIT, pick(0.3))
                + control(CALL, pick(0.5)))

    n = len(layout.in_lanes)
    executed = run(asc, 3000, commands, counts=lambda t: [rng.randint(0, 1) for _ in range(n)])
    segments = segments_from_seconds(executed)
    assert len([s for s in segments if s.interval == "green"]) > 50      # the fuzz did change phases
    assert check_segments(layout, segments, acyclic=True) == []
