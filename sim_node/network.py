"""The SUMO half of the road network: built from the config (netconvert, cached by content hash)
or taken from the user's `.net.xml`, and read with sumolib (without starting SUMO) into the
SUMO-free `tsc_ros.layout` types (in a `sim_node.road_network.Network`).

Every `load_network` also files the network's JSON description under the cache index of its
config (`sim_node.road_network.description_path`), where a controller process finds it without SUMO.
For a machine without SUMO, write the description to a file and give it to the controller as
its `network` parameter:

    python -m sim_node.network corridor.yaml --describe network.json
"""
from __future__ import annotations

import hashlib
import math
import shutil
import subprocess
import tempfile
from pathlib import Path

import sumo
import sumolib

from tsc_ros.layout import IntersectionLayout, Link, PhaseLayout, Step, standard_transition

from .config import (APPROACHES, OPPOSITE, ConfigError, NetworkConfig, GeneratedNetwork, GridNetwork,
                     IntersectionSpec, PhaseSpec, SumoNetwork, green_links, program_green_steps, program_state)
from .road_network import Network, cache_root, description_path, write_network

SUMO_BIN = Path(sumo.SUMO_HOME) / "bin"


# --------------------------------------------------------------------------------------------
# building a generated arterial
# --------------------------------------------------------------------------------------------
def _generated_xml(cfg: NetworkConfig) -> dict[str, str]:
    """Plain-XML netconvert inputs of the arterial: nodes, edges and lane connections."""
    net: GeneratedNetwork = cfg.network
    inters = cfg.intersections
    west_x, east_x = inters[0].x_m - net.entry_length_m, inters[-1].x_m + net.entry_length_m
    nodes = [f'<node id="W_end" x="{west_x}" y="0" type="dead_end"/>',
             f'<node id="E_end" x="{east_x}" y="0" type="dead_end"/>']
    edges, conns = [], []
    art_speed, cross_speed = net.arterial_speed_kmh / 3.6, net.cross_speed_kmh / 3.6
    chain = ["W_end", *[i.id for i in inters], "E_end"]

    def edge(a, b, lanes, speed):
        edges.append(f'<edge id="{a}_{b}" from="{a}" to="{b}" numLanes="{lanes}" speed="{speed:.3f}" priority="{3 if lanes == net.arterial_lanes else 1}"/>')

    for a, b in zip(chain, chain[1:]):
        edge(a, b, net.arterial_lanes, art_speed)
        edge(b, a, net.arterial_lanes, art_speed)
    for i, spec in enumerate(inters):
        n, s = f"{spec.id}_N", f"{spec.id}_S"
        nodes.append(f'<node id="{spec.id}" x="{spec.x_m}" y="0" type="traffic_light" tl="{spec.id}"/>')
        nodes.append(f'<node id="{n}" x="{spec.x_m}" y="{spec.cross_length_m}" type="dead_end"/>')
        nodes.append(f'<node id="{s}" x="{spec.x_m}" y="{-spec.cross_length_m}" type="dead_end"/>')
        for end in (n, s):
            edge(end, spec.id, spec.cross_lanes, cross_speed)
            edge(spec.id, end, spec.cross_lanes, cross_speed)
        west, east = chain[i], chain[i + 2]
        # incoming edge per approach, and outgoing edge for (approach, turn)
        incoming = {"W": f"{west}_{spec.id}", "E": f"{east}_{spec.id}",
                    "N": f"{n}_{spec.id}", "S": f"{s}_{spec.id}"}
        out = {"W": f"{spec.id}_{west}", "E": f"{spec.id}_{east}",
               "N": f"{spec.id}_{n}", "S": f"{spec.id}_{s}"}
        # heading after the turn, for each approach: left, through, right
        turn_to = {"W": {"L": "N", "T": "E", "R": "S"}, "E": {"L": "S", "T": "W", "R": "N"},
                   "N": {"L": "E", "T": "S", "R": "W"}, "S": {"L": "W", "T": "N", "R": "E"}}
        art = net.arterial_lanes
        for approach in APPROACHES:
            frm = incoming[approach]
            if approach in "WE":     # lane 0: right+through, middle: through, leftmost: left pocket
                pairs = [(0, "R", 0), (0, "T", 0)] + [(k, "T", k) for k in range(1, art - 1)] + \
                        [(art - 1, "L", spec.cross_lanes - 1)]
            elif spec.cross_lanes == 1:
                pairs = [(0, "R", 0), (0, "T", 0), (0, "L", art - 1)]
            else:
                pairs = [(0, "R", 0), (0, "T", 0), (1, "T", 1), (1, "L", art - 1)]
            for from_lane, turn, to_lane in pairs:
                to = out[turn_to[approach][turn]]
                conns.append(f'<connection from="{frm}" to="{to}" fromLane="{from_lane}" toLane="{to_lane}"/>')
    wrap = lambda tag, rows: f"<{tag}>\n  " + "\n  ".join(rows) + f"\n</{tag}>\n"
    return {"nodes.nod.xml": wrap("nodes", nodes), "edges.edg.xml": wrap("edges", edges),
            "connections.con.xml": wrap("connections", conns)}


