"""The field bridge with a mock SNMP client: plans become timed Hold / Force-Off / Omit / VehCall,
the frame comes from what the ASC reports, and a response that cannot be right is refused with
one line, nothing of it applied."""
import asyncio

import pytest

from msgs_py.messages import GreenPlan
from test_executor import three_phase_layout
from tsc_ros.field import ntcip
from tsc_ros.field.bridge import FieldBridge
from tsc_ros.field.snmp import FieldError, LinkError, ResponseError

pytestmark = pytest.mark.unit


class MockClient:
    """Answers GETs from `self.objects` (oid -> value); records SETs; `fail` raises instead."""

    name = "mock:161"

    def __init__(self):
        self.objects, self.sets, self.fail = {}, [], None

    async def get(self, oids):
        if self.fail:
            raise self.fail
        return [self.objects[tuple(o)] for o in oids]

    async def set(self, pairs):
        if self.fail:
            raise self.fail
        self.sets.append(dict(pairs))


def show(client, bridge, t, greens=(), yellows=(), status=ntcip.CONTROL_STATUS_SYSTEM, vehicles=0):
    """Put an ASC state into the mock's objects (every object the bridge reads)."""
    objects = {ntcip.GLOBAL_TIME: t, ntcip.UNIT_CONTROL_STATUS: status,
               ntcip.column(ntcip.PHASE_STATUS_ENTRY, ntcip.STATUS_GREENS, 1): ntcip.groups_of(greens).get(1, 0),
               ntcip.column(ntcip.PHASE_STATUS_ENTRY, ntcip.STATUS_YELLOWS, 1): ntcip.groups_of(yellows).get(1, 0)}
    for oid in bridge._read_oids:
        objects.setdefault(oid, vehicles if oid[-2] == ntcip.ZONE_VEHICLES and oid[:-2] == ntcip.ZONE_ENTRY else 0)
    client.objects = objects


def step(bridge, plan_for=None):
    """One second: read, frame, answer (plan_for(frame) when due), command."""
    frame = bridge.observe(asyncio.run(bridge.read()))
    if frame.decision_due:
        bridge.answer(plan_for(frame) if plan_for else None)
    asyncio.run(bridge.command())
    return frame


def control(client, col):
    return client.sets[-1][ntcip.column(ntcip.PHASE_CONTROL_ENTRY, col, 1)]


def make(acyclic=False, greens_s=(20, 8, 15)):
    client = MockClient()
    layout = three_phase_layout()
    bridge = FieldBridge(layout, ntcip.default_mapping(layout), client, acyclic=acyclic, greens_s=greens_s)
    return client, bridge


def test_a_plan_becomes_hold_then_force_off_omit_and_call_and_the_next_green_is_held_for_its_plan():
    client, bridge = make()
    show(client, bridge, 0, greens=(1, 5))
    frame = step(bridge)
    assert not frame.decision_due and control(client, ntcip.CONTROL_HOLD) == 0b10001     # hold NEMA 1+5
    for t in range(1, 21):
        show(client, bridge, t, greens=(1, 5))
        frame = step(bridge, lambda f: GreenPlan("x1", f.stamp_s, f.decision_id, 1, 12.0))
    assert frame.decision_due and frame.stamp_s == 20 and frame.elapsed_s == 20      # planned 20 s: the decision at 20
    assert control(client, ntcip.CONTROL_FORCE_OFF) == 0b10001 and control(client, ntcip.CONTROL_HOLD) == 0
    assert control(client, ntcip.CONTROL_VEH_CALL) == 0b100010                      # NEMA 2+6
    assert control(client, ntcip.CONTROL_OMIT) == 0b1010101                         # all but 2+6 (1, 3, 5, 7)
    show(client, bridge, 21, greens=(1, 5))        # the ASC has not ended it yet: force-off stays
    assert not step(bridge).decision_due and control(client, ntcip.CONTROL_FORCE_OFF) == 0b10001
    show(client, bridge, 22, yellows=(1, 5))
    frame = step(bridge)
    assert frame.interval == "yellow" and frame.next_phase_index == 1 and control(client, ntcip.CONTROL_FORCE_OFF) == 0
    for t in range(23, 27):
        show(client, bridge, t)
        assert step(bridge).interval == "all_red"
    due = []
    for t in range(27, 41):
        show(client, bridge, t, greens=(2, 6))
        frame = step(bridge)
        due.append(frame.decision_due)
        assert frame.phase_index == 1
    assert due.index(True) == 11 and frame.green_s[1] == 12.0     # green began at 26, decision at 38 = 26 + 12
    assert bridge.misses == 1            # the last decision went unanswered here


