"""The benchmark's networks, none of them the corridor: SUMO's own game nets, netgenerate grids,
spiders and random nets at a light and a near-saturated load, a net with protected lefts and
pedestrian crossings, and one whose lefts stay green across two phases.

    python -m trainer.benchmark_nets [--nets NAME,...] [--out DIR]     build them, print their signals
    python -m trainer.benchmark_nets --calibrate grid,spider,random [--out DIR]

Every net is built from fixed seeds into `DIR/<name>-<recipe hash>/` with a YAML beside it; a
folder that exists is reused. `--calibrate FAMILY` runs the net's own fixed programs over a
ladder of randomTrips periods (SUMO seeds 200-201, never an evaluation, selection or training
seed) and prints, per period, AD, backlog and gridlock: the `saturated` load is the shortest
period whose fixed run neither gridlocks nor leaves more than 2 % of the trips unstarted.
"""
from __future__ import annotations

import argparse
import contextlib
import hashlib
import io
import json
import shutil
import subprocess
import sys
import tempfile
import xml.etree.ElementTree as ET
from dataclasses import asdict, dataclass
from pathlib import Path

import sumo

from sim_node.config import ConfigError, load_config
from sim_node.network import SUMO_BIN, load_network

GAME = Path(sumo.SUMO_HOME) / "tools" / "game"
RANDOM_TRIPS = Path(sumo.SUMO_HOME) / "tools" / "randomTrips.py"
WINDOW_S = 1800              # of the generated nets' trips
TRIPS_SEED = 3
LIGHT_FACTOR = 3.0           # the light load: a third of the near-saturated demand (period x 3)
CALIBRATION_SEEDS = (200, 201)
CALIBRATION_PERIODS = (2.0, 1.6, 1.3, 1.1, 0.9, 0.75, 0.6, 0.5, 0.4, 0.32, 0.25, 0.2, 0.16, 0.12)
MAX_BACKLOG_SHARE = 0.02
# the game's additional file of outputs (tlsstate.xml, netstate.xml) every training episode would write
GAME_OUTPUTS = "input_additional.add.xml"


@dataclass(frozen=True)
class BenchNet:
    name: str
    about: str                               # how it is built and loaded, in words
    load: str                                # light | saturated | the game's own
    game: str = ""                           # a SUMO game net: its .sumocfg name in tools/game
    netgenerate: tuple[str, ...] = ()
    period_s: float = 0.0                    # randomTrips' period of vehicle trips (s between departures)
    trips: tuple[str, ...] = ()              # further randomTrips options of the vehicle trips
    pedestrian_period_s: float = 0.0         # 0: no pedestrians

    def key(self) -> str:
        """Of the recipe and the SUMO that builds it: a changed recipe is a new folder."""
        text = json.dumps(asdict(self), sort_keys=True) + (SUMO_BIN / "netgenerate").resolve().as_posix()
        version = subprocess.run([str(SUMO_BIN / "sumo"), "--version"], capture_output=True, text=True).stdout
        return hashlib.sha256((text + version.split("\n")[0]).encode()).hexdigest()[:10]


_GRID = ("--grid", "--grid.number", "3", "--grid.length", "200", "--grid.attach-length", "150",
         "--default.lanenumber", "2", "--tls.guess", "true", "--tls.default-type", "static", "--seed", "1")
_SPIDER = ("--spider", "--spider.arm-number", "5", "--spider.circle-number", "3", "--spider.space-radius", "150",
           "--default.lanenumber", "2", "--tls.guess", "true", "--tls.default-type", "static", "--seed", "2")
_RANDOM = ("--rand", "--rand.iterations", "40", "--rand.min-distance", "120", "--default.lanenumber", "2",
           "--default-junction-type", "traffic_light", "--tls.guess", "true", "--tls.default-type", "static",
           "--seed", "7")
_LEFTS_CROSSINGS = ("--grid", "--grid.number", "2", "--grid.length", "250", "--grid.attach-length", "150",
                    "--default.lanenumber", "2", "--turn-lanes", "1", "--turn-lanes.length", "60",
                    "--tls.guess", "true", "--tls.default-type", "static", "--tls.left-green.time", "6",
                    "--sidewalks.guess", "true", "--crossings.guess", "true", "--walkingareas", "true", "--seed", "1")
# tests/byo_nets.build_left_turns' recipe: lefts permissive (g) with the through, then protected (G)
_LEFT_TURNS = ("--grid", "--grid.x-number", "2", "--grid.y-number", "1", "--grid.length", "250",
               "--grid.attach-length", "200", "--default.lanenumber", "2", "--tls.guess", "true",
               "--turn-lanes", "1", "--turn-lanes.length", "60", "--tls.left-green.time", "6",
               "--tls.allred.time", "2", "--seed", "1")
_FRINGE = ("--fringe-factor", "10")

