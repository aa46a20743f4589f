"""The reference Delta-t rules (tsc_ros.baselines.DeltaRule: diagnostics and the behaviour-cloning
teachers of trainer.train) and the diagnose CLI."""
from __future__ import annotations

import subprocess
import sys

import pytest

from msgs_py.messages import DetectorFrame
from sim_node.config import load_config
from sim_node.network import load_network
from tsc_ros.baselines import DeltaRule

LAYOUT = load_network(load_config("corridor.yaml")).layouts["int3"]   # arterial, left, cross


def due_frame(next_phase: int, count: int, greens=(35.0, 10.0, 20.0)) -> DetectorFrame:
    n = len(LAYOUT.in_lanes)
    return DetectorFrame(
        intersection="int3", stamp_s=100.0, phase_index=(next_phase - 1) % 3, interval="green", elapsed_s=20.0,
        decision_due=True, decision_id=9, next_phase_index=next_phase, green_s=tuple(greens),
        lane_ids=LAYOUT.in_lanes, counts=(count,) * n, halting=(0,) * n, speeds_mps=(5.0,) * n,
        departures=(0,) * n, out_lane_ids=LAYOUT.out_lanes, out_counts=(0,) * len(LAYOUT.out_lanes))


@pytest.mark.parametrize("rule,next_phase,count,green", [
    ("zero", 0, 5, 35.0), ("min", 0, 5, 27.0), ("max", 2, 5, 28.0),
    ("queue", 0, 3, 27.0),          # target 4 + 2*3 = 10 s, clipped to gmin 15; nearest step from 35 is -8
    ("queue", 2, 10, 24.0),         # target 24 s: +4 from 20 s
    ("queue-floor", 0, 0, 27.0),    # the arterial's floor, 25 s: nearest step from 35 is -8
    ("queue-floor", 0, 14, 33.0),   # minor queues of 14 > 3: no floor, 4 + 2*14 = 32 s; -2 (33 s) is nearest
    ("queue-floor", 1, 0, 6.0),     # minor phase without a queue: its minimum (6 s), -4 from 10 s
    ("queue-floor", 2, 6, 12.0),    # minor: 2 s per vehicle, 12 s: -8 from 20 s
])
def test_rules_pick_the_action_step_nearest_their_target(rule, next_phase, count, green):
    plan = DeltaRule(LAYOUT, rule).plan(due_frame(next_phase, count))
    assert (plan.phase_index, plan.decision_id) == (next_phase, 9)
    assert plan.green_s == green


def test_diagnose_cli_prints_metrics_greens_and_rewards():
    done = subprocess.run([sys.executable, "-m", "trainer.diagnose", "corridor.yaml", "--controller",
                           "rule:queue-floor", "--scenario", "offpeak", "--duration", "300"],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    lines = done.stdout.splitlines()
    assert lines[0].startswith("rule:queue-floor offpeak seed 0 300 s: ATT")
    assert lines[1].startswith("mean green per phase (s): int1 ") and "Delta-t chosen" in lines[2]
    bad = subprocess.run([sys.executable, "-m", "trainer.diagnose", "corridor.yaml", "--controller", "rule:nope"],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "rule:nope" in bad.stderr


def test_the_arterial_floor_holds_only_while_the_minor_phases_have_no_queue():
    rule = DeltaRule(LAYOUT, "queue-floor")
    greens = (25.0, 10.0, 20.0)
    assert rule.plan(due_frame(0, 3, greens)).green_s == 25.0     # minor queues of 3: floor 25 s kept
    assert rule.plan(due_frame(0, 5, greens)).green_s == 17.0     # 5 > 3: 4 + 2*5 = 14 -> gmin 15; -8 nearest


def test_floor_options_set_the_arterial_floor_per_intersection():
    from trainer.diagnose import diagnose

    def arterial_greens(floors):
        out = diagnose("corridor.yaml", "rule:queue-floor", None, "offpeak", 0, 400, floors)
        return {i: g[0] for i, g in out["greens"].items()}

    default, moved = arterial_greens(None), arterial_greens({"int3": 40.0})
    assert moved["int3"] > default["int3"] + 5            # int3's arterial is held longer ...
    assert moved["int1"] == default["int1"]               # ... and int1 keeps its own floor (seeded run)


@pytest.mark.parametrize("option,message", [
    (["--controller", "rule:queue-floor", "--floor-at", "int9=24"], "--floor-at int9: not an intersection"),
    (["--controller", "rule:queue-floor", "--floor-at", "int3"], "expected ID=S with S > 0"),
    (["--controller", "rule:queue-floor", "--floor", "-3"], "--floor -3.0: expected S > 0"),
    (["--controller", "rule:queue", "--floor", "20"], "only for rule:queue-floor"),
])
def test_bad_floor_options_exit_2_naming_them(option, message):
    done = subprocess.run([sys.executable, "-m", "trainer.diagnose", "corridor.yaml", *option, "--duration", "60"],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and message in done.stderr and "Traceback" not in done.stderr