def test_acyclic_keeping_the_phase_extends_the_hold_up_to_max_green():
    client, bridge = make(acyclic=True)
    gmax = three_phase_layout().phases[0].max_green_s
    decisions = []
    for t in range(0, 80):
        show(client, bridge, t, greens=(1, 5))
        frame = step(bridge, lambda f: GreenPlan("x1", f.stamp_s, f.decision_id, 0, 7.0))
        if frame.decision_due:
            decisions.append(t)
    assert decisions[:3] == [20, 27, 34] and decisions[-1] == gmax       # at gmax: on to the successor
    assert control(client, ntcip.CONTROL_FORCE_OFF) == 0b10001


def test_a_plan_out_of_the_cycle_is_a_miss_and_the_successor_follows_with_its_last_green():
    client, bridge = make()
    for t in range(0, 21):
        show(client, bridge, t, greens=(1, 5))
        step(bridge, lambda f: GreenPlan("x1", f.stamp_s, f.decision_id, 2, 30.0))
    assert bridge.misses == 1 and bridge.rejections == {"out_of_order": 1}
    assert bridge.target == 1 and control(client, ntcip.CONTROL_VEH_CALL) == 0b100010


def test_when_the_asc_ends_a_green_itself_the_decision_is_still_asked():
    client, bridge = make()
    show(client, bridge, 0, greens=(1, 5))
    step(bridge)
    show(client, bridge, 1, yellows=(1, 5), status=ntcip.CONTROL_STATUS_BACKUP)
    frame = step(bridge)
    assert frame.decision_due and bridge.asc_ended_greens == 1 and bridge.backup_seen_s == [1]


def corrupt(oid_of, value):
    return lambda client, bridge: client.objects.__setitem__(oid_of(bridge), value)


status_oid = lambda col: (lambda bridge: ntcip.column(ntcip.PHASE_STATUS_ENTRY, col, 1))
zone_oid = lambda col, d=1: (lambda bridge: ntcip.column(ntcip.ZONE_ENTRY, col, d))


@pytest.mark.parametrize("damage, says", [
    (corrupt(status_oid(ntcip.STATUS_YELLOWS), 0b100010), "green and"),
    (corrupt(status_oid(ntcip.STATUS_GREENS), 0b10000001), "none of this intersection's"),
    (corrupt(status_oid(ntcip.STATUS_GREENS), 0b1), "no project phase is exactly these"),
    (corrupt(status_oid(ntcip.STATUS_GREENS), 300), "8 bits"),
    (corrupt(lambda b: ntcip.column(ntcip.VOLUME_OCCUPANCY_ENTRY, ntcip.DETECTOR_OCCUPANCY, 2), 251), "detector fault"),
    (corrupt(zone_oid(ntcip.ZONE_HALTING), -1), "zone halting"),
    (corrupt(zone_oid(ntcip.ZONE_HALTING), ntcip.COUNT_MAX + 1), "zone halting"),
    (corrupt(zone_oid(ntcip.ZONE_SPEED_CM_S), -1), "zone speed"),
    (corrupt(lambda b: ntcip.GLOBAL_TIME, 3), "clock went back"),
    (corrupt(lambda b: ntcip.UNIT_CONTROL_STATUS, 9), "unitControlStatus"),
    (corrupt(lambda b: ntcip.GLOBAL_TIME, "5"), "not an integer"),
])
def test_a_malformed_response_is_refused_with_one_line_and_nothing_applied(damage, says):
    client, bridge = make()
    for t in range(0, 5):
        show(client, bridge, t, greens=(1, 5))
        step(bridge)
    before = (bridge.phase_index, bridge.interval, bridge.decision_id, bridge._last, list(bridge.greens_s))
    show(client, bridge, 5, greens=(1, 5), vehicles=2)
    damage(client, bridge)
    with pytest.raises(ResponseError) as caught:
        asyncio.run(bridge.read())
    message = str(caught.value)
    assert says in message and "\n" not in message and message.startswith("x1 (mock:161)")
    assert (bridge.phase_index, bridge.interval, bridge.decision_id, bridge._last, list(bridge.greens_s)) == before


def test_a_link_failure_reaches_the_caller_as_one_field_error_and_changes_nothing():
    client, bridge = make()
    show(client, bridge, 0, greens=(1, 5))
    step(bridge)
    client.fail = LinkError("mock:161: No SNMP response received before timeout")
    with pytest.raises(FieldError, match="timeout"):
        asyncio.run(bridge.read())
    with pytest.raises(FieldError):
        asyncio.run(bridge.command())
    assert bridge._last.stamp_s == 0
