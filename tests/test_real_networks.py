"""A network brought as real ones arrive (tests/byo_nets.py: netconvert from plain XML, numeric
traffic-light ids, one program without any yellow, an approach that ends in a sub-metre lane,
route files from 07:00 and a .sumocfg) runs from a three-line YAML: offline and over ROS, every
controller, and training.
"""
from __future__ import annotations

import itertools
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from bringup_helpers import bringup_argv, finish, read_report
from byo_nets import BEGIN_S, WINDOW_S, build_city, build_crossings, city_yaml
from msgs_py.messages import DetectorFrame
from msgs_py.names import green_plan_topic, ros_name
from rosproc import start_ros_process
from sim_node.config import ConfigError, load_config, uncontrolled_note
from tsc_ros.baselines import MaxPressureSpec
from sim_node.demand import scenario_demand
from sim_node.invariants import check_state_log
from tsc_ros.layout import IntersectionLayout, Link, PhaseLayout, standard_transition
from sim_node.metrics import read_tripinfo
from sim_node.network import SUMO_BIN, load_network
from sim_node.simulation import Simulation, SimulationOptions
from trainer.evaluate import EpisodeSpec, run_episode
from tsc_ros.baselines import MaxPressureController

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def city(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("city")
    build_city(folder)
    return city_yaml(folder)


@pytest.fixture(scope="module")
def crossings(tmp_path_factory) -> Path:
    return build_crossings(tmp_path_factory.mktemp("crossings"))


def evaluate_cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "trainer.evaluate", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=300)


def test_three_lines_name_the_net_its_traffic_lights_window_and_ros_names(city):
    assert len(city.read_text().splitlines()) == 3
    cfg = load_config(city)
    assert cfg.ids == ("101", "202")                         # every traffic light of the net
    assert cfg.route_demand and cfg.default_scenario == "routes"
    assert (cfg.simulation.begin_s, cfg.simulation.end_s, cfg.simulation.window_s) == (BEGIN_S, BEGIN_S + WINDOW_S, WINDOW_S)
    assert [ros_name(i) for i in cfg.ids] == ["tl_101", "tl_202"]
    assert green_plan_topic("101") == "/tl_101/green_plan"


def test_a_controller_in_the_namespace_of_a_ros_name_controls_its_traffic_light(city, tmp_path):
    """Started by hand as `-r __ns:=/tl_101` without an `intersection` parameter, a controller
    node takes its namespace for the id; the ROS name is mapped back to the net's id."""
    from rosproc import write_bundle
    from tsc_ros.bundle import BundleError, build_controller, read_bundle
    bundle = read_bundle(write_bundle(tmp_path, str(city)))
    layout, _ = build_controller(bundle, "tl_101", "maxpressure")
    assert layout.id == "101"
    with pytest.raises(BundleError, match="tl_999"):
        build_controller(bundle, "tl_999", "maxpressure")


def test_the_programs_intergreens_are_kept_and_no_yellow_clearance_is_no_phase(city):
    network = load_network(load_config(city))
    own = network.layouts["101"]                # netconvert's program: green, 3 s yellow, green, ...
    assert [p.initial_green_s for p in own.phases] == [42, 42]
    assert [[(s.interval, s.duration_s) for s in p.transition] for p in own.phases] == [[("yellow", 3)]] * 2
    # the program starts with its phase 0 at offset 17 (SUMO: position (t - offset) mod cycle)
    assert own.program_start_s == 17
    no_yellow = network.layouts["202"]          # 30 s, 4 s clearance, 2 s red, 20 s, 4 s, 2 s
    assert [p.initial_green_s for p in no_yellow.phases] == [30, 20]
    for phase in no_yellow.phases:
        clearance, red = phase.transition
        assert (clearance.interval, clearance.duration_s, red.interval, red.duration_s) == ("yellow", 4, "all_red", 2)
        assert "y" not in clearance.state and "G" in clearance.state     # a step that only ends movements


def test_an_approach_ending_in_a_sub_metre_lane_sees_its_queue_upstream(city):
    cfg = load_config(city)
    network = load_network(cfg)
    layout = network.layouts["202"]
    short = [lane for lane in layout.in_lanes if layout.lane_lengths_m[lane] < 1.0]
    assert short, layout.lane_lengths_m
    for lane in short:
        pieces = layout.detector_stretch[lane]
        assert pieces[0][0] == lane and len(pieces) == 2
        assert sum(end - start for _, start, end in pieces) == pytest.approx(cfg.detectors.range_m)
    demand = scenario_demand(cfg, network, "routes", duration_s=WINDOW_S)
    most = 0
    with Simulation(network, demand, SimulationOptions(seed=0)) as sim:
        while not sim.done:
            frame: DetectorFrame = sim.advance()["202"]
            most = max(most, max(frame.halting[layout.in_lanes.index(lane)] for lane in short))
    assert most >= 3          # more queued vehicles than fit on the sub-metre lane itself


def plain_sumo(folder: Path, *inputs: str) -> tuple:
    """Plain SUMO in `folder` on `inputs` (``-c CFG``, or ``-n NET -r ROUTES --begin B --end E``)
    with seed 0 and no teleports: (its trip metrics over WINDOW_S, its tripinfo file)."""
    trip = folder / "plain-tripinfo.xml"
    subprocess.run([str(SUMO_BIN / "sumo"), *inputs, "--seed", "0", "--time-to-teleport", "-1",
                    "--tripinfo-output", str(trip), "--tripinfo-output.write-unfinished", "true",
                    "--tripinfo-output.write-undeparted", "true", "--no-step-log", "true", "--no-warnings", "true"],
                   cwd=folder, check=True, capture_output=True)
    return read_tripinfo(trip, WINDOW_S, 0), trip


