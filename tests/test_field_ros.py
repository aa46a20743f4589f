"""The field path on ROS, through real processes: `python -m tsc_ros.bringup corridor.yaml --field
ntcip` (sim node hosting the virtual ASCs, a field bridge and a controller per intersection).
Lockstep equals the offline field loop (sim_node.field) exactly; a realtime run reports the
SNMP link; an ASC that stops answering is an ERROR of its bridge on /diagnostics within 2 s, the
ASC falls back to its own plan and traffic keeps moving; a killed bridge is restarted and the
signals keep every safety interval; every UDP socket of the run is bound to 127.0.0.1."""
import asyncio
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from diagnostic_msgs.msg import DiagnosticStatus
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.msg import ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters

from bringup_helpers import command_line, descendants, finish, read_report, start_bringup
from byo_nets import build_city, city_yaml
from msgs_py.bag import Bag
from msgs_py.ros_codec import detectors_topic, green_plan_topic, plan_rejected_topic, plan_taken_topic
from rosproc import DiagnosticsWatch, loopback_violations, udp_binds
from sim_node.config import load_config
from sim_node.episode import EpisodeSpec
from sim_node.field import run_field
from sim_node.invariants import check_state_log
from sim_node.network import load_network
from tsc_ros.field.targets import load_nema_file

SEED = 3
RUN_TIMEOUT_S = 900.0      # a bound for a loaded 2-core machine, not a measured duration
EXACT_KEYS = ("att_s", "awt_s", "ad_s", "throughput_vph", "completed", "unfinished", "teleported", "backlog",
              "att_completed_s", "awt_completed_s", "ad_completed_s", "duration_s", "decisions",
              "missed_decisions", "clipped_plans", "asc_ended_greens", "backup_entries", "seed")
IDS = tuple(f"int{k}" for k in range(1, 6))
REALTIME_S = 60             # simulated s of each realtime run of the matrix, at 2x


class SocketWatch:
    """Samples the UDP sockets of bringup and everything below it while the run lasts."""

    def __init__(self, root_pid: int):
        self.root, self.seen, self.commands = root_pid, set(), set()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        while not self._stop.is_set():
            for pid in [self.root, *descendants(self.root)]:
                binds = udp_binds(pid)
                if binds:
                    self.seen |= binds
                    self.commands.add(command_line(pid).split(" -m ")[-1].split()[0] if " -m " in command_line(pid) else "?")
            time.sleep(0.2)

    def stop(self):
        self._stop.set()
        self._thread.join()


def layouts():
    return load_network(load_config("corridor.yaml")).layouts


NO_ACTUATION_POLICY = "params/policies/corridor_mappo_scratch_noactuation"   # the field ASC actuates itself


