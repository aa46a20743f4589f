"""Test helper: ROS subprocesses on the loopback environment, and what UDP sockets they hold.

End-to-end tests start real processes (sim node, controllers, echo) with `start_ros_process`,
watch their sockets with `watch_udp_binds` while they run, check them with `loopback_violations`,
and end them with `RosProcess.stop` (SIGINT, so rclpy shuts down cleanly; SIGKILL after a
timeout). Output goes to files, not pipes, so a chatty process can never block on a full pipe.

Socket inspection reads /proc: the socket inodes of /proc/PID/fd, looked up in
/proc/PID/net/udp and /proc/PID/net/udp6 (local address and port of each UDP socket).
"""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from tsc_ros.ros_environment import ros_environment

REPOSITORY_ROOT = Path(__file__).resolve().parent.parent
LOOPBACK_ADDRESS = "127.0.0.1"


# ---------------------------------------------------------------------------------------------
# UDP sockets of a process
# ---------------------------------------------------------------------------------------------

@dataclass(frozen=True, order=True)
class UdpBind:
    """The local end of one UDP socket: `family` is "udp" (IPv4) or "udp6"."""

    family: str
    address: str
    port: int

    def __str__(self) -> str:
        return f"{self.family} {self.address}:{self.port}"


def _socket_inodes(pid: int) -> set[int]:
    inodes: set[int] = set()
    fd_dir = f"/proc/{pid}/fd"
    try:
        names = os.listdir(fd_dir)
    except (FileNotFoundError, ProcessLookupError):
        return inodes
    for name in names:
        try:
            target = os.readlink(f"{fd_dir}/{name}")
        except OSError:  # closed between listdir and readlink
            continue
        if target.startswith("socket:["):
            inodes.add(int(target[8:-1]))
    return inodes


def _decode_address(hex_address: str) -> str:
    # /proc prints each 32-bit word of the address in host byte order.
    raw = bytes.fromhex(hex_address)
    if sys.byteorder == "little":
        raw = b"".join(raw[i:i + 4][::-1] for i in range(0, len(raw), 4))
    return socket.inet_ntop(socket.AF_INET if len(raw) == 4 else socket.AF_INET6, raw)


def udp_binds(pid: int) -> set[UdpBind]:
    """Every UDP socket process `pid` holds right now (empty once it has exited)."""
    inodes = _socket_inodes(pid)
    binds: set[UdpBind] = set()
    if not inodes:
        return binds
    for family in ("udp", "udp6"):
        try:
            with open(f"/proc/{pid}/net/{family}") as table:
                next(table)  # column header
                for line in table:
                    columns = line.split()
                    if int(columns[9]) in inodes:
                        hex_address, hex_port = columns[1].split(":")
                        binds.add(UdpBind(family, _decode_address(hex_address),
                                          int(hex_port, 16)))
        except (FileNotFoundError, ProcessLookupError):
            continue
    return binds


def loopback_violations(binds: Iterable[UdpBind]) -> list[UdpBind]:
    """The sockets not bound to 127.0.0.1 (every IPv6 socket counts: the profile has no UDPv6)."""
    return sorted(bind for bind in binds
                  if bind.family != "udp" or bind.address != LOOPBACK_ADDRESS)


# ---------------------------------------------------------------------------------------------
# ROS subprocesses
# ---------------------------------------------------------------------------------------------

@dataclass
class RosProcess:
    """A ROS subprocess started by `start_ros_process`, with its output in two files."""

    name: str
    popen: subprocess.Popen
    stdout_path: Path
    stderr_path: Path
    binds_seen: set[UdpBind] = field(default_factory=set)

    @property
    def pid(self) -> int:
        return self.popen.pid

    def running(self) -> bool:
        return self.popen.poll() is None

    def stdout(self) -> str:
        return self.stdout_path.read_text()

    def stderr(self) -> str:
        return self.stderr_path.read_text()

    def sample_udp_binds(self) -> set[UdpBind]:
        """The sockets held now; also added to `binds_seen`."""
        binds = udp_binds(self.pid)
        self.binds_seen |= binds
        return binds

    def wait(self, timeout_s: float) -> int:
        """Its exit code; raises subprocess.TimeoutExpired if it is still running."""
        return self.popen.wait(timeout=timeout_s)

    def finish(self, timeout_s: float) -> int:
        """Its exit code once it ends on its own within `timeout_s`; stopped either way (raises
        subprocess.TimeoutExpired if it had to be stopped)."""
        try:
            return self.wait(timeout_s)
        finally:
            self.stop()

    def stop(self, timeout_s: float = 5.0) -> int:
        """End it: SIGINT (rclpy shuts down cleanly), SIGKILL if still alive after `timeout_s`.

        Returns the exit code (negative: killed by that signal).
        """
        if self.popen.poll() is None:
            self.popen.send_signal(signal.SIGINT)
            try:
                self.popen.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait(timeout=timeout_s)
        return self.popen.returncode

    def describe(self) -> str:
        """Name, pid, exit code and output, for assertion messages."""
        code = self.popen.poll()
        return (f"{self.name} (pid {self.pid}, exit {code}):\n--- stdout\n{self.stdout()}"
                f"--- stderr\n{self.stderr()}")