def assert_same_run(ours: dict, plain) -> None:
    """Our run's metrics and plain SUMO's: the same trips, the same times within 1 %."""
    assert ours["completed"] == plain.completed > 300
    assert ours["ad_s"] == pytest.approx(plain.ad_s, rel=0.01)
    assert ours["att_s"] == pytest.approx(plain.att_s, rel=0.01)


def test_fixed_runs_the_nets_own_programs_as_plain_sumo_does(city):
    assert_same_run(run_episode(EpisodeSpec(str(city), "fixed", "", 0, 0)), plain_sumo(city.parent, "-c", "city.sumocfg")[0])


def test_pedestrian_crossings_signal_heads_show_what_the_program_shows(crossings, tmp_path):
    """Signals with pedestrian crossings (netconvert numbers their signal heads after the vehicle
    links): every state carries the heads, none is a movement; fixed runs the programs as plain
    SUMO does with the pedestrians walking; MaxPressure keeps the invariants."""
    network = load_network(load_config(crossings))
    assert len(network.layouts) == 4
    for layout in network.layouts.values():
        signals = {len(p.green_state) for p in layout.phases}
        assert len(signals) == 1 and signals.pop() > len(layout.links), layout.id
        assert all(k < len(layout.links) for p in layout.phases for k in p.served_links)
        assert len(layout.all_red_state()) == len(layout.phases[0].green_state)
        # the pedestrian clearance after each green (the walk ends, vehicles go on) is an
        # intergreen step, run whole
        n = len(layout.links)
        for p in layout.phases:
            clearance = p.transition[0].state
            assert clearance[:n] == p.green_state[:n] and set(clearance[n:]) == {"r"} != set(p.green_state[n:]), p
    log = tmp_path / "fixed.log"
    ours = run_episode(EpisodeSpec(str(crossings), "fixed", "", 0, 0, state_log=str(log)))
    assert check_state_log(log, network.layouts) == []
    plain, trip = plain_sumo(crossings.parent, "-n", "x.net.xml", "-r", "x.rou.xml,x.ped.xml",
                             "--begin", "0", "--end", str(WINDOW_S))
    assert trip.read_text().count("<personinfo") > 100
    assert_same_run(ours, plain)
    log = tmp_path / "maxpressure.log"
    m = run_episode(EpisodeSpec(str(crossings), "maxpressure", "", 0, 0, state_log=str(log)))
    assert m["completed"] > 300 and check_state_log(log, network.layouts, network.layouts) == []


def _plain_sumo_equals_fixed(config: Path, net: str, routes: str, folder: Path, begin_s: int = 0) -> None:
    assert_same_run(run_episode(EpisodeSpec(str(config), "fixed", "", 0, 0)),
                    plain_sumo(folder, "-n", net, "-r", routes, "--begin", str(begin_s),
                               "--end", str(begin_s + WINDOW_S))[0])


def test_an_exclusive_pedestrian_phase_runs_whole_within_the_intergreen(crossings, tmp_path):
    """A step that gives only pedestrians green (a Barnes dance) is no green phase to choose: it
    is part of the intergreen after the vehicle phase before it, run whole every cycle, so
    `fixed` still runs the program as plain SUMO does; the vehicle phases stay the two."""
    text = (crossings.parent / "x.net.xml").read_text()
    yellow = '<phase duration="3"  state="yyyyyrrrrryyyyyrrrrrrrrr"/>'
    start = text.index('<tlLogic id="A0"')
    at = text.index(yellow, start) + len(yellow)
    text = text[:at] + (f'<phase duration="8" state="{"r" * 20}GGGG"/><phase duration="2" state="{"r" * 24}"/>'
                        ) + text[at:]
    folder = tmp_path
    (folder / "x.net.xml").write_text(text)
    for name in ("x.rou.xml", "x.ped.xml"):
        (folder / name).write_text((crossings.parent / name).read_text())
    config = folder / "x.yaml"
    config.write_text(crossings.read_text())
    layout = load_network(load_config(config)).layouts["A0"]
    assert len(layout.phases) == 2
    assert [(st.interval, st.state[20:], st.duration_s) for st in layout.phases[0].transition][-2:] == [
        ("all_red", "GGGG", 8), ("all_red", "rrrr", 2)]        # all red for the vehicles
    _plain_sumo_equals_fixed(config, "x.net.xml", "x.rou.xml,x.ped.xml", folder)
    network = load_network(load_config(config))
    for controller, acyclic in (("fixed", ()), ("maxpressure", network.layouts)):
        log = folder / f"{controller}.log"
        run_episode(EpisodeSpec(str(config), controller, "", 0, 0, state_log=str(log)))
        assert check_state_log(log, network.layouts, acyclic) == [], controller


def _with_program_101(city: Path, folder: Path, phases: list[tuple[int, str]]) -> Path:
    """A YAML over the city net with 101's program (SUMO runs its last) replaced by `phases`."""
    text = (city.parent / "city.net.xml").read_text()
    rows = "".join(f'<phase duration="{d}" state="{st}"/>' for d, st in phases)
    text = re.sub(r'(<tlLogic id="101" type="static" programID="own" offset="17">).*?(</tlLogic>)',
                  lambda m: m.group(1) + rows + m.group(2), text, flags=re.S)
    (folder / "lead.net.xml").write_text(text)
    config = folder / "lead.yaml"
    config.write_text(f"network: {{kind: sumo, net_file: lead.net.xml, route_files: [{city.parent / 'city.rou.xml'}]}}\n"
                      f"simulation: {{begin_s: {BEGIN_S}, end_s: {BEGIN_S + WINDOW_S}}}\n")
    return config


