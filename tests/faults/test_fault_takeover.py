"""A rogue node cannot take an intersection over: plans are authenticated (msgs_py.plan_auth).

A realtime bringup run (rl controllers with a test policy, keys generated per run, recorded) with
tests/faults/rogue.py --takeover int3 answering every due decision of int3 at once with a
well-formed plan (the due phase, its maximum green, label "rogue"): unsigned, and in the second
variant signed with a key of its own. Without authentication such a plan is taken whenever it
arrives first. Proved here: the rogue wins no decision (no plan of it among what int3's
executor took, /int3/plan_taken in the bag, while the bag's /int3/green_plan holds its plans);
every one of its plans is counted as ``unauthenticated`` under its label with the reason
(``unsigned``, ``unknown_key``) and the rogue among the topic's publishers in the report, and
recorded as refused with that kind and reason (/int3/plan_rejected); the
sim node said WARN on /diagnostics within 1 s of the rogue's first plan (the rogue measures it:
it sees both its plan and the WARN); and ``sim_node.replay --check rl`` on that bag, comparing
the executed plans, finds no difference.
"""
from __future__ import annotations

import json
import subprocess
import sys

import pytest
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.serialization import deserialize_message

from bringup_helpers import finish, read_report, start_bringup
from fault_helpers import make_policy, start_rogue, wait_for_output
from msgs_py.bag import Bag
from msgs_py.plan_auth import write_plan_key
from msgs_py.ros_codec import deserialize_green_plan

# wall-clock deadlines: the ROS tier runs these alone, after the rest (Makefile, test)
pytestmark = pytest.mark.realtime

REPORT_BOUND_S = 1.0        # what issue 35 asks; measured figures are printed (docs/ros.md)


@pytest.mark.parametrize("variant", ["unsigned", "wrong_key"])
def test_a_rogue_answering_every_decision_wins_none_and_is_reported(tmp_path, ros_domain_id, variant):
    policy = make_policy(tmp_path / "policy", seed=4)
    report_path, bag_path = tmp_path / "report.json", tmp_path / "run.mcap"
    rogue_options = ["--takeover", "int3"]
    if variant == "wrong_key":
        write_plan_key(tmp_path / "rogue.key")
        rogue_options += ["--sign-with", str(tmp_path / "rogue.key")]
    bringup = start_bringup(tmp_path, ros_domain_id, "--controller", "rl", "--policy", str(policy),
                            "--mode", "realtime", "--rate", "10", "--duration", "400", "--metrics-period", "0",
                            "--report", str(report_path), "--record", str(bag_path))
    rogue = None
    try:
        assert wait_for_output(bringup, "every controller is up", 60.0), bringup.describe()
        rogue = start_rogue(tmp_path, ros_domain_id, *rogue_options)
        assert wait_for_output(rogue, "rogue ready", 20.0), rogue.describe()
        code = finish(bringup, 120.0)
    finally:
        if rogue is not None:
            rogue.stop()
        bringup.stop()
    assert code == 0, bringup.describe()
    result = json.loads(rogue.stdout().strip().splitlines()[-1])
    sent = result["sent"]["takeover"]
    assert sent >= 3, result

    report = read_report(report_path)
    assert report["plan_authentication"] is True
    reason = "unsigned" if variant == "unsigned" else "unknown_key"
    refused = report["unauthenticated_plans"]["int3"]
    assert set(refused["by_label"]) == {"rogue"}, refused
    assert set(refused["by_label"]["rogue"]) == {reason}, refused
    # every plan it sent while the run went on (its last may come after the end)
    assert sent - 1 <= refused["by_label"]["rogue"][reason] <= sent, (refused, sent)
    assert report["rejected_plans"]["unauthenticated"] == refused["by_label"]["rogue"][reason], report
    assert "/rogue" in refused["publishers"], refused
    assert set(report["unauthenticated_plans"]) == {"int3"}, report["unauthenticated_plans"]

    # what ran: int3's executor took the real controller's plans, none of the rogue's
    bag = Bag(bag_path)
    taken = [deserialize_green_plan(data) for _, _, data in bag.messages(["/int3/plan_taken"])]
    offered = [deserialize_green_plan(data) for _, _, data in bag.messages(["/int3/green_plan"])]
    assert sum(p.controller == "rogue" for p in offered) >= sent - 1      # the bag held the rogue's traffic
    assert taken and all(p.controller != "rogue" and p.auth for p in taken), taken
    assert len({p.decision_id for p in taken}) == len(taken)               # one plan ran per decision
    assert len(taken) >= sent - 2, (len(taken), sent)                      # the real one answered them
    # and what was refused, each with its kind and reason: every rogue plan the run saw
    rejected = [dict((kv.key, kv.value) for kv in status.values) | {"reason": status.message}
                for _, _, data in bag.messages(["/int3/plan_rejected"])
                for status in deserialize_message(data, DiagnosticArray).status]
    rogue_refusals = [r for r in rejected if r.get("controller") == "rogue"]
    assert len(rogue_refusals) == refused["by_label"]["rogue"][reason], (len(rogue_refusals), refused)
    assert all(r["kind"] == "unauthenticated" and r["reason"] == reason for r in rogue_refusals), rogue_refusals[:3]

    warn_after_s = result["warn_after_s"]
    print(f"{variant}: WARN on /diagnostics {warn_after_s * 1e3:.1f} ms after the rogue's first plan")
    assert warn_after_s is not None and warn_after_s < REPORT_BOUND_S, result

    check = subprocess.run([sys.executable, "-m", "sim_node.replay", str(bag_path), "--check", "rl",
                            "--policy", str(policy)], capture_output=True, text=True, timeout=120)
    assert check.returncode == 0, check.stdout + check.stderr
    last = check.stdout.strip().splitlines()[-1]
    assert "plan_taken plans" in last and last.endswith(" compared, 0 differences"), last
