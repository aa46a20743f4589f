"""What the pictures say, checked on the data they are drawn from: the greens as they ran and
where a gap-out cut one short, the phases a cyclic signal skipped, the lane groups of a queue
plot with what their detectors hold, the progression bands of a time-space diagram, and the
scenario's clock on the axes (a state log's header and a bag's run info carry it)."""
import math

import pytest

from sim_node import plot
from sim_node.config import clock_text, load_config
from sim_node.episode import EpisodeSpec, run_info
from sim_node.invariants import read_state_log_header
from sim_node.network import load_network
from sim_node.plot import (GreenRun, Interval, green_runs, lane_groups, skipped_phases, through_bands,
                           timeline_from_state_log)
from trainer.evaluate import run_episode


def test_a_green_cut_short_by_a_gap_out_keeps_its_decided_green():
    intervals = [Interval(0, "green", 0, 20), Interval(0, "yellow", 20, 23), Interval(0, "all_red", 23, 25),
                 Interval(1, "green", 25, 55), Interval(1, "yellow", 55, 58)]
    decided = [(-5.0, 0, 40.0, 8.0), (20.0, 1, 30.0, -2.0), (100.0, 0, 50.0, 0.0)]
    runs = green_runs(intervals, decided)
    assert runs == [GreenRun(0, 0, 20, 40.0, 8.0), GreenRun(1, 25, 55, 30.0, -2.0)]
    assert runs[0].cut and runs[0].ran_s == 20 and not runs[1].cut
    # a green no plan decided (the run's first, say) has no decided green and is never "cut"
    [alone] = green_runs([Interval(2, "green", 0, 12)], [])
    assert alone.decided_s is None and math.isnan(alone.delta_s) and not alone.cut


def test_the_phases_a_cyclic_signal_passed_over_are_the_skipped_ones():
    runs = [GreenRun(0, 0, 20, None, 0), GreenRun(2, 25, 40, None, 0), GreenRun(0, 45, 60, None, 0),
            GreenRun(1, 65, 80, None, 0), GreenRun(2, 85, 90, None, 0)]
    # 0 -> 2 passes over 1; 2 -> 0 wraps the cycle (nothing between); 0 -> 1 -> 2 is the order
    assert skipped_phases(runs, 3) == [(25, 1)]
    # on four phases, 3 -> 2 passes over 0 and 1
    assert skipped_phases([GreenRun(3, 0, 9, None, 0), GreenRun(2, 14, 20, None, 0)], 4) == [(14, 0), (14, 1)]


def test_progression_bands_are_the_times_a_vehicle_at_the_design_speed_meets_only_green():
    v = 10.0
    # stop 0 at 0 m green [0, 30); stop 1 at 200 m (20 s on) green [30, 50): a band from 10 to 30 s
    stops = [(0.0, ([0.0], [30.0])), (200.0, ([30.0], [50.0]))]
    assert through_bands(stops, v, (0.0, 60.0)) == [(10.0, 30.0)]
    # offset the second signal badly: no vehicle makes both greens
    assert through_bands([(0.0, ([0.0], [30.0])), (200.0, ([55.0], [70.0]))], v, (0.0, 60.0)) == []


def test_lane_groups_split_pockets_from_through_lanes_and_hold_what_their_detectors_cover():
    network = load_network(load_config("corridor.yaml"))
    layout = network.layouts["int3"]
    groups = {g.name.split(" (")[0]: g for g in lane_groups(layout, network.config.detectors.range_m)}
    assert {"W left", "W through", "E left", "E through"} <= set(groups)
    assert len(groups["W left"].lanes) == 1 and len(groups["W through"].lanes) == 2
    # a lane group follows its own movement's signal: the arterial left's phase, not the through's
    left_link = layout.link(groups["W left"].signal_index)
    assert left_link.turn == "L" and left_link.approach == "W"
    assert layout.link(groups["W through"].signal_index).turn == "T"
    # 100 m of detector per lane at 7.5 m a stopped vehicle
    assert groups["W through"].capacity_veh == int(2 * network.config.detectors.range_m // plot.JAM_SPACING_M)
    every = [lane for g in groups.values() for lane in g.lanes]
    assert sorted(every) == sorted(set(every)) and set(every) == set(layout.in_lanes)


@pytest.mark.parametrize("scenario, clock", [("peak", 9 * 3600), ("offpeak", 21 * 3600)])
def test_the_scenario_clock_reaches_the_pictures_from_a_state_log_and_a_bag(tmp_path, scenario, clock):
    log = tmp_path / "states.log"
    run_episode(EpisodeSpec("corridor.yaml", "fixed", scenario, 0, 60, state_log=str(log)))
    assert read_state_log_header(log)["clock_start_s"] == str(clock)
    assert timeline_from_state_log(log).clock_start_s == clock
    assert run_info(EpisodeSpec("corridor.yaml", "fixed", scenario, 0, 60), "offline")["clock_start_s"] == str(clock)
    assert clock_text(clock + 75, with_seconds=True) == f"{clock // 3600:02d}:01:15"
    assert clock_text(clock + 75) == f"{clock // 3600:02d}:01"


def test_a_profile_window_and_a_route_net_count_their_clocks_from_their_begin(tmp_path):
    from byo_nets import BEGIN_S, build_city, city_yaml
    build_city(tmp_path / "city")
    config = city_yaml(tmp_path / "city")
    assert run_info(EpisodeSpec(str(config), "fixed", "", 0, 0), "offline")["clock_start_s"] == str(BEGIN_S)
    day = run_info(EpisodeSpec("corridor.yaml", "fixed", "day", 0, 600, begin="06:30"), "offline")
    assert (day["clock_start_s"], day["clock_start"]) == (str(6 * 3600 + 1800), "06:30:00")