def test_a_leading_green_runs_whole_at_the_end_of_the_intergreen(city, tmp_path):
    """Real programs start some movements of a phase early (a leading green, as in SUMO's own
    Ingolstadt net): a green step that only adds movements to the next one, and lasts no longer,
    is no phase of its own but the end of the intergreen before it, run whole; `fixed` runs the
    program as plain SUMO does. An acyclic change from the phase before it has its yellow and
    all-red alone: the leading green is green time, no clearance."""
    lead, main, other = "rrrGGGrrrrrrrr", "rrrGGGgrrrGGGg", "GGgrrrrGGgrrrr"
    config = _with_program_101(city, tmp_path, [(3, lead), (30, main), (3, "rrryyyyrrryyyy"), (2, "r" * 14),
                                                (35, other), (3, "yyyrrrryyyrrrr"), (2, "r" * 14)])
    layout = load_network(load_config(config)).layouts["101"]
    assert [(p.green_state, p.initial_green_s) for p in layout.phases] == [(main, 30), (other, 35)]
    assert [(st.state, st.duration_s) for st in layout.phases[1].transition] == [
        ("yyyrrrryyyrrrr", 3), ("r" * 14, 2), (lead, 3)]
    _plain_sumo_equals_fixed(config, "lead.net.xml", str(city.parent / "city.rou.xml"), tmp_path, BEGIN_S)
    network = load_network(load_config(config))
    log = tmp_path / "fixed.log"
    run_episode(EpisodeSpec(str(config), "fixed", "", 1, 300, state_log=str(log)))
    assert check_state_log(log, network.layouts) == []
    assert layout.phases[1].clearance_s == (3, 2)
    assert [(st.state, st.duration_s) for st in layout.transition_between(1, 0)] == [
        ("yyyrrrryyyrrrr", 3), ("r" * 14, 2)]


def test_an_overlap_step_after_a_green_runs_whole_at_the_start_of_the_intergreen(city, tmp_path):
    """A long green, then a short one that only adds movements before the yellow (a lagging
    green, an overlap in German and US timing plans): the short step is no phase of its own but
    the start of the intergreen after the long one, run whole; `fixed` runs the program as plain
    SUMO does, and the controllers that change greens (local actuation, MaxPressure's acyclic
    changes) keep every safety interval, the overlap green time and no clearance."""
    lead, main, other = "rrrGGGrrrrrrrr", "rrrGGGgrrrGGGg", "GGgrrrrGGgrrrr"
    config = _with_program_101(city, tmp_path, [(30, lead), (5, main), (3, "rrryyyyrrryyyy"), (2, "r" * 14),
                                                (35, other), (3, "yyyrrrryyyrrrr"), (2, "r" * 14)])
    network = load_network(load_config(config))
    layout = network.layouts["101"]
    assert [(p.green_state, p.initial_green_s) for p in layout.phases] == [(lead, 30), (other, 35)]
    assert [(st.state, st.duration_s) for st in layout.phases[0].transition] == [
        (main, 5), ("rrryyyyrrryyyy", 3), ("r" * 14, 2)]
    assert layout.phases[0].clearance_s == (3, 2)
    # an acyclic change ends what the phase's main green serves, with its own yellow and all-red
    assert [(st.state, st.duration_s) for st in layout.transition_between(0, 1)] == [
        ("rrryyyrrrrrrrr", 3), ("r" * 14, 2)]
    _plain_sumo_equals_fixed(config, "lead.net.xml", str(city.parent / "city.rou.xml"), tmp_path, BEGIN_S)
    ids = tuple(network.layouts)
    logs = {}
    for controller, actuation, acyclic in (("fixed", (), ()), ("fixed", ("gap_out", "skip", "presence"), ()),
                                           ("maxpressure", (), ids)):
        log = logs[controller, actuation] = tmp_path / f"{controller}-{len(actuation)}.log"
        m = run_episode(EpisodeSpec(str(config), controller, "", 1, 400, state_log=str(log), actuation=actuation))
        assert m["completed"] > 0
        assert check_state_log(log, network.layouts, acyclic=acyclic, skipping=ids if actuation else ()) == [], \
            (controller, actuation)
    # under local actuation the overlap still runs whole, after a main green cut short or not
    actuated = logs["fixed", ("gap_out", "skip", "presence")].read_text()
    assert " 101 " in actuated and main in actuated


def test_a_program_still_refused_names_the_workaround_that_keeps_the_other_signals(city, tmp_path):
    """A green followed by a green that ends movements without any intergreen is no program
    tsc-ros can run: the error says to list the other intersections, which leaves that signal on
    its own program (a one-line note says so) and every other signal's intergreens as they are."""
    main, other = "rrrGGGgrrrGGGg", "GGgrrrrGGgrrrr"
    config = _with_program_101(city, tmp_path, [(30, main), (35, other), (3, "yyyrrrryyyrrrr"), (2, "r" * 14)])
    with pytest.raises(ConfigError, match=r"intersection 101: green phase 0 of its program is followed by no "
                                          r"intergreen; .*list them under intersections: \[\{id: '202'\}\], and 101 runs "
                                          r"its own program"):
        load_network(load_config(config))
    listed = tmp_path / "listed.yaml"
    listed.write_text(config.read_text() + "intersections: [{id: '202'}]\n")
    cfg = load_config(listed)
    assert cfg.ids == ("202",) and cfg.unlisted == ("101",)
    assert uncontrolled_note(cfg) == ("listed.yaml: 1 of the net's traffic lights are not listed under intersections "
                                      "and run their own programs, uncontrolled: 101")
    assert list(load_network(cfg).layouts) == ["202"]


