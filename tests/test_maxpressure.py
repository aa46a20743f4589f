"""MaxPressure's spillback and lost-time rules on a net built as real ones arrive
(tests/byo_nets.build_city, junction 101: phase 0 east-west, phase 1 north-south, 50-m detectors):
a link into a full outgoing lane gets no pressure, and a change gives the new phase the green
its queue needs."""
from __future__ import annotations

import pytest

from byo_nets import build_city, city_yaml
from msgs_py.messages import DetectorFrame
from sim_node.config import load_config
from sim_node.network import load_network
from tsc_ros.baselines import MaxPressureController, MaxPressureSpec
from tsc_ros.bundle import build_controllers
from sim_node.episode import EpisodeSpec, episode_bundle, prepare_episode


@pytest.fixture(scope="module")
def city(tmp_path_factory):
    folder = tmp_path_factory.mktemp("city")
    build_city(folder)
    return city_yaml(folder)


@pytest.fixture(scope="module")
def junction(city):
    network = load_network(load_config(city))
    return network.layouts["101"], network.config.detectors.range_m


def frame(layout, phase: int, queues: dict[str, int], exits: dict[str, int] = {}) -> DetectorFrame:
    counts = tuple(queues.get(lane, 0) for lane in layout.in_lanes)
    return DetectorFrame(intersection=layout.id, stamp_s=10.0, phase_index=phase, interval="green", elapsed_s=10.0,
                         decision_due=True, decision_id=1, next_phase_index=1 - phase,
                         green_s=tuple(float(p.initial_green_s) for p in layout.phases), lane_ids=layout.in_lanes,
                         counts=counts, halting=counts, speeds_mps=(0.0,) * len(counts),
                         departures=(0,) * len(counts), out_lane_ids=layout.out_lanes,
                         out_counts=tuple(exits.get(lane, 0) for lane in layout.out_lanes))


# 12 vehicles on each lane of 101's west approach: the right and a through share w_101_0, the
# other through and the left share w_101_1; the through of w_101_0 goes into 101_202_0, whose
# first 50 m store 6.7 cars at 7.5 m: full at 0.9 of that, 6 cars. Phase 1's links into it: the
# right turn of the (empty) south lane, which shares that lane with two other links.
WEST = {"w_101_0": 12, "w_101_1": 12}
NORTH = {"n1_101_0": 20}
SOUTH = {"s1_101_0": 14}
FULL = {"101_202_0": 6}
NEARLY = {"101_202_0": 5}


def test_the_layout_is_the_one_the_test_reads(junction):
    layout, range_m = junction
    assert range_m == 50.0 and layout.lane_lengths_m["101_202_0"] > range_m
    through = {(l.in_lane, l.out_lane) for l in layout.links if l.approach == "W" and l.turn == "T"}
    assert through == {("w_101_0", "101_202_0"), ("w_101_1", "101_202_1")}
    assert {l.index for l in layout.links if l.approach == "W"} <= set(layout.phases[0].served_links)
    assert {l.index for l in layout.links if l.approach == "S"} <= set(layout.phases[1].served_links)


def test_a_movement_into_a_full_exit_lane_gets_no_pressure(junction):
    layout, range_m = junction
    mp = MaxPressureController(layout, MaxPressureSpec(), range_m)
    # room on 101_202_0: right 6 + through (12 - 5) / 2 + through 6 + left 6
    # and phase 1: the north lane's 20, the south right turn (0 - 5) / 3
    assert mp.pressures(frame(layout, 0, {**WEST, **NORTH}, NEARLY)) == pytest.approx([21.5, 20 - 5 / 3])
    # full: the links into it count nothing; the other links of their lanes keep their shares
    assert mp.pressures(frame(layout, 0, {**WEST, **NORTH}, FULL)) == [18.0, 20.0]
    # so the green goes to the north approach, which can move, not to a through that cannot
    assert mp.plan(frame(layout, 0, {**WEST, **NORTH}, NEARLY)).phase_index == 0
    assert mp.plan(frame(layout, 1, {**WEST, **NORTH}, FULL)).phase_index == 1
    # exit_full_share 0: no exit is ever full; the plain difference (12 - 6) / 2 would keep the
    # blocked through green
    plain = MaxPressureController(layout, MaxPressureSpec(exit_full_share=0), range_m)
    assert plain.pressures(frame(layout, 0, {**WEST, **NORTH}, FULL)) == [21.0, 18.0]
    assert plain.plan(frame(layout, 1, {**WEST, **NORTH}, FULL)).phase_index == 0


def test_full_is_the_detected_stretch_of_the_exit_at_jam_spacing(junction):
    layout, _ = junction
    # 100-m detectors: 13.3 cars stored, full at 12; 6 cars is room
    mp = MaxPressureController(layout, MaxPressureSpec(), 100.0)
    assert mp.pressures(frame(layout, 0, WEST, FULL))[0] == 21.0
    assert mp.pressures(frame(layout, 0, WEST, {"101_202_0": 12}))[0] == 18.0


def test_a_change_gives_the_new_phase_the_green_its_queue_needs(junction):
    layout, range_m = junction
    mp = MaxPressureController(layout, MaxPressureSpec(), range_m)
    plan = mp.plan(frame(layout, 0, SOUTH))
    assert (plan.phase_index, plan.green_s) == (1, 28.0)          # 14 queued at 2 s each
    short = mp.plan(frame(layout, 0, {"s1_101_0": 3}))
    assert (short.phase_index, short.green_s) == (1, float(layout.phases[1].min_green_s))   # 6 s < gmin
    long = mp.plan(frame(layout, 0, {"s1_101_0": 40}))
    assert long.green_s == float(layout.phases[1].max_green_s) < 80.0    # asks no more than gmax
    kept = mp.plan(frame(layout, 1, SOUTH))
    assert (kept.phase_index, kept.green_s) == (1, 5.0)           # keeping it: one extension
    gmin = MaxPressureController(layout, MaxPressureSpec(discharge_headway_s=0), range_m)
    assert gmin.plan(frame(layout, 0, SOUTH)).green_s == float(layout.phases[1].min_green_s)


def test_the_bundle_gives_maxpressure_the_detectors_range(city):
    """What an offline run and a controller node build from: the config's detector range, so an
    exit is full at the same count on every path."""
    cfg_text = city.read_text() + "detectors: {range_m: 100}\nmaxpressure: {exit_full_share: 0.5, jam_spacing_m: 10}\n"
    other = city.with_name("city100.yaml")
    other.write_text(cfg_text)
    bundle = episode_bundle(prepare_episode(EpisodeSpec(str(other), "maxpressure", "", 0, 0)))
    mp = build_controllers(bundle, "maxpressure")["101"]
    layout = bundle.layouts["101"]
    # 0.5 x 100 m / 10 m: full at 5 cars
    assert mp.pressures(frame(layout, 0, WEST, NEARLY))[0] == 18.0
    assert mp.pressures(frame(layout, 0, WEST, {"101_202_0": 4}))[0] == 22.0
