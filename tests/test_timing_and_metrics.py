"""Two computations checked against figures worked out by hand: Webster's fixed-time plan
(sim_node.fixed_time.webster_plan, what fixed_time_plan runs on a scenario's flows) on a two-signal
example, and the corridor metrics of a small tripinfo file (sim_node.metrics.read_tripinfo)."""
import pytest

from sim_node.config import FixedTimeSpec
from sim_node.fixed_time import webster_plan
from sim_node.metrics import read_tripinfo
from tsc_ros.layout import IntersectionLayout, Link, PhaseLayout, standard_transition

pytestmark = pytest.mark.unit


def two_phase_signal(ident: str, x_m: float, max_green_0: int) -> IntersectionLayout:
    """Phase 0: W through + right on one lane, E through, E permissive left (g) on its own lane;
    phase 1: N and S through. Yellow 3 s and all-red 2 s after each phase."""
    links = tuple(Link(k, lane, f"{ident}_out{k}", lane.rsplit("_", 1)[0], f"{ident}_o{k}", lane.split("_")[1], turn)
                  for k, (lane, turn) in enumerate([(f"{ident}_W_0", "T"), (f"{ident}_W_0", "R"),
                                                    (f"{ident}_E_0", "T"), (f"{ident}_E_1", "L"),
                                                    (f"{ident}_N_0", "T"), (f"{ident}_S_0", "T")]))
    phases = (PhaseLayout("main", "GGGgrr", 10, max_green_0, 30, (0, 1, 2, 3), standard_transition("GGGgrr", 3, 2)),
              PhaseLayout("side", "rrrrGG", 10, 60, 20, (4, 5), standard_transition("rrrrGG", 3, 2)))
    lanes = tuple(dict.fromkeys(link.in_lane for link in links))
    return IntersectionLayout(ident, links, lanes, tuple(link.out_lane for link in links),
                              {lane: 200.0 for lane in lanes}, phases, (), (x_m, 0.0))


def test_webster_plan_matches_the_hand_computed_example():
    layouts = {"A": two_phase_signal("A", 0.0, 60), "B": two_phase_signal("B", 250.0, 50)}
    flows = {("A", 0): 540, ("A", 1): 100, ("A", 2): 450, ("A", 3): 60, ("A", 4): 270, ("A", 5): 180,
             ("B", 0): 960, ("B", 1): 100, ("B", 2): 700, ("B", 3): 200, ("B", 4): 360, ("B", 5): 300}
    plan = webster_plan(layouts, flows, FixedTimeSpec())   # s = 1800 veh/h/lane, 4 s lost per phase
    # A: lane W_0 carries 540 + 1.2 * 100 = 660 pcu/h (E_0: 450, E_1: 2 * 60 = 120): y0 = 660/1800;
    #    y1 = 270/1800 = 0.15; Y = 0.51667, C = (1.5 * 8 + 5) / (1 - Y) = 35.2 s -> the 60 s minimum
    # B: W_0 = 960 + 120 = 1080 (E_0: 700, E_1: 400): y0 = 0.6; y1 = 0.2; Y = 0.8, C = 17 / 0.2 = 85 s
    assert plan.critical_ratio == pytest.approx({"A": 660 / 1800 + 0.15, "B": 0.8})
    assert plan.cycle_s == 85                               # the longest, for both
    # 85 s less 2 x 5 s of intergreen = 75 s of green in proportion to y:
    # A: 75 * 0.3667 / 0.5167 = 53.2 -> 53, 75 * 0.15 / 0.5167 = 21.8 -> 22
    # B: 75 * 0.6 / 0.8 = 56.25 -> 56, clipped to its max green 50, the 6 s left go to phase 1: 19 + 6 = 25
    assert plan.starts["A"].greens_s == (53, 22)
    assert plan.starts["B"].greens_s == (50, 25)
    # green wave at 45 km/h = 12.5 m/s: B starts 250 / 12.5 = 20 s after A
    assert (plan.starts["A"].offset_s, plan.starts["B"].offset_s) == (0, 20)


TRIPINFO = """<?xml version="1.0" encoding="UTF-8"?>
<tripinfos>
    <tripinfo id="done_a" depart="10.00" departDelay="2.00" arrival="110.00" duration="100.00" waitingTime="20.00" timeLoss="30.00"/>
    <tripinfo id="done_b" depart="20.00" departDelay="0.00" arrival="100.00" duration="80.00" waitingTime="10.00" timeLoss="16.00">
        <emissions CO2_abs="1.0"/>
    </tripinfo>
    <tripinfo id="driving" depart="500.00" departDelay="4.00" arrival="-1" duration="100.00" waitingTime="40.00" timeLoss="50.00"/>
    <tripinfo id="never_in" depart="-1" departDelay="60.00" arrival="-1" duration="7.00" waitingTime="3.00" timeLoss="5.00"/>
</tripinfos>
"""


def test_read_tripinfo_matches_the_hand_computed_figures(tmp_path):
    path = tmp_path / "tripinfo.xml"
    path.write_text(TRIPINFO)
    m = read_tripinfo(path, duration_s=600, teleported=1)
    # every vehicle due counts, with its insertion delay; the one never inserted only with that
    # delay (its duration, waiting and loss are void): ATT (102 + 80 + 104 + 60) / 4
    assert m.att_s == pytest.approx(86.5)
    assert m.awt_s == pytest.approx((22 + 10 + 44 + 60) / 4)            # 34.0
    assert m.ad_s == pytest.approx((32 + 16 + 54 + 60) / 4)             # 40.5
    assert (m.completed, m.unfinished, m.backlog, m.teleported) == (2, 1, 1, 1)
    assert m.throughput_vph == pytest.approx(2 / (600 / 3600))          # 12 veh/h
    # SUMO's plain means over the completed trips
    assert (m.att_completed_s, m.awt_completed_s, m.ad_completed_s) == pytest.approx((90.0, 15.0, 23.0))
