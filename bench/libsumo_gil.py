"""Whether a Python thread runs while libsumo simulates: the reason lockstep takes plans between
two simulated seconds, not during one; and whether it would through libsumo's C++ entry point.

    python bench/libsumo_gil.py [--config corridor.yaml] [--seconds 600] [--repeats 3]

A second thread counts in a tight loop while the main thread makes one call that simulates
`--seconds` seconds of the config's peak scenario, and then while it sleeps for as long as that
call took. A call that released the GIL would let the counter run during it as fast as it runs
during the sleep; printed: the counts per wall second in both, and their ratio. Two calls,
alternating per repeat: libsumo's `simulationStep` (SWIG's wrapper, what the core calls), and
the same C++ function, `libsumo::Simulation::step(double)`, called through ctypes, which
releases the GIL for the call (the symbol is exported by libsumo's extension module). Both runs
of a repeat simulate the same traffic with the same seed: the vehicles in the network at the
end and those arrived during the call are printed for each, and must match.
(The sim node's plan callbacks are Python run by the executor; if none can run while SUMO
steps, a plan that arrives meanwhile waits for the step's end: the `take` stage of docs/ros.md,
"Where the latency goes". Through ctypes a C++ exception thrown by the step, a SUMO error
mid-run, would end the process instead of raising: the core does not call it so.)
"""
from __future__ import annotations

import argparse
import ctypes
import statistics
import tempfile
import threading
import time
from pathlib import Path

import libsumo

from sim_node.config import load_config
from sim_node.demand import scenario_demand, write_routes
from sim_node.network import SUMO_BIN, load_network


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="corridor.yaml")
    ap.add_argument("--seconds", type=int, default=600, help="simulated seconds in the one call")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    cfg = load_config(args.config)
    network = load_network(cfg)
    demand = scenario_demand(cfg, network, cfg.default_scenario, duration_s=args.seconds, seed=0)
    routes = write_routes(network, demand, Path(tempfile.mkdtemp(prefix="bench-gil-")) / "routes.rou.xml")
    count, stop = [0], threading.Event()
    native = ctypes.CDLL(libsumo._libsumo.__file__)._ZN7libsumo10Simulation4stepEd   # the loaded module
    native.argtypes, native.restype = [ctypes.c_double], None
    calls = {"simulationStep (SWIG)": libsumo.simulationStep, "C++ step through ctypes": native}

    def spin() -> None:
        while not stop.is_set():
            count[0] += 1

    during = {name: [] for name in calls}
    idle = {name: [] for name in calls}
    traffic = {name: [] for name in calls}
    for _ in range(args.repeats):
        for name, call in calls.items():
            libsumo.start([str(SUMO_BIN / "sumo"), "--net-file", str(network.net_file), "--route-files", str(routes),
                           "--seed", "0", "--no-step-log", "true", "--no-warnings", "true",
                           "--duration-log.disable", "true"])
            stop.clear()
            thread = threading.Thread(target=spin)
            thread.start()
            time.sleep(0.05)
            before, began = count[0], time.perf_counter()
            call(float(args.seconds))
            call_s = time.perf_counter() - began
            during[name].append((count[0] - before) / call_s)
            before, began = count[0], time.perf_counter()
            time.sleep(call_s)
            idle[name].append((count[0] - before) / (time.perf_counter() - began))
            stop.set()
            thread.join()
            traffic[name].append((libsumo.vehicle.getIDCount(), libsumo.simulation.getArrivedNumber()))
            libsumo.close()
    print(f"{args.config}: one call of {args.seconds} simulated s each, {args.repeats} alternating repeats; "
          "a counter thread's counts per wall s")
    for name in calls:
        d, i = statistics.median(during[name]), statistics.median(idle[name])
        print(f"{name:<24} while SUMO steps {d:12.0f}, while main sleeps {i:12.0f}: ratio {d / i:.4f} "
              f"({'the GIL is held while SUMO steps' if d / i < 0.1 else 'Python runs during the step'}); "
              f"vehicles in the network at the end, arrived during the call: {traffic[name]}")
    if len({tuple(v) for v in traffic.values()}) != 1:
        raise SystemExit("the two calls simulated different traffic")


if __name__ == "__main__":
    main()
