"""A virtual actuated signal controller (ASC) per intersection, an NTCIP 1202 SNMP agent on
127.0.0.1, for offline field runs and fault tests.

Details: docs/internals.md, "Module notes", `sim_node/virtual_asc.py`."""
from __future__ import annotations

import argparse
import asyncio
import contextlib
import os
import signal
import sys
from collections.abc import Callable
from pathlib import Path

from msgs_py.messages import GreenPlan
from tsc_ros.executor import SignalExecutor, SignalStart
from tsc_ros.field import ntcip
from tsc_ros.field.ntcip import NemaMapping, OID
from tsc_ros.field.snmp import SnmpCredentials
from tsc_ros.layout import IntersectionLayout

LOOPBACK = "127.0.0.1"


class WriteRefused(ValueError):
    """A SET the ASC refuses whole: `kind` is the SNMP error status, `index` the varbind."""

    def __init__(self, kind: str, index: int, message: str):
        super().__init__(message)
        self.kind, self.index = kind, index


def asc_start(layout: IntersectionLayout) -> SignalStart:
    """How a virtual ASC's executor starts: phase 0 green, every green planned at its minimum
    (the ASC extends it second by second)."""
    return SignalStart(tuple(p.min_green_s for p in layout.phases), 0)


class VirtualAsc:
    def __init__(self, executor: SignalExecutor, mapping: NemaMapping, *, backup_time_s: int = 5,
                 recall: tuple[int, ...] = (0,), log: Callable[[str], None] | None = None):
        if not executor.acyclic:
            raise ValueError(f"{executor.id}: a virtual ASC chooses its phases: its executor runs acyclic")
        layout = executor.layout
        ntcip.check_mapping(mapping, layout, f"{layout.id}: mapping")
        self.executor, self.layout, self.mapping = executor, layout, mapping
        self.id = layout.id
        self.max_phases = 8 if mapping.structure == ntcip.DUAL_RING else 16
        self.groups = self.max_phases // 8
        self.recall = frozenset(recall)
        self.backup_time_s = int(backup_time_s)
        self.control = {col: [0] * (self.groups + 1) for col in ntcip.CONTROL_COLUMNS}   # [group]
        self.since_set_s = 0
        self.in_backup = True        # no central control until the first command
        self.backup_entries = 0
        self.sets = 0
        self.stamp_s = 0
        self.commanded_s: int | None = None    # the ASC second of the last control SET
        self.configured = False                # unitBackupTime was set (a bridge took charge)
        self._log = log or (lambda line: print(line, file=sys.stderr, flush=True))
        n_in, n_out = len(layout.in_lanes), len(layout.out_lanes)
        self.counts, self.halting, self.speeds_cm_s = [0] * n_in, [0] * n_in, [0] * n_in
        self.volume, self.occupancy = [0] * n_in, [0] * n_in
        self.out_counts = [0] * n_out
        self._nema_of = {n: k for k, pair in enumerate(mapping.nema) for n in pair}

    # -- what the cabinet's detectors read ------------------------------------------------
    def sense(self, stamp_s: int, counts, halting, speeds_mps, departures, occupancy_pct, out_counts) -> None:
        self.stamp_s = int(stamp_s)
        self.counts, self.halting = [int(c) for c in counts], [int(h) for h in halting]
        self.speeds_cm_s = [int(round(v * 100.0)) for v in speeds_mps]
        self.volume = [min(255, int(d)) for d in departures]
        self.occupancy = [min(200, int(round(2.0 * o))) for o in occupancy_pct]
        self.out_counts = [int(c) for c in out_counts]

    # -- control objects, by project phase --------------------------------------------------
    def _active(self, col: int) -> frozenset[int]:
        """Project phases with any of their NEMA phases' bit set in control column `col`."""
        nema = set()
        for g in range(1, self.groups + 1):
            nema |= ntcip.phases_in(g, self.control[col][g])
        return frozenset(self._nema_of[n] for n in nema if n in self._nema_of)

    # -- one second ------------------------------------------------------------------------
    def step(self) -> None:
        """After this second's commands: the backup timer, then the executor's due decision."""
        self.since_set_s += 1          # seconds since the last control SET, this one included
        if not self.in_backup and self.since_set_s - 1 > self.backup_time_s:
            self.in_backup = True
            self.backup_entries += 1
            for col in self.control:
                self.control[col] = [0] * (self.groups + 1)
            self._log(f"{self.id}: backup mode at t = {self.stamp_s} s: no control SET for {self.since_set_s - 1} s "
                      f"(unitBackupTime {self.backup_time_s} s); running its own plan (free actuated)")
        ex = self.executor
        due = ex.due
        if due is None or due.stamp_s != ex.now_s:
            return
        ex.submit(self._plan(due))

    def _plan(self, due) -> GreenPlan:
        ex, layout = self.executor, self.layout
        n = len(layout.phases)
        p, elapsed = ex.phase_index, ex.elapsed_s
        calls = layout.phase_calls(self.counts)
        omit, hold = self._active(ntcip.CONTROL_OMIT), self._active(ntcip.CONTROL_HOLD)
        force_off, veh_call = self._active(ntcip.CONTROL_FORCE_OFF), self._active(ntcip.CONTROL_VEH_CALL)
        demand = [k not in omit and (calls[k] or k in veh_call or k in self.recall) for k in range(n)]
        others = any(demand[k] for k in range(n) if k != p)
        keep = (p not in force_off and elapsed < layout.phases[p].max_green_s
                and (p in hold or calls[p] or not others))
        if keep:
            return GreenPlan(self.id, ex.now_s, due.decision_id, p, 1.0, 0.0, "virtual_asc")
        order = [(p + j) % n for j in range(1, n)]
        q = next((k for k in order if demand[k]), None)
        if q is None:
            q = next((k for k in order if k not in omit), (p + 1) % n)
        return GreenPlan(self.id, ex.now_s, due.decision_id, q, float(layout.phases[q].min_green_s), 0.0,
                         "virtual_asc")

    # -- the MIB ---------------------------------------------------------------------------
    def _shown(self) -> tuple[set[int], set[int]]:
        ex = self.executor
        pair = set(self.mapping.nema[ex.phase_index])
        if ex.interval == "green":
            return pair, set()
        if ex.interval == "yellow":
            return set(), pair
        return set(), set()

    def read(self, oid: OID) -> int | None:
        """The value of object `oid`, None when the ASC has no such object."""
        oid = tuple(oid)
        if oid == ntcip.GLOBAL_TIME:
            return self.stamp_s
        if oid == ntcip.UNIT_CONTROL_STATUS:
            return ntcip.CONTROL_STATUS_BACKUP if self.in_backup else ntcip.CONTROL_STATUS_SYSTEM
        if oid == ntcip.UNIT_BACKUP_TIME:
            return self.backup_time_s
        if oid == ntcip.MAX_PHASES:
            return self.max_phases
        if oid == ntcip.MAX_PHASE_GROUPS:
            return self.groups
        if oid == ntcip.MAX_VEHICLE_DETECTORS:
            return len(self.counts) + len(self.out_counts)
        if oid == ntcip.VOLUME_OCCUPANCY_SEQUENCE:
            return self.stamp_s % 256
        if oid == ntcip.VOLUME_OCCUPANCY_PERIOD:
            return 1
        if len(oid) < 3:
            return None
        entry, col, index = oid[:-2], oid[-2], oid[-1]
        if entry == ntcip.PHASE_STATUS_ENTRY and 1 <= index <= self.groups:
            greens, yellows = self._shown()
            used = set(self.mapping.used)
            ex = self.executor
            values = {ntcip.STATUS_GREENS: greens, ntcip.STATUS_YELLOWS: yellows,
                      ntcip.STATUS_REDS: used - greens - yellows,
                      ntcip.STATUS_VEH_CALLS: {m for k, c in enumerate(self.layout.phase_calls(self.counts)) if c
                                               for m in self.mapping.nema[k]},
                      ntcip.STATUS_PHASE_NEXTS: set() if ex.interval == "green" else set(self.mapping.nema[ex.leads_to])}
            if col in values:
                return ntcip.groups_of(values[col]).get(index, 0)
            return None
        if entry == ntcip.PHASE_CONTROL_ENTRY and col in self.control and 1 <= index <= self.groups:
            return self.control[col][index]
        if entry == ntcip.PHASE_ENTRY and index in self._nema_of:
            phase = self.layout.phases[self._nema_of[index]]
            yellow_s, all_red_s = phase.clearance_s
            return {ntcip.PHASE_MIN_GREEN: phase.min_green_s, ntcip.PHASE_MAXIMUM1: phase.max_green_s,
                    ntcip.PHASE_YELLOW_CHANGE: 10 * yellow_s, ntcip.PHASE_RED_CLEAR: 10 * all_red_s,
                    ntcip.PHASE_RING: self.mapping.ring(index)}.get(col)
        detectors = len(self.counts)
        if entry == ntcip.VOLUME_OCCUPANCY_ENTRY and 1 <= index <= detectors:
            return {ntcip.DETECTOR_VOLUME: self.volume, ntcip.DETECTOR_OCCUPANCY: self.occupancy}.get(col, [None] * detectors)[index - 1]
        if entry == ntcip.ZONE_ENTRY and 1 <= index <= detectors + len(self.out_counts):
            if index > detectors:
                return self.out_counts[index - detectors - 1] if col == ntcip.ZONE_VEHICLES else None
            return {ntcip.ZONE_VEHICLES: self.counts, ntcip.ZONE_HALTING: self.halting,
                    ntcip.ZONE_SPEED_CM_S: self.speeds_cm_s}.get(col, [None] * detectors)[index - 1]
        return None

    def write(self, pairs) -> None:
        """Apply every (oid, value) of one SET, or none: WriteRefused names the first bad one."""
        pairs = [(tuple(o), v) for o, v in pairs]
        control_oids = {ntcip.column(ntcip.PHASE_CONTROL_ENTRY, col, g): (col, g)
                        for col in ntcip.CONTROL_COLUMNS for g in range(1, self.groups + 1)}
        for i, (oid, value) in enumerate(pairs):
            name = ".".join(map(str, oid))
            if oid not in control_oids and oid != ntcip.UNIT_BACKUP_TIME:
                kind = "notWritable" if self.read(oid) is not None else "noCreation"
                raise WriteRefused(kind, i, f"{self.id}: {name} is not writable")
            if not isinstance(value, int) or isinstance(value, bool):
                raise WriteRefused("wrongType", i, f"{self.id}: {name} = {value!r}: not an INTEGER")
            top = 65535 if oid == ntcip.UNIT_BACKUP_TIME else ntcip.GROUP_MAX
            low = 1 if oid == ntcip.UNIT_BACKUP_TIME else 0
            if not low <= value <= top:
                raise WriteRefused("wrongValue", i, f"{self.id}: {name} = {value}: expected {low}..{top}")
        touched_control = False
        for oid, value in pairs:
            if oid == ntcip.UNIT_BACKUP_TIME:
                self.backup_time_s = value
                self.configured = True
            else:
                col, g = control_oids[oid]
                self.control[col][g] = value
                touched_control = True
        self.sets += 1
        if touched_control:
            self.commanded_s = self.stamp_s
            self.since_set_s = 0
            if self.in_backup and self.backup_entries:
                self._log(f"{self.id}: system control again at t = {self.stamp_s} s")
            self.in_backup = False