def _run_cached(kind: str, inputs: dict[str, str], command: list[str], cfg: NetworkConfig) -> Path:
    """Run a SUMO network tool once per distinct input, in a cache folder named by its hash."""
    digest = hashlib.sha256(_sumo_version().encode() + " ".join(command).encode())
    for name in sorted(inputs):
        digest.update(name.encode() + inputs[name].encode())
    target = cache_root() / "networks" / f"{kind}-{digest.hexdigest()[:16]}"
    net_file = target / "network.net.xml"
    if net_file.exists():
        return net_file
    target.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="net-", dir=target.parent))
    try:
        for name, text in inputs.items():
            (work / name).write_text(text)
        done = subprocess.run(command + ["--output-file", "network.net.xml"], cwd=work,
                              capture_output=True, text=True)
        if done.returncode != 0:
            raise RuntimeError(f"{Path(command[0]).name} failed for {cfg.path}:\n{done.stderr.strip()}")
        try:
            work.rename(target)
        except OSError:   # another process built the same network meanwhile
            shutil.rmtree(work, ignore_errors=True)
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
    return net_file


def build_grid_net(cfg: NetworkConfig) -> Path:
    g: GridNetwork = cfg.network
    command = [str(SUMO_BIN / "netgenerate"), "--grid", "--grid.x-number", str(g.cols),
               "--grid.y-number", str(g.rows), "--grid.length", str(g.spacing_m),
               "--grid.attach-length", str(g.attach_length_m), "--default.lanenumber", str(g.lanes),
               "--default.speed", f"{g.speed_kmh / 3.6:.3f}", "--default-junction-type", "traffic_light",
               "--tls.default-type", "static", "--no-turnarounds", "true", "--seed", "1",
               "--no-warnings", "true"]
    return _run_cached("grid", {}, command, cfg)


def _sumo_version() -> str:
    return sumo.__version__ if hasattr(sumo, "__version__") else "unknown"


def build_generated_net(cfg: NetworkConfig) -> Path:
    """netconvert the arterial, once per distinct input: the result is cached by content hash."""
    command = [str(SUMO_BIN / "netconvert"), "--node-files", "nodes.nod.xml",
               "--edge-files", "edges.edg.xml", "--connection-files", "connections.con.xml",
               "--no-turnarounds", "true", "--tls.default-type", "static",
               "--offset.disable-normalization", "true", "--no-warnings", "true"]
    return _run_cached("arterial", _generated_xml(cfg), command, cfg)


