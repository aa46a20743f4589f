"""A rogue node on the real topics of a running corridor cannot break the signals.

The rogue is tests/faults/rogue.py, a real ROS process. Two runs, both lockstep, both checked
with the invariant checker (zero violations):

1. The rogue is int3's only controller (the sim node and the other four controllers started
   directly, without plan keys: the sim node authenticates nothing, so every bad plan reaches
   the signal executor, whose survival of it is the point here). For every decision it sends, in this order, plans with NaN, +inf and -inf greens,
   the wrong phase, another and an unknown intersection, a future, a negative and a past
   decision id, a NaN stamp, a green that is not a number, bytes that are not a message, and
   only then a finite green far out of range (-40 s or 1e12 s, alternating), then more of those.
   Proved: every kind is rejected by its documented kind (non_finite, out_of_order,
   wrong_topic, wrong_decision, late, malformed) and logged exactly once by the sim node, the
   rejected plans do not end the wait, so the out-of-range plan that follows is taken and
   clipped: no decision is missed and every green int3 ran is exactly its phase's gmin or gmax.

2. A bringup run (rl controllers with a test policy, so controllers read their neighbours'
frames) with tests/faults/rogue.py publishing, next to the real nodes:
- for every decision of int2 and int3, a burst of 30 bad GreenPlans, taking turns through every kind:
  NaN, +inf, -inf, negative and huge greens, the wrong phase, another intersection's and an
  unknown intersection's id, a future, a past and a negative decision id, a NaN stamp, a green
  that is not a number; and bytes that are not a message (30 is three times the depth of a
  controller's plan queue, within the sim node's inbox of 100: a longer burst is a flood that
  can push the real plan out before it is read, and costs that decision, safely);
- on /int2/detectors and /int3/detectors, frames of the wrong length claiming a decision is due,
  and bytes that are not a message.

Bringup authenticates plans (a key per intersection per run, msgs_py.plan_auth), so the rogue's
plans, none signed, stop at the sim node's verification before any other check. Proved: the run
finishes with every node up (bringup exit 0, no restart); every bad plan was rejected as
``unauthenticated`` (reason ``unsigned``, under the rogue's label, the rogue among the topic's
publishers in the report) or, for bytes that are not a plan, ``malformed``, each logged exactly
once per intersection by the sim node and otherwise counted; no decision was missed (a rejected
rogue plan neither ends the wait for the real one nor takes its place); the controllers logged
the wrong-length frames and answered nothing from them; and the invariant checker finds zero
violations in the state log.
"""
from __future__ import annotations

import json
import sys

from bringup_helpers import finish, read_report, start_bringup
from fault_helpers import (corridor_network, invariant_violations, make_policy, rejections_logged,
                           start_controller, start_rogue, wait_for_output)
from rosproc import start_ros_process
from sim_node.invariants import read_state_log

TARGETS = ("int2", "int3")
AUTHENTICATED = {"unauthenticated", "malformed"}    # what the rogue's plans get where plans are signed
# kinds the sim node must have rejected when it authenticates nothing
EVERY_KIND = {"wrong_topic", "wrong_decision", "malformed", "late", "non_finite", "out_of_order"}


def test_a_rogue_controller_gets_every_bad_plan_rejected_and_only_clipped_greens_run(tmp_path, ros_domain_id,
                                                                                   corridor_bundles):
    report_path, state_log = tmp_path / "report.json", tmp_path / "state.log"
    others = [start_controller(tmp_path, ros_domain_id, i, f"bundle:={corridor_bundles()}", "controller:=fixed",
                               "use_sim_time:=true") for i in ("int1", "int2", "int4", "int5")]
    rogue = start_rogue(tmp_path, ros_domain_id, "--answer", "int3")
    sim = start_ros_process([sys.executable, "-m", "sim_node", "--ros-args", "-p", "config:=corridor.yaml",
                             "-p", "controller:=fixed", "-p", "duration:=900", "-p", "handshake_timeout_s:=40.0",
                             "-p", "metrics_period_s:=0", "-p", f"report:={report_path}",
                             "-p", f"state_log:={state_log}"], name="sim_node", log_dir=tmp_path, domain_id=ros_domain_id)
    try:
        code = sim.wait(55.0)
    finally:
        for process in (sim, rogue, *others):
            process.stop()
    assert code == 0, sim.describe()
    log = sim.stderr()
    report = read_report(report_path)
    rejected = report["rejected_plans"]
    assert EVERY_KIND <= set(rejected), rejected
    logged = rejections_logged("\n".join(f"[sim_node] {line}" for line in log.splitlines()))
    for kind in rejected:
        assert logged.get(("int3", kind)) == 1, (kind, logged)             # each kind logged once
    assert {i for i, _ in logged} == {"int3"}, logged
    assert report["missed_decisions"] == 0 and report["plan_timeouts"] == 0, report
    assert report["per_seed"][0]["clipped_plans"] >= 10, report["per_seed"][0]
    assert log.count("int3: plan clipped") == 1, log                       # logged once, then counted

    assert invariant_violations(state_log) == []
    layout = corridor_network().layouts["int3"]
    segments, end_s = read_state_log(state_log)
    greens = [s for s in segments["int3"][1:] if s.interval == "green" and s.end_s < end_s]
    assert len(greens) >= 10
    for seg in greens:                                                      # exactly what clipping gives
        phase = layout.phases[seg.phase_index]
        assert seg.end_s - seg.start_s in (phase.min_green_s, phase.max_green_s), seg
    assert {seg.end_s - seg.start_s == layout.phases[seg.phase_index].min_green_s for seg in greens} == {True, False}


