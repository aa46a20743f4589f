"""What the wire path costs: a detector frame serialized (the sim node) and read back (every
controller that reads it), and a plan serialized (a controller) and read back (the sim node),
each with the codec's readers and writers against the slower ways they replace.

    python bench/codec_speed.py [--config corridor.yaml] [--seconds 120] [--repeats 5]

The frames are every intersection's of `--seconds` simulated seconds of the config's first
scenario; the plans, one per frame, as a controller would answer it. Per repeat, alternating:
`serialize_detector_frame` of every frame; `deserialize_detector_frame` of every serialized
one as it runs (`ros_cdr.read_single_status`: the keys compared as bytes, never decoded), then
with that turned off (the KeyValues in one pass of bytes operations, `_tail_strings`), then
with both off (every string read one at a time, what rclpy's bytes with unzeroed padding take);
plans through `serialize_green_plan` / `deserialize_green_plan` and through rclpy's messages
(`serialize_message(encode_green_plan(p))`, `decode_green_plan(deserialize_message(...))`).
Printed: microseconds per message (median over repeats) and the paired ratios.
"""
from __future__ import annotations

import argparse
import statistics
import time

from diagnostic_msgs.msg import DiagnosticArray
from rclpy.serialization import deserialize_message, serialize_message

from msgs_py import ros_cdr, ros_codec
from msgs_py.messages import GreenPlan
from msgs_py.ros_codec import (decode_green_plan, deserialize_detector_frame, deserialize_green_plan,
                               encode_green_plan, serialize_detector_frame, serialize_green_plan)
from sim_node.config import load_config
from sim_node.demand import scenario_demand
from sim_node.network import load_network
from sim_node.simulation import Simulation, SimulationOptions


def per_item_us(work, items) -> float:
    began = time.perf_counter()
    for item in items:
        work(item)
    return (time.perf_counter() - began) / len(items) * 1e6


def ratio(times: dict, a: str, b: str) -> float:
    return statistics.median(x / y for x, y in zip(times[a], times[b]))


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
    plans = [GreenPlan(f.intersection, f.stamp_s, f.decision_id, f.next_phase_index,
                       f.green_s[f.next_phase_index] + 2.0, 2.0, "rl:corridor_mappo_scratch") for f in frames]
    data = [serialize_detector_frame(f) for f in frames]
    plan_data = [serialize_green_plan(p) for p in plans]
    rclpy_plan_data = [serialize_message(encode_green_plan(p)) for p in plans]
    single, bulk = ros_codec.read_single_status, ros_cdr._tail_strings
    if [deserialize_detector_frame(d) for d in data] != frames:
        raise SystemExit("frames do not read back as they were written")
    if [deserialize_green_plan(d) for d in plan_data] != plans:
        raise SystemExit("plans do not read back as they were written")
    times = {k: [] for k in ("serialize", "keys as bytes", "bulk", "string by string",
                             "plan out", "plan out rclpy", "plan in", "plan in rclpy")}
    for _ in range(args.repeats):
        times["serialize"].append(per_item_us(serialize_detector_frame, frames))
        times["keys as bytes"].append(per_item_us(deserialize_detector_frame, data))
        try:
            ros_codec.read_single_status = lambda _: None
            times["bulk"].append(per_item_us(deserialize_detector_frame, data))
            ros_cdr._tail_strings = lambda *_: None
            times["string by string"].append(per_item_us(deserialize_detector_frame, data))
        finally:
            ros_codec.read_single_status, ros_cdr._tail_strings = single, bulk
        times["plan out"].append(per_item_us(serialize_green_plan, plans))
        times["plan out rclpy"].append(per_item_us(lambda p: serialize_message(encode_green_plan(p)), plans))
        times["plan in"].append(per_item_us(deserialize_green_plan, plan_data))
        times["plan in rclpy"].append(per_item_us(
            lambda d: decode_green_plan(deserialize_message(d, DiagnosticArray)), rclpy_plan_data))
    median = {k: statistics.median(v) for k, v in times.items()}
    print(f"{cfg.name}: {len(frames)} frames and as many plans ({args.seconds} simulated s), "
          f"{args.repeats} alternating repeats; microseconds per message (median)")
    print(f"serialize_detector_frame                          {median['serialize']:7.1f}")
    for name in ("keys as bytes", "bulk", "string by string"):
        print(f"deserialize_detector_frame, {name:<21} {median[name]:7.1f}")
    print(f"serialize_green_plan                              {median['plan out']:7.1f}   "
          f"rclpy's message and serialize_message {median['plan out rclpy']:7.1f}")
    print(f"deserialize_green_plan                            {median['plan in']:7.1f}   "
          f"deserialize_message and decode        {median['plan in rclpy']:7.1f}")
    print("paired ratios (median of the repeats): frame read, keys as bytes / bulk "
          f"{ratio(times, 'keys as bytes', 'bulk'):.2f}, bulk / string by string "
          f"{ratio(times, 'bulk', 'string by string'):.2f}; plan out ours / rclpy "
          f"{ratio(times, 'plan out', 'plan out rclpy'):.2f}, plan in ours / rclpy "
          f"{ratio(times, 'plan in', 'plan in rclpy'):.2f}")


if __name__ == "__main__":
    main()
