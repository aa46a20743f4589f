"""Controllers on another host: two network namespaces of this machine, joined by a veth pair
and nothing else (addresses 10.203.0.1 and 10.203.0.2, the project's own test hosts, reachable
from nowhere), the sim node in one and the five controllers in the other, each side with the
profile `python -m tsc_ros.dds_profile` writes for it (UDPv4 on its own address only, no shared
memory, unicast discovery of the other host). A lockstep run across them equals the one-host
offline run, and every socket of every process is bound to its host's own address.

It needs `ip netns` (root, as CI runs): without it the test fails, it does not skip."""
import json
import os
import subprocess
import sys

import pytest

from rosproc import start_ros_process, watch_udp_binds, write_bundle
from sim_node.config import load_config
from trainer.evaluate import EpisodeSpec, run_episode
from tsc_ros.dds_profile import hosts_profile

SEED, DURATION_S = 4, 150
SIM_HOST, CONTROLLER_HOST = "10.203.0.1", "10.203.0.2"


def ip(*args: str) -> None:
    done = subprocess.run(["ip", *args], capture_output=True, text=True)
    assert done.returncode == 0, f"ip {' '.join(args)}: {done.stderr.strip()} (the test needs root for ip netns)"


@pytest.fixture
def hosts():
    """(sim host namespace, controller host namespace), joined by a veth pair; removed after."""
    tag = os.getpid() % 100000
    sim_ns, ctl_ns = f"tsc{tag}s", f"tsc{tag}c"
    ip("netns", "add", sim_ns)
    try:
        ip("netns", "add", ctl_ns)
        ip("link", "add", f"tv{tag}s", "type", "veth", "peer", "name", f"tv{tag}c")
        for ns, link, address in ((sim_ns, f"tv{tag}s", SIM_HOST), (ctl_ns, f"tv{tag}c", CONTROLLER_HOST)):
            ip("link", "set", link, "netns", ns)
            ip("-n", ns, "addr", "add", f"{address}/24", "dev", link)
            ip("-n", ns, "link", "set", link, "up")
            ip("-n", ns, "link", "set", "lo", "up")
        yield sim_ns, ctl_ns
    finally:
        for ns in (sim_ns, ctl_ns):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)


def test_controllers_on_another_host_reproduce_the_one_host_run(tmp_path, hosts, ros_domain_id):
    sim_ns, ctl_ns = hosts
    profiles = {}
    for name, own, other in (("sim", SIM_HOST, CONTROLLER_HOST), ("controllers", CONTROLLER_HOST, SIM_HOST)):
        profiles[name] = tmp_path / f"fastdds_{name}.xml"
        profiles[name].write_text(hosts_profile(own, [other]))
    cfg = load_config("corridor.yaml")
    bundle = write_bundle(tmp_path, scenario="offpeak")
    offline = run_episode(EpisodeSpec("corridor.yaml", "maxpressure", "offpeak", SEED, DURATION_S))
    report = tmp_path / "report.json"
    controllers = [start_ros_process(
        ["ip", "netns", "exec", ctl_ns, sys.executable, "-m", "tsc_ros.controller", "--bundle", str(bundle),
         "--intersection", ident, "--controller", "maxpressure", "--ros-args", "-p", "use_sim_time:=true"],
        name=f"{ident}_controller", log_dir=tmp_path, domain_id=ros_domain_id,
        extra_env={"TSC_ROS_DDS_PROFILE": str(profiles["controllers"])}) for ident in cfg.ids]
    sim = start_ros_process(
        ["ip", "netns", "exec", sim_ns, sys.executable, "-m", "sim_node", "--ros-args", "-p", "config:=corridor.yaml",
         "-p", "controller:=maxpressure", "-p", "scenario:=offpeak", "-p", f"seed:={SEED}",
         "-p", f"duration:={DURATION_S}", "-p", "mode:=lockstep", "-p", "plan_timeout_s:=20.0",
         "-p", "handshake_timeout_s:=120.0", "-p", "metrics_period_s:=0", "-p", f"report:={report}"],
        name="sim_node", log_dir=tmp_path, domain_id=ros_domain_id,
        extra_env={"TSC_ROS_DDS_PROFILE": str(profiles["sim"])})
    processes = [sim, *controllers]
    try:
        watch_udp_binds(processes, lambda: not sim.running(), timeout_s=600)
        assert sim.wait(60) == 0, sim.describe()
    finally:
        sim.stop()
        codes = [c.stop(timeout_s=30) for c in controllers]
    assert codes == [0] * len(controllers), "\n".join(c.describe() for c in controllers)
    result = json.loads(report.read_text())
    [ros] = result["per_seed"]
    assert ros == offline
    assert offline["decisions"] > 15 and result["missed_decisions"] == 0
    # each process on its own host's address alone: nothing on loopback, nothing on 0.0.0.0
    for process, own in ((sim, SIM_HOST), *((c, CONTROLLER_HOST) for c in controllers)):
        addresses = {bind.address for bind in process.binds_seen}
        assert addresses == {own}, (process.name, sorted(process.binds_seen))


@pytest.mark.unit
@pytest.mark.parametrize("address, peers, message", [
    ("10.0.0.300", ["10.0.0.1"], "--address '10.0.0.300': expected an IPv4 address"),
    ("10.0.0.2", ["host-1"], "--peers 'host-1': expected an IPv4 address"),
    ("0.0.0.0", ["10.0.0.1"], "--address '0.0.0.0': a host's own unicast address"),
    ("10.0.0.2", ["239.255.0.1"], "--peers '239.255.0.1': a host's own unicast address"),
    ("10.0.0.2", ["10.0.0.2"], "--peers: 10.0.0.2 is this host's own --address"),
])
def test_a_profile_is_refused_for_an_address_that_is_not_a_hosts(address, peers, message):
    from tsc_ros.dds_profile import DdsProfileError
    with pytest.raises(DdsProfileError) as error:
        hosts_profile(address, peers)
    assert message in str(error.value)


@pytest.mark.unit
def test_the_environment_takes_a_users_profile_and_refuses_a_missing_one(tmp_path):
    from tsc_ros.ros_environment import RosEnvironmentError, ros_environment
    profile = tmp_path / "hosts.xml"
    profile.write_text(hosts_profile("10.0.0.2", ["10.0.0.1"]))
    env = ros_environment(7, base={"TSC_ROS_DDS_PROFILE": str(profile)})
    assert env["FASTRTPS_DEFAULT_PROFILES_FILE"] == str(profile.resolve()) and env["ROS_DOMAIN_ID"] == "7"
    with pytest.raises(RosEnvironmentError, match="TSC_ROS_DDS_PROFILE=.*none.xml: no such file"):
        ros_environment(7, base={"TSC_ROS_DDS_PROFILE": str(tmp_path / "none.xml")})
