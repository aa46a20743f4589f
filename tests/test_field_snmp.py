"""The field link over real SNMP on 127.0.0.1: the virtual ASC agent (in this process, or its own
process on the wall clock) and the bridge's SNMPv3 client. Wrong credentials are refused by the
agent and reported by the bridge; a manager without credentials changes nothing; a slow or
unreachable ASC is reported within 2 s and the ASC falls back to its own plan; a malformed
answer is refused with one line."""
import asyncio
import os
import re
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import pytest

from sim_node.field import free_udp_ports
from sim_node.invariants import check_state_log
from sim_node.virtual_asc import AscAgent, VirtualAsc, asc_start
from tsc_ros.bundle import read_bundle
from tsc_ros.executor import SignalExecutor
from tsc_ros.field import ntcip
from tsc_ros.field.bridge import FieldBridge
from tsc_ros.field.snmp import LinkError, RefusedError, ResponseError, SnmpClient, SnmpCredentials

pytestmark = pytest.mark.sim

ROOT = Path(__file__).resolve().parent.parent
GOOD = SnmpCredentials("tsc-test", "auth-key-of-the-test", "priv-key-of-the-test")
# The bound for reporting a dead link. Each request times out after 0.5 s here: the
# report comes at about 0.5 s, leaving 1.5 s for a loaded 2-core machine.
REPORT_BOUND_S = 2.0
TIMEOUT_S = 0.5


@pytest.fixture(scope="module")
def bundle(corridor_bundles):
    return read_bundle(corridor_bundles())


def local_agent(layout, port, credentials=GOOD):
    start = asc_start(layout)
    asc = VirtualAsc(SignalExecutor(layout, greens_s=start.greens_s, acyclic=True), ntcip.default_mapping(layout),
                     log=lambda _: None)
    return asc, AscAgent(asc, port, credentials)


def hold_oid():
    return ntcip.column(ntcip.PHASE_CONTROL_ENTRY, ntcip.CONTROL_HOLD, 1)


def test_authpriv_reads_and_writes_wrong_credentials_are_refused_and_a_community_manager_changes_nothing(bundle):
    layout = bundle.layouts["int1"]
    port, = free_udp_ports(1)

    async def run():
        asc, agent = local_agent(layout, port)
        good = SnmpClient("127.0.0.1", port, GOOD, timeout_s=TIMEOUT_S)
        wrong_key = SnmpClient("127.0.0.1", port, SnmpCredentials("tsc-test", "not-the-auth-key", "priv-key-of-the-test"),
                               timeout_s=TIMEOUT_S)
        wrong_user = SnmpClient("127.0.0.1", port, SnmpCredentials("intruder", "auth-key-of-the-test",
                                                                   "priv-key-of-the-test"), timeout_s=TIMEOUT_S)
        community = SnmpClient("127.0.0.1", port, SnmpCredentials(community="public"), timeout_s=TIMEOUT_S)
        try:
            assert await good.get([ntcip.MAX_PHASES, ntcip.MAX_PHASE_GROUPS]) == [8, 1]
            await good.set([(hold_oid(), 0b10001)])
            assert asc.control[ntcip.CONTROL_HOLD][1] == 0b10001
            outcomes = {}
            for name, client in (("key", wrong_key), ("user", wrong_user)):
                with pytest.raises(RefusedError) as caught:
                    await client.set([(hold_oid(), 0)])
                outcomes[name] = str(caught.value)
            with pytest.raises(LinkError):          # no community configured: the agent answers nothing
                await community.set([(hold_oid(), 0)])
            assert asc.control[ntcip.CONTROL_HOLD][1] == 0b10001 and asc.sets == 1       # nothing changed
            assert await good.get([hold_oid()]) == [0b10001]
            return outcomes, sockets_of(os.getpid())
        finally:
            for client in (good, wrong_key, wrong_user, community):
                client.close()
            agent.close()

    outcomes, sockets = asyncio.run(run())
    assert "digest" in outcomes["key"].lower() and f"127.0.0.1:{port}" in outcomes["key"]
    assert "unknown" in outcomes["user"].lower() and "\n" not in outcomes["user"]
    assert f"127.0.0.1:{port}" in sockets and all(a.startswith("127.0.0.1:") for a in sockets), sockets


def sockets_of(pid: int) -> list[str]:
    """Local addresses of the UDP sockets process `pid` holds (ss -uanp)."""
    out = subprocess.run(["ss", "-uanp"], capture_output=True, text=True, timeout=30).stdout
    return [line.split()[3] for line in out.splitlines() if f"pid={pid}," in line]


