"""Simulation core speed against a bare libsumo stepping loop, measured side by side.

    python bench/sim_speed.py [--duration S] [--repeats N] [--scenario peak]

Both runs use the same network, the same route file and the same SUMO options. The core runs
the fixed-time controller through the executors, a DetectorFrame built (its detectors read)
whenever one is read (a due decision's); the bare loop only calls simulationStep while SUMO runs
the same fixed-time plan (greens, intergreens, offsets) as its own static programs, so both move
the same traffic, once without detectors and once with the core's detectors in the net (what
SUMO itself spends on them). Runs alternate (core, bare, bare with detectors, core, ...) so
machine load hits them alike; the ratios are core speed / bare speed (target >= 0.9) and core /
bare with the same detectors. Each run is timed from start to close: the core's includes
writing its route and detector files and reading the metrics from SUMO's tripinfo at close,
the bare loop's route file is written before its timing starts; the CPU time each spent outside
its stepping loop is printed too.
"""
from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import libsumo

from sim_node.closed_loop import run_closed_loop
from sim_node.config import load_config
from sim_node.demand import scenario_demand, write_routes
from sim_node.fixed_time import start_plan
from sim_node.network import SUMO_BIN, load_network
from sim_node.simulation import Simulation, SimulationOptions, write_detectors
from tsc_ros.decision import make_controller


def _clock() -> tuple[float, float]:
    return time.perf_counter(), time.process_time()


def _speed(duration_s: int, start: tuple[float, float]) -> tuple[float, float]:
    """(sim-s per wall-s, sim-s per CPU-s of this process)."""
    wall, cpu = _clock()
    return duration_s / (wall - start[0]), duration_s / (cpu - start[1])


def core_run(network, demand, plan, seed: int):
    """(speeds, vehicles at the end, CPU s outside the stepping loop: start-up and close)."""
    controllers = {i: make_controller("fixed", network.layouts[i], plan) for i in network.layouts}
    start = _clock()
    sim = Simulation(network, demand, SimulationOptions(seed=seed, start=plan.starts))
    outside = time.process_time() - start[1]
    run_closed_loop(sim, controllers, network.layouts)
    vehicles = libsumo.vehicle.getIDCount()
    closing = time.process_time()
    sim.close()       # SUMO writes the tripinfo, the core reads the metrics from it
    return _speed(demand.duration_s, start), vehicles, outside + time.process_time() - closing


def static_programs(network, plan, path: Path) -> Path:
    """The fixed-time plan as SUMO static programs."""
    rows = ["<additional>"]
    for ident, layout in network.layouts.items():
        start = plan.starts[ident]
        rows.append(f'  <tlLogic id="{ident}" type="static" programID="bench" offset="{start.offset_s}">')
        for k, phase in enumerate(layout.phases):
            rows.append(f'    <phase duration="{start.greens_s[k]}" state="{phase.green_state}"/>')
            for step in phase.transition:
                rows.append(f'    <phase duration="{step.duration_s}" state="{step.state}"/>')
        rows.append("  </tlLogic>")
    path.write_text("\n".join(rows + ["</additional>"]) + "\n")
    return path


def bare_run(network, demand, plan, seed: int, detectors: bool = False) -> float:
    work = Path(tempfile.mkdtemp(prefix="bench-bare-"))
    routes = write_routes(network, demand, work / "routes.rou.xml")
    additional = [str(static_programs(network, plan, work / "programs.add.xml"))]
    if detectors:
        additional.append(str(write_detectors(network, network.config.detectors.range_m, work / "detectors.add.xml")))
    start = _clock()
    libsumo.start([str(SUMO_BIN / "sumo"), "--net-file", str(network.net_file), "--route-files", str(routes),
                   "--additional-files", ",".join(additional),
                   "--step-length", "1", "--begin", "0", "--end", str(demand.duration_s), "--seed", str(seed),
                   "--time-to-teleport", "-1", "--tripinfo-output", str(work / "tripinfo.xml"),
                   "--tripinfo-output.write-unfinished", "true", "--tripinfo-output.write-undeparted", "true",
                   "--no-step-log", "true", "--no-warnings", "true", "--duration-log.disable", "true",
                   "--collision.action", "warn"])
    outside = time.process_time() - start[1]
    for _ in range(demand.duration_s):
        libsumo.simulationStep()
    vehicles = libsumo.vehicle.getIDCount()
    closing = time.process_time()
    libsumo.close()
    return _speed(demand.duration_s, start), vehicles, outside + time.process_time() - closing


def scenario_bench(doc: str, duration_s: int, extra: tuple = ()):
    """The options of a bench over one scenario's fixed-time plan (--config, --scenario,
    --duration, --repeats, and the bench's own `extra`: (names, keywords) of add_argument),
    parsed, and what they name: (args, cfg, network, demand, plan)."""
    ap = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    ap.add_argument("--config", default="corridor.yaml")
    ap.add_argument("--scenario", default="peak")
    ap.add_argument("--duration", type=int, default=duration_s)
    ap.add_argument("--repeats", type=int, default=3)
    for names, keywords in extra:
        ap.add_argument(*names, **keywords)
    args = ap.parse_args()
    cfg = load_config(args.config)
    network = load_network(cfg)
    demand = scenario_demand(cfg, network, args.scenario, duration_s=args.duration, seed=0)
    return args, cfg, network, demand, start_plan(network, args.scenario)


def main() -> None:
    args, cfg, network, demand, plan = scenario_bench(__doc__, 1800)
    core, bare, bare_det, vehicles = [], [], [], []
    outside = {"core": [], "bare": [], "bare with detectors": []}
    for k in range(args.repeats):
        speed, n_core, cpu = core_run(network, demand, plan, seed=k)
        core.append(speed)
        outside["core"].append(cpu)
        speed, n_bare, cpu = bare_run(network, demand, plan, seed=k)
        bare.append(speed)
        outside["bare"].append(cpu)
        speed, n_det, cpu = bare_run(network, demand, plan, seed=k, detectors=True)
        bare_det.append(speed)
        outside["bare with detectors"].append(cpu)
        vehicles.append((n_core, n_bare, n_det))
    print(f"scenario {args.scenario}, {args.duration} simulated s, {args.repeats} alternating repeats")
    for k, unit in ((0, "wall"), (1, "CPU")):
        c = [x[k] for x in core]
        b = [x[k] for x in bare]
        d = [x[k] for x in bare_det]
        print(f"sim-s per {unit}-s  core (fixed-time, detectors, frames):  median {statistics.median(c):6.0f}  "
              f"runs {[round(x) for x in c]}")
        print(f"sim-s per {unit}-s  bare libsumo stepping loop:            median {statistics.median(b):6.0f}  "
              f"runs {[round(x) for x in b]}")
        print(f"sim-s per {unit}-s  bare loop with the core's detectors:   median {statistics.median(d):6.0f}  "
              f"runs {[round(x) for x in d]}")
        print(f"ratio core/bare ({unit}), median of the paired runs: "
              f"{statistics.median([x / y for x, y in zip(c, b)]):.3f}  (target >= 0.9)")
        print(f"ratio core/bare with detectors ({unit}), median of the paired runs: "
              f"{statistics.median([x / y for x, y in zip(c, d)]):.3f}")
    print("CPU s outside the stepping loop per run (start-up, close; the core's close reads the tripinfo "
          "metrics), median: " + ", ".join(f"{name} {statistics.median(v):.3f}" for name, v in outside.items()))
    print(f"vehicles in the network at the end (core, bare, bare with detectors) per repeat: {vehicles}")


if __name__ == "__main__":
    main()