# -- the SNMP agent ---------------------------------------------------------------------------
class AscAgent:
    """An SNMP agent serving `asc`'s objects on 127.0.0.1:`port` (SNMPv3 USM authPriv SHA/AES
    for `credentials`' user; SNMPv2c only when the credentials carry an explicit community).
    `mute` drops every request unanswered (a link fault, for tests and the fault runs)."""

    def __init__(self, asc: VirtualAsc, port: int, credentials: SnmpCredentials):
        from pysnmp.carrier.asyncio.dgram import udp
        from pysnmp.entity import config, engine
        from pysnmp.entity.rfc3413 import cmdrsp, context

        self.asc, self.port = asc, int(port)
        self.mute = False
        # held while the ASC's objects are read or written: a host that steps the ASC from another
        # thread (sim_node.field.AscHost) passes its condition, notified after every SET
        self.lock = contextlib.nullcontext()
        self.notify = lambda: None
        self.engine = engine.SnmpEngine()
        config.add_transport(self.engine, udp.DOMAIN_NAME, udp.UdpTransport().open_server_mode((LOOPBACK, self.port)))
        tree = ntcip.ASC[:6]              # 1.3.6.1.4.1.1206: NTCIP
        if credentials.community is not None:
            config.add_v1_system(self.engine, "tsc-area", credentials.community)
            for model in (1, 2):
                config.add_vacm_user(self.engine, model, "tsc-area", "noAuthNoPriv", tree, tree)
                config.add_vacm_user(self.engine, model, "tsc-area", "noAuthNoPriv", ntcip.EXPERIMENTAL, ntcip.EXPERIMENTAL)
        else:
            config.add_v3_user(self.engine, credentials.user, config.USM_AUTH_HMAC96_SHA, credentials.auth_key,
                               config.USM_PRIV_CFB128_AES, credentials.priv_key)
            config.add_vacm_user(self.engine, 3, credentials.user, "authPriv", tree, tree)
            config.add_vacm_user(self.engine, 3, credentials.user, "authPriv", ntcip.EXPERIMENTAL, ntcip.EXPERIMENTAL)
        snmp_context = context.SnmpContext(self.engine)
        snmp_context.unregister_context_name(b"")
        snmp_context.register_context_name(b"", _Instrumentation(self))
        cmdrsp.GetCommandResponder(self.engine, snmp_context)
        cmdrsp.SetCommandResponder(self.engine, snmp_context)

    def close(self) -> None:
        self.engine.transport_dispatcher.close_dispatcher()


