"""Small networks built the way real ones arrive: plain-XML nodes and edges through netconvert,
traffic-light programs of the net's own (one with no yellow at all), numeric OSM-style ids, an
approach split just before the stop line, and route files whose departures start at 07:00
(25200 s) with a `.sumocfg` that says so.

    west --- 101 ---+- 202 --- east          101, 202: traffic lights (numeric ids)
                    |                        the east approach of 202 ends in a sub-metre lane
"""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import sumo
import sumolib

from sim_node.network import SUMO_BIN

BEGIN_S = 25200            # 07:00
WINDOW_S = 900


def _write(folder: Path, name: str, rows: list[str], tag: str) -> str:
    (folder / name).write_text(f"<{tag}>\n  " + "\n  ".join(rows) + f"\n</{tag}>\n")
    return name


def build_city(folder: Path, *, main_vph: float = 900, side_vph: float = 150) -> Path:
    """The net, its route file and `city.sumocfg` in `folder`; returns the sumocfg."""
    folder.mkdir(parents=True, exist_ok=True)
    nodes = ['<node id="w" x="-300" y="0" type="dead_end"/>',
             '<node id="101" x="0" y="0" type="traffic_light" tl="101"/>',
             '<node id="202" x="250" y="0" type="traffic_light" tl="202"/>',
             '<node id="split" x="258" y="0" type="priority"/>',      # OSM-style node just east of 202
             '<node id="e" x="550" y="0" type="dead_end"/>',
             '<node id="n1" x="0" y="200" type="dead_end"/>', '<node id="s1" x="0" y="-200" type="dead_end"/>',
             '<node id="n2" x="250" y="200" type="dead_end"/>', '<node id="s2" x="250" y="-200" type="dead_end"/>']
    edges = []

    def road(a: str, b: str, lanes: int, speed: float = 13.89):
        edges.append(f'<edge id="{a}_{b}" from="{a}" to="{b}" numLanes="{lanes}" speed="{speed}"/>')
        edges.append(f'<edge id="{b}_{a}" from="{b}" to="{a}" numLanes="{lanes}" speed="{speed}"/>')

    road("w", "101", 2)
    road("101", "202", 2)
    road("202", "split", 2)
    road("split", "e", 2)
    for n in ("n1", "s1"):
        road(n, "101", 1, 11.11)
    for n in ("n2", "s2"):
        road(n, "202", 1, 11.11)
    _write(folder, "city.nod.xml", nodes, "nodes")
    _write(folder, "city.edg.xml", edges, "edges")
    done = subprocess.run([str(SUMO_BIN / "netconvert"), "--node-files", "city.nod.xml", "--edge-files",
                           "city.edg.xml", "--no-turnarounds", "true", "--tls.default-type", "static",
                           "--offset.disable-normalization", "true", "--no-warnings", "true",
                           "--output-file", "city.raw.net.xml"], cwd=folder, capture_output=True, text=True)
    if done.returncode:
        raise RuntimeError(done.stderr)
    _own_programs(folder)
    _routes(folder, main_vph, side_vph)
    (folder / "city.sumocfg").write_text(
        '<configuration>\n  <input>\n    <net-file value="city.net.xml"/>\n'
        '    <route-files value="city.rou.xml"/>\n  </input>\n'
        f'  <time>\n    <begin value="{BEGIN_S}"/>\n    <end value="{BEGIN_S + WINDOW_S}"/>\n  </time>\n'
        '</configuration>\n')
    return folder / "city.sumocfg"


def _own_programs(folder: Path) -> None:
    """101 keeps netconvert's program (yellow) with an offset; 202 gets a program without any
    yellow: each green ends with a 4-s clearance step that keeps the through movements green
    and stops the others, then 2 s of all red, as some real arterial programs do."""
    net = sumolib.net.readNet(str(folder / "city.raw.net.xml"), withPrograms=True)
    rows = []
    for tls in net.getTrafficLights():
        program = next(iter(tls.getPrograms().values()))
        phases = program.getPhases()
        if tls.getID() == "101":
            rows.append('<tlLogic id="101" type="static" programID="own" offset="17">')
            rows += [f'  <phase duration="{p.duration:g}" state="{p.state}"/>' for p in phases]
        else:
            greens = [p for p in phases if "y" not in p.state and any(c in "Gg" for c in p.state)]
            rows.append('<tlLogic id="202" type="static" programID="own" offset="0">')
            for k, p in enumerate(greens[:2]):
                rows.append(f'  <phase duration="{30 if k == 0 else 20}" state="{p.state}"/>')
                clearance = "".join("G" if c == "G" and i % 2 == 0 else "r" for i, c in enumerate(p.state))
                if "G" not in clearance or clearance == p.state:
                    clearance = "".join("G" if c == "G" else "r" for c in p.state[:1]) + "r" * (len(p.state) - 1)
                rows.append(f'  <phase duration="4" state="{clearance}"/>')
                rows.append(f'  <phase duration="2" state="{"r" * len(p.state)}"/>')
        rows.append('</tlLogic>')
    _write(folder, "city.tll.xml", rows, "tlLogics")
    done = subprocess.run([str(SUMO_BIN / "netconvert"), "--sumo-net-file", "city.raw.net.xml",
                           "--tllogic-files", "city.tll.xml", "--no-warnings", "true",
                           "--output-file", "city.net.xml"], cwd=folder, capture_output=True, text=True)
    if done.returncode:
        raise RuntimeError(done.stderr)


