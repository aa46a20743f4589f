"""Whether a Python thread runs while libsumo simulates: the reason lockstep takes plans between
two simulated seconds, not during one.

    python bench/libsumo_gil.py [--config corridor.yaml] [--seconds 600] [--repeats 3]

A second thread counts in a tight loop while the main thread makes one `simulationStep` call
that simulates `--seconds` seconds of the config's peak scenario, and then while it sleeps for
as long as that call took. A call that released the GIL would let the counter run during it as
fast as it runs during the sleep; printed: the counts per wall second in both, and their ratio.
(The sim node's plan callbacks are Python run by the executor; if none can run while SUMO
steps, a plan that arrives meanwhile waits for the step's end: the `take` stage of docs/ros.md,
"Where the latency goes".)
"""
from __future__ import annotations

import argparse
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

    def spin() -> None:
        while not stop.is_set():
            count[0] += 1

    during, idle = [], []
    for _ in range(args.repeats):
        libsumo.start([str(SUMO_BIN / "sumo"), "--net-file", str(network.net_file), "--route-files", str(routes),
                       "--no-step-log", "true", "--no-warnings", "true", "--duration-log.disable", "true"])
        stop.clear()
        thread = threading.Thread(target=spin)
        thread.start()
        time.sleep(0.05)
        before, began = count[0], time.perf_counter()
        libsumo.simulationStep(float(args.seconds))
        call_s = time.perf_counter() - began
        during.append((count[0] - before) / call_s)
        before, began = count[0], time.perf_counter()
        time.sleep(call_s)
        idle.append((count[0] - before) / (time.perf_counter() - began))
        stop.set()
        thread.join()
        libsumo.close()
    d, i = statistics.median(during), statistics.median(idle)
    print(f"{args.config}: one simulationStep call of {args.seconds} simulated s, {args.repeats} repeats")
    print(f"counter thread while SUMO steps : {d:12.0f} counts per wall s  (runs {[round(x) for x in during]})")
    print(f"counter thread while main sleeps: {i:12.0f} counts per wall s  (runs {[round(x) for x in idle]})")
    print(f"ratio {d / i:.4f}: {'libsumo holds the GIL while it steps' if d / i < 0.1 else 'Python runs during the step'}")


if __name__ == "__main__":
    main()
