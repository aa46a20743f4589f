"""The nodes' ROS parameters as a stock `ros2 param` client sees them, over the parameter
services: every parameter listed answers get (what `ros2 param dump` does), a live parameter
takes effect, a restart-only one is refused with a reason, integers are taken for floats, and a
bad value at start-up exits 2 with one line naming the parameter."""
import os
import subprocess
import sys
import threading
from pathlib import Path

import pytest
import rclpy
from rcl_interfaces.msg import ParameterType
from rclpy.executors import SingleThreadedExecutor
from rclpy.lifecycle import TransitionCallbackReturn
from rclpy.parameter import Parameter, parameter_value_to_python
from rclpy.parameter_client import AsyncParameterClient

from rosproc import REPOSITORY_ROOT
from sim_node.config import DEFAULT_POLICY_DIR
from sim_node.node import SimNode
from sim_node.parameters import SIM_PARAMETERS
from sim_node.threads import EVENT_THREAD_PREFIX
from tsc_ros.controller import ControllerNode
from tsc_ros.controller import PARAMETERS as CONTROLLER_PARAMETERS


@pytest.fixture
def ros():
    """A context, an executor, and a parameter client of a given node name."""
    context = rclpy.Context()
    nodes = []

    def start(node_class, *args):
        rclpy.init(context=context, args=["--ros-args", *args])
        node = node_class(context=context)
        probe = rclpy.create_node("param_probe", context=context)
        nodes.extend([node, probe])
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        executor.add_node(probe)
        client = AsyncParameterClient(probe, node.get_fully_qualified_name())
        assert client.wait_for_services(timeout_sec=20.0)

        def call(future):
            executor.spin_until_future_complete(future, timeout_sec=20.0)
            assert future.done()
            return future.result()
        return node, client, call

    try:
        yield start
    finally:
        for node in nodes:
            node.destroy_node()
        rclpy.try_shutdown(context=context)


def dump(client, call) -> dict:
    """Name -> value of every parameter the node lists, as `ros2 param dump` gets them."""
    names = call(client.list_parameters()).result.names
    values = call(client.get_parameters(names)).values
    assert len(values) == len(names)           # an uninitialized parameter would empty the answer
    return {n: parameter_value_to_python(v) for n, v in zip(names, values)}


def test_controller_parameters_dump_completely_and_live_ones_take_effect(ros, tmp_path, corridor_bundles):
    bundle = corridor_bundles(actuation="gap_out,skip,presence")      # no policy; the shipped policy's actuation
    node, client, call = ros(ControllerNode, "-r", "__ns:=/int3", "-p", "sim_timeout_s:=3",
                             "-p", f"bundle:={bundle}")
    assert node.trigger_configure() == TransitionCallbackReturn.SUCCESS    # builds the controller
    assert node.sim_timeout_s == 3.0 and isinstance(node.sim_timeout_s, float)   # an integer for a float
    dumped = dump(client, call)
    assert {p.name for p in CONTROLLER_PARAMETERS} | {"use_sim_time"} <= set(dumped)
    assert dumped["neighbours"] == [] and dumped["stale_after_s"] == 2.0 and dumped["controller"] == "fixed"
    assert dumped["sim_timeout_s"] == 3.0 and isinstance(dumped["sim_timeout_s"], float)   # a double, as declared
    described = call(client.describe_parameters(["bundle", "stale_after_s"])).descriptors
    assert described[0].read_only and described[0].description
    assert not described[1].read_only and described[1].floating_point_range[0].from_value == 0.0

    [result] = call(client.set_parameters([Parameter("stale_after_s", Parameter.Type.INTEGER, 5)])).results
    assert result.successful and node.stale_after_s == 5.0
    [value] = call(client.get_parameters(["stale_after_s"])).values
    assert value.type == ParameterType.PARAMETER_DOUBLE and value.double_value == 5.0   # still a double
    [result] = call(client.set_parameters([Parameter("stale_after_s", value=-1.0)])).results
    assert not result.successful and "stale_after_s" in result.reason and node.stale_after_s == 5.0
    for name, value in (("bundle", str(tmp_path)), ("neighbours", ["int2"])):
        [result] = call(client.set_parameters([Parameter(name, value=value)])).results
        assert not result.successful and result.reason, name
    assert node.layout.neighbours == ("int2", "int4")

    [result] = call(client.set_parameters([Parameter("controller", value="maxpressure")])).results
    assert result.successful and node.controller.name == "maxpressure" and node.kind == "maxpressure"
    [result] = call(client.set_parameters([Parameter("controller", value="rl")])).results   # no policy
    assert not result.successful and "policy" in result.reason and node.controller.name == "maxpressure"
    [result] = call(client.set_parameters([Parameter("policy", value=str(DEFAULT_POLICY_DIR)),
                                           Parameter("controller", value="rl")])).results[-1:]
    assert result.successful and node.controller.name == "rl"
    assert node.controller.label == f"rl:{DEFAULT_POLICY_DIR.name}"          # what its plans say
    missing = str(tmp_path / "no_policy")
    [result] = call(client.set_parameters([Parameter("policy", value=missing)])).results
    assert not result.successful and node.controller.label == f"rl:{DEFAULT_POLICY_DIR.name}"
    assert result.reason.startswith(f"parameter policy={missing!r}: ") and "manifest.json" in result.reason