def _routes(folder: Path, main_vph: float, side_vph: float) -> None:
    end = BEGIN_S + WINDOW_S
    flows = [("we", "w_101", "split_e", main_vph), ("ew", "e_split", "101_w", main_vph),
             ("n1s", "n1_101", "101_s1", side_vph), ("s1n", "s1_101", "101_n1", side_vph),
             ("n2s", "n2_202", "202_s2", side_vph), ("s2n", "s2_202", "202_n2", side_vph),
             ("n1e", "n1_101", "split_e", side_vph / 2), ("ws2", "w_101", "202_s2", side_vph / 2)]
    rows = ['<vType id="car" length="5" minGap="2.5" accel="2.6" decel="4.5" sigma="0.5"/>']
    rows += [f'<flow id="{i}" type="car" begin="{BEGIN_S}" end="{end}" from="{a}" to="{b}" '
             f'period="exp({v / 3600:.6f})" departLane="best"/>' for i, a, b, v in flows]
    _write(folder, "city.rou.xml", rows, "routes")


def build_crossings(folder: Path) -> Path:
    """A 2x2 grid of signalised junctions with sidewalks and pedestrian crossings, as netconvert
    guesses them for a city net (each program's states carry the crossings' signal heads after
    the vehicle links, and a pedestrian clearance step after each green), its vehicles and
    pedestrians from randomTrips with fixed seeds, and a five-line YAML; returns the YAML."""
    folder.mkdir(parents=True, exist_ok=True)
    tools = Path(sumo.SUMO_HOME) / "tools"
    done = subprocess.run([str(SUMO_BIN / "netgenerate"), "--grid", "--grid.number", "2", "--grid.length", "200",
                           "--grid.attach-length", "150", "--default.lanenumber", "2", "--tls.guess", "true",
                           "--sidewalks.guess", "true", "--crossings.guess", "true", "--walkingareas", "true",
                           "--seed", "1", "--no-warnings", "true", "-o", "x.net.xml"],
                          cwd=folder, capture_output=True, text=True)
    if done.returncode:
        raise RuntimeError(done.stderr)
    for options in (["-r", "x.rou.xml", "--validate", "-p", "2", "--seed", "3", "--fringe-factor", "10"],
                    ["-o", "x.ped.xml", "--pedestrians", "-p", "4", "--seed", "4", "--prefix", "p"]):
        done = subprocess.run([sys.executable, str(tools / "randomTrips.py"), "-n", "x.net.xml", "-e", str(WINDOW_S),
                               *options], cwd=folder, capture_output=True, text=True)
        if done.returncode:
            raise RuntimeError(done.stderr)
    path = folder / "x.yaml"
    path.write_text("network: {kind: sumo, net_file: x.net.xml, route_files: [x.rou.xml, x.ped.xml]}\n"
                    f"simulation: {{begin_s: 0, end_s: {WINDOW_S}}}\n")
    return path


def build_left_turns(folder: Path) -> Path:
    """Two signalised junctions on a road, each approach with a left-turn lane, as netconvert
    programs them with protected lefts (`--tls.left-green.time`): a through phase with the lefts
    permissive (g), then the lefts protected (G) while the opposing through ends, so the lefts are
    green in two consecutive phases; 2 s of all red after each protected left. Vehicles from
    randomTrips with a fixed seed, a five-line YAML; returns the YAML."""
    folder.mkdir(parents=True, exist_ok=True)
    tools = Path(sumo.SUMO_HOME) / "tools"
    done = subprocess.run([str(SUMO_BIN / "netgenerate"), "--grid", "--grid.x-number", "2", "--grid.y-number", "1",
                           "--grid.length", "250", "--grid.attach-length", "200", "--default.lanenumber", "2",
                           "--tls.guess", "true", "--turn-lanes", "1", "--turn-lanes.length", "60",
                           "--tls.left-green.time", "6", "--tls.allred.time", "2", "--seed", "1",
                           "--no-warnings", "true", "-o", "l.net.xml"], cwd=folder, capture_output=True, text=True)
    if done.returncode:
        raise RuntimeError(done.stderr)
    done = subprocess.run([sys.executable, str(tools / "randomTrips.py"), "-n", "l.net.xml", "-e", str(WINDOW_S),
                           "-p", "1.5", "--seed", "3", "--fringe-factor", "10", "--validate", "-r", "l.rou.xml"],
                          cwd=folder, capture_output=True, text=True)
    if done.returncode:
        raise RuntimeError(done.stderr)
    path = folder / "l.yaml"
    path.write_text("network: {kind: sumo, net_file: l.net.xml, route_files: [l.rou.xml]}\n"
                    f"simulation: {{begin_s: 0, end_s: {WINDOW_S}}}\n")
    return path


def city_yaml(folder: Path, extra: str = "") -> Path:
    """The shortest config for the net: three lines (plus `extra`)."""
    path = folder / "city.yaml"
    path.write_text("network:\n  kind: sumo\n  sumocfg: city.sumocfg\n" + extra)
    return path


if __name__ == "__main__":      # python tests/byo_nets.py DIR: build the net and its 3-line YAML in DIR
    target = Path(sys.argv[1] if len(sys.argv) > 1 else "city")
    build_city(target)
    print(city_yaml(target))