def _instrumentation_base():
    from pysnmp.smi import instrum
    return instrum.AbstractMibInstrumController


class _Instrumentation(_instrumentation_base()):
    """The MIB of one virtual ASC: reads and writes go to `VirtualAsc.read`/`write`, after
    the engine's access control (VACM) allows them."""

    def __init__(self, agent: AscAgent):
        self.agent = agent

    def read_variables(self, *var_binds, **context):
        from pysnmp.error import PySnmpError
        from pysnmp.proto import rfc1902, rfc1905

        if self.agent.mute:
            raise PySnmpError("muted")       # not an SMI error: the responder sends nothing
        out = []
        with self.agent.lock:
            for i, (name, value) in enumerate(var_binds):
                # VACM: raises for a user without access; True when the object is outside its view
                hidden = context["acFun"]("read", (name, value), **{**context, "idx": i})
                got = None if hidden else self.agent.asc.read(tuple(name))
                out.append((name, rfc1905.noSuchObject if got is None else rfc1902.Integer32(got)))
        return out

    def read_next_variables(self, *var_binds, **context):
        from pysnmp.proto import rfc1905
        return [(name, rfc1905.endOfMibView) for name, _ in var_binds]

    def write_variables(self, *var_binds, **context):
        from pyasn1.type import univ
        from pysnmp.error import PySnmpError
        from pysnmp.smi import error as smi_error

        if self.agent.mute:
            raise PySnmpError("muted")
        for i, (name, value) in enumerate(var_binds):
            if context["acFun"]("write", (name, value), **{**context, "idx": i}):
                raise smi_error.NotWritableError(name=name, idx=i)
        pairs = [(tuple(name), int(value) if isinstance(value, univ.Integer) else value) for name, value in var_binds]
        try:
            with self.agent.lock:
                self.agent.asc.write(pairs)
                self.agent.notify()
        except WriteRefused as refused:
            errors = {"notWritable": smi_error.NotWritableError, "noCreation": smi_error.NoCreationError,
                      "wrongType": smi_error.WrongTypeError, "wrongValue": smi_error.WrongValueError}
            raise errors[refused.kind](name=var_binds[refused.index][0], idx=refused.index) from None
        return list(var_binds)


