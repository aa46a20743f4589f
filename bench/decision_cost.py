"""What one decision costs a controller node's Python, warm and from cold caches, per controller.

    python bench/decision_cost.py [--config corridor.yaml] [--duration S] [--repeats N]
        [--controllers fixed,maxpressure,rl] [--evict-mb 64]

A controller node's answer to a decision is: decode its own frame (`deserialize_detector_frame`,
what its raw subscriptions hand it) and, when the controller reads them, its watched
intersections' frames of that second, the controller's `plan`, and the plan's bytes
(`serialize_green_plan`). This bench replays that work
in one process, without ROS, on the decisions of an offline run (peak, seed 0, `--duration`
simulated s, the controller itself answering, with the local actuation rl was trained with), so
it is the node's own work and nothing of DDS or of the executor. Each repeat times every
decision twice, alternating: warm (the decisions back to back, as a benchmark loop runs them)
and cold (`--evict-mb` of memory written before each decision, so code and data come from RAM
again, as in a node that sleeps between decisions while other processes run). Printed per
controller: median and p99 microseconds per decision, warm and cold, and the median of the
repeats' cold / warm ratios.
"""
from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Mapping

import numpy as np

from msgs_py.ros_codec import deserialize_detector_frame, serialize_detector_frame, serialize_green_plan
from sim_node.closed_loop import run_closed_loop
from sim_node.config import load_config, resolve_policy_dir
from sim_node.episode import EpisodeSpec, prepare_episode
from sim_node.episode import episode_controllers
from sim_node.network import load_network
from sim_node.simulation import Simulation
from tsc_ros.decision import watched
from tsc_ros.plans import run_actuation
from tsc_ros.rl_decision import load_policy_for


def decisions_of(config: str, kind: str, duration_s: int) -> tuple[dict, list]:
    """The controllers of an offline `kind` run and, per due decision, the intersection and the
    (intersection, serialized frame) pairs its node holds: its own first, then its watched ones
    in order."""
    trained = load_policy_for(load_network(load_config(config)), resolve_policy_dir(None)).actuation if kind == "rl" else ()
    episode = prepare_episode(EpisodeSpec(config, kind, "peak", 0, duration_s,
                                          actuation=run_actuation(kind, None, trained)))
    controllers, layouts = episode_controllers(episode), episode.network.layouts
    cases = []
    with Simulation(episode.network, episode.demand, episode.options) as sim:
        def observe(frames) -> None:
            if sim.done:          # the run ends: nobody answers these
                return
            for ident in layouts:
                if frames.decision_due(ident):
                    reads = (ident, *watched(layouts[ident], controllers[ident]))
                    cases.append((ident, tuple((n, serialize_detector_frame(frames[n])) for n in reads)))

        run_closed_loop(sim, controllers, layouts, observe=observe)
    return controllers, cases


class Watched(Mapping):
    """The watched intersections' frames, each decoded when the controller first reads it, as
    the node's `tsc_ros.controller.NeighbourFrames` does (fixed time never reads them)."""

    def __init__(self, data: dict[str, bytes]):
        self._data, self._frames = data, {}

    def __getitem__(self, ident: str):
        frame = self._frames.get(ident)
        if frame is None:
            frame = self._frames[ident] = deserialize_detector_frame(self._data[ident])
        return frame

    def __iter__(self):
        return iter(self._data)

    def __len__(self) -> int:
        return len(self._data)


def answer(controllers: dict, ident: str, data: tuple[tuple[str, bytes], ...]) -> bytes:
    (_, own), *others = data
    plan = controllers[ident].plan(deserialize_detector_frame(own), Watched(dict(others)))
    return serialize_green_plan(plan)


def timed_us(controllers: dict, cases: list, evict: bytearray | None) -> list[float]:
    out = []
    for ident, data in cases:
        if evict is not None:
            evict[::64] = b"\x01" * len(range(0, len(evict), 64))   # a byte in every cache line
        began = time.perf_counter()
        answer(controllers, ident, data)
        out.append((time.perf_counter() - began) * 1e6)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="corridor.yaml")
    ap.add_argument("--duration", type=int, default=900)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--controllers", default="fixed,maxpressure,rl")
    ap.add_argument("--evict-mb", type=int, default=64)
    args = ap.parse_args()
    evict = bytearray(args.evict_mb << 20)
    runs = {kind: decisions_of(args.config, kind, args.duration) for kind in args.controllers.split(",")}
    print(f"{args.config}: decisions of {args.duration} simulated s (peak, seed 0), {args.repeats} alternating "
          f"repeats, cold = {args.evict_mb} MB written before each decision; microseconds per decision")
    print(f"{'controller':<12} {'decisions':>9} {'warm median':>12} {'warm p99':>9} {'cold median':>12} "
          f"{'cold p99':>9} {'cold / warm':>12}")
    for kind, (controllers, cases) in runs.items():
        warm, cold, ratios = [], [], []
        for _ in range(args.repeats):
            w = timed_us(controllers, cases, None)
            c = timed_us(controllers, cases, evict)
            warm += w
            cold += c
            ratios.append(statistics.median(c) / statistics.median(w))
        print(f"{kind:<12} {len(cases):>9} {statistics.median(warm):12.1f} {np.percentile(warm, 99):9.1f} "
              f"{statistics.median(cold):12.1f} {np.percentile(cold, 99):9.1f} {statistics.median(ratios):12.2f}")


if __name__ == "__main__":
    main()
