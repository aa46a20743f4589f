"""Recording runs as ROS 2 bags (MCAP), replaying them, and drawing them.

A lockstep ROS run recorded by bringup and the offline run of the same spec (trainer.evaluate
--record) must open with the same topics, types, schemas and QoS metadata, hold the same message
counts and, message for message, the same content; the files must be laid out as rosbag2's MCAP
storage writes them, which an independent decoder (mcap-ros2-support) reads from the schema text
alone. Replay must drive a controller node without SUMO and find no difference for the controller
that made the recording; the plots must come out of a bag, a state log and a report.
"""
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from bringup_helpers import finish, start_bringup
from msgs_py.bag import Bag, message_definition
from msgs_py.ros_codec import PLAN_QOS
from rosproc import start_ros_process
from trainer.evaluate import main as evaluate_main

DURATION = "240"
INTERGREEN_S = 5       # the corridor's yellow and all-red: a plan is taken when its intergreen ends
RUN = ("--controller", "fixed", "--scenario", "peak", "--duration", DURATION)
SEPARATOR = "=" * 80 + "\n"


@pytest.fixture(scope="module")
def bags(tmp_path_factory, ros_domain_id):
    """(ROS bag, offline bag, fcd of the offline run, state log of the ROS run, report, the wall
    time span of both runs in ns) of one spec."""
    tmp = tmp_path_factory.mktemp("recording")
    began_ns = time.time_ns()
    ros_bag, off_bag, fcd, state_log = tmp / "ros.mcap", tmp / "offline.mcap", tmp / "fcd.xml", tmp / "states.log"
    bringup = start_bringup(tmp, ros_domain_id, *RUN, "--record", str(ros_bag), "--report",
                            str(tmp / "report.json"), "--state-log", str(state_log))
    assert finish(bringup) == 0, bringup.describe()
    assert evaluate_main(["corridor.yaml", *RUN, "--seeds", "1", "--record", str(off_bag), "--fcd", str(fcd)]) == 0
    return ros_bag, off_bag, fcd, state_log, tmp / "report.json", (began_ns, time.time_ns())