def test_signal_indices_the_net_leaves_unused_are_no_movement(city, tmp_path):
    """Real nets leave signal indices without a connection among the vehicle links (Ingolstadt's
    OSM net has such gaps): here 101's links from index 3 on move one up and index 3 shows red in
    every step; the layout takes the gap, and `fixed` runs as plain SUMO does."""
    text = (city.parent / "city.net.xml").read_text()

    def shift(match):
        index = int(match.group(1))
        return f'tl="101" linkIndex="{index + 1 if index >= 3 else index}"'
    text = re.sub(r'tl="101" linkIndex="(\d+)"', shift, text)
    text = re.sub(r'<tlLogic id="101".*?</tlLogic>',      # each program of 101: index 3 red throughout
                  lambda program: re.sub(r'state="([^"]+)"', lambda m: f'state="{m.group(1)[:3]}r{m.group(1)[3:]}"',
                                         program.group(0)), text, flags=re.S)
    (tmp_path / "gap.net.xml").write_text(text)
    config = tmp_path / "gap.yaml"
    config.write_text(f"network: {{kind: sumo, net_file: gap.net.xml, route_files: [{city.parent / 'city.rou.xml'}]}}\n"
                      f"simulation: {{begin_s: {BEGIN_S}, end_s: {BEGIN_S + WINDOW_S}}}\n")
    layout = load_network(load_config(config)).layouts["101"]
    indices = [link.index for link in layout.links]
    assert 3 not in indices and indices == sorted(indices) and max(indices) == len(indices)
    assert all(3 not in p.served_links for p in layout.phases)
    assert layout.link(4).in_lane == load_network(load_config(city)).layouts["101"].link(3).in_lane
    _plain_sumo_equals_fixed(config, "gap.net.xml", str(city.parent / "city.rou.xml"), tmp_path, BEGIN_S)


def test_the_time_space_diagram_of_a_grid_runs_along_the_road_it_is_given(crossings, tmp_path):
    """A grid's intersections in the config's order are no road (A1 and B0 are not neighbours):
    the time-space diagram is refused before any figure, saying how to name one; along a named
    road (a north-south one here) it is drawn; a road through non-neighbours is refused."""
    from sim_node.plot import _BOUND, arterial_of
    bag, fcd = tmp_path / "run.mcap", tmp_path / "fcd.xml"
    done = evaluate_cli(str(crossings), "--controller", "maxpressure", "--seeds", "1", "--duration", "300",
                        "--record", str(bag), "--fcd", str(fcd), cwd=tmp_path)
    assert done.returncode == 0, done.stderr

    def plot_cli(out: str, *options: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "sim_node.plot", str(bag), "--out", str(tmp_path / out),
                               "--fcd", str(fcd), *options], capture_output=True, text=True, timeout=300)

    refused = plot_cli("default")
    assert refused.returncode == 2 and refused.stderr.strip() == (
        "error: x.yaml: its intersections in the config's order: A1 and B0 are not neighbours, so not one road; "
        "name the road's intersections in order with --arterial ID,ID,..."), refused.stderr
    assert not list((tmp_path / "default").glob("*.png"))
    drawn = plot_cli("road", "--arterial", "A0,A1")
    assert drawn.returncode == 0, drawn.stderr
    assert Path(drawn.stdout.split()[-1]).name == "time_space.png"
    network = load_network(load_config(crossings))
    assert arterial_of(network, "A0,A1") == ("A0", "A1")
    (x0, y0), (x1, y1) = network.layouts["A0"].position_m, network.layouts["A1"].position_m
    assert x0 == x1 and y1 > y0 and _BOUND["N"] == "northbound"     # A0 -> A1 runs north
    bad = plot_cli("bad", "--arterial", "A0,B1")
    assert bad.returncode == 2 and "A0 and B1 are not neighbours" in bad.stderr, bad.stderr