def test_the_sim_node_stays_on_wall_time_as_the_clock_source(ros):
    node, client, call = ros(SimNode, "-p", "duration:=60")
    [result] = call(client.set_parameters([Parameter("use_sim_time", value=True)])).results
    assert not result.successful and "publishes /clock" in result.reason
    assert node.get_parameter("use_sim_time").value is False


def test_sim_node_parameters_dump_completely_and_rate_and_reads_are_live(ros):
    node, client, call = ros(SimNode, "-p", "duration:=60", "-p", "rate:=5")
    assert node.settings.rate == 5.0
    dumped = dump(client, call)
    assert {p.name for p in SIM_PARAMETERS} | {"use_sim_time"} <= set(dumped)
    [result] = call(client.set_parameters([Parameter("rate", value=20.0)])).results
    assert result.successful and node.settings.rate == 20.0
    [result] = call(client.set_parameters([Parameter("duration", value=10)])).results
    assert not result.successful and result.reason and node.settings.spec.duration_s == 60
    # fixed time reads no neighbour: by default no other frame is sent for or awaited by a node
    assert node._reads["int3"] == frozenset()
    # a controller swapped live for one that reads its neighbours gets their frames at decisions
    [result] = call(client.set_parameters([Parameter("reads", value="int3=int2,int4")])).results
    assert result.successful and node._reads["int3"] == {"int2", "int4"} and node._reads["int2"] == frozenset()
    [result] = call(client.set_parameters([Parameter("reads", value="int3=int9")])).results
    assert not result.successful and "reads" in result.reason and node._reads["int3"] == {"int2", "int4"}


def test_a_pinned_sim_node_moves_its_dds_timer_thread_to_the_other_cpus(ros):
    """move_dds_timer: a sim node pinned to one CPU (as bringup pins it) moves its Fast DDS timer
    thread (dds.ev.*) to the machine's other CPUs, and no other thread."""
    allowed = os.sched_getaffinity(0)
    own = min(allowed)

    def affinities() -> dict[int, tuple[str, set[int]]]:
        tasks = Path("/proc/self/task")
        return {int(t.name): ((t / "comm").read_text().strip(), os.sched_getaffinity(int(t.name)))
                for t in tasks.iterdir()}

    before = affinities()
    os.sched_setaffinity(0, {own})          # this thread builds the node: pinned, as bringup pins it
    try:
        ros(SimNode, "-p", "duration:=60", "-p", "move_dds_timer:=true")
        after = affinities()
        timers = {tid for tid, (name, _) in after.items() if name.startswith(EVENT_THREAD_PREFIX)}
        assert timers
        # on one CPU there is nowhere else to go
        assert all(after[tid][1] == (allowed - {own} or allowed) for tid in timers)
        others = {tid for tid in after if tid not in timers and tid in before and tid != threading.get_native_id()}
        assert all(after[tid][1] == before[tid][1] for tid in others)
    finally:
        os.sched_setaffinity(0, allowed)
        for tid, (name, _) in affinities().items():       # the pytest process's threads as they were
            if name.startswith(EVENT_THREAD_PREFIX):
                os.sched_setaffinity(tid, allowed)


