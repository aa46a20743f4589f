"""Test helper: run `python -m tsc_ros.bringup` as a real subprocess and find its children.

Bringup is started with `rosproc.start_ros_process` (loopback ROS environment of the session's
domain; bringup keeps TSC_ROS_DOMAIN_ID, so its nodes land on the same domain), and its output
goes to files. `descendants` lists the processes bringup started, from /proc, so their UDP
sockets can be sampled too.
"""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from rosproc import RosProcess, start_ros_process
from sim_node.bringup import descendants# noqa: F401  (the helpers' callers use it from here)

BRINGUP_TIMEOUT_S = 60.0


def bringup_argv(*options: str, config: str = "corridor.yaml") -> list[str]:
    return [sys.executable, "-m", "tsc_ros.bringup", config, *options]


def start_bringup(tmp_path: Path, domain_id: int, *options: str, name: str = "bringup",
                  extra_env: dict[str, str] | None = None, config: str = "corridor.yaml") -> RosProcess:
    return start_ros_process(bringup_argv(*options, config=config), name=name, log_dir=tmp_path, domain_id=domain_id,
                             extra_env=extra_env)


def finish(process: RosProcess, timeout_s: float = BRINGUP_TIMEOUT_S) -> int:
    """Wait for bringup to end on its own (stopping it if it does not) and return its status."""
    try:
        return process.wait(timeout_s)
    except subprocess.TimeoutExpired:
        process.stop()
        raise AssertionError(f"bringup did not finish within {timeout_s:g} s:\n{process.describe()}")


def read_report(path: Path) -> dict:
    return json.loads(path.read_text())


def command_line(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as cmdline:
            return cmdline.read().replace(b"\0", b" ").decode(errors="replace").strip()
    except (FileNotFoundError, ProcessLookupError):
        return ""