# -- one ASC on the wall clock ------------------------------------------------------------------
def credentials_from_environment() -> SnmpCredentials:
    community = os.environ.get("TSC_SNMP_COMMUNITY")
    if community:
        return SnmpCredentials(community=community)
    return SnmpCredentials(os.environ.get("TSC_SNMP_USER", ""), os.environ.get("TSC_SNMP_AUTH_KEY", ""),
                           os.environ.get("TSC_SNMP_PRIV_KEY", ""))


def write_state_line(out, t: int, executor: SignalExecutor, last: list) -> None:
    """One state-log line (sim_node.invariants' format) when the interval or state changed."""
    shown = (executor.phase_index, executor.interval, executor.state)
    if shown != (last[0] if last else None):
        last[:] = [shown]
        out.write(f"{t} {executor.id} {executor.phase_index} {executor.interval} "
                  f"{executor.greens_s[executor.phase_index]} {executor.state}\n")
        out.flush()


async def serve(layout: IntersectionLayout, mapping: NemaMapping, port: int, credentials: SnmpCredentials, *,
                tick_s: float, backup_time_s: int, state_log: Path | None, stop: asyncio.Event) -> VirtualAsc:
    start = asc_start(layout)
    executor = SignalExecutor(layout, greens_s=start.greens_s, offset_s=start.offset_s, acyclic=True)
    asc = VirtualAsc(executor, mapping, backup_time_s=backup_time_s)
    agent = AscAgent(asc, port, credentials)
    out = open(state_log, "w") if state_log else None
    last: list = []
    zeros_in, zeros_out = [0] * len(layout.in_lanes), [0] * len(layout.out_lanes)
    print(f"{layout.id}: virtual ASC on {LOOPBACK}:{port} ({'SNMPv2c community' if credentials.community else 'SNMPv3 authPriv'})",
          file=sys.stderr, flush=True)
    t = 0
    try:
        if out:
            out.write(f"# virtual_asc: {layout.id}\n# acyclic: {layout.id}\n")
        while not stop.is_set():
            executor.poll(float(t))
            asc.sense(t, zeros_in, zeros_in, zeros_in, zeros_in, zeros_in, zeros_out)
            asc.step()
            executor.tick()
            if out:
                write_state_line(out, t, executor, last)
            t += 1
            try:
                await asyncio.wait_for(stop.wait(), tick_s)
            except asyncio.TimeoutError:
                pass
    finally:
        agent.close()
        if out:
            out.write(f"END {t}\n")
            out.close()
    return asc