# near-saturated periods from `python -m trainer.benchmark_nets --calibrate ...` (docs/benchmark.md)
SATURATED_PERIOD_S = {"grid": 0.5, "spider": 0.9, "random": 2.0, "lefts-crossings": 0.75, "left-turns": 1.1}

_GENERATED = {
    "grid": ("netgenerate 3x3 grid, 200-m blocks, 2 lanes, guessed static programs with yellow", _GRID, _FRINGE),
    "spider": ("netgenerate spider, 5 arms x 3 circles, 2 lanes, guessed static programs with yellow", _SPIDER,
               ("--fringe-factor", "5")),
    "random": ("netgenerate random net (40 iterations), every junction a guessed traffic light; the one-green "
               "ones run their own programs", _RANDOM, ()),
    "lefts-crossings": ("netgenerate 2x2 grid, a left-turn lane per approach, protected lefts "
                        "(--tls.left-green.time 6), sidewalks and guessed pedestrian crossings, pedestrians",
                        _LEFTS_CROSSINGS, _FRINGE),
    "left-turns": ("netgenerate 2x1 road of two signals with left-turn lanes whose lefts stay green from the "
                   "through phase into the protected-left phase (tests/byo_nets.build_left_turns' recipe)",
                   _LEFT_TURNS, _FRINGE),
}


def _suite() -> dict[str, BenchNet]:
    nets = [BenchNet("fkk_in", "SUMO's game net fkk_in (Ingolstadt): its .sumocfg, without the game's output file",
                     "the game's own", game="fkk_in"),
            BenchNet("A10KW", "SUMO's game net A10KW (a motorway junction, OSM)", "the game's own", game="A10KW"),
            BenchNet("grid6", "SUMO's game net grid6", "the game's own", game="grid6")]
    for family in ("grid", "spider", "random"):
        about, args, trips = _GENERATED[family]
        period = SATURATED_PERIOD_S[family]
        nets.append(BenchNet(f"{family}-light", about, "light", netgenerate=args, period_s=period * LIGHT_FACTOR,
                             trips=trips))
        nets.append(BenchNet(f"{family}-saturated", about, "saturated", netgenerate=args, period_s=period,
                             trips=trips))
    for family, pedestrians in (("lefts-crossings", 4.0), ("left-turns", 0.0)):
        about, args, trips = _GENERATED[family]
        nets.append(BenchNet(family, about, "saturated", netgenerate=args, period_s=SATURATED_PERIOD_S[family],
                             trips=trips, pedestrian_period_s=pedestrians))
    return {n.name: n for n in nets}


SUITE = _suite()


def _run(command: list[str], cwd: Path) -> None:
    done = subprocess.run(command, cwd=cwd, capture_output=True, text=True)
    if done.returncode:
        raise RuntimeError(f"{' '.join(command)} (in {cwd}): {done.stderr.strip() or done.stdout.strip()}")


def _build_game(net: BenchNet, folder: Path) -> Path:
    source = GAME / f"{net.game}.sumocfg"
    tree = ET.parse(source)
    for element in tree.iter():
        if element.tag == "additional-files":
            files = [f for f in element.get("value", "").split(",") if f.strip() and f.strip() != GAME_OUTPUTS]
            element.set("value", ",".join(files))
    shutil.copytree(GAME / net.game, folder / net.game)
    tree.write(folder / f"{net.game}.sumocfg")
    path = folder / "net.yaml"
    path.write_text(f"network:\n  kind: sumo\n  sumocfg: {net.game}.sumocfg\n")
    return path


def _build_generated(net: BenchNet, folder: Path) -> Path:
    _run([str(SUMO_BIN / "netgenerate"), *net.netgenerate, "--no-warnings", "true", "-o", "net.net.xml"], folder)
    _run([sys.executable, str(RANDOM_TRIPS), "-n", "net.net.xml", "-e", str(WINDOW_S), "-p", f"{net.period_s:g}",
          "--seed", str(TRIPS_SEED), "--validate", "-r", "trips.rou.xml", *net.trips], folder)
    routes = ["trips.rou.xml"]
    if net.pedestrian_period_s:
        _run([sys.executable, str(RANDOM_TRIPS), "-n", "net.net.xml", "-e", str(WINDOW_S), "--pedestrians",
              "-p", f"{net.pedestrian_period_s:g}", "--seed", str(TRIPS_SEED + 1), "--prefix", "p",
              "-o", "walks.rou.xml"], folder)
        routes.append("walks.rou.xml")
    for leftover in folder.glob("*.trips.xml"):      # randomTrips' intermediate trips, the routes are what runs
        leftover.unlink()
    path = folder / "net.yaml"
    path.write_text(f"network: {{kind: sumo, net_file: net.net.xml, route_files: [{', '.join(routes)}]}}\n"
                    f"simulation: {{begin_s: 0, end_s: {WINDOW_S}}}\n")
    return path