def decoded(path: Path) -> dict[str, list]:
    """Per topic, (publish time: the simulated time, message as plain data) in log-time order,
    decoded by mcap-ros2-support from the schemas."""
    out: dict[str, list] = {}
    with open(path, "rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        for _, channel, message, msg in reader.iter_decoded_messages(log_time_order=True):
            if channel.topic == "/clock":
                value = (msg.clock.sec, msg.clock.nanosec)
            else:
                value = (msg.header.frame_id, msg.header.stamp.sec,
                         [(s.name, [(kv.key, kv.value) for kv in s.values]) for s in msg.status])
            out.setdefault(channel.topic, []).append((message.publish_time, value))
    return out


def test_a_bag_is_laid_out_as_rosbag2_writes_mcap(bags):
    ros_bag, off_bag, *_, (began_ns, ended_ns) = bags
    for path in (ros_bag, off_bag):
        bag = Bag(path)
        assert bag.profile == "ros2"
        assert bag.metadata["rosbag2"] == {"ROS_DISTRO": "jazzy"}
        assert bag.run_info["controller"] == "fixed" and bag.run_info["scenario"] == "peak"
        for name, topic in bag.topics.items():
            assert topic.schema_encoding == "ros2msg" and topic.message_encoding == "cdr", name
            assert topic.type_hash.startswith("RIHS01_") and len(topic.type_hash) == 7 + 64, name
            profiles = yaml.safe_load(topic.offered_qos_profiles)
            assert profiles and all(set(p) == {
                "history", "depth", "reliability", "durability", "deadline", "lifespan", "liveliness",
                "liveliness_lease_duration", "avoid_ros_namespace_conventions"} for p in profiles), name
        detectors = bag.topics["/int3/detectors"]
        assert detectors.type == "diagnostic_msgs/msg/DiagnosticArray"
        assert detectors.count == int(DURATION) + 1                # seconds 0..DURATION
        assert bag.topics["/clock"].type == "rosgraph_msgs/msg/Clock"
        assert bag.topics["/clock"].count == int(DURATION) + 1
        assert bag.topics["/network/metrics"].count == int(DURATION) // 10
        plan = yaml.safe_load(bag.topics["/int3/green_plan"].offered_qos_profiles)[0]
        assert plan["reliability"] == "reliable" and plan["liveliness"] == "automatic"
        assert plan["liveliness_lease_duration"] == {"sec": 1, "nsec": 0}      # PLAN_QOS's lease
        # a recorded run's /clock is reliable (msgs_py.ros_codec.RECORDED_CLOCK_QOS): a recorder
        # that falls behind gets it later rather than never
        assert yaml.safe_load(bag.topics["/clock"].offered_qos_profiles)[0]["reliability"] == "reliable"
        # log time is the wall time a message was received (written, offline), as rosbag2 logs
        # it; publish time the simulated second it is about, its header stamp
        assert began_ns < bag.start_ns <= bag.end_ns < ended_ns
        with open(path, "rb") as stream:
            published = [message.publish_time for _, _, message in make_reader(stream).iter_messages()]
        assert min(published) == 0 and max(published) == int(DURATION) * 10**9
        # the scenario's clock at stamp 0: the corridor's peak is its profile's 09:00-10:00
        assert (bag.run_info["clock_start_s"], bag.run_info["clock_start"]) == (str(9 * 3600), "09:00:00")
    # the schema carries every dependency after a separator line, each once
    schema = Bag(off_bag).topics["/int1/detectors"].schema
    assert schema.startswith((Path(sys.prefix) / "share/diagnostic_msgs/msg/DiagnosticArray.msg").read_text())
    deps = [part.split("\n", 1)[0] for part in schema.split(SEPARATOR)[1:]]
    assert deps == ["MSG: diagnostic_msgs/DiagnosticStatus", "MSG: diagnostic_msgs/KeyValue",
                    "MSG: std_msgs/Header", "MSG: builtin_interfaces/Time"]
    assert message_definition("rosgraph_msgs/msg/Clock").count(SEPARATOR) == 1


def unsigned(messages: list) -> list:
    """Messages without their plans' `auth` KeyValue: a ROS run's plans are signed (bringup's
    keys, msgs_py.plan_auth), the offline run's are not, and the rest is the same."""
    def strip(value):
        if len(value) != 3:             # /clock: (sec, nanosec)
            return value
        frame_id, sec, statuses = value
        return frame_id, sec, [(name, [kv for kv in values if kv[0] != "auth"]) for name, values in statuses]
    return [(t, strip(value)) for t, value in messages]


def test_a_ros_run_and_the_offline_run_hold_the_same_topics_schemas_and_messages(bags):
    ros_bag, off_bag, *_ = bags
    ros, off = Bag(ros_bag), Bag(off_bag)
    # the ROS run has the nodes' health and the plans the executors took and refused on top; everything else
    # is the same, QoS included
    taken = {name.replace("/green_plan", "/plan_taken") for name in off.topics if name.endswith("/green_plan")}
    refused = {name.replace("/plan_taken", "/plan_rejected") for name in taken}
    assert set(ros.topics) == set(off.topics) | {"/diagnostics"} | taken | refused
    assert all(ros.topics[name].count == 0 for name in refused)      # lockstep, nobody else: none refused
    assert ros.topics["/diagnostics"].count > 0
    for name, topic in off.topics.items():
        other = ros.topics[name]
        assert (other.type, other.schema, other.type_hash, other.offered_qos_profiles, other.count) == \
            (topic.type, topic.schema, topic.type_hash, topic.offered_qos_profiles, topic.count), name
    ros_messages, off_messages = decoded(ros_bag), decoded(off_bag)
    for name in off.topics:
        assert unsigned(ros_messages[name]) == off_messages[name], name
    for name in taken:      # lockstep, nothing else on the domain: every plan sent is one that ran,
        # but for one answering a decision the run ended before needing (within the last intergreen)
        ran, sent = ros_messages[name], ros_messages[name.replace("/plan_taken", "/green_plan")]
        assert sent[:len(ran)] == ran and len(sent) - len(ran) <= 1, name
        assert all(float(DURATION) - stamp_ns / 1e9 <= INTERGREEN_S for stamp_ns, _ in sent[len(ran):]), name
        assert all(value[2][0][1][-1][0] == "auth" for _, value in ros_messages[name]), name     # signed
    # the sim node stepped once the recorder said it had matched every publisher (the counts
    # above hold because of it: a publisher can see the recorder before the recorder sees it)
    recorder = [dict(kv) for _, (_, _, statuses) in ros_messages["/diagnostics"]
                for name, kv in statuses if name == "recorder"]
    assert any(r["unmatched_topics"] == "" for r in recorder), recorder
    frame = off_messages["/int3/detectors"][5][1]
    assert frame[0] == "int3" and frame[2][0][0] == "detectors" and frame[2][0][1][0] == ("stamp_s", "5.0")


def test_replay_checks_the_recording_controller_and_finds_a_different_one(bags):
    _, off_bag, *_ = bags
    same = subprocess.run([sys.executable, "-m", "sim_node.replay", str(off_bag), "--check", "fixed"],
                          capture_output=True, text=True, timeout=120)
    assert same.returncode == 0, same
    assert same.stdout.strip().splitlines()[-1].endswith(" compared, 0 differences")
    other = subprocess.run([sys.executable, "-m", "sim_node.replay", str(off_bag), "--check", "maxpressure"],
                           capture_output=True, text=True, timeout=120)
    assert other.returncode == 1, other
    assert "recorded phase" in other.stdout and not other.stdout.strip().endswith(" 0 differences")


def test_replay_drives_a_controller_node_without_sumo(bags, tmp_path, ros_domain_id, corridor_bundles):
    ros_bag, *_ = bags
    # the controller imports no SUMO (tests/without_sumo.py hides it)
    controller = start_ros_process(
        [sys.executable, str(Path(__file__).parent / "without_sumo.py"), "tsc_ros.controller", "--ros-args",
         "-r", "__ns:=/int3", "-p", "controller:=fixed", "-p", "use_sim_time:=true",
         "-p", f"bundle:={corridor_bundles()}"],
        name="controller", log_dir=tmp_path, domain_id=ros_domain_id)
    try:
        replay = start_ros_process([sys.executable, "-m", "sim_node.replay", str(ros_bag), "--compare",
                                    "--rate", "0", "--wait", "30"],
                                   name="replay", log_dir=tmp_path, domain_id=ros_domain_id)
        code = replay.finish(120)
    finally:
        controller.stop()
    assert code == 0, replay.describe() + controller.describe()
    assert "BLOCKED_IMPORTS_ATTEMPTED" not in controller.stderr(), controller.describe()
    last = replay.stdout().strip().splitlines()[-1]
    assert last.startswith("compare live controllers") and "of int3 compared, 0 differences" in last, last
    assert int(last.split(": ")[1].split()[0]) == Bag(ros_bag).topics["/int3/green_plan"].count


def test_plots_from_a_bag_a_state_log_and_a_report(bags, tmp_path):
    ros_bag, off_bag, fcd, state_log, report, _ = bags
    out = tmp_path / "plots"
    result = subprocess.run([sys.executable, "-m", "sim_node.plot", str(off_bag), "--out", str(out),
                             "--fcd", str(fcd), "--window", "0:240"], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result
    written = [Path(line) for line in result.stdout.split()]
    names = {p.name for p in written}
    assert names == {*(f"timing_int{k}.png" for k in range(1, 6)), *(f"queues_int{k}.png" for k in range(1, 6)),
                     "time_space.png"}
    for path in written:
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 10_000, path
    result = subprocess.run([sys.executable, "-m", "sim_node.plot", str(state_log), "--out", str(tmp_path / "log"),
                             "--config", "corridor.yaml"], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result
    assert sorted(Path(p).name for p in result.stdout.split()) == [f"timing_int{k}.png" for k in range(1, 6)]
    result = subprocess.run([sys.executable, "-m", "sim_node.plot", str(report), "--out", str(tmp_path / "rep")],
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0 and result.stdout.split() == [str(tmp_path / "rep" / "metrics.png")], result


@pytest.mark.parametrize("tool", ["sim_node.replay", "sim_node.plot", "msgs_py.bag"])
def test_bad_input_gets_one_error_line_naming_the_file(tool, tmp_path):
    not_a_bag = tmp_path / "notes.txt"
    not_a_bag.write_text("hello\n")
    for path, why in ((tmp_path / "missing.mcap", "no such file"), (not_a_bag, "not an MCAP")):
        argv = [sys.executable, "-m", tool, str(path)] + (["--out", str(tmp_path / "o")] if tool == "sim_node.plot" else [])
        result = subprocess.run(argv, capture_output=True, text=True, timeout=60)
        assert result.returncode == 2, result
        lines = result.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: ") and str(path) in lines[0], result.stderr
        assert why in lines[0] or (tool == "sim_node.plot" and "neither an MCAP bag" in lines[0]), lines[0]


def test_replay_names_an_unknown_topic(bags):
    _, off_bag, *_ = bags
    result = subprocess.run([sys.executable, "-m", "sim_node.replay", str(off_bag), "--topics", "/int9/detectors"],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and "'/int9/detectors'" in result.stderr and str(off_bag) in result.stderr, result
    assert "Traceback" not in result.stderr


def test_the_qos_text_is_what_a_publisher_offers_as_discovery_reports_it():
    from msgs_py.bag import as_discovered, qos_yaml, replay_qos
    [entry] = yaml.safe_load(qos_yaml([as_discovered(PLAN_QOS)]))
    assert entry["history"] == "unknown" and entry["depth"] == 0          # DDS does not announce them
    assert entry["deadline"] == {"sec": 9223372036, "nsec": 854775807}   # RMW_DURATION_INFINITE
    replayed = replay_qos(qos_yaml([as_discovered(PLAN_QOS)]))
    assert (replayed.reliability, replayed.durability, replayed.liveliness) == \
        (PLAN_QOS.reliability, PLAN_QOS.durability, PLAN_QOS.liveliness)
    assert replayed.liveliness_lease_duration == PLAN_QOS.liveliness_lease_duration