def main(argv=None) -> int:
    from tsc_ros.bundle import read_bundle

    ap = argparse.ArgumentParser(prog="python -m sim_node.virtual_asc", description=__doc__.split("\n\n")[0])
    ap.add_argument("--bundle", required=True, help="controller bundle folder (python -m sim_node.bundle)")
    ap.add_argument("--intersection", required=True)
    ap.add_argument("--port", type=int, required=True, help="UDP port on 127.0.0.1")
    ap.add_argument("--tick-s", type=float, default=1.0, help="wall s per ASC second (default 1)")
    ap.add_argument("--backup-time-s", type=int, default=5)
    ap.add_argument("--state-log", default=None, type=Path)
    args = ap.parse_args(argv)
    bundle = read_bundle(args.bundle)
    ident = bundle.intersection(args.intersection, "--intersection")
    layout = bundle.layouts[ident]
    try:
        credentials = credentials_from_environment()
    except ValueError as error:
        print(f"error: {error} (TSC_SNMP_USER, TSC_SNMP_AUTH_KEY, TSC_SNMP_PRIV_KEY)", file=sys.stderr)
        return 2

    async def run():
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        await serve(layout, ntcip.default_mapping(layout), args.port, credentials, tick_s=args.tick_s,
                    backup_time_s=args.backup_time_s, state_log=args.state_log, stop=stop)

    asyncio.run(run())
    return 0


if __name__ == "__main__":
    sys.exit(main())
