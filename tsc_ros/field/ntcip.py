"""The NTCIP 1202 v03 objects the field path uses, and the mapping of the project's phases onto
NEMA phases (rings and barriers).

OIDs are tuples of ints. A group object (phaseStatusGroup*, phaseControlGroup*) carries 8 phases
as bits: bit 0 is phase 8*g - 7, bit 7 is phase 8*g (NTCIP 1202 2.2.4, 2.2.5).
"""
from __future__ import annotations

from dataclasses import dataclass

from ..errors import ConfigError
from ..layout import IntersectionLayout

OID = tuple[int, ...]

ASC: OID = (1, 3, 6, 1, 4, 1, 1206, 4, 2, 1)          # NTCIP 1202 asc node

# -- phase (asc.1) -------------------------------------------------------------------------
MAX_PHASES: OID = ASC + (1, 1, 0)          # maxPhases: phases this unit supports
PHASE_ENTRY: OID = ASC + (1, 2, 1)         # phaseEntry.<column>.<phase>
PHASE_MIN_GREEN = 4                        # phaseMinimumGreen (s): green never ends before it
PHASE_MAXIMUM1 = 6                         # phaseMaximum1 (s): the longest green with a conflicting call
PHASE_YELLOW_CHANGE = 8                    # phaseYellowChange (0.1 s)
PHASE_RED_CLEAR = 9                        # phaseRedClear (0.1 s): the all-red after the yellow
PHASE_RING = 22                            # phaseRing: the ring the phase runs in
MAX_PHASE_GROUPS: OID = ASC + (1, 3, 0)    # maxPhaseGroups: groups of 8 phases (status, control)
PHASE_STATUS_ENTRY: OID = ASC + (1, 4, 1)  # phaseStatusGroupEntry.<column>.<group>
STATUS_REDS = 2                            # phaseStatusGroupReds: phases showing red
STATUS_YELLOWS = 3                         # phaseStatusGroupYellows: phases in their yellow change
STATUS_GREENS = 4                          # phaseStatusGroupGreens: phases showing green
STATUS_VEH_CALLS = 8                       # phaseStatusGroupVehCalls: phases with a vehicle call
STATUS_PHASE_NEXTS = 11                    # phaseStatusGroupPhaseNexts: phases committed to next
PHASE_CONTROL_ENTRY: OID = ASC + (1, 5, 1)  # phaseControlGroupEntry.<column>.<group>
CONTROL_OMIT = 2                           # phaseControlGroupPhaseOmit: the phase is not served
CONTROL_HOLD = 4                           # phaseControlGroupHold: retain the phase's green
CONTROL_FORCE_OFF = 5                      # phaseControlGroupForceOff: end the green (not before min)
CONTROL_VEH_CALL = 6                       # phaseControlGroupVehCall: a vehicle call on the phase
CONTROL_COLUMNS = (CONTROL_OMIT, CONTROL_HOLD, CONTROL_FORCE_OFF, CONTROL_VEH_CALL)
CONTROL_NAMES = {CONTROL_OMIT: "phaseControlGroupPhaseOmit", CONTROL_HOLD: "phaseControlGroupHold",
                 CONTROL_FORCE_OFF: "phaseControlGroupForceOff", CONTROL_VEH_CALL: "phaseControlGroupVehCall"}
STATUS_NAMES = {STATUS_REDS: "phaseStatusGroupReds", STATUS_YELLOWS: "phaseStatusGroupYellows",
                STATUS_GREENS: "phaseStatusGroupGreens", STATUS_VEH_CALLS: "phaseStatusGroupVehCalls",
                STATUS_PHASE_NEXTS: "phaseStatusGroupPhaseNexts"}

# -- detector (asc.2) ----------------------------------------------------------------------
MAX_VEHICLE_DETECTORS: OID = ASC + (2, 1, 0)     # maxVehicleDetectors
VOLUME_OCCUPANCY_SEQUENCE: OID = ASC + (2, 5, 1, 0)  # volumeOccupancySequence: bumps each period
VOLUME_OCCUPANCY_PERIOD: OID = ASC + (2, 5, 2, 0)    # volumeOccupancyPeriod (s): here 1
VOLUME_OCCUPANCY_ENTRY: OID = ASC + (2, 5, 4, 1)     # volumeOccupancyEntry.<column>.<detector>
DETECTOR_VOLUME = 1                          # detectorVolume: vehicles counted in the last period
DETECTOR_OCCUPANCY = 2                       # detectorOccupancy: 0..200 in 0.5 %; 251..255 faults