@pytest.mark.parametrize("module,override,name", [
    ("tsc_ros.controller", "stale_after_s:=-1", "stale_after_s"),
    ("tsc_ros.controller", "controller:=3", "controller"),
    ("sim_node", "rate:=0", "rate"),
    ("sim_node", "seed:=x", "seed"),
    ("sim_node", "actuation:=presence", "actuation"),          # presence needs gap_out
    ("sim_node", "frames:=decisions -p mode:=realtime", "frames"),   # a field detector reports every second
    ("sim_node", "frames:=some", "frames"),
    ("sim_node", "reads:=int1=int9", "reads"),                  # not an intersection of the corridor
    ("sim_node", "reads:=int1", "reads"),
    ("sim_node", "timing_log:=/nonexistent/sim_node.txt", "timing_log"),
    ("sim_node", "move_dds_timer:=1", "move_dds_timer"),
    ("sim_node", "use_sim_time:=true", "use_sim_time"),            # the /clock source itself
    ("tsc_ros.controller", "timing_log:=/nonexistent/controller_int3.txt", "timing_log"),
    # a controller runs from a bundle, and says so when it has none or a wrong one
    ("tsc_ros.controller", "intersection:=int3 -p controller:=rl", "bundle"),
    ("tsc_ros.controller", "intersection:=int3 -p bundle:=params", "bundle"),
])
def test_a_bad_parameter_exits_2_with_one_line_naming_it(module, override, name):
    done = subprocess.run([sys.executable, "-m", module, "--ros-args", "-p", *override.split()],
                          capture_output=True, text=True, timeout=120, cwd=REPOSITORY_ROOT)
    assert done.returncode == 2, done.stderr
    lines = [line for line in (done.stdout + done.stderr).splitlines() if line.strip()]
    assert len(lines) == 1 and f"parameter {name}" in lines[0] and "Traceback" not in lines[0], lines


def test_a_controller_refuses_a_policy_trained_with_other_actuation_than_the_signals_run(ros, corridor_bundles):
    node, client, call = ros(ControllerNode, "-r", "__ns:=/int3", "-p", f"bundle:={corridor_bundles()}",
                             "-p", "controller:=rl", "-p", f"policy:={DEFAULT_POLICY_DIR}")
    assert node.trigger_configure() != TransitionCallbackReturn.SUCCESS        # trained with gap_out,skip,presence


def test_a_policy_swap_is_refused_when_the_new_policy_was_trained_with_other_actuation(ros, corridor_bundles):
    node, client, call = ros(ControllerNode, "-r", "__ns:=/int2",
                             "-p", f"bundle:={corridor_bundles(actuation='gap_out,skip,presence')}")
    assert node.trigger_configure() == TransitionCallbackReturn.SUCCESS
    [result] = call(client.set_parameters([Parameter("policy", value=str(DEFAULT_POLICY_DIR)),
                                           Parameter("controller", value="rl")])).results[-1:]
    assert result.successful and node.controller.label == f"rl:{DEFAULT_POLICY_DIR.name}"
    other = str(DEFAULT_POLICY_DIR.parent / "corridor_mappo_neighbor_randomized")
    [result] = call(client.set_parameters([Parameter("policy", value=other)])).results
    assert not result.successful and "trained with local actuation none" in result.reason
    assert node.controller.label == f"rl:{DEFAULT_POLICY_DIR.name}"              # the running one stays
