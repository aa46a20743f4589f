"""What a detector frame costs on the wire path: serializing it (the sim node), reading it back
(every controller that reads it), with msgs_py.ros_cdr's bulk reader and string by string.

    python bench/codec_speed.py [--config corridor.yaml] [--seconds 120] [--repeats 5]

The frames are every intersection's of `--seconds` simulated seconds of the config's first
scenario. Per repeat, alternating: `serialize_detector_frame` of every frame, then
`deserialize_detector_frame` of every serialized one with the bulk reader (`_tail_strings`:
the KeyValues of the message's last status in one pass of bytes operations), then the same with
the bulk reader turned off (every string read one at a time, what rclpy's bytes with unzeroed
padding take). Printed: microseconds per frame (median over repeats) and the paired ratio bulk /
string by string.
"""
from __future__ import annotations

import argparse
import statistics
import time

from msgs_py import ros_cdr
from msgs_py.ros_codec import deserialize_detector_frame, serialize_detector_frame
from sim_node.config import load_config
from sim_node.demand import scenario_demand
from sim_node.network import load_network
from sim_node.simulation import Simulation, SimulationOptions


def per_frame_us(work, items) -> float:
    began = time.perf_counter()
    for item in items:
        work(item)
    return (time.perf_counter() - began) / len(items) * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="corridor.yaml")
    ap.add_argument("--seconds", type=int, default=120)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    cfg = load_config(args.config)
    network = load_network(cfg)
    demand = scenario_demand(cfg, network, cfg.default_scenario, duration_s=args.seconds, seed=0)
    frames = []
    with Simulation(network, demand, SimulationOptions(seed=0)) as sim:
        frames += sim.observe().values()
        while not sim.done:
            frames += sim.advance().values()
    data = [serialize_detector_frame(f) for f in frames]
    bulk = ros_cdr._tail_strings
    if [deserialize_detector_frame(d) for d in data] != frames:
        raise SystemExit("frames do not read back as they were written")
    times = {"serialize": [], "bulk": [], "string by string": []}
    for _ in range(args.repeats):
        times["serialize"].append(per_frame_us(serialize_detector_frame, frames))
        times["bulk"].append(per_frame_us(deserialize_detector_frame, data))
        ros_cdr._tail_strings = lambda *_: None
        try:
            times["string by string"].append(per_frame_us(deserialize_detector_frame, data))
        finally:
            ros_cdr._tail_strings = bulk
    print(f"{cfg.name}: {len(frames)} frames ({args.seconds} simulated s), {args.repeats} alternating repeats")
    print(f"serialize_detector_frame                      {statistics.median(times['serialize']):7.1f} us per frame")
    for name in ("bulk", "string by string"):
        print(f"deserialize_detector_frame, {name:<17} {statistics.median(times[name]):7.1f} us per frame")
    ratio = statistics.median(a / b for a, b in zip(times["bulk"], times["string by string"]))
    print(f"bulk / string by string (median of the paired repeats): {ratio:.2f}")


if __name__ == "__main__":
    main()