def test_rogue_plans_and_frames_are_ignored_or_clipped_and_the_invariants_hold(tmp_path, ros_domain_id):
    policy = make_policy(tmp_path / "policy", seed=4)
    report_path, state_log = tmp_path / "report.json", tmp_path / "state.log"
    # a generous plan timeout: a controller slowed by a loaded machine is not what this test is
    # about (it checks that the rogue's messages cost no decision)
    bringup = start_bringup(tmp_path, ros_domain_id, "--controller", "rl", "--policy", str(policy),
                            "--duration", "1800", "--report", str(report_path), "--state-log", str(state_log),
                            "--metrics-period", "0", "--plan-timeout", "10")
    rogue = None
    try:
        # after the handshake, so the rogue's topics cannot pass for a controller's
        assert wait_for_output(bringup, "every controller is up", 50.0), bringup.describe()
        rogue = start_rogue(tmp_path, ros_domain_id, "--plans", ",".join(TARGETS), "--frames", ",".join(TARGETS),
                            "--period", "0.2", "--burst", "30")
        assert wait_for_output(rogue, "rogue ready", 20.0), rogue.describe()
        code = finish(bringup, 55.0)
    finally:
        if rogue is not None:
            rogue.stop()
        bringup.stop()
    out = bringup.stdout()
    assert code == 0, bringup.describe()
    assert "restarting" not in out

    sent = json.loads(rogue.stdout().strip().splitlines()[-1])["sent"]
    for kind in ("nan", "+inf", "-inf", "negative", "huge", "out_of_order", "wrong_intersection",
                 "future_decision", "past_decision", "malformed", "garbage", "wrong_length_frame"):
        assert sent.get(kind, 0) >= 3, (kind, sent)              # the rogue was there for several decisions

    report = read_report(report_path)
    rejected = report["rejected_plans"]
    assert set(rejected) == AUTHENTICATED, rejected
    logged = rejections_logged(out)
    assert logged == {(ident, "malformed"): 1 for ident in TARGETS}, logged     # each kind logged once
    for ident in TARGETS:
        assert out.count(f"{ident}: plan rejected (unauthenticated, unsigned)") == 1, out
        refused = report["unauthenticated_plans"][ident]
        assert set(refused["by_label"]) == {"rogue"} and set(refused["by_label"]["rogue"]) == {"unsigned"}, refused
        assert "/rogue" in refused["publishers"], refused
    assert set(report["unauthenticated_plans"]) == set(TARGETS), report["unauthenticated_plans"]
    decodable = sum(n for kind, n in sent.items() if kind not in ("malformed", "garbage", "wrong_length_frame"))
    # all but what was still in flight when the run ended
    assert rejected["unauthenticated"] >= decodable - 2 * 30, (rejected, sent)

    # nothing the rogue sent cost a decision
    assert report["missed_decisions"] == 0, report
    assert report["plan_timeouts"] == 0, report
    assert invariant_violations(state_log) == []

    # the controllers saw the wrong-length frames, said so, and kept answering
    for ident in TARGETS:
        lines = [line for line in out.splitlines()
                 if line.startswith(f"[{ident}/controller]") and f"malformed frame on /{ident}/detectors" in line]
        assert any("lanes" in line for line in lines), out
    assert "Traceback" not in out
