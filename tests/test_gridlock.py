"""Gridlock is marked, never averaged away: a run in which a vehicle stands still for
`simulation.gridlock_s` (teleporting off) is flagged per seed with the second and the lane, counted
in the aggregate and printed in the metrics table, for every controller; a normal corridor run is
not flagged; the watch that only reads the vehicles when one could have reached the limit finds
the same second as reading them every second."""
from __future__ import annotations

import json
from pathlib import Path

import libsumo
import pytest

from byo_nets import BEGIN_S, WINDOW_S, build_city
from sim_node.config import ConfigError, load_config
from sim_node.closed_loop import run_closed_loop
from sim_node.episode import EpisodeSpec, episode_controllers, prepare_episode
from sim_node.metrics import format_table, summarize
from sim_node.simulation import Simulation
from trainer.evaluate import main as evaluate

STAND_S = 120


def _yaml(folder: Path, name: str, route_files: str, gridlock_s: object = STAND_S) -> Path:
    path = folder / name
    path.write_text(f"network: {{kind: sumo, net_file: city.net.xml, route_files: [{route_files}]}}\n"
                    f"simulation: {{begin_s: {BEGIN_S}, end_s: {BEGIN_S + WINDOW_S}, gridlock_s: {gridlock_s}}}\n")
    return path


@pytest.fixture(scope="module")
def city(tmp_path_factory) -> Path:
    """The two-signal city net; `blocked.yaml`: its eastern exit closed by two vehicles that stop on
    both lanes of it for good, `open.yaml`: the same traffic without them."""
    folder = tmp_path_factory.mktemp("gridlock")
    build_city(folder)
    stops = "".join(f'  <vehicle id="block{k}" depart="{BEGIN_S}" departLane="{k}" departPos="0"><route edges="split_e"/>'
                    f'<stop lane="split_e_{k}" endPos="280" duration="100000"/></vehicle>\n' for k in (0, 1))
    (folder / "block.rou.xml").write_text(f"<routes>\n{stops}</routes>\n")
    _yaml(folder, "blocked.yaml", "city.rou.xml, block.rou.xml")
    _yaml(folder, "open.yaml", "city.rou.xml")
    return folder


@pytest.mark.parametrize("controller", ["fixed", "maxpressure", "actuated"])
def test_a_blocked_exit_is_marked_gridlocked_in_the_json_and_the_table(city, controller, tmp_path, capsys):
    out = tmp_path / "result.json"
    assert evaluate([str(city / "blocked.yaml"), "--controller", controller, "--seeds", "1", "--json", str(out)]) == 0
    table = capsys.readouterr().out
    result = json.loads(out.read_text())
    [seed] = result["per_seed"]
    assert seed["gridlock"] is True and result["gridlocked_seeds"] == 1
    # the queue behind the blocked exit: it began after the first vehicles reached it, in the window
    assert seed["gridlock_lane"].startswith("split_e_") and 0 < seed["gridlock_s"] <= WINDOW_S - STAND_S
    assert seed["stuck_at_end"] > 0                       # it never cleared
    row = next(line for line in table.splitlines() if line.startswith(controller))
    assert row.split()[-1] == "1/1"
    assert (f"GRIDLOCK {controller} routes seed 0: a vehicle stood still from t = {seed['gridlock_s']:.0f} s "
            f"on lane {seed['gridlock_lane']}; {seed['stuck_at_end']} vehicles still standing") in table