def start_ros_process(argv: Sequence[str], *, name: str, log_dir: Path, domain_id: int,
                      extra_env: Mapping[str, str] | None = None,
                      cwd: Path = REPOSITORY_ROOT) -> RosProcess:
    """Start `argv` on the loopback ROS environment of `domain_id`, output into `log_dir`.

    Use ``[sys.executable, "-m", "tsc_ros.echo", ...]`` style argv so the venv's Python runs it.
    """
    environment = ros_environment(domain_id, base={**os.environ, **(extra_env or {})})    # TSC_ROS_DDS_PROFILE
    environment["PYTHONUNBUFFERED"] = "1"
    if extra_env:
        environment.update(extra_env)
    log_dir.mkdir(parents=True, exist_ok=True)
    stdout_path = log_dir / f"{name}.stdout"
    stderr_path = log_dir / f"{name}.stderr"
    with open(stdout_path, "w") as stdout, open(stderr_path, "w") as stderr:
        popen = subprocess.Popen(list(argv), cwd=cwd, env=environment, stdin=subprocess.DEVNULL,
                                 stdout=stdout, stderr=stderr)
    return RosProcess(name, popen, stdout_path, stderr_path)


def watch_udp_binds(processes: Iterable[RosProcess], until: Callable[[], bool], *,
                    timeout_s: float, interval_s: float = 0.02) -> bool:
    """Sample the sockets of `processes` every `interval_s` until `until()` or `timeout_s`.

    Each process collects what was seen in `binds_seen` (sockets of short-lived processes are
    caught while they exist). Returns whether `until()` became true.
    """
    processes = list(processes)
    deadline = time.monotonic() + timeout_s
    while True:
        for process in processes:
            process.sample_udp_binds()
        if until():
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(interval_s)


def write_bundle(folder: Path, config: str = "corridor.yaml", scenario: str | None = None, policy=None,
                 actuation: str | None = None, begin: str | None = None) -> Path:
    """`python -m sim_node.bundle CONFIG --out FOLDER/bundle ...`: the controllers' bundle."""
    from sim_node.bundle import export_bundle
    out, _ = export_bundle(config, Path(folder) / "bundle", scenario, begin, policy, actuation)
    return out


# ---------------------------------------------------------------------------------------------
# /diagnostics, watched from the test process
# ---------------------------------------------------------------------------------------------

class DiagnosticsWatch:
    """Every /diagnostics status, with the monotonic time it came, from a node of its own
    context in the test process; `spin_until` spins it while a condition is false."""

    def __init__(self, name: str):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray

        from msgs_py.ros_codec import DIAGNOSTICS_QOS, DIAGNOSTICS_TOPIC
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.seen: list = []          # (time.monotonic(), DiagnosticStatus)
        self.node = rclpy.create_node(name, context=self.context)
        self.node.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC,
                                      lambda msg: self.seen.extend((time.monotonic(), s) for s in msg.status),
                                      DIAGNOSTICS_QOS)
        self.executor = rclpy.executors.SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def spin_until(self, condition: Callable[[], bool], timeout_s: float,
                   while_running: RosProcess | None = None) -> bool:
        """True once `condition()` holds; False after `timeout_s` or when `while_running` ended."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and (while_running is None or while_running.running()):
            self.executor.spin_once(timeout_sec=0.05)
            if condition():
                return True
        return False

    def close(self) -> None:
        import rclpy
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)