def test_a_traffic_light_of_two_junctions_neighbours_the_others_not_itself(tmp_path):
    """netconvert's --tls.join makes one traffic light of close junctions (here the two of each
    column of a 4 x 2 grid with 25-m inner links): its neighbours are the other traffic lights
    next to any of its junctions, never itself, and its position their centre."""
    done = subprocess.run([str(SUMO_BIN / "netgenerate"), "--grid", "--grid.x-number", "4", "--grid.y-number", "2",
                           "--grid.x-length", "250", "--grid.y-length", "25", "--grid.attach-length", "150",
                           "--default.lanenumber", "2", "--tls.guess", "true", "--tls.join", "true", "--tls.join-dist", "40",
                           "--no-warnings", "true",
                           "-o", "j.net.xml"], cwd=tmp_path, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    (tmp_path / "j.rou.xml").write_text("<routes/>\n")
    config = tmp_path / "j.yaml"
    config.write_text("network: {kind: sumo, net_file: j.net.xml, route_files: [j.rou.xml]}\n")
    layouts = load_network(load_config(config)).layouts
    columns = [f"joinedS_{c}0_{c}1" for c in "ABCD"]
    assert list(layouts) == columns
    assert {i: layouts[i].neighbours for i in columns} == {
        columns[0]: (columns[1],), columns[1]: (columns[0], columns[2]),
        columns[2]: (columns[1], columns[3]), columns[3]: (columns[2],)}
    assert layouts[columns[0]].position_m == (150.0, 162.5)


def test_a_city_of_signals_runs_in_at_most_32_controller_processes_by_default(tmp_path):
    """A process per intersection (the field's shape) is bringup's default while that makes at
    most MAX_CONTROLLER_PROCESSES processes (a controller process holds about 80 MB); a 6 x 6 grid
    of 36 signals gets 2 nodes per process, said in one line; the option still sets it."""
    from sim_node.bringup import MAX_CONTROLLER_PROCESSES, _parser, controller_children, validate
    assert MAX_CONTROLLER_PROCESSES == 32
    config = tmp_path / "grid6.yaml"
    config.write_text((REPO / "params" / "grid5x5.yaml").read_text().replace("rows: 5", "rows: 6")
                      .replace("cols: 5", "cols: 6"))
    said: list[str] = []
    args = _parser().parse_args([str(config), "--controller", "fixed"])
    plan = validate(args, said.append)
    assert len(plan.ids) == 36 and args.controllers_per_process == 2
    assert said == ["36 intersections: 2 controller nodes per process, 18 processes (at most 32 by default; "
                    "--controllers-per-process sets it)"]
    assert len(controller_children(plan.ids, args.controllers_per_process, sys.executable, tmp_path / "p.yaml")) == 18
    for argv, per in (([str(config), "--controllers-per-process", "1"], 1), (["corridor.yaml"], 1)):
        said.clear()
        args = _parser().parse_args([*argv, "--controller", "fixed"])
        validate(args, said.append)
        assert args.controllers_per_process == per and not said


@pytest.mark.parametrize("controller", ["fixed", "fixed+actuation", "maxpressure", "actuated"])
def test_every_baseline_keeps_the_invariants_on_the_programs_intergreens(city, controller, tmp_path):
    log = tmp_path / "states.log"
    controller, _, actuated = controller.partition("+")
    actuation = ("gap_out", "skip", "presence") if actuated else ()   # zones across the nets' short lanes
    m = run_episode(EpisodeSpec(str(city), controller, "", 1, 0, state_log=str(log), actuation=actuation))
    assert m["completed"] > 300 and m["missed_decisions"] == 0
    if actuation:          # greens gap out before the nets' own intergreens; two-phase signals never skip
        assert m["gap_outs"] > 0 and m["skips"] == 0
    if controller != "actuated":         # SUMO runs the actuated program itself: no state log
        network = load_network(load_config(city))
        acyclic = network.layouts if controller == "maxpressure" else ()
        skipping = network.layouts if actuation else ()
        assert check_state_log(log, network.layouts, acyclic, skipping) == []


def test_the_invariant_checker_reads_the_run_from_the_state_logs_header(city, tmp_path):
    """`python -m sim_node.invariants STATE_LOG` on a brought net's MaxPressure run needs no
    options: the log names its config and its acyclic signals; given, the options override it."""
    log = tmp_path / "maxpressure.log"
    run_episode(EpisodeSpec(str(city), "maxpressure", "", 0, 300, state_log=str(log)))
    assert f"# config: {city.resolve()}" in log.read_text().splitlines()
    assert "# acyclic: 101,202" in log.read_text().splitlines()

    def check(*options):
        return subprocess.run([sys.executable, "-m", "sim_node.invariants", str(log), *options], cwd=tmp_path,
                              capture_output=True, text=True, timeout=120)
    done = check()
    assert done.returncode == 0 and done.stdout.strip() == "0 violations", done
    cyclic = check("--acyclic", "")          # checked as cyclic: 202's own no-yellow intergreens expected
    assert cyclic.returncode == 1 and "is not the configured GrrrrrrrGrrrrr" in cyclic.stdout, cyclic
    other = check("--config", "corridor.yaml")
    assert other.returncode == 2 and f"{log}: config_hash = {load_config(city).config_hash}: the run was of " \
        "another network" in other.stderr, other


def test_the_shipped_policy_on_a_brought_net_is_refused_saying_whose_it_is(city):
    """Without --policy, rl means the shipped corridor's policy: on another net the message says
    so and what to pass, for trainer.evaluate and for bringup's default controller."""
    from sim_node.bringup import _parser, validate
    says = ("a shipped policy, trained for another network (the shipped corridor, params/corridor.yaml), "
            f"not for {city.resolve()}; pass --policy DIR with a policy trained for this net "
            f"(python -m trainer.train {city.resolve()} --turning static --out DIR)")
    done = evaluate_cli(str(city), "--controller", "rl", "--seeds", "1", "--duration", "60", cwd=city.parent)
    assert done.returncode == 2 and says in done.stderr and "Traceback" not in done.stderr, done.stderr
    with pytest.raises(ValueError, match=re.escape(says)):
        validate(_parser().parse_args([str(city)]), lambda line: None)


def test_maxpressure_beats_the_nets_own_fixed_programs(city):
    att = {c: sum(run_episode(EpisodeSpec(str(city), c, "", s, 0))["att_s"] for s in (0, 1)) / 2
           for c in ("fixed", "maxpressure")}
    assert att["maxpressure"] < 0.95 * att["fixed"], att


def test_route_file_options_are_honoured_or_refused(city):
    cfg = load_config(city)
    network = load_network(cfg)
    assert scenario_demand(cfg, network, "routes", volume_scale=0.5).scale == 0.5
    half = run_episode(EpisodeSpec(str(city), "fixed", "", 0, 0, volume_scale=0.5))
    full = run_episode(EpisodeSpec(str(city), "fixed", "", 0, 0))
    assert 0.35 < half["completed"] / full["completed"] < 0.65        # SUMO's --scale
    with pytest.raises(ConfigError, match="turning-ratio randomization"):
        scenario_demand(cfg, network, "routes", turning_noise=0.2)
    for args, says in ((["--turning-noise", "0.2"], "turning-ratio randomization"),
                       (["--scenario", "peak"], "'peak': not a scenario")):
        done = evaluate_cli(str(city), "--controller", "fixed", "--seeds", "1", *args, cwd=city.parent)
        assert done.returncode == 2 and says in done.stderr and "Traceback" not in done.stderr, done.stderr


def test_lockstep_ros_run_on_the_net_equals_the_offline_run(city, tmp_path, ros_domain_id):
    """Numeric ids over ROS (namespaces /tl_101, /tl_202), a window that starts at 07:00."""
    offline = run_episode(EpisodeSpec(str(city), "maxpressure", "", 2, 300))
    report = tmp_path / "report.json"
    bringup = start_ros_process(bringup_argv("--controller", "maxpressure", "--seed", "2", "--duration", "300",
                                             "--report", str(report), config=str(city)),
                                name="bringup", log_dir=tmp_path, domain_id=ros_domain_id)
    assert finish(bringup) == 0, bringup.describe()
    [ros] = read_report(report)["per_seed"]
    assert ros == offline and offline["decisions"] > 10


@pytest.mark.slow
def test_training_runs_end_to_end_and_the_policy_evaluates(city, tmp_path):
    out = tmp_path / "policy"
    refused = subprocess.run([sys.executable, "-m", "trainer.train", str(city), "--turning", "randomized",
                              "--episodes", "1", "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert refused.returncode == 2 and "--turning" in refused.stderr and "Traceback" not in refused.stderr
    # no --turning: a route-file net trains static (its routes fix the turns)
    done = subprocess.run([sys.executable, "-m", "trainer.train", str(city), "--episodes", "2",
                           "--workers", "1", "--episodes-per-update", "2", "--duration", "300", "--eval-seeds", "1",
                           "--eval-duration", "300", "--out", str(out)], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "greedy rl routes" in done.stdout
    options = json.loads((out / "manifest.json").read_text())["training"]["options"]
    assert options["turning"] == "static" and options["train_scenario"] == "routes"
    result = evaluate_cli(str(city), "--controller", "rl", "--policy", str(out), "--seeds", "1", "--duration", "300",
                          "--json", "-", cwd=city.parent)
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout[result.stdout.index("{"):])
    assert report["scenario"] == "routes" and report["completed"] > 100 and report["per_seed"][0]["decisions"] > 10


# --------------------------------------------------------------------------------------------
# MaxPressure per movement, without SUMO
# --------------------------------------------------------------------------------------------
def shared_lane_layout() -> IntersectionLayout:
    """One lane feeds a through link (phase 0) and a left link (phase 1); a second lane feeds
    only phase 1."""
    links = (Link(0, "a", "x", "A", "X", "W", "T"), Link(1, "a", "y", "A", "Y", "W", "L"),
             Link(2, "b", "z", "B", "Z", "N", "T"))
    phases = tuple(PhaseLayout(f"p{k}", state, 10, 60, 20, served, standard_transition(state, 3, 2))
                   for k, (state, served) in enumerate((("Grr", (0,)), ("rGG", (1, 2)))))
    return IntersectionLayout("j", links, ("a", "b"), ("x", "y", "z"), {}, phases, ())


def frame_at(stamp_s: float, phase: int, halting: tuple[int, int], counts: tuple[int, int] | None = None) -> DetectorFrame:
    counts = counts or halting
    return DetectorFrame(intersection="j", stamp_s=stamp_s, phase_index=phase, interval="green", elapsed_s=10.0,
                         decision_due=True, decision_id=1, next_phase_index=1 - phase, green_s=(20.0, 20.0),
                         lane_ids=("a", "b"), counts=counts, halting=halting, speeds_mps=(0.0, 0.0),
                         departures=(0, 0), out_lane_ids=("x", "y", "z"), out_counts=(0, 0, 0))


def test_a_lanes_queue_is_shared_among_its_movements():
    mp = MaxPressureController(shared_lane_layout(), MaxPressureSpec(queue="halting"))
    # lane a's 8 vehicles count half for each phase; phase 1 also has lane b's 3
    assert mp.pressures(frame_at(0.0, 0, (8, 3))) == [4.0, 7.0]


def test_no_phase_with_waiting_vehicles_is_starved_past_max_wait():
    mp = MaxPressureController(shared_lane_layout(), MaxPressureSpec(queue="halting", max_wait_s=120))
    # phase 1 holds a far larger pressure (41 vs 1), yet phase 0 (its share of lane a waiting,
    # red since t = 0) is served once it has waited 120 s
    assert mp.plan(frame_at(60.0, 1, (2, 40))).phase_index == 1
    assert mp.plan(frame_at(119.0, 1, (2, 40))).phase_index == 1
    assert mp.plan(frame_at(120.0, 1, (2, 40))).phase_index == 0
    # a phase with nobody waiting is not forced
    mp = MaxPressureController(shared_lane_layout(), MaxPressureSpec(queue="halting", max_wait_s=120))
    assert mp.plan(frame_at(500.0, 1, (0, 40))).phase_index == 1


def test_a_traffic_light_with_one_green_phase_runs_its_own_program(city, tmp_path):
    """With no `intersections` list, the traffic lights whose programs have a single green phase
    (nothing to choose) are not intersections: SUMO runs their programs, the tools say which,
    and one listed by name is refused with its count."""
    import libsumo
    text = (city.parent / "city.net.xml").read_text()
    start = text.index('<tlLogic id="202" type="static" programID="own"')
    end = text.index("</tlLogic>", start)
    links = len(re.search(r'state="([^"]+)"', text[start:end]).group(1))
    text = text[:start] + ('<tlLogic id="202" type="static" programID="own" offset="0">\n'
                           f'        <phase duration="40" state="{"G" * links}"/>\n'
                           f'        <phase duration="3" state="{"y" * links}"/>\n'
                           f'        <phase duration="2" state="{"r" * links}"/>\n    ') + text[end:]
    (tmp_path / "one.net.xml").write_text(text)
    config = tmp_path / "one.yaml"
    config.write_text(f"network: {{kind: sumo, net_file: one.net.xml, route_files: [{city.parent / 'city.rou.xml'}]}}\n")
    cfg = load_config(config)
    assert cfg.ids == ("101",) and cfg.uncontrolled == ("202",)
    assert uncontrolled_note(cfg) == ("one.yaml: 1 of the net's traffic lights run their own programs, uncontrolled "
                                      "(fewer than 2 green phases: no green to choose): 202")
    assert uncontrolled_note(load_config(city)) is None
    network = load_network(cfg)
    assert list(network.layouts) == ["101"]
    states = []
    with Simulation(network, scenario_demand(cfg, network, "routes", duration_s=120), SimulationOptions(seed=0)) as sim:
        while not sim.done:
            sim.advance()
            states.append(libsumo.trafficlight.getRedYellowGreenState("202")[0])
    runs = [(k, len(list(g))) for k, g in itertools.groupby(states)]
    assert [k for k, _ in runs[:4]] == ["G", "y", "r", "G"] and [n for _, n in runs[1:3]] == [3, 2], runs
    done = evaluate_cli(str(config), "--controller", "maxpressure", "--seeds", "1", "--duration", "300", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert f"note: {uncontrolled_note(cfg)}" in done.stderr.splitlines()
    listed = tmp_path / "listed.yaml"
    listed.write_text(config.read_text() + "intersections: [{id: '101'}, {id: '202'}]\n")
    with pytest.raises(ConfigError, match=r"intersection 202: its program has 1 green phases \(need 2\+\)"):
        load_network(load_config(listed))
    assert load_config(listed).uncontrolled == ()
    (tmp_path / "none.net.xml").write_text(_one_green_everywhere(text))
    bare = tmp_path / "none.yaml"
    bare.write_text(config.read_text().replace("one.net.xml", "none.net.xml"))
    with pytest.raises(ConfigError, match=r"none.yaml: network.net_file = .*none.net.xml.*none of the net's 2 "
                                          r"traffic lights has a program with 2 or more green phases"):
        load_config(bare)


_CAR = '<vType id="car" length="5" minGap="2.5" accel="2.6" decel="4.5" sigma="0.5"/>'


def _sumocfg(folder: Path, city: Path, routes: str, additional: str | None) -> Path:
    """A three-line YAML over a .sumocfg in `folder` with the city's net, `routes` as its route
    file and `additional` (if given) as its additional file."""
    (folder / "r.rou.xml").write_text(routes)
    extra = ""
    if additional is not None:
        (folder / "a.add.xml").write_text(additional)
        extra = '<additional-files value="a.add.xml"/>'
    (folder / "c.sumocfg").write_text(
        f'<configuration><input><net-file value="{city.parent / "city.net.xml"}"/><route-files value="r.rou.xml"/>'
        f'{extra}</input><time><begin value="{BEGIN_S}"/><end value="{BEGIN_S + WINDOW_S}"/></time></configuration>\n')
    config = folder / "c.yaml"
    config.write_text("network:\n  kind: sumo\n  sumocfg: c.sumocfg\n")
    return config


def test_a_sumocfgs_additional_files_are_loaded_and_their_programs_run(city, tmp_path):
    """The .sumocfg's additional files are loaded before tsc-ros's own: the vehicle type the
    routes use is found there, and a traffic-light program there is the one SUMO runs (the last
    loaded), so the layouts take it and `fixed` runs it as plain SUMO does."""
    routes = (city.parent / "city.rou.xml").read_text()
    assert _CAR in routes
    program = ('<tlLogic id="101" type="static" programID="alt" offset="7">'
               '<phase duration="25" state="rrrGGGgrrrGGGg"/><phase duration="3" state="rrryyyyrrryyyy"/>'
               '<phase duration="35" state="GGgrrrrGGgrrrr"/><phase duration="3" state="yyyrrrryyyrrrr"/></tlLogic>')
    config = _sumocfg(tmp_path, city, routes.replace(_CAR, ""), f"<additional>{_CAR}{program}</additional>\n")
    cfg = load_config(config)
    assert cfg.network.additional_files == ((tmp_path / "a.add.xml").resolve(),)
    assert cfg.config_hash != load_config(city).config_hash        # its programs are the net's
    network = load_network(cfg)
    assert [p.initial_green_s for p in network.layouts["101"].phases] == [25, 35]
    assert [p.initial_green_s for p in load_network(load_config(city)).layouts["101"].phases] == [42, 42]
    ours = run_episode(EpisodeSpec(str(config), "fixed", "", 0, 0))
    assert_same_run(ours, plain_sumo(tmp_path, "-c", "c.sumocfg")[0])
    net_program = run_episode(EpisodeSpec(str(city), "fixed", "", 0, 0))
    assert ours["att_s"] != net_program["att_s"]


def test_files_sumo_refuses_end_the_run_in_one_line(city, tmp_path):
    """What SUMO refuses in a user's files (a vehicle type no file defines, at the start or in a
    flow it loads mid-run) ends the run with one line naming the config and SUMO's words; an
    additional file that switches programs itself (a WAUT) or programs a traffic light the net
    does not have is refused before anything runs."""
    routes = (city.parent / "city.rou.xml").read_text()
    first = tmp_path / "first"
    first.mkdir()
    config = _sumocfg(first, city, routes.replace(_CAR, ""), None)
    done = evaluate_cli(str(config), "--controller", "fixed", "--seeds", "1", cwd=first)
    assert done.returncode == 2 and "Traceback" not in done.stderr, done.stderr
    assert done.stderr.strip().splitlines()[-1] == (f"error: {config}: SUMO could not load the run: "
                                                    "The vehicle type 'car' for flow 'we' is not known."), done.stderr
    late = tmp_path / "late"
    late.mkdir()
    config = _sumocfg(late, city, _with_late_lorry(routes), None)
    done = evaluate_cli(str(config), "--controller", "fixed", "--seeds", "1", cwd=late)
    assert done.returncode == 2 and "Traceback" not in done.stderr, done.stderr
    last = done.stderr.strip().splitlines()[-1]
    stopped = (rf"error: {re.escape(str(config))}: SUMO stopped the run at t = \d+ s \(simulated s from "
               r"the window's begin\): The vehicle type 'lorry' for vehicle 'lorry' is not known\.")
    assert re.fullmatch(stopped, last), last
    trained = subprocess.run([sys.executable, "-m", "trainer.train", str(config), "--turning", "static",
                              "--episodes", "1", "--workers", "1", "--eval-seeds", "1", "--out", str(late / "run")],
                             capture_output=True, text=True, timeout=300, cwd=late)
    assert trained.returncode == 2 and "Traceback" not in trained.stderr, trained.stderr[-2000:]
    assert re.search(stopped + r" \(the checkpoint of the last finished update stays\)", trained.stderr), trained.stderr
    waut = tmp_path / "waut"
    waut.mkdir()
    config = _sumocfg(waut, city, routes, '<additional><WAUT id="w" startProg="0" refTime="0">'
                                          '<wautSwitch time="100" to="0"/></WAUT></additional>\n')
    with pytest.raises(ConfigError, match=r"c.yaml: network.sumocfg = .*a.add.xml.*defines a WAUT \('w'\)"):
        load_config(config)
    stray = tmp_path / "stray"
    stray.mkdir()
    config = _sumocfg(stray, city, routes, '<additional><tlLogic id="999" type="static" programID="x" offset="0">'
                                           '<phase duration="30" state="G"/></tlLogic></additional>\n')
    with pytest.raises(ConfigError, match=r"program 'x' for traffic light '999', which city.net.xml does not have"):
        load_network(load_config(config))


def _with_late_lorry(routes: str) -> str:
    """`routes` with a lorry of a type no file defines, 600 s into the window, after a car 500 s
    in, at which SUMO's reader stops until the run gets within --route-steps (200 s) of it: SUMO
    reads the lorry mid-run."""
    route = '<route edges="w_101 101_202 202_split split_e"/>'
    return routes.replace("</routes>", f'<vehicle id="car" type="car" depart="{BEGIN_S + 500}">{route}</vehicle>'
                                       f'<vehicle id="lorry" type="lorry" depart="{BEGIN_S + 600}">{route}</vehicle>'
                                       "\n</routes>")


def test_a_run_sumo_stops_midway_ends_the_ros_stack_with_its_words(city, tmp_path, ros_domain_id):
    config = _sumocfg(tmp_path, city, _with_late_lorry((city.parent / "city.rou.xml").read_text()), None)
    bringup = start_ros_process(bringup_argv("--controller", "fixed", "--duration", str(WINDOW_S), config=str(config)),
                                name="bringup", log_dir=tmp_path, domain_id=ros_domain_id)
    assert finish(bringup) == 1, bringup.describe()
    out = bringup.stdout() + bringup.stderr()
    assert "Traceback" not in out, bringup.describe()
    assert re.search(r"\[sim_node\] \[ERROR\] .*: SUMO stopped the run at t = \d+ s .*The vehicle type 'lorry' "
                     r"for vehicle 'lorry' is not known\.", out), bringup.describe()
    assert "error: sim_node exited with status 2" in out, bringup.describe()


def _one_green_everywhere(net_text: str) -> str:
    """`net_text` with every traffic light's program a single green phase, its yellow and red."""
    def program(match):
        head, body = match.group(1), match.group(2)
        links = len(re.search(r'state="([^"]+)"', body).group(1))
        return (f'{head}\n        <phase duration="40" state="{"G" * links}"/>\n'
                f'        <phase duration="3" state="{"y" * links}"/>\n    </tlLogic>')
    return re.sub(r'(<tlLogic [^>]*>)(.*?)</tlLogic>', program, net_text, flags=re.S)


def test_a_program_without_an_intergreen_between_two_greens_is_refused_with_its_name(city, tmp_path):
    """The executor never switches from one green straight to another: such a program is a
    config error naming the traffic light, not a run that skips the yellow."""
    text = (city.parent / "city.net.xml").read_text()
    start = text.index('<tlLogic id="202" type="static" programID="own"')
    end = text.index("</tlLogic>", start)
    text = text[:start] + ('<tlLogic id="202" type="static" programID="own" offset="0">\n'
                           '        <phase duration="30" state="rrrGGGgrrrGGGg"/>\n'
                           '        <phase duration="20" state="GGgrrrrGGgrrrr"/>\n    ') + text[end:]
    (tmp_path / "bad.net.xml").write_text(text)
    config = tmp_path / "bad.yaml"
    config.write_text(f"network: {{kind: sumo, net_file: bad.net.xml, route_files: [{city.parent / 'city.rou.xml'}]}}\n")
    with pytest.raises(ConfigError, match=r"intersection 202: green phase 0 of its program is followed by no intergreen"):
        load_network(load_config(config))
    done = evaluate_cli(str(config), "--controller", "fixed", "--seeds", "1", cwd=tmp_path)
    assert done.returncode == 2 and "bad.yaml" in done.stderr and "Traceback" not in done.stderr, done.stderr
