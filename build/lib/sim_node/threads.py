"""Which CPUs the DDS middleware's own threads of this process run on.

Bringup pins the sim node to a CPU of its own (tsc_ros.bringup, `--pin`), and every thread the
process starts inherits it, the middleware's among them. Fast DDS wakes its timer thread
(``dds.ev.<participant>``) for every reliable sample the node publishes, once per matched reader,
and on the node's own CPU each wake-up preempts the simulation. The sim node's `move_dds_timer`
parameter moves that thread to the machine's other CPUs (bringup sets it when it pins the node;
on a 2-CPU machine that is the controllers' CPU); the threads that receive plans stay with the node, so a plan is still
taken on its CPU.
docs/speed.md, "The sim node's DDS timer thread", has what it buys. Linux (/proc).
"""
from __future__ import annotations

import os
from pathlib import Path

EVENT_THREAD_PREFIX = "dds.ev."      # Fast DDS 2.x: ResourceEvent's thread, one per participant


def other_cpus() -> frozenset[int]:
    """The machine's CPUs the calling thread is not pinned to (empty when it runs on all)."""
    return frozenset(range(os.cpu_count() or 1)) - frozenset(os.sched_getaffinity(0))


def move_threads(prefix: str, cpus: frozenset[int]) -> list[int]:
    """Pin every thread of this process whose name starts with `prefix` to `cpus`; returns the
    thread ids moved. OSError when the CPUs cannot be used (not on this machine, outside the
    process's cpuset: the kernel keeps those of `cpus` it allows, and refuses when none is) or
    /proc is not there."""
    moved = []
    for task in sorted(Path("/proc/self/task").iterdir()):
        try:
            name = (task / "comm").read_text().strip()
        except FileNotFoundError:        # the thread ended meanwhile
            continue
        if name.startswith(prefix):
            os.sched_setaffinity(int(task.name), cpus)
            moved.append(int(task.name))
    return moved