# -- unit (asc.3) --------------------------------------------------------------------------
UNIT_BACKUP_TIME: OID = ASC + (3, 3, 0)     # unitBackupTime (s): no control SET for longer ->
                                            # backup mode, control objects reset to 0
UNIT_CONTROL_STATUS: OID = ASC + (3, 5, 0)  # unitControlStatus: who controls the unit
CONTROL_STATUS_OTHER, CONTROL_STATUS_SYSTEM, CONTROL_STATUS_BACKUP = 1, 2, 4
CONTROL_STATUS_NAMES = {1: "other", 2: "systemControl", 3: "systemStandby", 4: "backupMode", 5: "manual",
                        6: "timebase", 7: "interconnect", 8: "interconnectBackup"}

# -- NTCIP 1201 ----------------------------------------------------------------------------
GLOBAL_TIME: OID = (1, 3, 6, 1, 4, 1, 1206, 4, 2, 6, 3, 1, 0)   # globalTime (s): the unit's clock;
                                            # a virtual ASC's is the simulated second

# -- not NTCIP: what the controllers read that 1202 has no object for ----------------------
# Vehicles within detector range, those halting, their mean speed and the outgoing lanes' counts
# (a queue detection system's zone counts). Under the IANA experimental arc, unregistered: a real
# deployment points these at its detection system's own objects (docs/field.md).
EXPERIMENTAL: OID = (1, 3, 6, 1, 3, 1206, 1)
ZONE_ENTRY: OID = EXPERIMENTAL + (1, 1)       # zoneEntry.<column>.<detector>
ZONE_VEHICLES = 1                             # vehicles within range of the stop line
ZONE_HALTING = 2                              # of them, halting (< 0.1 m/s)
ZONE_SPEED_CM_S = 3                           # their mean speed (cm/s; 0 when empty)

GROUP_MAX = 255          # a group object is 8 bits
COUNT_MAX = 10_000       # a zone count beyond this is no reading
SPEED_MAX_CM_S = 10_000


def column(entry: OID, col: int, index: int) -> OID:
    return entry + (col, index)


def groups_of(phases) -> dict[int, int]:
    """NEMA phase numbers -> {group number: bit mask} (every group touched, 0 bits included)."""
    masks: dict[int, int] = {}
    for n in phases:
        g = (n - 1) // 8 + 1
        masks[g] = masks.get(g, 0) | (1 << ((n - 1) % 8))
    return masks


def phases_in(group: int, mask: int) -> frozenset[int]:
    """The NEMA phases whose bits are set in group object `group`'s value `mask`."""
    return frozenset(8 * (group - 1) + b + 1 for b in range(8) if mask >> b & 1)


# -- phases -> NEMA ------------------------------------------------------------------------
DUAL_RING, SINGLE_RING = "dual_ring", "single_ring"
RING_1, RING_2 = frozenset({1, 2, 3, 4}), frozenset({5, 6, 7, 8})
BARRIER_LEFT = frozenset({1, 2, 5, 6})        # the standard eight-phase dual ring's two sides


class MappingError(ConfigError):
    """A phase -> NEMA mapping that cannot run the intersection's phases."""


@dataclass(frozen=True)
class NemaMapping:
    """Per project phase (a layout's green phases in cyclic order) the NEMA phases that time it:
    two concurrent phases of the eight-phase dual ring (one per ring, one side of the barrier),
    or one phase of a single ring (1..16)."""

    intersection: str
    structure: str
    nema: tuple[tuple[int, ...], ...]

    @property
    def used(self) -> tuple[int, ...]:
        return tuple(sorted(n for pair in self.nema for n in pair))

    @property
    def phase_groups(self) -> int:
        """Groups of 8 phases the unit needs (maxPhaseGroups)."""
        return (max(self.used) - 1) // 8 + 1

    def project_phase(self, nema_phases: frozenset[int]) -> int | None:
        """The project phase whose NEMA phases are exactly `nema_phases`; None for none."""
        for k, pair in enumerate(self.nema):
            if frozenset(pair) == nema_phases:
                return k
        return None

    def ring(self, nema_phase: int) -> int:
        if self.structure == SINGLE_RING:
            return 1
        return 1 if nema_phase in RING_1 else 2


