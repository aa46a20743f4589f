"""The field bridge of one intersection: the controller's green plans become timed NTCIP 1202
phase control (Hold, Force-Off, Omit, VehCall) on the signal controller (ASC), and the ASC's
phase status and detector data become the DetectorFrames the controller consumes, so the
controller is the one every other path runs.

Command, then verify: every second the bridge reads the ASC's status and detectors (one GET),
builds the frame from what it read, never from what it asked for, and writes the control
objects it wants in force (one SET, which also refreshes the ASC's backup timer). A green
counts as ended only when the ASC's status shows it ended. The decision protocol is the
executor's (tsc_ros.executor): a decision falls due when the planned green of the current
phase has run; the plan names the next phase's green (cyclic) or the next phase (acyclic,
keeping the phase extends it up to gmax). A response that cannot be right is refused whole
(`FieldError`, one line): nothing of it reaches the bridge's state.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from msgs_py.messages import DetectorFrame, GreenPlan

from ..layout import IntersectionLayout
from . import ntcip
from .ntcip import NemaMapping, OID
from .snmp import FieldError, ResponseError


@dataclass(frozen=True)
class AscReading:
    """One validated GET of the ASC: its clock, control status, the project phase showing
    green or yellow (None: neither, an all-red) and the detectors in layout order."""

    stamp_s: int
    control_status: int
    phase_index: int | None
    interval: str
    counts: tuple[int, ...]
    halting: tuple[int, ...]
    speeds_mps: tuple[float, ...]
    departures: tuple[int, ...]
    occupancy_pct: tuple[float, ...]
    out_counts: tuple[int, ...]


def round_green(value: float) -> int:
    return int(math.floor(value + 0.5))


class FieldBridge:
    def __init__(self, layout: IntersectionLayout, mapping: NemaMapping, client, *, acyclic: bool,
                 greens_s: tuple[int, ...] | None = None):
        ntcip.check_mapping(mapping, layout, f"{layout.id}: mapping")
        self.layout, self.mapping, self.client = layout, mapping, client
        self.id = layout.id
        self.acyclic = acyclic
        n = len(layout.phases)
        greens = greens_s if greens_s is not None else tuple(p.initial_green_s for p in layout.phases)
        self.greens_s = [self._clip(k, g) for k, g in enumerate(greens[:n])]
        self._groups = tuple(range(1, mapping.phase_groups + 1))
        self._in_dets, self._out_dets = ntcip.detector_numbers(layout)
        self._read_oids = self._make_read_oids()
        # what the bridge tracks, from the readings alone
        self.phase_index = 0
        self.interval = "green"
        self.green_began_s = 0
        self.planned_s = self.greens_s[0]
        self.decision_id = 0
        self._decided = False           # the current green's decision was made
        self._due_now = False
        self.target: int | None = None   # the phase the bridge steers the ASC to
        self._target_green_s = 0
        self._last: AscReading | None = None
        self.control_status = 0
        # what happened
        self.decisions = self.misses = self.clipped = self.asc_ended_greens = 0
        self.rejections: dict[str, int] = {}
        self.backup_seen_s: list[int] = []

    def _clip(self, k: int, green_s: int) -> int:
        p = self.layout.phases[k]
        return min(max(int(green_s), p.min_green_s), p.max_green_s)

    # -- reading -------------------------------------------------------------------------
    def _make_read_oids(self) -> list[OID]:
        oids = [ntcip.GLOBAL_TIME, ntcip.UNIT_CONTROL_STATUS]
        for g in self._groups:
            oids += [ntcip.column(ntcip.PHASE_STATUS_ENTRY, ntcip.STATUS_GREENS, g),
                     ntcip.column(ntcip.PHASE_STATUS_ENTRY, ntcip.STATUS_YELLOWS, g)]
        for d in self._in_dets:
            oids += [ntcip.column(ntcip.VOLUME_OCCUPANCY_ENTRY, ntcip.DETECTOR_VOLUME, d),
                     ntcip.column(ntcip.VOLUME_OCCUPANCY_ENTRY, ntcip.DETECTOR_OCCUPANCY, d),
                     ntcip.column(ntcip.ZONE_ENTRY, ntcip.ZONE_VEHICLES, d),
                     ntcip.column(ntcip.ZONE_ENTRY, ntcip.ZONE_HALTING, d),
                     ntcip.column(ntcip.ZONE_ENTRY, ntcip.ZONE_SPEED_CM_S, d)]
        oids += [ntcip.column(ntcip.ZONE_ENTRY, ntcip.ZONE_VEHICLES, d) for d in self._out_dets]
        return oids

    async def read(self) -> AscReading:
        """GET the ASC's status and detectors; FieldError (one line) when the link fails or the
        answer cannot be right."""
        values = await self.client.get(self._read_oids)
        return self.parse(values)

    def parse(self, values: list[int]) -> AscReading:
        """The reading `values` (answers to the read OIDs, in order) gives, checked whole."""
        where = f"{self.id} ({getattr(self.client, 'name', 'ASC')})"

        def refuse(oid: OID, value, why: str):
            raise ResponseError(f"{where}: {'.'.join(map(str, oid))} = {value!r}: {why}")

        oids = self._read_oids
        if len(values) != len(oids):
            raise ResponseError(f"{where}: {len(values)} values for {len(oids)} objects")
        for oid, v in zip(oids, values):
            if not isinstance(v, int) or isinstance(v, bool):
                refuse(oid, v, "not an integer")
        it = iter(zip(oids, values))
        oid, stamp = next(it)
        if stamp < 0 or (self._last is not None and stamp < self._last.stamp_s):
            refuse(oid, stamp, f"the unit's clock went back (last {self._last.stamp_s if self._last else '-'})")
        oid, status = next(it)
        if status not in ntcip.CONTROL_STATUS_NAMES:
            refuse(oid, status, "not a unitControlStatus value (1..8)")
        used = frozenset(self.mapping.used)
        greens, yellows = set(), set()
        for g in self._groups:
            for target in (greens, yellows):
                oid, mask = next(it)
                if not 0 <= mask <= ntcip.GROUP_MAX:
                    refuse(oid, mask, "a phase group is 8 bits (0..255)")
                phases = ntcip.phases_in(g, mask)
                if phases - used:
                    refuse(oid, mask, f"NEMA phase {sorted(phases - used)} is none of this intersection's "
                                      f"{sorted(used)}")
                target |= phases
        if greens and yellows:
            raise ResponseError(f"{where}: NEMA phases {sorted(greens)} green and {sorted(yellows)} yellow at "
                                "once: the mapping runs one project phase at a time")
        shown = greens or yellows
        phase = self.mapping.project_phase(frozenset(shown)) if shown else None
        if shown and phase is None:
            raise ResponseError(f"{where}: NEMA phases {sorted(shown)} {'green' if greens else 'yellow'}: no "
                                f"project phase is exactly these ({[list(p) for p in self.mapping.nema]})")
        interval = "green" if greens else "yellow" if yellows else "all_red"
        volume, occupancy, counts, halting, speeds = [], [], [], [], []
        for _ in self._in_dets:
            oid, v = next(it)
            if not 0 <= v <= 255:
                refuse(oid, v, "detectorVolume is 0..255")
            volume.append(v)
            oid, v = next(it)
            if not 0 <= v <= 200:
                refuse(oid, v, "detectorOccupancy is 0..200 (0.5 %); 251..255 report a detector fault")
            occupancy.append(v / 2.0)
            oid, v = next(it)
            if not 0 <= v <= ntcip.COUNT_MAX:
                refuse(oid, v, f"zone vehicles is 0..{ntcip.COUNT_MAX}")
            counts.append(v)
            oid, v = next(it)
            # not bounded by the zone's vehicles: detectors count the two their own ways (SUMO's
            # lane-area detectors read halting 2 with vehicles 1 on tests/byo_nets' city), and
            # the direct path takes such a frame as it is
            if not 0 <= v <= ntcip.COUNT_MAX:
                refuse(oid, v, f"zone halting is 0..{ntcip.COUNT_MAX}")
            halting.append(v)
            oid, v = next(it)
            if not 0 <= v <= ntcip.SPEED_MAX_CM_S:
                refuse(oid, v, f"zone speed is 0..{ntcip.SPEED_MAX_CM_S} cm/s")
            speeds.append(v / 100.0)
        out_counts = []
        for _ in self._out_dets:
            oid, v = next(it)
            if not 0 <= v <= ntcip.COUNT_MAX:
                refuse(oid, v, f"zone vehicles is 0..{ntcip.COUNT_MAX}")
            out_counts.append(v)
        return AscReading(stamp, status, phase, interval, tuple(counts), tuple(halting), tuple(speeds),
                          tuple(volume), tuple(occupancy), tuple(out_counts))

    # -- the decision protocol -----------------------------------------------------------
    def observe(self, reading: AscReading) -> DetectorFrame:
        """Take a validated reading: track the phase the ASC shows and return the frame; its
        `decision_due` says a plan is owed now (`answer`)."""
        t = reading.stamp_s
        first = self._last is None
        self._due_now = False
        self.control_status = reading.control_status
        if reading.control_status == ntcip.CONTROL_STATUS_BACKUP and not first:
            self.backup_seen_s.append(t)
        n = len(self.layout.phases)
        if reading.interval == "green":
            k = reading.phase_index
            if first or not (self.interval == "green" and self.phase_index == k):
                # a new green: it ran during [t-1, t) (a bridge started mid-green counts from now)
                self.green_began_s = t if first else t - 1
                if self.target == k:
                    planned = self._target_green_s
                else:
                    planned = self.greens_s[k]
                self.phase_index, self.planned_s = k, planned
                self.greens_s[k] = planned
                self._decided, self.target = False, None
            self.interval = "green"
            if not self._decided and t - self.green_began_s >= self.planned_s:
                self._decide()
        else:
            if reading.phase_index is not None:
                self.phase_index = reading.phase_index
            if self.interval == "green" and not self._decided and not first:
                self.asc_ended_greens += 1        # the ASC ended it (its own plan): a decision is still owed
                self._decide()
            self.interval = reading.interval
        self._last = reading
        nxt = self.target if self.target is not None else (self.phase_index + 1) % n
        return DetectorFrame(
            intersection=self.id, stamp_s=float(t), phase_index=self.phase_index, interval=self.interval,
            elapsed_s=float(t - self.green_began_s), decision_due=self._due_now, decision_id=self.decision_id,
            next_phase_index=nxt, green_s=tuple(float(g) for g in self.greens_s),
            lane_ids=self.layout.in_lanes, counts=reading.counts, halting=reading.halting,
            speeds_mps=reading.speeds_mps, departures=reading.departures,
            out_lane_ids=self.layout.out_lanes, out_counts=reading.out_counts)

    def _decide(self) -> None:
        self.decision_id += 1
        self.decisions += 1
        self._decided = True
        self._due_now = True

    @property
    def decision_due(self) -> bool:
        return self._due_now

    def _reject(self, plan: GreenPlan) -> str | None:
        if plan.intersection != self.id:
            return "wrong_intersection"
        if plan.decision_id != self.decision_id:
            return "wrong_decision"
        if not isinstance(plan.phase_index, int) or isinstance(plan.phase_index, bool) \
                or not 0 <= plan.phase_index < len(self.layout.phases):
            return "bad_phase"
        if not self.acyclic and plan.phase_index != (self.phase_index + 1) % len(self.layout.phases):
            return "out_of_order"
        try:
            green = float(plan.green_s)
        except (TypeError, ValueError):
            return "non_finite"
        return None if math.isfinite(green) else "non_finite"

    def answer(self, plan: GreenPlan | None) -> str | None:
        """The controller's plan for the decision due now (None: it gave none, a miss). Returns
        the kind of rejection, as the executor would, or None."""
        if not self._due_now:
            raise RuntimeError(f"{self.id}: no decision is due")
        self._due_now = False
        n = len(self.layout.phases)
        p = self.phase_index
        reason = None if plan is None else self._reject(plan)
        if reason is not None:
            self.rejections[reason] = self.rejections.get(reason, 0) + 1
        if plan is None or reason is not None:
            self.misses += 1
            self.target, self._target_green_s = (p + 1) % n, self.greens_s[(p + 1) % n]
            return reason
        requested = round_green(max(-1e9, min(1e9, float(plan.green_s))))
        if self.acyclic and plan.phase_index == p and self.interval == "green":
            elapsed = self._last.stamp_s - self.green_began_s
            extra = min(max(requested, 1), self.layout.phases[p].max_green_s - elapsed)
            self.clipped += extra != max(requested, 1)
            if extra > 0:
                self.planned_s = elapsed + extra
                self.greens_s[p] = self.planned_s
                self._decided = False
                return None
            # at gmax the phase must change: on to its successor with its last green (the executor's rule)
            self.target, self._target_green_s = (p + 1) % n, self.greens_s[(p + 1) % n]
            return None
        q = plan.phase_index
        green = self._clip(q, requested)
        self.clipped += green != requested
        self.target, self._target_green_s = q, green
        return None

    def commands(self) -> list[tuple[OID, int]]:
        """The control objects to have in force now, every group's four (a write to any of them
        resets the ASC's backup timer)."""
        nema = self.mapping.nema
        hold, force_off, omit, call = set(), set(), set(), set()
        if self.target is None:
            if self.interval == "green":
                hold = set(nema[self.phase_index])       # keep the green until the plan's end
        else:
            if self.interval == "green":
                force_off = set(nema[self.phase_index])
            omit = set(self.mapping.used) - set(nema[self.target])
            call = set(nema[self.target])
        values = {ntcip.CONTROL_OMIT: ntcip.groups_of(omit), ntcip.CONTROL_HOLD: ntcip.groups_of(hold),
                  ntcip.CONTROL_FORCE_OFF: ntcip.groups_of(force_off), ntcip.CONTROL_VEH_CALL: ntcip.groups_of(call)}
        return [(ntcip.column(ntcip.PHASE_CONTROL_ENTRY, col, g), values[col].get(g, 0))
                for g in self._groups for col in ntcip.CONTROL_COLUMNS]

    async def command(self) -> None:
        """SET the control objects `commands` gives (all or none: one PDU); FieldError when the
        ASC does not take them."""
        await self.client.set(self.commands())

    async def configure(self, backup_time_s: int) -> None:
        """Set the ASC's unit backup time and check that it holds the mapping's phases."""
        if not 1 <= int(backup_time_s) <= 65535:
            raise ValueError(f"{self.id}: backup_time_s = {backup_time_s!r}: expected 1..65535 s")
        max_phases, groups = await self.client.get([ntcip.MAX_PHASES, ntcip.MAX_PHASE_GROUPS])
        if max_phases < max(self.mapping.used) or groups < self.mapping.phase_groups:
            raise ResponseError(f"{self.id}: the ASC has maxPhases {max_phases}, maxPhaseGroups {groups}; the "
                                f"mapping needs NEMA phases {list(self.mapping.used)}")
        await self.client.set([(ntcip.UNIT_BACKUP_TIME, int(backup_time_s))])


__all__ = ["AscReading", "FieldBridge", "FieldError"]
