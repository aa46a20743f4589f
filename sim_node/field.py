"""The offline field loop: the simulation, a virtual ASC per intersection (sim_node.virtual_asc),
and per intersection a field bridge and the controller, in one process on one asyncio loop,
talking real SNMP (v3 authPriv) over 127.0.0.1; lockstep, one simulated second at a time.

Each second t: the ASCs' detectors read the simulation; every bridge GETs its ASC's status and
detectors and builds the frame; the controllers answer the due decisions; every bridge SETs its
control objects; every ASC answers its executor; the simulation advances. `transport="direct"`
runs the same loop with the bridges reading and writing the ASC objects in-process (no SNMP):
the reference the SNMP path must reproduce exactly.

    python -m sim_node.field CONFIG --controller maxpressure --seeds 1 --duration 300
"""
from __future__ import annotations

import argparse
import asyncio
import json
import secrets
import socket
import sys
import threading
import time
from dataclasses import replace

import libsumo

from tsc_ros.bundle import build_controllers
from tsc_ros.decision import answer_due
from tsc_ros.field import ntcip
from tsc_ros.field.bridge import FieldBridge
from tsc_ros.field.snmp import FieldError, LinkFigures, SnmpClient, SnmpCredentials, close_loop
from tsc_ros.plans import ACYCLIC_CONTROLLERS, NODE_CONTROLLERS

from .config import ConfigError, load_config
from .network import load_network
from .episode import EpisodeSpec, episode_bundle, episode_metrics, prepare_episode
from .simulation import Simulation
from .virtual_asc import LOOPBACK, AscAgent, VirtualAsc, WriteRefused, asc_start

TRANSPORTS = ("snmp", "direct")


class DirectClient:
    """The bridge's client without SNMP: reads and writes a VirtualAsc's objects in-process,
    with SnmpClient's checks (the same values reach the bridge)."""

    def __init__(self, asc: VirtualAsc):
        self.asc, self.name = asc, f"direct:{asc.id}"
        self.figures = LinkFigures()

    async def get(self, oids) -> list[int]:
        self.figures.requests += 1
        values = [self.asc.read(o) for o in oids]
        missing = [o for o, v in zip(oids, values) if v is None]
        if missing:
            self.figures.failures += 1
            raise FieldError(f"{self.name}: no such object {'.'.join(map(str, missing[0]))}")
        self.figures.round_trips_s.append(0.0)
        return values

    async def set(self, pairs) -> None:
        self.figures.requests += 1
        try:
            self.asc.write(pairs)
        except WriteRefused as error:
            self.figures.failures += 1
            raise FieldError(f"{self.name}: {error.kind}: {error}") from None
        self.figures.round_trips_s.append(0.0)

    def close(self) -> None:
        pass


def free_udp_ports(n: int) -> list[int]:
    """`n` UDP ports free on 127.0.0.1 now (the kernel's choice)."""
    sockets = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(n)]
    try:
        for s in sockets:
            s.bind((LOOPBACK, 0))
        return [s.getsockname()[1] for s in sockets]
    finally:
        for s in sockets:
            s.close()


def field_spec(spec: EpisodeSpec) -> EpisodeSpec:
    if spec.controller not in NODE_CONTROLLERS:
        raise ValueError(f"controller={spec.controller!r}: the field path runs {', '.join(NODE_CONTROLLERS)}")
    if spec.actuation:
        raise ValueError("actuation: the virtual ASC runs its own actuation; give none")
    return spec


def field_episode(episode):
    """`episode` with every signal timed by its ASC: acyclic executors (the ASC picks each next
    phase), each started at its minimum greens, no local actuation (the ASC's own)."""
    layouts = episode.network.layouts
    episode.options = replace(episode.options, acyclic=frozenset(layouts),
                              start={i: asc_start(layouts[i]) for i in layouts}, actuation=frozenset())
    return episode