def test_a_set_out_of_range_is_refused_whole_and_a_malformed_answer_with_one_line(bundle):
    layout = bundle.layouts["int1"]
    port, = free_udp_ports(1)

    async def run():
        asc, agent = local_agent(layout, port)
        client = SnmpClient("127.0.0.1", port, GOOD, timeout_s=TIMEOUT_S)
        try:
            with pytest.raises(RefusedError, match="wrongValue"):
                await client.set([(hold_oid(), 17), (ntcip.column(ntcip.PHASE_CONTROL_ENTRY, ntcip.CONTROL_OMIT, 1), 999)])
            assert asc.control[ntcip.CONTROL_HOLD][1] == 0
            bridge = FieldBridge(layout, asc.mapping, client, acyclic=True)
            asc.occupancy[0] = 251                     # a detector fault as the unit reports one
            with pytest.raises(ResponseError) as fault:
                await bridge.read()
            asc.occupancy[0] = 0
            # a bridge that expects a detector more than the ASC has: an object the ASC does not have
            ghost = replace(layout, in_lanes=layout.in_lanes + ("ghost_0",))
            other = FieldBridge(ghost, asc.mapping, client, acyclic=True)
            with pytest.raises(ResponseError) as missing:
                await other.read()
            return str(fault.value), str(missing.value)
        finally:
            client.close()
            agent.close()

    fault, missing = asyncio.run(run())
    assert "detector fault" in fault and "\n" not in fault
    assert "NoSuchObject" in missing and "\n" not in missing


def start_asc_process(bundle_dir, port, tmp_path, tick_s=0.05, backup_time_s=5):
    env = {**os.environ, "PYTHONPATH": str(ROOT), "TSC_SNMP_USER": GOOD.user, "TSC_SNMP_AUTH_KEY": GOOD.auth_key,
           "TSC_SNMP_PRIV_KEY": GOOD.priv_key}
    err = open(tmp_path / "asc.err", "w")
    process = subprocess.Popen([sys.executable, "-m", "sim_node.virtual_asc", "--bundle", str(bundle_dir),
                                "--intersection", "int1", "--port", str(port), "--tick-s", str(tick_s),
                                "--backup-time-s", str(backup_time_s), "--state-log", str(tmp_path / "asc.log")],
                               cwd=ROOT, env=env, stderr=err, stdout=subprocess.DEVNULL)
    return process


async def wait_answering(client, process, seconds=60.0):
    deadline = time.monotonic() + seconds
    while True:
        try:
            return await client.get([ntcip.GLOBAL_TIME])
        except LinkError:
            if process.poll() is not None or time.monotonic() > deadline:
                raise


def test_a_slow_then_dead_asc_is_reported_within_2_s_and_the_asc_falls_back_to_its_own_plan(corridor_bundles,
                                                                                             bundle, tmp_path):
    layout = bundle.layouts["int1"]
    port, = free_udp_ports(1)
    process = start_asc_process(corridor_bundles(), port, tmp_path)
    took = {}

    async def run():
        client = SnmpClient("127.0.0.1", port, GOOD, timeout_s=TIMEOUT_S)
        bridge = FieldBridge(layout, ntcip.default_mapping(layout), client, acyclic=True)
        try:
            await wait_answering(client, process)
            await bridge.configure(5)
            for _ in range(8):                         # the bridge in control: it reads and commands
                bridge.observe(await bridge.read())
                if bridge.decision_due:
                    bridge.answer(None)
                await bridge.command()
                await asyncio.sleep(0.1)
            took["status_in_control"] = (await client.get([ntcip.UNIT_CONTROL_STATUS]))[0]
            took["sockets"] = sockets_of(process.pid)
            process.send_signal(signal.SIGSTOP)         # slow: the ASC answers nothing for a while
            began = time.monotonic()
            with pytest.raises(LinkError) as slow:
                await bridge.read()
            took["slow_s"], took["slow"] = time.monotonic() - began, str(slow.value)
            process.send_signal(signal.SIGCONT)
            await asyncio.sleep(6.0)        # no commands now: 120 ASC s (0.05 wall s each), past the backup time
            took["status_after"], took["clock"] = await client.get([ntcip.UNIT_CONTROL_STATUS, ntcip.GLOBAL_TIME])
            process.send_signal(signal.SIGTERM)
            process.wait(30)
            began = time.monotonic()
            with pytest.raises(LinkError) as dead:
                await bridge.read()
            took["dead_s"], took["dead"] = time.monotonic() - began, str(dead.value)
        finally:
            client.close()

    try:
        asyncio.run(run())
    finally:
        if process.poll() is None:
            process.kill()
            process.wait(30)
    assert process.returncode == 0
    assert took["status_in_control"] == ntcip.CONTROL_STATUS_SYSTEM
    assert took["sockets"] and all(a.startswith("127.0.0.1:") for a in took["sockets"]), took["sockets"]
    assert took["slow_s"] < REPORT_BOUND_S and "timeout" in took["slow"] and "\n" not in took["slow"]
    assert took["dead_s"] < REPORT_BOUND_S and f"127.0.0.1:{port}" in took["dead"]
    assert took["status_after"] == ntcip.CONTROL_STATUS_BACKUP
    stderr = (tmp_path / "asc.err").read_text()
    assert re.search(r"int1: backup mode at t = \d+ s: no control SET", stderr), stderr
    # its own plan kept the signal moving, within the safety invariants
    log = tmp_path / "asc.log"
    greens = {line.split()[2] for line in log.read_text().splitlines() if " green " in line}
    assert len(greens) >= 2, log.read_text()
    assert check_state_log(log, {"int1": layout}, acyclic=["int1"]) == []
