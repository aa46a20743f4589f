"""DDS stays on loopback: the environment tsc_ros.ros_environment builds, the shipped Fast DDS profile, and
real processes that discover each other, exchange messages and bind every UDP socket to 127.0.0.1.
"""
import os
import socket
import subprocess
import sys
import time
import xml.etree.ElementTree as ElementTree

import pytest
import rclpy
import yaml
from builtin_interfaces.msg import Time
from rclpy.executors import SingleThreadedExecutor
from rosgraph_msgs.msg import Clock
from std_msgs.msg import String

from msgs_py.messages import DetectorFrame
from msgs_py.ros_codec import DETECTOR_QOS, MESSAGE_TYPE, detectors_topic, encode_detector_frame
from rosproc import loopback_violations, start_ros_process, udp_binds, watch_udp_binds
from tsc_ros.ros_environment import DOMAIN_ID_VARIABLE, FASTDDS_PROFILE, RosEnvironmentError, caller_domain_id, pick_domain_id, ros_environment

PROFILE_NS = {"dds": "http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"}

# Publishes one GreenPlan on /int3/green_plan every 0.1 s until SIGINT, like a controller node.
PLAN_PUBLISHER = """
import rclpy
from rclpy.executors import ExternalShutdownException
from msgs_py.messages import GreenPlan
from msgs_py.ros_codec import MESSAGE_TYPE, PLAN_QOS, encode_green_plan, green_plan_topic

rclpy.init()
node = rclpy.create_node("test_plan_publisher")
publisher = node.create_publisher(MESSAGE_TYPE, green_plan_topic("int3"), PLAN_QOS)
plan = encode_green_plan(GreenPlan("int3", 3600.0, 42, 2, 29.5, 2.0, "mappo"))
node.create_timer(0.1, lambda: publisher.publish(plan))
try:
    rclpy.spin(node)
except (KeyboardInterrupt, ExternalShutdownException):
    pass
finally:
    node.destroy_node()
    rclpy.try_shutdown()
"""


def echo_argv(topic: str, *options: str) -> list[str]:
    return [sys.executable, "-m", "tsc_ros.echo", topic, *options]


def echoed_messages(text: str) -> list[dict]:
    return [document for document in yaml.safe_load_all(text) if document is not None]


def values_of(echoed: dict) -> dict[str, str]:
    [status] = echoed["status"]
    return {pair["key"]: pair["value"] for pair in status["values"]}


# ---------------------------------------------------------------------------------------------
# The environment
# ---------------------------------------------------------------------------------------------