def check_mapping(mapping: NemaMapping, layout: IntersectionLayout, where: str) -> NemaMapping:
    """`mapping` when it can run `layout`'s phases; MappingError naming `where` and the value."""
    def fail(why: str):
        raise MappingError(f"{where}: nema_phases = {[list(p) for p in mapping.nema]!r} ({mapping.structure}): {why}")

    if mapping.structure not in (DUAL_RING, SINGLE_RING):
        raise MappingError(f"{where}: structure = {mapping.structure!r}: expected {DUAL_RING} or {SINGLE_RING}")
    if len(mapping.nema) != len(layout.phases):
        fail(f"{len(mapping.nema)} entries for the {len(layout.phases)} phases of {layout.id}")
    seen: set[int] = set()
    top = 8 if mapping.structure == DUAL_RING else 16
    for k, pair in enumerate(mapping.nema):
        if not pair or any(not isinstance(n, int) or isinstance(n, bool) or not 1 <= n <= top for n in pair):
            fail(f"phase {k}: NEMA phases must be integers 1..{top}")
        if seen & set(pair) or len(set(pair)) != len(pair):
            fail(f"phase {k}: NEMA phase {sorted(seen & set(pair) or pair)} used twice")
        seen |= set(pair)
        if mapping.structure == SINGLE_RING and len(pair) != 1:
            fail(f"phase {k}: a single ring times one NEMA phase at a time")
        if mapping.structure == DUAL_RING:
            if len(pair) != 2:
                fail(f"phase {k}: a dual-ring phase is two concurrent NEMA phases, one per ring")
            a, b = pair
            if (a in RING_1) == (b in RING_1):
                fail(f"phase {k}: {a} and {b} are in the same ring")
            if (a in BARRIER_LEFT) != (b in BARRIER_LEFT):
                fail(f"phase {k}: {a} and {b} are on opposite sides of the barrier")
    return mapping


def default_mapping(layout: IntersectionLayout) -> NemaMapping:
    """The mapping derived from the layout: phase k as NEMA (k+1, k+5) of the dual ring when
    every phase serves two approaches at once and there are at most 4 (NEMA 1+5, 2+6 left of the
    barrier, 3+7, 4+8 right of it), else phase k as NEMA k+1 of a single ring (no concurrency
    to express; at most 16)."""
    n = len(layout.phases)
    concurrent = all(len({layout.link(i).approach for i in p.served_links}) >= 2 for p in layout.phases)
    if concurrent and n <= 4:
        mapping = NemaMapping(layout.id, DUAL_RING, tuple((k + 1, k + 5) for k in range(n)))
    elif n <= 16:
        mapping = NemaMapping(layout.id, SINGLE_RING, tuple((k + 1,) for k in range(n)))
    else:
        raise MappingError(f"{layout.id}: {n} phases; NTCIP 1202 phase groups here carry at most 16")
    return check_mapping(mapping, layout, f"{layout.id}: default mapping")


def mapping_from_data(data, layout: IntersectionLayout, where: str) -> NemaMapping:
    """A mapping from plain data {"structure": ..., "nema_phases": [[2, 6], ...]}."""
    if not isinstance(data, dict) or "nema_phases" not in data:
        raise MappingError(f"{where}: {data!r}: expected {{'structure': ..., 'nema_phases': [[...], ...]}}")
    raw = data["nema_phases"]
    if not isinstance(raw, list) or not all(isinstance(p, list) for p in raw):
        raise MappingError(f"{where}.nema_phases = {raw!r}: expected a list of lists of NEMA phase numbers")
    return check_mapping(NemaMapping(layout.id, str(data.get("structure", DUAL_RING)),
                                     tuple(tuple(p) for p in raw)), layout, where)


def mapping_data(mapping: NemaMapping) -> dict:
    return {"structure": mapping.structure, "nema_phases": [list(p) for p in mapping.nema]}


def detector_numbers(layout: IntersectionLayout) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """Vehicle detector numbers: incoming lane k (in_lanes order) is detector k+1, outgoing lane
    k is detector len(in_lanes)+k+1 (a system detector)."""
    n_in = len(layout.in_lanes)
    return tuple(range(1, n_in + 1)), tuple(range(n_in + 1, n_in + len(layout.out_lanes) + 1))