@pytest.fixture(scope="module")
def brought(tmp_path_factory):
    """(config, rl policy) of a brought net (tests/byo_nets.build_city): the policy a tiny training
    without local actuation gives (2 episodes of 150 s), enough to run rl over the field path."""
    folder = tmp_path_factory.mktemp("brought")
    build_city(folder / "city")
    config = city_yaml(folder / "city")
    policy = folder / "policy"
    done = subprocess.run([sys.executable, "-m", "trainer.train", str(config), "--actuation", "none", "--episodes", "2",
                           "--episodes-per-update", "2", "--duration", "150", "--eval-seeds", "0", "--workers", "1",
                           "--hidden", "16", "16", "--out", str(policy)], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    return str(config), str(policy)


def run_of(net: str, controller: str, brought) -> tuple[str, str, str | None]:
    """(config, scenario, policy) of a test run on `net` with `controller`."""
    if net == "brought":
        config, policy = brought
        return config, "routes", policy if controller == "rl" else None
    return "corridor.yaml", "offpeak", str(Path(__file__).resolve().parents[1] / NO_ACTUATION_POLICY) \
        if controller == "rl" else None


def field_run(tmp_path, ros_domain_id, config: str, controller: str, scenario: str, duration_s: int, *extra: str):
    """Bringup on the field path to its end, every UDP socket of its processes watched meanwhile,
    each on loopback: (the bringup, the watch)."""
    bringup = start_bringup(tmp_path, ros_domain_id, "--field", "ntcip", "--controller", controller,
                            "--scenario", scenario, "--seed", str(SEED), "--duration", str(duration_s), *extra,
                            config=config)
    watch = SocketWatch(bringup.pid)
    try:
        assert finish(bringup, RUN_TIMEOUT_S) == 0, bringup.describe()
    finally:
        watch.stop()
    assert loopback_violations(watch.seen) == [], watch.seen
    return bringup, watch


# the corridor's lockstep field runs take about 0.7 wall s per simulated second (an SNMPv3
# authPriv GET and SET a second per intersection): 90 s give each 19 or more decisions there.
# Lockstep, yet with a wall-clock deadline: each SNMP request times out after 0.5 s (resent, and
# the run stays exact, but the link error is reported and fails the test); beside other tests on
# a loaded machine a request did time out, so these run alone with the realtime ones
@pytest.mark.realtime
@pytest.mark.parametrize("net, controller, duration_s, record", [
    ("corridor", "fixed", 90, False), ("corridor", "maxpressure", 90, False), ("corridor", "rl", 90, True),
    ("brought", "fixed", 120, False), ("brought", "maxpressure", 150, False), ("brought", "rl", 120, False)])
def test_lockstep_field_bringup_equals_the_offline_field_loop(tmp_path, ros_domain_id, brought, net, controller,
                                                               duration_s, record):
    """The corridor with each controller kind (rl with a policy trained without local actuation,
    recorded), and a brought net (tests/byo_nets.build_city: SUMO ids 101 and 202, ROS names
    tl_101 and tl_202) whose cabinet 101 numbers its phases its own way (--nema: the bridge and the
    virtual ASC read it from the run's field file; a bridge reading another numbering than its
    ASC's would refuse every reading, which the link-error check below catches)."""
    nema = ()
    config, scenario, policy = run_of(net, controller, brought)
    if net == "brought":
        # junction 101's cabinet numbers its phases its own way (a single ring, 3 then 1)
        nema_file = tmp_path / "nema.yaml"
        nema_file.write_text("'101': {structure: single_ring, nema_phases: [[3], [1]]}\n")
        nema = ("--nema", str(nema_file))
    ids = load_config(config).ids
    offline_log, ros_log = tmp_path / "offline.log", tmp_path / "ros.log"
    offline = asyncio.run(run_field(EpisodeSpec(config, controller, scenario, SEED, duration_s, policy=policy,
                                                state_log=str(offline_log)), log=lambda _: None,
                                    nema=load_nema_file(nema[1], load_network(load_config(config)).layouts)
                                    if nema else None))
    report_path, bag_path = tmp_path / "report.json", tmp_path / "run.mcap"
    extra = (("--policy", policy) if policy else ()) + (("--record", str(bag_path)) if record else ()) + nema
    bringup, watch = field_run(tmp_path, ros_domain_id, config, controller, scenario, duration_s, "--mode", "lockstep",
                               "--report", str(report_path), "--state-log", str(ros_log), *extra)
    report = read_report(report_path)
    [ros] = report["per_seed"]
    assert {k: ros[k] for k in EXACT_KEYS} == {k: offline[k] for k in EXACT_KEYS}
    assert ros_log.read_text() == offline_log.read_text()       # the same signal states, second by second
    assert offline["decisions"] >= 5 and offline["completed"] > 0 and offline["missed_decisions"] == 0
    assert report["field"]["uncommanded_seconds"] == 0
    bridges = report["field"]["bridges"]
    assert set(bridges) == set(ids)
    for ident, figures in bridges.items():
        # a GET and a SET each second, t = 0 .. duration, plus the configuration's two
        assert figures["requests"] >= 2 * (duration_s + 1) + 2, (ident, figures)
        assert figures["skipped_ticks"] == 0 and figures["clock_mismatches"] == 0, (ident, figures)
    out = bringup.stdout()
    assert "SNMP link (SNMPv3 authPriv, ntcip), per intersection:" in out and "p99 ms" in out, out
    assert f"every controller reached finalized ({len(ids)})" in out, out
    assert "Task was destroyed but it is pending" not in bringup.stderr() + out
    assert "SNMP link failed" not in bringup.stderr() + out        # every reading taken, every second commanded
    # the sim node (its agents), the bridges, the controllers: all were seen holding sockets
    assert {"sim_node", "tsc_ros.field.bridge_node", "tsc_ros.controller"} <= watch.commands, watch.commands
    if record:
        # every second's clock and every intersection's frames, which the bridges publish
        bag = Bag(bag_path)
        assert bag.topics["/clock"].count == duration_s + 1
        for ident in ids:
            assert bag.topics[detectors_topic(ident)].count == duration_s + 1, ident
            assert bag.topics[green_plan_topic(ident)].count >= 1, ident
            # the bridge executes the plans here: the one it took per decision, none refused
            figures = bridges[ident]
            assert bag.topics[plan_taken_topic(ident)].count == figures["decisions"] - figures["missed_decisions"]
            assert bag.topics[plan_rejected_topic(ident)].count == 0, ident


@pytest.mark.realtime
@pytest.mark.parametrize("net, controller", [("corridor", "fixed"), ("corridor", "rl"), ("brought", "fixed"),
                                             ("brought", "maxpressure"), ("brought", "rl")])
def test_a_realtime_field_run_misses_nothing(tmp_path, ros_domain_id, brought, net, controller):
    """Realtime at 2x (60 simulated s; rl at 1x) over the field path (MaxPressure on the corridor: the
    link-fault test below): every decision answered, every SNMP request answered, every second
    commanded, every socket on loopback. rl answers only once its neighbours' frames are in, each
    behind its own bridge's SNMP round trip (p99 0.31-0.47 s in a CI run), and a bridge waits for
    the plan half a simulated second (0.25 s at 2x): at 2x one decision in 13 was missed there."""
    config, scenario, policy = run_of(net, controller, brought)
    ids = load_config(config).ids
    extra = ("--policy", policy) if policy else ()
    rate = "1" if controller == "rl" else "2"
    report_path, log = tmp_path / "report.json", tmp_path / "states.log"
    field_run(tmp_path, ros_domain_id, config, controller, scenario, REALTIME_S, "--mode", "realtime", "--rate", rate,
              "--report", str(report_path), "--state-log", str(log), *extra)
    report = read_report(report_path)
    [seed] = report["per_seed"]
    assert report["mode"] == "realtime" and seed["decisions"] >= 3 and seed["missed_decisions"] == 0, seed
    for ident, figures in report["field"]["bridges"].items():
        assert figures["failures"] == 0 and figures["requests"] >= 2 * REALTIME_S, (ident, figures)
    assert all(a["backup_entries"] == 0 for a in report["field"]["ascs"].values()), report["field"]["ascs"]
    assert set(report["field"]["bridges"]) == set(ids)
    # the ASC serves a cyclic plan's next phase only with demand, as its own actuation (skip)
    acyclic = ids if controller == "maxpressure" else ()
    violations = check_state_log(log, load_network(load_config(config)).layouts, acyclic=acyclic, skipping=ids)
    if net == "brought" and controller != "maxpressure":
        # known (docs/field.md, "What remains"): the virtual ASC has no overlaps, so under a cyclic
        # plan a movement green in two consecutive phases of the city's 202 gets a yellow between
        # them, where the net's program keeps it green; the checker names each such intergreen,
        # nothing else
        assert all("yellow: state" in v and "is not the configured" in v for v in violations), violations
    else:
        assert violations == []


def _set_parameter(node, executor, name: str, values: list[str]) -> None:
    client = node.create_client(SetParameters, "/sim_node/set_parameters")
    assert client.wait_for_service(timeout_sec=30.0)
    request = SetParameters.Request(parameters=[ParameterMsg(name=name, value=ParameterValue(
        type=ParameterType.PARAMETER_STRING_ARRAY, string_array_value=values))])
    future = client.call_async(request)
    executor.spin_until_future_complete(future, timeout_sec=30.0)
    assert future.result() is not None and future.result().results[0].successful, future.result()


@pytest.mark.realtime
def test_realtime_field_run_reports_and_an_asc_that_stops_answering_is_an_error_within_2_s(tmp_path, ros_domain_id):
    report_path, log = tmp_path / "report.json", tmp_path / "states.log"
    diagnostics = DiagnosticsWatch("field_watch")
    seen, node, executor = diagnostics.seen, diagnostics.node, diagnostics.executor
    bringup = start_bringup(tmp_path, ros_domain_id, "--field", "ntcip", "--controller", "maxpressure",
                            "--scenario", "offpeak", "--seed", str(SEED), "--duration", "100", "--mode", "realtime",
                            "--report", str(report_path), "--state-log", str(log))
    watch = SocketWatch(bringup.pid)
    try:
        def spin_until(condition, timeout_s=RUN_TIMEOUT_S) -> bool:
            return diagnostics.spin_until(condition, timeout_s, bringup)

        ok = lambda: any(s.name == "int3/field_bridge" and s.level == DiagnosticStatus.OK
                         and dict((v.key, v.value) for v in s.values)["decisions"] not in ("0",) for _, s in seen)
        assert spin_until(ok), bringup.describe()
        _set_parameter(node, executor, "muted_ascs", ["int3"])
        muted_at = time.monotonic()
        error = lambda: any(t > muted_at and s.name == "int3/field_bridge" and s.level == DiagnosticStatus.ERROR
                            for t, s in seen)
        assert spin_until(error, 30.0), bringup.describe()
        first = min(t for t, s in seen if t > muted_at and s.name == "int3/field_bridge"
                    and s.level == DiagnosticStatus.ERROR)
        print(f"int3/field_bridge ERROR on /diagnostics {first - muted_at:.2f} s after the mute")
        # the bound: the request timeout (0.5 s) plus at most a realtime second before the next GET
        assert first - muted_at <= 2.0
        assert spin_until(lambda: any(t > first and s.name == "int2/field_bridge" for t, s in seen), 30.0)
        others = [s for t, s in seen if t > first and s.name == "int2/field_bridge"]
        assert others and others[-1].level != DiagnosticStatus.ERROR
        assert finish(bringup, RUN_TIMEOUT_S) == 0, bringup.describe()
    finally:
        watch.stop()
        bringup.stop()
        diagnostics.close()
    report = read_report(report_path)
    assert report["mode"] == "realtime"
    field = report["field"]
    assert field["ascs"]["int3"]["backup_entries"] == 1 and field["ascs"]["int3"]["in_backup"]
    assert all(field["ascs"][i]["backup_entries"] == 0 for i in IDS if i != "int3")
    bridges = field["bridges"]
    assert bridges["int3"]["failures"] > 0 and "timeout" in bridges["int3"]["last_error"].lower(), bridges["int3"]
    assert all(bridges[i]["requests"] > 100 for i in IDS)
    out = bringup.stdout()
    assert "SNMP link (SNMPv3 authPriv, ntcip), per intersection:" in out, out
    assert "backup mode" in out, out       # the ASC's own log line, from the sim node
    # traffic keeps moving and int3, on its own plan, keeps changing phases after the mute
    assert report["per_seed"][0]["completed"] > 0
    states = [line.split() for line in log.read_text().splitlines() if " int3 " in line and line[0].isdigit()]
    assert len({s[2] for s in states[-6:] if s[3] == "green"}) >= 2, states[-6:]
    assert check_state_log(log, layouts(), acyclic=IDS) == []
    assert loopback_violations(watch.seen) == [], watch.seen


def test_a_killed_bridge_is_restarted_and_the_signals_keep_every_safety_interval(tmp_path, ros_domain_id):
    report_path, log = tmp_path / "report.json", tmp_path / "states.log"
    bringup = start_bringup(tmp_path, ros_domain_id, "--field", "ntcip", "--controller", "fixed",
                            "--scenario", "offpeak", "--seed", str(SEED), "--duration", "150", "--mode", "lockstep",
                            "--report", str(report_path), "--state-log", str(log))
    killed = None
    deadline = time.monotonic() + RUN_TIMEOUT_S
    try:
        while time.monotonic() < deadline and bringup.running():
            stamps = [int(line.split()[0]) for line in (log.read_text().splitlines() if log.exists() else [])
                      if line[:1].isdigit()]
            if stamps and max(stamps) >= 40:
                break
            time.sleep(0.5)
        bridge = [pid for pid in descendants(bringup.pid)
                  if "tsc_ros.field.bridge_node" in command_line(pid) and "__ns:=/int2" in command_line(pid)]
        assert len(bridge) == 1, bringup.describe()
        import os
        os.kill(bridge[0], signal.SIGKILL)
        killed = bridge[0]
        code = finish(bringup, RUN_TIMEOUT_S)
    finally:
        bringup.stop()
    out = bringup.stdout()
    assert killed is not None
    assert code == 1, out                   # a child failed (and was restarted): the run says so
    assert "int2/field_bridge exited with status -9; restarting it (1 of 3)" in out, out
    report = read_report(report_path)
    bridges = report["field"]["bridges"]
    # the restarted bridge took charge again: it read, decided and commanded after its restart
    assert bridges["int2"]["requests"] > 20 and bridges["int2"]["decisions"] > 0, bridges["int2"]
    assert report["field"]["uncommanded_seconds"] > 0      # int2's seconds while no bridge ran
    assert check_state_log(log, layouts(), acyclic=IDS) == []
    assert report["per_seed"][0]["completed"] > 0
