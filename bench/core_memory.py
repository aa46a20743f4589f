"""Where the sim node's memory goes over a long run: the offline core alone (no ROS), a window
of the profile under one controller, the process's resident memory and Python's own heap
sampled every period, side by side in one run.

    python bench/core_memory.py [--config corridor.yaml] [--controller fixed] [--scenario day]
        [--begin HH:MM] [--duration S] [--period S] [--seed S] [--top N] [--bare]

Prints per period: simulated time, vehicles in the network and finished so far, RSS (VmRSS,
/proc) and the Python heap traced by tracemalloc (allocated by Python code, numpy included;
SUMO's C++ heap is the rest of RSS); then the growth per simulated hour after the first period
of each, and the `--top` source lines whose traced allocations grew most between the end of
the first period and the end of the run. RSS that grows while the traced heap stays flat is
native (libsumo, allocator fragmentation), not the project's Python objects.

`--bare` then runs libsumo alone, in a fresh process each, on the same files the core wrote
(net, routes, detectors), stepping with nothing read and the net's own programs: as written, and
without the detectors file. What grows there is SUMO's own.
"""
from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import libsumo  # noqa: E402

from sim_node.closed_loop import run_closed_loop  # noqa: E402
from sim_node.episode import EpisodeSpec, episode_controllers, prepare_episode  # noqa: E402
from sim_node.simulation import Simulation  # noqa: E402


def rss_mb() -> float:
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    raise RuntimeError("no VmRSS in /proc/self/status")


def growth_per_hour(samples: list[tuple[float, float]]) -> float:
    """Least-squares slope (per simulated hour) of (simulated s, MB) after the first sample."""
    points = samples[1:] if len(samples) > 2 else samples
    if len(points) < 2:
        return float("nan")
    n = len(points)
    mx = sum(t for t, _ in points) / n
    my = sum(v for _, v in points) / n
    sxx = sum((t - mx) ** 2 for t, _ in points)
    return 3600.0 * sum((t - mx) * (v - my) for t, v in points) / sxx


def bare_run(command: list[str], period_s: int) -> list[tuple[float, float]]:
    """(simulated s, RSS MB) every `period_s` of libsumo stepping `command` to its end, alone."""
    libsumo.start(command)
    samples, t = [], 0
    end = float(command[command.index("--end") + 1]) - float(command[command.index("--begin") + 1])
    while t < end and libsumo.simulation.getMinExpectedNumber() > 0:
        libsumo.simulationStep()
        t += 1
        if t % period_s == 0:
            samples.append((float(t), rss_mb()))
    libsumo.close()
    return samples


def bare(episode, period_s: int) -> None:
    """`bare_run` of the core's own SUMO command, each variant in a process of its own."""
    keep = Path(tempfile.mkdtemp(prefix="core-memory-"))
    try:
        with Simulation(episode.network, episode.demand, episode.options) as sim:
            command = [c.replace(str(sim._workdir), str(keep)) for c in sim._sumo_command()]
            for f in sim._workdir.iterdir():
                shutil.copy(f, keep)
        at = command.index("--additional-files")
        variants = {"as the core writes it": command, "without the detectors": command[:at] + command[at + 2:]}
        for name, variant in variants.items():
            done = subprocess.run([sys.executable, __file__, "--bare-command", json.dumps(variant),
                                   "--period", str(period_s)], capture_output=True, text=True, check=True)
            samples = json.loads(done.stdout)
            print(f"bare libsumo, {name}: RSS {samples[0][1]:.1f} MB after the first period, {samples[-1][1]:.1f} at the "
                  f"end; {growth_per_hour(samples):+.3f} MB per simulated hour after the first, "
                  f"{second_half_growth(samples):+.3f} over the second half")
    finally:
        shutil.rmtree(keep, ignore_errors=True)


def second_half_growth(samples: list[tuple[float, float]]) -> float:
    """MB per simulated hour from the middle sample to the last: what still grows once the run's
    first half (a day's morning peak and its high-water mark) is behind it."""
    if len(samples) < 3:
        return float("nan")
    (t0, v0), (t1, v1) = samples[len(samples) // 2], samples[-1]
    return 3600.0 * (v1 - v0) / (t1 - t0)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="corridor.yaml")
    ap.add_argument("--controller", default="fixed")
    ap.add_argument("--scenario", default="day")
    ap.add_argument("--begin", default=None)
    ap.add_argument("--duration", type=int, default=0, help="simulated s (0: the window's)")
    ap.add_argument("--period", type=int, default=3600)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--top", type=int, default=8)
    ap.add_argument("--bare", action="store_true", help="then libsumo alone on the same files (see above)")
    ap.add_argument("--bare-command", default=None, help=argparse.SUPPRESS)    # one bare run (a child)
    args = ap.parse_args(argv)
    if args.bare_command:
        print(json.dumps(bare_run(json.loads(args.bare_command), args.period)))
        return 0
    if args.period <= 0:
        ap.error(f"--period = {args.period}: out of range")

    tracemalloc.start(1)
    episode = prepare_episode(EpisodeSpec(args.config, args.controller, args.scenario, args.seed, args.duration,
                                          begin=args.begin))
    controllers = episode_controllers(episode)
    rows, first_snapshot, started = [], None, time.monotonic()
    with Simulation(episode.network, episode.demand, episode.options) as sim:
        start_s, arrived = sim.now_s, 0

        def sample(frames) -> None:
            nonlocal arrived, first_snapshot
            if sim.now_s > start_s:
                arrived += libsumo.simulation.getArrivedNumber()
            elapsed = sim.now_s - start_s
            if elapsed <= 0 or elapsed % args.period:
                return
            traced, _ = tracemalloc.get_traced_memory()
            rows.append((elapsed, libsumo.vehicle.getIDCount(), arrived, rss_mb(), traced / 2 ** 20))
            if first_snapshot is None:
                first_snapshot = tracemalloc.take_snapshot()
            print(f"  {elapsed / 3600:6.2f} h  vehicles {rows[-1][1]:5d}  finished {arrived:7d}  "
                  f"RSS {rows[-1][3]:8.1f} MB  traced {rows[-1][4]:7.2f} MB  ({time.monotonic() - started:.0f} wall s)",
                  flush=True)

        run_closed_loop(sim, controllers, episode.network.layouts, observe=sample)
        last_snapshot = tracemalloc.take_snapshot()
    rss = [(t, r) for t, _, _, r, _ in rows]
    traced = [(t, h) for t, _, _, _, h in rows]
    print(f"growth after the first period: RSS {growth_per_hour(rss):+.3f} MB per simulated hour "
          f"({second_half_growth(rss):+.3f} over the second half), traced Python heap "
          f"{growth_per_hour(traced):+.3f} ({second_half_growth(traced):+.3f})")
    if first_snapshot is not None:
        print(f"largest traced growth from the end of the first period to the end (top {args.top}):")
        for stat in last_snapshot.compare_to(first_snapshot, "lineno")[:args.top]:
            frame = stat.traceback[0]
            print(f"  {stat.size_diff / 1024:+9.1f} KiB  {stat.count_diff:+7d} blocks  {frame.filename}:{frame.lineno}")
    if args.bare:
        tracemalloc.stop()
        bare(episode, args.period)
    return 0


if __name__ == "__main__":
    sys.exit(main())