class AscHost:
    """The virtual ASCs of a simulation as SNMP agents served from a thread of their own (its
    asyncio loop), for a process whose main thread steps the simulation (the sim node). One
    condition guards the ASCs: the agents hold it while they read or write objects, the
    simulation while it senses, steps and advances; a control SET notifies it, so a lockstep
    loop learns at once that a bridge has commanded its second."""

    def __init__(self, sim: Simulation, ports: dict[str, int], credentials: SnmpCredentials, *,
                 backup_time_s: int, log, mappings: dict[str, ntcip.NemaMapping] | None = None):
        ids = tuple(sim.executors)
        self.sim, self.log = sim, log
        self.condition = threading.Condition()
        mappings = mappings or {}
        self.ascs = {i: VirtualAsc(sim.executors[i], mappings.get(i) or ntcip.default_mapping(sim.executors[i].layout),
                                   backup_time_s=backup_time_s, log=log) for i in ids}
        self.agents: dict[str, AscAgent] = {}
        self._loop = asyncio.new_event_loop()
        started = threading.Event()
        failure: list[BaseException] = []

        def serve() -> None:
            asyncio.set_event_loop(self._loop)
            try:
                for i in ids:
                    agent = AscAgent(self.ascs[i], ports[i], credentials)
                    agent.lock, agent.notify = self.condition, self.condition.notify_all
                    self.agents[i] = agent
            except BaseException as error:      # a port taken: the caller says which
                failure.append(error)
            started.set()
            if not failure:
                self._loop.run_forever()
            for agent in self.agents.values():
                agent.close()
            close_loop(self._loop)      # pysnmp's timer task, cancelled by the agents' close

        self._thread = threading.Thread(target=serve, name="asc-agents", daemon=True)
        self._thread.start()
        started.wait()
        if failure:
            self._thread.join()
            raise RuntimeError(f"virtual ASCs: cannot serve on 127.0.0.1 ({', '.join(f'{i}:{ports[i]}' for i in ids)}): "
                               f"{failure[0]}")

    def configured(self) -> list[str]:
        with self.condition:
            return [i for i, a in self.ascs.items() if a.configured]

    def sense(self) -> None:
        with self.condition:
            for asc in self.ascs.values():
                sense(asc, self.sim)

    def wait_commanded(self, idents, timeout_s: float) -> list[str]:
        """Block at most `timeout_s` until every ASC of `idents` took a control SET at its
        current second; returns those that did not."""
        t = int(self.sim.now_s)

        def pending():
            return [i for i in idents if self.ascs[i].commanded_s != t]
        with self.condition:
            self.condition.wait_for(lambda: not pending(), timeout=max(0.0, timeout_s))
            return pending()

    def step_and_advance(self):
        """The ASCs answer their executors, then the simulation advances one second."""
        with self.condition:
            for asc in self.ascs.values():
                asc.step()
            return self.sim.advance()

    def mute(self, idents) -> None:
        """The agents of `idents` drop every request (a link fault), the others answer."""
        for i, agent in self.agents.items():
            agent.mute = i in idents

    def close(self) -> None:
        if self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(timeout=10.0)


def sense(asc: VirtualAsc, sim: Simulation) -> None:
    """The ASC's detectors at this second, from the simulation's."""
    layout = asc.layout
    counts, halting, speeds, departures = sim.readings(asc.id)
    # SUMO reports a negative occupancy for a loop with no complete interval (the run's last second)
    occupancy = [max(0.0, libsumo.inductionloop.getLastIntervalOccupancy(f"stop:{lane}")) for lane in layout.in_lanes]
    outs = [libsumo.lanearea.getLastStepVehicleNumber(f"out:{lane}") for lane in layout.out_lanes]
    asc.sense(int(sim.now_s), counts, halting, speeds, departures, occupancy, outs)