def test_the_same_traffic_without_the_block_is_not_gridlocked(city, tmp_path, capsys):
    out = tmp_path / "result.json"
    assert evaluate([str(city / "open.yaml"), "--controller", "fixed", "--seeds", "1", "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["gridlocked_seeds"] == 0 and result["per_seed"][0]["gridlock"] is False
    assert result["per_seed"][0]["gridlock_s"] is None and "GRIDLOCK" not in capsys.readouterr().out


def test_a_normal_corridor_peak_hour_is_not_gridlocked(tmp_path):
    out = tmp_path / "result.json"
    assert evaluate(["corridor.yaml", "--controller", "actuated", "--scenario", "peak", "--seeds", "1",
                     "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["gridlocked_seeds"] == 0 and result["completed"] > 4000


def test_reading_the_vehicles_only_when_one_can_reach_the_limit_finds_the_same_second(city):
    """The watch reads every vehicle only when the longest standstill could have reached the limit;
    reading them every second must find the standstill at the same second."""
    episode = prepare_episode(EpisodeSpec(str(city / "blocked.yaml"), "fixed", "", 0, 0))
    controllers = episode_controllers(episode)
    first = None
    with Simulation(episode.network, episode.demand, episode.options) as sim:
        def every_second(_) -> None:
            nonlocal first
            longest = max(map(libsumo.vehicle.getWaitingTime, libsumo.vehicle.getIDList()), default=0.0)
            if first is None and longest >= STAND_S:
                first = sim.now_s - longest
            assert (sim.gridlock.since_s is not None) == (first is not None), sim.now_s

        run_closed_loop(sim, controllers, episode.network.layouts, observe=every_second)
        assert first is not None and sim.gridlock.since_s == first


def test_the_aggregate_counts_gridlocked_seeds_and_the_table_names_each():
    record = {"att_s": 100.0, "awt_s": 30.0, "ad_s": 40.0, "throughput_vph": 1000.0, "completed": 1000,
              "unfinished": 50, "teleported": 0, "backlog": 0}
    seeds = [{**record, "seed": 0, "gridlock": False, "gridlock_s": None, "gridlock_lane": None, "stuck_at_end": 0},
             {**record, "seed": 1, "gridlock": True, "gridlock_s": 1520.0, "gridlock_lane": "a_b_0", "stuck_at_end": 0},
             {**record, "seed": 2, "gridlock": True, "gridlock_s": 61.0, "gridlock_lane": "c_d_1", "stuck_at_end": 7}]
    report = summarize("maxpressure", "peak", seeds)
    assert report["gridlocked_seeds"] == 2
    table = format_table([report]).splitlines()
    assert table[2].split()[-1] == "2/3"
    assert table[3:] == [
        "GRIDLOCK maxpressure peak seed 1: a vehicle stood still from t = 1520 s on lane a_b_0; cleared by the end",
        "GRIDLOCK maxpressure peak seed 2: a vehicle stood still from t = 61 s on lane c_d_1; "
        "7 vehicles still standing at the end"]


@pytest.mark.parametrize("value, says", [(5, "must be >= 10"), (30.5, "whole number"), ("soon", "must be a number")])
def test_a_gridlock_time_out_of_range_is_refused_naming_the_key(city, value, says):
    with pytest.raises(ConfigError, match=rf"simulation.gridlock_s = .*{says}"):
        load_config(_yaml(city, "bad.yaml", "city.rou.xml", value))


def test_a_lockstep_ros_run_reports_and_prints_the_same_gridlock(city, tmp_path, ros_domain_id):
    """The sim node's report and bringup's table carry the flag from the same Simulation and
    summarize: a lockstep ROS run of the blocked exit is the offline run, gridlock included."""
    from bringup_helpers import bringup_argv, finish, read_report
    from rosproc import start_ros_process
    from trainer.evaluate import run_episode

    config = str(city / "blocked.yaml")
    offline = run_episode(EpisodeSpec(config, "fixed", "", 0, 0))
    report = tmp_path / "report.json"
    bringup = start_ros_process(bringup_argv("--controller", "fixed", "--report", str(report), config=config),
                                name="bringup", log_dir=tmp_path, domain_id=ros_domain_id)
    assert finish(bringup) == 0, bringup.describe()
    ros = read_report(report)
    assert ros["gridlocked_seeds"] == 1 and ros["per_seed"][0]["gridlock"] is True
    assert {k: ros["per_seed"][0][k] for k in ("gridlock_s", "gridlock_lane", "stuck_at_end")} == \
        {k: offline[k] for k in ("gridlock_s", "gridlock_lane", "stuck_at_end")}
    assert f"GRIDLOCK fixed routes seed 0: a vehicle stood still from t = {offline['gridlock_s']:.0f} s" in bringup.stdout()