def test_ros_environment_sets_the_loopback_variables_on_a_copy():
    base = {"PATH": "/usr/bin", "ROS_LOCALHOST_ONLY": "1", "ROS_DISCOVERY_SERVER": "10.0.0.1",
            "ROS_STATIC_PEERS": "192.168.1.7", "RMW_IMPLEMENTATION": "rmw_cyclonedds_cpp",
            "FASTRTPS_DEFAULT_PROFILES_FILE": "/elsewhere.xml"}
    environment = ros_environment(17, base=base)
    assert environment["FASTRTPS_DEFAULT_PROFILES_FILE"] == str(FASTDDS_PROFILE)
    assert FASTDDS_PROFILE.is_file()
    assert FASTDDS_PROFILE.parent.name == "params"
    assert environment["RMW_IMPLEMENTATION"] == "rmw_fastrtps_cpp"
    assert environment["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "SYSTEM_DEFAULT"
    assert environment["ROS_DOMAIN_ID"] == "17"
    assert environment[DOMAIN_ID_VARIABLE] == "17"
    assert environment["PATH"] == "/usr/bin"
    for widening in ("ROS_LOCALHOST_ONLY", "ROS_DISCOVERY_SERVER", "ROS_STATIC_PEERS"):
        assert widening not in environment
    assert base["RMW_IMPLEMENTATION"] == "rmw_cyclonedds_cpp"  # the base is not modified


def test_explicit_tsc_ros_domain_id_wins_over_ros_domain_id_and_pid():
    assert pick_domain_id({DOMAIN_ID_VARIABLE: "23", "ROS_DOMAIN_ID": "5"}, pid=1234) == 23
    assert ros_environment(base={DOMAIN_ID_VARIABLE: "23"})["ROS_DOMAIN_ID"] == "23"


def test_an_exported_ros_domain_id_is_honoured_unless_isolated():
    assert pick_domain_id({"ROS_DOMAIN_ID": "91"}, pid=1234) == 91
    assert ros_environment(base={"ROS_DOMAIN_ID": "91"})["ROS_DOMAIN_ID"] == "91"
    with pytest.raises(RosEnvironmentError, match="ROS_DOMAIN_ID=150 outside 0..101"):
        pick_domain_id({"ROS_DOMAIN_ID": "150"}, pid=1234)


def test_an_isolated_derived_domain_id_ignores_ros_domain_id_and_stays_in_1_to_101():
    for pid in (0, 100, 101, 4_194_303):
        assert 1 <= pick_domain_id({"ROS_DOMAIN_ID": "0"}, pid=pid, isolated=True) <= 101


def test_derived_domain_id_moves_past_a_domain_in_use_on_this_host():
    pid = 4242
    first_choice = pick_domain_id({}, pid=pid)
    occupant = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        # participant 0's discovery port of that domain, as a running ROS process would hold it
        occupant.bind(("127.0.0.1", 7400 + 250 * first_choice + 10))
        second_choice = pick_domain_id({}, pid=pid)
    finally:
        occupant.close()
    assert second_choice != first_choice
    assert 1 <= second_choice <= 101


def test_sibling_lanes_of_one_parent_never_share_a_domain_even_past_one_in_use():
    for pid in (0, 57, 100, 4_194_303):
        picks = [pick_domain_id({}, pid=pid, lane=(i, 3)) for i in range(3)]
        assert len(set(picks)) == 3 and all(1 <= d <= 101 for d in picks), picks
        assert [(d - 1) % 3 for d in picks] == [0, 1, 2]
    # lane 0's choice taken by another run: lane 0 moves on within its own lane, past lane 1's
    first = pick_domain_id({}, pid=57, lane=(0, 2))
    occupant = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        occupant.bind(("127.0.0.1", 7400 + 250 * first + 10))
        moved = pick_domain_id({}, pid=57, lane=(0, 2))
    finally:
        occupant.close()
    assert moved != first and (moved - 1) % 2 == 0
    assert moved != pick_domain_id({}, pid=57, lane=(1, 2))
    # one lane is the plain derivation
    assert pick_domain_id({}, pid=4242, lane=(0, 1)) == pick_domain_id({}, pid=4242)
    for lane in ((2, 2), (-1, 2), (0, 0), (0, 102)):
        with pytest.raises(RosEnvironmentError, match="lane"):
            pick_domain_id({}, pid=1, lane=lane)


@pytest.mark.parametrize("text", ["seven", "102", "-1", "3.0"])
def test_bad_tsc_ros_domain_id_is_refused(text):
    with pytest.raises(RosEnvironmentError, match=DOMAIN_ID_VARIABLE):
        pick_domain_id({DOMAIN_ID_VARIABLE: text})


def test_empty_tsc_ros_domain_id_counts_as_unset():
    assert 1 <= pick_domain_id({DOMAIN_ID_VARIABLE: ""}, pid=77) <= 101
    assert caller_domain_id({DOMAIN_ID_VARIABLE: "", "ROS_DOMAIN_ID": ""}) is None


def test_watchers_join_tsc_ros_domain_id_else_ros_domain_id():
    assert caller_domain_id({DOMAIN_ID_VARIABLE: "12", "ROS_DOMAIN_ID": "30"}) == 12
    assert caller_domain_id({"ROS_DOMAIN_ID": "30"}) == 30
    assert caller_domain_id({}) is None


def test_session_environment_is_applied_for_in_process_rclpy(ros_domain_id):
    assert os.environ["ROS_DOMAIN_ID"] == str(ros_domain_id)
    assert os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"] == str(FASTDDS_PROFILE)


# ---------------------------------------------------------------------------------------------
# The profile, read statically
# ---------------------------------------------------------------------------------------------

def test_profile_declares_only_shared_memory_and_loopback_udp_with_unicast_discovery():
    root = ElementTree.parse(FASTDDS_PROFILE).getroot()
    descriptors = root.findall(".//dds:transport_descriptor", PROFILE_NS)
    kinds = sorted(d.findtext("dds:type", namespaces=PROFILE_NS) for d in descriptors)
    assert kinds == ["SHM", "UDPv4"]
    [udp] = [d for d in descriptors if d.findtext("dds:type", namespaces=PROFILE_NS) == "UDPv4"]
    allowed = [a.text for a in udp.findall("dds:interfaceWhiteList/dds:address", PROFILE_NS)]
    assert allowed == ["127.0.0.1"]
    [participant] = root.findall(".//dds:participant", PROFILE_NS)
    assert participant.get("is_default_profile") == "true"
    rtps = participant.find("dds:rtps", PROFILE_NS)
    assert rtps.findtext("dds:useBuiltinTransports", namespaces=PROFILE_NS) == "false"
    builtin = rtps.find("dds:builtin", PROFILE_NS)
    assert builtin.find("dds:metatrafficMulticastLocatorList", PROFILE_NS) is None
    assert rtps.find("dds:defaultMulticastLocatorList", PROFILE_NS) is None
    for locator_list in ("metatrafficUnicastLocatorList", "initialPeersList"):
        addresses = [a.text for a in builtin.findall(
            f"dds:{locator_list}/dds:locator/dds:udpv4/dds:address", PROFILE_NS)]
        assert addresses == ["127.0.0.1"], locator_list


# ---------------------------------------------------------------------------------------------
# Real processes
# ---------------------------------------------------------------------------------------------

def test_publisher_and_echo_exchange_a_plan_with_every_udp_socket_on_loopback(
        tmp_path, ros_domain_id):
    publisher = start_ros_process([sys.executable, "-c", PLAN_PUBLISHER], name="publisher",
                                  log_dir=tmp_path, domain_id=ros_domain_id)
    echo = None
    try:
        echo = start_ros_process(echo_argv("/int3/green_plan", "--once", "--timeout", "20"),
                                 name="echo", log_dir=tmp_path, domain_id=ros_domain_id)
        finished = watch_udp_binds([publisher, echo], until=lambda: not echo.running(),
                                   timeout_s=30.0)
        assert finished, echo.describe()
        assert echo.wait(1.0) == 0, echo.describe()
        publisher.sample_udp_binds()
        assert publisher.running(), publisher.describe()
    finally:
        if echo is not None:
            echo.stop()
        publisher_exit = publisher.stop()

    for process in (publisher, echo):
        assert process.binds_seen, f"no UDP socket seen for {process.describe()}"
        assert loopback_violations(process.binds_seen) == [], process.describe()
        assert "XMLPARSER" not in process.stderr(), process.describe()
    assert publisher_exit == 0, publisher.describe()

    [echoed] = echoed_messages(echo.stdout())
    assert echoed["header"]["frame_id"] == "int3"
    assert echoed["header"]["stamp"] == {"sec": 3600, "nanosec": 0}
    [status] = echoed["status"]
    assert status["name"] == "green_plan"
    assert status["hardware_id"] == "int3"
    assert status["level"] == "\0"
    assert values_of(echoed) == {"stamp_s": "3600.0", "decision_id": "42", "phase": "2",
                                 "green_s": "29.5", "delta_s": "2.0", "controller": "mappo"}
    assert echo.stdout().rstrip().endswith("---")


def test_in_process_node_reaches_echo_subprocesses_and_stays_on_loopback(
        tmp_path, ros_domain_id):
    # One node in this test process publishes three kinds of topic; three echo subprocesses
    # watch them: a DiagnosticArray topic named by the codec, /clock, and a topic whose type
    # echo can only learn from the ROS graph.
    frame = DetectorFrame(
        intersection="int3", stamp_s=61.0, phase_index=0, interval="green", elapsed_s=12.0,
        decision_due=False, decision_id=3, next_phase_index=1, green_s=(25.0, 20.0),
        lane_ids=("s_n_in_0", "w_e_in_0"), counts=(5, 2), halting=(4, 0),
        speeds_mps=(0.5, 11.0), departures=(1, 1))
    detectors = encode_detector_frame(frame)
    clock = Clock(clock=Time(sec=61, nanosec=500_000_000))
    note = String(data="int3 detector e_w_in_1 stuck")
    context = rclpy.Context()
    rclpy.init(context=context)
    executor = SingleThreadedExecutor(context=context)
    node = rclpy.create_node("test_in_process_publisher", context=context)
    echoes = []
    try:
        publishers = [
            (node.create_publisher(MESSAGE_TYPE, detectors_topic("int3"), DETECTOR_QOS),
             detectors),
            (node.create_publisher(Clock, "/clock", 10), clock),
            (node.create_publisher(String, "/int3/maintenance_note", 10), note),
        ]
        node.create_timer(0.1, lambda: [pub.publish(msg) for pub, msg in publishers])
        executor.add_node(node)
        for name, topic in (("echo_detectors", "/int3/detectors"), ("echo_clock", "/clock"),
                            ("echo_note", "/int3/maintenance_note")):
            echoes.append(start_ros_process(echo_argv(topic, "--once", "--timeout", "30"),
                                            name=name, log_dir=tmp_path,
                                            domain_id=ros_domain_id))
        own_binds = set()
        deadline = time.monotonic() + 40.0
        while any(echo.running() for echo in echoes) and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
            for echo in echoes:
                echo.sample_udp_binds()
            own_binds |= udp_binds(os.getpid())
        for echo in echoes:
            assert echo.wait(1.0) == 0, echo.describe()
    finally:
        for echo in echoes:
            echo.stop()
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=context)

    assert own_binds, "the test process holds no UDP socket: did its participant start?"
    assert loopback_violations(own_binds) == []
    for echo in echoes:
        assert echo.binds_seen and loopback_violations(echo.binds_seen) == [], echo.describe()
    echo_detectors, echo_clock, echo_note = echoes
    [echoed] = echoed_messages(echo_detectors.stdout())
    assert echoed["status"][0]["name"] == "detectors"
    values = values_of(echoed)
    assert values["in/s_n_in_0/count"] == "5"
    assert values["in/s_n_in_0/halting"] == "4"
    assert values["in/w_e_in_0/speed_mps"] == "11.0"
    assert values["green_s[1]"] == "20.0"
    assert echoed_messages(echo_clock.stdout()) == [
        {"clock": {"sec": 61, "nanosec": 500_000_000}}]
    assert echoed_messages(echo_note.stdout()) == [{"data": "int3 detector e_w_in_1 stuck"}]


def test_echo_once_exits_1_when_nothing_arrives_in_time(tmp_path, ros_domain_id):
    echo = start_ros_process(echo_argv("/int9/green_plan", "--once", "--timeout", "1.5"),
                             name="echo", log_dir=tmp_path, domain_id=ros_domain_id)
    try:
        exit_code = echo.wait(20.0)
    finally:
        echo.stop()
    assert exit_code == 1, echo.describe()
    assert echo.stdout() == ""
    assert "nothing received on /int9/green_plan within 1.5 s" in echo.stderr()


def test_echo_without_a_domain_is_a_usage_error(tmp_path):
    environment = {key: value for key, value in os.environ.items()
                   if key not in (DOMAIN_ID_VARIABLE, "ROS_DOMAIN_ID")}
    result = subprocess.run(echo_argv("/int3/green_plan", "--once"), env=environment,
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    assert "TSC_ROS_DOMAIN_ID" in result.stderr
