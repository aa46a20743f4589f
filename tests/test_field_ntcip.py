"""The NTCIP object model's phase -> NEMA mapping: a default derived from the layout, and one
clear error for a mapping that cannot run the intersection's phases."""
import pytest

from test_executor import three_phase_layout
from tsc_ros.field import ntcip
from tsc_ros.field.ntcip import DUAL_RING, SINGLE_RING, MappingError, NemaMapping
from tsc_ros.layout import IntersectionLayout, Link, PhaseLayout, standard_transition

pytestmark = pytest.mark.unit


def split_phased_layout(n: int = 4) -> IntersectionLayout:
    """One approach per phase (split phasing): nothing runs concurrently."""
    links = tuple(Link(k, f"in{k}", f"out{k}", f"e{k}", f"o{k}", "WENS"[k], "T") for k in range(n))
    phases = tuple(PhaseLayout(f"p{k}", "".join("G" if j == k else "r" for j in range(n)), 8, 40, 15, (k,),
                               standard_transition("".join("G" if j == k else "r" for j in range(n)), 3, 2))
                   for k in range(n))
    return IntersectionLayout("split", links, tuple(l.in_lane for l in links), tuple(l.out_lane for l in links),
                              {}, phases, ())


def test_concurrent_phases_map_onto_the_dual_ring_one_per_ring_each_side_of_the_barrier():
    mapping = ntcip.default_mapping(three_phase_layout())
    assert mapping.structure == DUAL_RING
    assert mapping.nema == ((1, 5), (2, 6), (3, 7))
    assert [mapping.ring(n) for n in (1, 5)] == [1, 2]
    assert mapping.project_phase(frozenset({2, 6})) == 1 and mapping.project_phase(frozenset({2})) is None


def test_a_net_without_concurrency_maps_onto_one_ring():
    mapping = ntcip.default_mapping(split_phased_layout())
    assert mapping.structure == SINGLE_RING and mapping.nema == ((1,), (2,), (3,), (4,))


@pytest.mark.parametrize("structure, nema, says", [
    (DUAL_RING, [[1, 2], [3, 7], [4, 8]], "same ring"),
    (DUAL_RING, [[1, 7], [2, 6], [4, 8]], "opposite sides of the barrier"),
    (DUAL_RING, [[1, 5], [2, 6]], "2 entries for the 3 phases"),
    (DUAL_RING, [[1, 5], [1, 5], [3, 7]], "used twice"),
    (DUAL_RING, [[1, 5], [2, 6], [3, 9]], "integers 1..8"),
    (SINGLE_RING, [[1, 5], [2], [3]], "one NEMA phase at a time"),
    ("triple_ring", [[1], [2], [3]], "structure = 'triple_ring'"),
])
def test_an_inconsistent_mapping_is_refused_with_one_line_naming_the_value(structure, nema, says):
    with pytest.raises(MappingError) as caught:
        ntcip.mapping_from_data({"structure": structure, "nema_phases": nema}, three_phase_layout(), "field.json: x1")
    message = str(caught.value)
    assert says in message and "field.json: x1" in message and "\n" not in message


def test_a_mapping_survives_its_plain_data():
    layout = three_phase_layout()
    mapping = NemaMapping("x1", DUAL_RING, ((2, 6), (1, 5), (4, 8)))
    assert ntcip.mapping_from_data(ntcip.mapping_data(mapping), layout, "x") == mapping


def test_phase_groups_carry_phase_8g_minus_7_in_bit_0():
    for n in range(1, 17):
        (group, mask), = ntcip.groups_of([n]).items()
        assert ntcip.phases_in(group, mask) == {n}
    assert ntcip.groups_of([1, 5]) == {1: 0b10001} and ntcip.groups_of([9, 16]) == {2: 0b10000001}