def build(net: BenchNet, cache: Path) -> Path:
    """The net's YAML in `cache`, built unless its folder exists (written whole or not at all)."""
    folder = cache / f"{net.name}-{net.key()}"
    if (folder / "net.yaml").is_file():
        return folder / "net.yaml"
    cache.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{net.name}-", dir=cache))
    try:
        (_build_game if net.game else _build_generated)(net, staging)
        staging.rename(folder)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return folder / "net.yaml"


def describe(yaml_path: Path) -> dict:
    """What the benchmark reports of a net: controlled and uncontrolled signals, its window."""
    cfg = load_config(yaml_path)
    network = load_network(cfg)
    _, duration = cfg.window(cfg.scenario(None))
    return {"controlled": len(network.layouts), "uncontrolled": len(cfg.uncontrolled),
            "green_phases": {tl: len(layout.phases) for tl, layout in network.layouts.items()},
            "window_s": duration}


def calibrate(family: str, cache: Path, periods: tuple[float, ...] = CALIBRATION_PERIODS) -> list[dict]:
    """The fixed programs' run at each period (heaviest last), until one gridlocks or backs up."""
    from trainer.evaluate import main as evaluate_main
    about, args, trips = _GENERATED[family]
    rows = []
    for period in periods:
        net = BenchNet(f"calibrate-{family}-{period:g}", about, "calibration", netgenerate=args, period_s=period,
                       trips=trips, pedestrian_period_s=4.0 if family == "lefts-crossings" else 0.0)
        yaml_path = build(net, cache)
        out = yaml_path.parent / "fixed.json"
        with contextlib.redirect_stdout(io.StringIO()):
            code = evaluate_main([str(yaml_path), "--controller", "fixed", "--seeds", str(len(CALIBRATION_SEEDS)),
                                  "--seed-base", str(CALIBRATION_SEEDS[0]), "--workers", "1", "--json", str(out)])
        if code:
            raise RuntimeError(f"calibrating {family} at period {period:g}: trainer.evaluate exited {code}")
        result = json.loads(out.read_text())
        due = result["completed"] + result["unfinished"] + result["backlog"]
        row = {"period_s": period, "due": due, "ad_s": result["ad_s"], "att_s": result["att_s"],
               "backlog": result["backlog"], "gridlocked_seeds": result["gridlocked_seeds"]}
        row["ok"] = row["gridlocked_seeds"] == 0 and row["backlog"] <= MAX_BACKLOG_SHARE * due
        rows.append(row)
        print(f"{family:<16} period {period:>5g} s  due {due:>7.1f}  AD {row['ad_s']:7.1f} s  ATT {row['att_s']:7.1f} s"
              f"  backlog {row['backlog']:7.1f}  gridlock {row['gridlocked_seeds']}/{len(CALIBRATION_SEEDS)}"
              f"  {'ok' if row['ok'] else 'over'}", flush=True)
        if not row["ok"]:
            break
    return rows


def suite_nets(names: str | None) -> list[BenchNet]:
    """The nets `--nets` names (None: the whole suite), or a ConfigError naming the first unknown."""
    if names is None:
        return list(SUITE.values())
    chosen = [n.strip() for n in names.split(",") if n.strip()]
    if not chosen:
        raise ConfigError(f"--nets {names!r}: names no net (have {', '.join(SUITE)})")
    for name in chosen:
        if name not in SUITE:
            raise ConfigError(f"--nets {name!r}: not a net of the suite (have {', '.join(SUITE)})")
    return [SUITE[n] for n in dict.fromkeys(chosen)]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m trainer.benchmark_nets", description=__doc__.split("\n\n")[0])
    ap.add_argument("--nets", default=None, metavar="NAME,...", help=f"default: all ({', '.join(SUITE)})")
    ap.add_argument("--out", default="runs/benchmark/nets", metavar="DIR")
    ap.add_argument("--calibrate", default=None, metavar="FAMILY,...", help=f"of {', '.join(_GENERATED)}")
    args = ap.parse_args(argv)
    cache = Path(args.out)
    try:
        if args.calibrate:
            families = [f.strip() for f in args.calibrate.split(",") if f.strip()]
            for family in families:
                if family not in _GENERATED:
                    raise ConfigError(f"--calibrate {family!r}: not a generated family (have {', '.join(_GENERATED)})")
            for family in families:
                rows = calibrate(family, cache / "calibration")
                fits = [r["period_s"] for r in rows if r["ok"]]
                print(f"{family}: near saturation at period {fits[-1]:g} s" if fits else
                      f"{family}: even period {rows[0]['period_s']:g} s is over capacity", flush=True)
            return 0
        for net in suite_nets(args.nets):
            path = build(net, cache)
            d = describe(path)
            print(f"{net.name:<20} {d['controlled']:>3} controlled, {d['uncontrolled']:>3} uncontrolled, "
                  f"{d['window_s']} s  {path}")
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
