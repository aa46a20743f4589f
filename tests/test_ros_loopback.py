"""DDS stays on loopback for a whole bringup: while it runs, every UDP socket of bringup (the
controllers' lifecycle manager), the sim node and every controller process is bound to 127.0.0.1
(sampled from /proc, tests/rosproc.py).
"""
import os

import pytest

from bringup_helpers import command_line, descendants, finish, read_report, start_bringup
from rosproc import loopback_violations, udp_binds, watch_udp_binds

# wall-clock deadlines: the ROS tier runs these alone, after the rest (Makefile, test)
pytestmark = pytest.mark.realtime

N_INTERSECTIONS = 5


def test_every_udp_socket_of_a_running_bringup_binds_loopback(tmp_path, ros_domain_id):
    report_path = tmp_path / "report.json"
    # realtime at 25x for 300 s: twelve seconds of traffic to sample sockets from (with six, one
    # controller's sockets went unsampled in about one run of four on a loaded machine)
    bringup = start_bringup(tmp_path, ros_domain_id, "--controller", "fixed", "--mode", "realtime",
                            "--rate", "25", "--duration", "300", "--report", str(report_path))
    seen: dict[int, set] = {}

    def sample() -> bool:
        for pid in (bringup.pid, *descendants(bringup.pid)):
            binds = udp_binds(pid)
            if binds:
                seen.setdefault(pid, set()).update(binds)
                commands[pid] = commands.get(pid) or command_line(pid)
        return not bringup.running()

    commands: dict[int, str] = {}
    try:
        assert watch_udp_binds([bringup], until=sample, timeout_s=60.0), bringup.describe()
    finally:
        code = finish(bringup)
    assert code == 0, bringup.describe()
    assert read_report(report_path)["completed"] > 0

    ros_pids = [pid for pid in seen if "sim_node" in commands[pid] or "tsc_ros.controller" in commands[pid]]
    assert sum("sim_node" in commands[p] for p in ros_pids) == 1, commands
    assert sum("tsc_ros.controller" in commands[p] for p in ros_pids) == N_INTERSECTIONS, commands
    assert bringup.pid in seen                # bringup is on DDS too: the controllers' lifecycle manager
    for pid, binds in seen.items():
        assert loopback_violations(binds) == [], f"{commands[pid]}: {sorted(map(str, binds))}"
    assert not [p for p in descendants(os.getpid()) if "tsc_ros" in command_line(p) or "sim_node" in command_line(p)]