async def run_field(spec: EpisodeSpec, *, transport: str = "snmp", backup_time_s: int = 5, timeout_s: float = 0.5,
                    ports: dict[str, int] | None = None, wrong_port: frozenset[str] = frozenset(),
                    log=None, nema: dict[str, dict] | None = None) -> dict:
    """One field episode; the metrics of `episode_metrics` with the bridges' decisions and
    misses, what the ASCs did (backup entries) and, per intersection, the link's figures.
    `wrong_port`: intersections whose bridge is pointed at a port where no ASC listens (the
    ASC unreachable from the start: it runs its own plan)."""
    if transport not in TRANSPORTS:
        raise ValueError(f"transport={transport!r}: expected one of {', '.join(TRANSPORTS)}")
    log = log or (lambda line: print(line, file=sys.stderr, flush=True))
    spec = field_spec(spec)
    episode = field_episode(prepare_episode(spec))
    layouts = episode.network.layouts
    ids = tuple(layouts)
    bundle = episode_bundle(episode)
    controllers = build_controllers(bundle, spec.controller)
    nema = nema or {}
    mappings = {i: ntcip.mapping_from_data(nema[i], layouts[i], f"nema.{i}") if i in nema
                else ntcip.default_mapping(layouts[i]) for i in ids}
    acyclic = spec.controller in ACYCLIC_CONTROLLERS
    credentials = SnmpCredentials("tsc-field", secrets.token_hex(16), secrets.token_hex(16))
    agents: list[AscAgent] = []
    clients = {}
    began = time.perf_counter()
    with Simulation(episode.network, episode.demand, episode.options) as sim:
        ascs = {i: VirtualAsc(sim.executors[i], mappings[i], backup_time_s=backup_time_s, log=log) for i in ids}
        try:
            if transport == "snmp":
                chosen = ports or dict(zip(ids, free_udp_ports(len(ids) + len(wrong_port))))
                spare = iter(free_udp_ports(len(wrong_port))) if wrong_port else iter(())
                for i in ids:
                    agents.append(AscAgent(ascs[i], chosen[i], credentials))
                    port = next(spare) if i in wrong_port else chosen[i]
                    clients[i] = SnmpClient(LOOPBACK, port, credentials, timeout_s=timeout_s)
            else:
                clients = {i: DirectClient(ascs[i]) for i in ids}
            bridges = {i: FieldBridge(layouts[i], mappings[i], clients[i], acyclic=acyclic,
                                      greens_s=bundle.plan.starts[i].greens_s) for i in ids}
            down: dict[str, str] = {}

            def report(ident: str, error: Exception | None) -> None:
                if error is None:
                    if ident in down:
                        log(f"field: {ident}: link back at t = {sim.now_s:g} s")
                        del down[ident]
                    return
                if down.get(ident) != str(error):
                    log(f"field: {ident}: {error} (t = {sim.now_s:g} s)")
                down[ident] = str(error)

            configured = await asyncio.gather(*(b.configure(backup_time_s) for b in bridges.values()),
                                              return_exceptions=True)
            for ident, outcome in zip(ids, configured):
                if isinstance(outcome, Exception) and not isinstance(outcome, FieldError):
                    raise outcome
                report(ident, outcome if isinstance(outcome, Exception) else None)
            while True:
                for i in ids:
                    sense(ascs[i], sim)
                readings = await asyncio.gather(*(bridges[i].read() for i in ids), return_exceptions=True)
                frames = {}
                for ident, reading in zip(ids, readings):
                    if isinstance(reading, Exception):
                        if not isinstance(reading, FieldError):
                            raise reading
                        report(ident, reading)
                        continue
                    if reading.stamp_s != int(sim.now_s):
                        report(ident, FieldError(f"{ident}: the ASC's clock reads {reading.stamp_s} s at "
                                                 f"t = {sim.now_s:g} s"))
                        continue
                    report(ident, None)
                    frames[ident] = bridges[ident].observe(reading)
                reached = {i: controllers[i] for i in frames}
                plans = {p.intersection: p for p in answer_due(reached, layouts, frames)}
                for ident in frames:
                    if bridges[ident].decision_due:
                        bridges[ident].answer(plans.get(ident))
                sent = await asyncio.gather(*(bridges[i].command() for i in frames), return_exceptions=True)
                for ident, outcome in zip(frames, sent):
                    if isinstance(outcome, Exception):
                        if not isinstance(outcome, FieldError):
                            raise outcome
                        report(ident, outcome)
                if sim.done:
                    break        # the last second is read, answered and commanded, as a ROS run does
                for asc in ascs.values():
                    asc.step()
                sim.advance()
            wall_s = time.perf_counter() - began
            metrics = episode_metrics(sim, episode)
        finally:
            for agent in agents:
                agent.close()
            for client in clients.values():
                client.close()
    metrics["decisions"] = sum(b.decisions for b in bridges.values())
    metrics["missed_decisions"] = sum(b.misses for b in bridges.values())
    metrics["clipped_plans"] = sum(b.clipped for b in bridges.values())
    metrics["asc_ended_greens"] = sum(b.asc_ended_greens for b in bridges.values())
    metrics["backup_entries"] = {i: a.backup_entries for i, a in ascs.items()}
    metrics["transport"] = transport
    metrics["link"] = {i: clients[i].figures.as_dict() for i in ids}
    metrics["wall_s"] = round(wall_s, 3)
    return metrics