# --------------------------------------------------------------------------------------------
# reading layouts
# --------------------------------------------------------------------------------------------
def _approach_of(edge) -> str:
    """Compass side a vehicle on `edge` comes from, by the heading of the edge's last segment."""
    shape = edge.getShape()
    (x0, y0), (x1, y1) = shape[-2], shape[-1]
    heading = math.degrees(math.atan2(y1 - y0, x1 - x0)) % 360  # 0 = travelling east
    # travelling east means coming from the west
    return ("W", "S", "E", "N")[int(((heading + 45) % 360) // 90)]


_TURN = {"s": "T", "l": "L", "L": "L", "t": "L", "r": "R", "R": "R"}


def _links(net, tls_id: str) -> tuple[Link, ...]:
    tls = net.getTLS(tls_id)
    by_index: dict[int, Link] = {}
    for in_lane, out_lane, index in tls.getConnections():
        if index in by_index:
            continue
        conn = next(c for c in in_lane.getOutgoing() if c.getToLane() == out_lane)
        by_index[index] = Link(index, in_lane.getID(), out_lane.getID(), in_lane.getEdge().getID(),
                               out_lane.getEdge().getID(), _approach_of(in_lane.getEdge()),
                               _TURN.get(conn.getDirection(), "T"))
    return tuple(by_index[k] for k in sorted(by_index))


def _state_from_movements(links: tuple[Link, ...], phase: PhaseSpec) -> str:
    """G for each link whose movement the phase serves; g (yield) for a left turn that faces
    an opposing through movement in the same phase."""
    served = set()
    for token in phase.movements:
        approach, turn = token.split(".")
        served |= {l.index for l in links if l.approach == approach and turn in ("*", l.turn)}
    through = {l.approach for l in links if l.index in served and l.turn == "T"}
    state = []
    for link in links:
        if link.index not in served:
            state.append("r")
        elif link.turn == "L" and OPPOSITE[link.approach] in through:
            state.append("g")
        else:
            state.append("G")
    return "".join(state)


def _program_phases(net, tls_id: str, spec: IntersectionSpec, cfg: NetworkConfig, vehicle: set[int]
                    ) -> tuple[list[tuple[str, PhaseSpec, tuple[Step, ...]]], int]:
    """The green phases of the net's own program (`vehicle`: the signal indices of its vehicle
    links), in order, each with the intergreen that
    follows it in the program (its yellow, all-red and clearance steps), and the SUMO time at
    which the first green phase starts (mod the cycle).

    Which steps are green phases is `sim_node.config.program_green_steps`'s rule, the one that
    also picks the default intersections of a net. With `signal:` in the config, the configured
    yellow and all-red replace the program's intergreens."""
    tls = net.getTLS(tls_id)
    programs = tls.getPrograms()
    if not programs:
        raise ConfigError(f"{cfg.path}: intersection {tls_id}: the net has no program for it")
    program = list(programs.values())[-1]      # SUMO runs the last program the net defines
    steps = [(program_state(p.state), p) for p in program.getPhases()]
    n = len(steps)
    green_at = program_green_steps([(state, p.duration) for state, p in steps], vehicle)
    if len(green_at) < 2:
        raise ConfigError(f"{cfg.path}: intersection {tls_id}: its program has {len(green_at)} green phases (need 2+)")
    if len(spec.phases) > len(green_at):
        raise ConfigError(f"{cfg.path}: intersection {tls_id}: {len(spec.phases)} phases configured "
                          f"but its program has {len(green_at)} green phases")
    out = []
    for j, k in enumerate(green_at):
        state, phase = steps[k]
        given = spec.phases[j] if j < len(spec.phases) else None
        if given is None:
            duration = int(round(phase.duration))
            gmin = int(round(phase.minDur)) if getattr(phase, "minDur", None) not in (None, -1) else min(10, duration)
            gmax = int(round(phase.maxDur)) if getattr(phase, "maxDur", None) not in (None, -1) and phase.maxDur < 1e5 else max(60, duration)
            gmin, gmax = max(1, min(gmin, duration)), max(gmax, duration, 1)
            given = PhaseSpec(name=f"phase{j}", min_green_s=gmin, max_green_s=gmax,
                              initial_green_s=max(gmin, min(duration, gmax)))
        if cfg.signal_given:
            transition = standard_transition(state, cfg.signal.yellow_s, cfg.signal.all_red_s)
        else:
            nxt = green_at[(j + 1) % len(green_at)]
            between = [steps[i % n] for i in range(k + 1, nxt if nxt > k else nxt + n)]
            # a change interval while some vehicle link still shows yellow or green; all red for
            # the vehicles otherwise (an exclusive pedestrian step too)
            transition = _merge(tuple(Step("yellow" if "y" in st.lower() or green_links(st) & vehicle else "all_red",
                                           st, int(round(ph.duration))) for st, ph in between))
            if not transition or any(s.duration_s < 1 for s in transition):
                raise ConfigError(f"{cfg.path}: intersection {tls_id}: green phase {j} of its program is "
                                  f"followed by {'no intergreen' if not transition else 'a step shorter than 1 s'}; "
                                  "tsc-ros needs at least one whole-second intergreen step between green phases; "
                                  + _left_out_hint(cfg, tls_id))
        out.append((state, given, transition))
    # the program's step 0 starts at SUMO time `offset` (mod the cycle); the first green k later
    cycle = sum(p.duration for _, p in steps)
    first_green_s = int(round(float(program.getOffset())
                              + sum(p.duration for _, p in steps[:green_at[0]]))) % max(1, int(round(cycle)))
    return out, first_green_s


def _left_out_hint(cfg: NetworkConfig, tls_id: str) -> str:
    """How to run a net without one of its signals and every other one unchanged."""
    others = [ident for ident in cfg.ids if ident != tls_id]
    if not others:
        return "it is the config's only intersection"
    listed = ("[" + ", ".join(f"{{id: '{ident}'}}" for ident in others) + "]" if len(others) <= 20
              else f"(the {len(others)} others, each as {{id: ...}})")
    return (f"to control the others as they are, list them under intersections: {listed}, and {tls_id} "
            f"runs its own program (signal: {{yellow_s, all_red_s}} would replace every "
            "signal's intergreens instead)")


def _merge(steps: tuple[Step, ...]) -> tuple[Step, ...]:
    """Consecutive steps of one interval and state as one (a state log cannot tell them apart)."""
    out: list[Step] = []
    for step in steps:
        if out and (out[-1].interval, out[-1].state) == (step.interval, step.state):
            out[-1] = Step(step.interval, step.state, out[-1].duration_s + step.duration_s)
        else:
            out.append(step)
    return tuple(out)


def _centre(nodes) -> tuple[float, float]:
    """The mean position of a traffic light's junctions (its one junction's, as a rule)."""
    coords = [node.getCoord()[:2] for node in nodes]
    return (sum(c[0] for c in coords) / len(coords), sum(c[1] for c in coords) / len(coords))


def _topology_neighbours(net, ids: set[str], tls_of_node: dict[str, str], tls_id: str) -> tuple[str, ...]:
    """The other traffic lights reachable from `tls_id`'s junctions (every one of them: a traffic
    light may control several, as netconvert's --tls.join makes) in either direction without
    crossing another signalized junction: walk edges through unsignalized nodes and through the
    traffic light's own junctions."""
    found: set[str] = set()
    mine = [node for node, tls in tls_of_node.items() if tls == tls_id]
    for forward in (True, False):
        frontier, seen = [net.getNode(node) for node in mine], set(mine)
        while frontier:
            node = frontier.pop()
            edges = node.getOutgoing() if forward else node.getIncoming()
            for edge in edges:
                nxt = edge.getToNode() if forward else edge.getFromNode()
                nid = nxt.getID()
                if nid in seen:
                    continue
                seen.add(nid)
                tls = tls_of_node.get(nid)
                if tls is None:
                    frontier.append(nxt)
                elif tls in ids and tls != tls_id:
                    found.add(tls)
    return tuple(sorted(found))


def _detector_stretch(net, lane_id: str, range_m: float, signalized: set[str],
                      taken: set[str]) -> tuple[tuple[str, float, float], ...]:
    """The (lane, from, to) pieces a detector of `range_m` metres upstream of the stop line of
    `lane_id` covers: the lane's own last metres, then, while range is left, the lanes feeding it
    across nodes that are no junction (one road in, as where OSM splits an edge or a lane count
    changes), never past a signalized node. Each upstream lane counts towards one controlled lane
    only (`taken`), so a vehicle is never counted twice."""
    lane = net.getLane(lane_id)
    length = lane.getLength()
    pieces = [(lane_id, max(0.0, length - range_m), length)]
    frontier = [(lane, range_m - length)]
    while frontier:
        here, left = frontier.pop(0)
        if left <= 0:
            continue
        node = here.getEdge().getFromNode()
        # the roads into this node, the reverse of the lane's own edge aside
        roads_in = [e for e in node.getIncoming()
                    if e.getFunction() != "internal" and e.getFromNode() != here.getEdge().getToNode()]
        if node.getID() in signalized or len(roads_in) != 1:
            continue
        for up in here.getIncoming():
            if up.getID() in taken or up.getEdge().getFunction() == "internal" or not up.allows("passenger"):
                continue
            taken.add(up.getID())
            up_length = up.getLength()
            pieces.append((up.getID(), max(0.0, up_length - left), up_length))
            frontier.append((up, left - up_length))
    return tuple(pieces)


def _add_programs(net, tls_ids: set[str], cfg: NetworkConfig) -> None:
    """The traffic-light programs of the config's additional files added to the net's, each
    after the net's own (SUMO runs the last program loaded, and loads additional files after
    the net)."""
    for path, program in cfg.network.additional_programs:
        if program.id not in tls_ids:
            raise ConfigError(f"{cfg.path}: network additional file {path}: program {program.program_id!r} "
                              f"for traffic light {program.id!r}, which {cfg.network.net_file.name} does not have")
        tls = net.getTLS(program.id)
        made = sumolib.net.TLSProgram(program.program_id, float(program.offset), program.type)
        for state, duration, min_dur, max_dur in program.phases:
            made.addPhase(state, duration, -1 if min_dur is None else min_dur, -1 if max_dur is None else max_dur)
        tls.getPrograms().pop(program.program_id, None)     # a redefinition runs, and runs last
        tls.addProgram(made)


def load_network(cfg: NetworkConfig) -> Network:
    """Build (or find in cache) the net and read one layout per configured intersection."""
    if isinstance(cfg.network, SumoNetwork):
        net_file = cfg.network.net_file
    elif isinstance(cfg.network, GridNetwork):
        net_file = build_grid_net(cfg)
    else:
        net_file = build_generated_net(cfg)
    net = sumolib.net.readNet(str(net_file), withPrograms=True, withConnections=True)
    tls_ids = {t.getID() for t in net.getTrafficLights()}
    if isinstance(cfg.network, SumoNetwork):
        _add_programs(net, tls_ids, cfg)
    ids = set(cfg.ids)
    for spec in cfg.intersections:
        if spec.id not in tls_ids:
            raise ConfigError(f"{cfg.path}: intersections.{spec.id}: no traffic light {spec.id!r} in "
                              f"{net_file.name} (it has: {', '.join(sorted(tls_ids)) or 'none'})")
    tls_of_node = {}
    for tls in net.getTrafficLights():
        for in_lane, _, _ in tls.getConnections():
            tls_of_node[in_lane.getEdge().getToNode().getID()] = tls.getID()
    signalized = set(tls_of_node)
    for spec in cfg.intersections:
        if spec.id not in tls_of_node.values():
            raise ConfigError(f"{cfg.path}: intersections.{spec.id}: traffic light controls no connection")
    layouts = {}
    for spec in cfg.intersections:
        links = _links(net, spec.id)
        vehicle = {link.index for link in links}
        if isinstance(cfg.network, GeneratedNetwork):
            phases = [(_state_from_movements(links, p), p) for p in spec.phases]
            phases = [(st, p, standard_transition(st, cfg.signal.yellow_s, cfg.signal.all_red_s)) for st, p in phases]
            program_start = 0
        else:
            phases, program_start = _program_phases(net, spec.id, spec, cfg, vehicle)
        phase_layouts = []
        for k, (state, p, transition) in enumerate(phases):
            # a signal index without a vehicle link (a pedestrian crossing's head, one the net
            # leaves unused) shows what the program shows with the phase, and is no movement
            if len(state) <= links[-1].index or len(state) != len(phases[0][0]):
                raise ConfigError(f"{cfg.path}: {spec.id} phase {k}: state {state!r} has {len(state)} signals, "
                                  f"the net's vehicle links at this traffic light run to index {links[-1].index}")
            served = tuple(i for i, c in enumerate(state) if c in "Gg" and i in vehicle)
            if not served:      # a generated net's phase of no movement it has (program phases always serve one)
                raise ConfigError(f"{cfg.path}: {spec.id} phase {k} ({p.name}) serves no vehicle movement of this "
                                  "junction")
            phase_layouts.append(PhaseLayout(p.name or f"phase{k}", state, p.min_green_s, p.max_green_s,
                                             p.initial_green_s, served, transition))
        in_lanes = tuple(dict.fromkeys(l.in_lane for l in links))
        out_lanes = tuple(dict.fromkeys(l.out_lane for l in links))
        lengths = {lane: net.getLane(lane).getLength() for lane in (*in_lanes, *out_lanes)}
        taken = set(in_lanes)
        stretch = {lane: _detector_stretch(net, lane, cfg.detectors.range_m, signalized, taken) for lane in in_lanes}
        junctions = [net.getNode(n) for n, t in tls_of_node.items() if t == spec.id]
        neighbours = spec.neighbours if spec.neighbours is not None else \
            _topology_neighbours(net, ids, tls_of_node, spec.id)
        layouts[spec.id] = IntersectionLayout(spec.id, links, in_lanes, out_lanes, lengths,
                                              tuple(phase_layouts), tuple(neighbours),
                                              _centre(junctions), stretch,
                                              program_start)
    successors = {}
    for edge in net.getEdges():
        back = edge.getFromNode().getID()
        successors[edge.getID()] = tuple(sorted(
            e.getID() for e in edge.getOutgoing() if e.getToNode().getID() != back))
    if isinstance(cfg.network, GeneratedNetwork):
        speed_limit = cfg.network.arterial_speed_kmh / 3.6
    else:
        speed_limit = max(net.getLane(lane).getSpeed() for lay in layouts.values() for lane in lay.in_lanes)
    network = Network(Path(net_file), layouts, _sources(cfg, net), successors, cfg, float(speed_limit))
    write_network(network, description_path(cfg))
    return network


def _sources(cfg: NetworkConfig, net) -> dict[str, str]:
    """Entry point name -> the edge vehicles enter on."""
    if isinstance(cfg.network, GeneratedNetwork):
        first, last = cfg.intersections[0].id, cfg.intersections[-1].id
        out = {"W": f"W_end_{first}", "E": f"E_end_{last}"}
        for spec in cfg.intersections:
            out[f"{spec.id}.N"] = f"{spec.id}_N_{spec.id}"
            out[f"{spec.id}.S"] = f"{spec.id}_S_{spec.id}"
        return out
    if set(cfg.demand.sources) == {"fringe"}:   # edges leaving a dead end, equal shares
        return {e.getID(): e.getID() for e in net.getEdges()
                if e.getFunction() != "internal" and
                all(i.getFromNode() == e.getToNode() for i in e.getFromNode().getIncoming())}
    out = {}
    for name in cfg.demand.sources:
        if not net.hasEdge(name):
            raise ConfigError(f"{cfg.path}: demand.sources.{name}: no such edge in {cfg.network.net_file.name}")
        out[name] = name
    return out


def main(argv: list[str] | None = None) -> int:
    import argparse
    import sys

    from .config import load_config

    ap = argparse.ArgumentParser(prog="python -m sim_node.network",
                                 description="Build the network of a config and write its description.")
    ap.add_argument("config", help="corridor YAML (a bare name resolves to the shipped params/)")
    ap.add_argument("--describe", metavar="FILE", required=True,
                    help="write the JSON network description a controller reads (parameter network)")
    args = ap.parse_args(argv)
    try:
        network = load_network(load_config(args.config))
    except ConfigError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(write_network(network, args.describe))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