def print_link(metrics: dict, out=sys.stdout) -> None:
    print(f"SNMP link ({metrics['transport']}), per intersection:", file=out)
    print(f"  {'intersection':<14}{'requests':>9}{'failures':>9}{'p50 ms':>9}{'p99 ms':>9}", file=out)
    for ident, f in metrics["link"].items():
        print(f"  {ident:<14}{f['requests']:>9}{f['failures']:>9}{f['rtt_p50_ms']:>9.2f}{f['rtt_p99_ms']:>9.2f}", file=out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sim_node.field", description=__doc__.split("\n\n")[0])
    ap.add_argument("config")
    ap.add_argument("--controller", choices=NODE_CONTROLLERS, default="maxpressure")
    ap.add_argument("--scenario", default=None)
    ap.add_argument("--seeds", type=int, default=1)
    ap.add_argument("--seed-base", type=int, default=0)
    ap.add_argument("--duration", type=int, default=300, metavar="S")
    ap.add_argument("--policy", default=None, metavar="DIR")
    ap.add_argument("--transport", choices=TRANSPORTS, default="snmp")
    ap.add_argument("--backup-time-s", type=int, default=5)
    ap.add_argument("--timeout-s", type=float, default=0.5, help="per SNMP request (default 0.5)")
    ap.add_argument("--state-log", default=None, metavar="PATH", help="executed signal states (one seed)")
    ap.add_argument("--json", default=None, metavar="PATH|-")
    ap.add_argument("--nema", default=None, metavar="FILE.yaml",
                    help="per intersection the NEMA phases of its cabinet (docs/field.md); default: derived")
    args = ap.parse_args(argv)
    nema = None
    if args.nema is not None:
        from tsc_ros.field.targets import FieldFileError, load_nema_file
        try:
            nema = load_nema_file(args.nema, load_network(load_config(args.config)).layouts)
        except (FieldFileError, ConfigError) as error:
            print(f"error: --nema: {error}", file=sys.stderr)
            return 2
    results = []
    for seed in range(args.seed_base, args.seed_base + args.seeds):
        spec = EpisodeSpec(args.config, args.controller, args.scenario or "", seed, args.duration,
                           policy=args.policy, state_log=args.state_log)
        metrics = asyncio.run(run_field(spec, transport=args.transport, backup_time_s=args.backup_time_s,
                                        timeout_s=args.timeout_s, nema=nema))
        results.append(metrics)
        print(f"seed {seed}: " + ", ".join(f"{k} {v}" for k, v in metrics.items()
                                           if isinstance(v, (int, float)) and not isinstance(v, bool)))
        print_link(metrics)
    if args.json:
        text = json.dumps(results, indent=1)
        if args.json == "-":
            print(text)
        else:
            with open(args.json, "w") as out:
                out.write(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
