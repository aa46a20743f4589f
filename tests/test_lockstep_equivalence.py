"""What was evaluated is what runs: a lockstep ROS run (bringup: sim node + one controller process
per intersection, or several controller nodes per process) gives exactly the offline metrics (trainer.evaluate.run_episode) of the same
controller, scenario, seed and duration, and executes exactly the same signal states.
"""
import sys
from pathlib import Path

import pytest

from bringup_helpers import finish, read_report, start_bringup
from trainer.evaluate import EpisodeSpec, run_episode

sys.path.insert(0, str(Path(__file__).parent / "faults"))
from fault_helpers import make_policy  # noqa: E402  (a valid artifact with random weights)

DURATION_S = 300
SEED = 3

# The controllers compared. "rl" runs an artifact with random weights made for the corridor:
# equivalence depends on the observation, inference and plan path being the same, not on how well
# the weights were learnt (bringup passes --policy to every controller node).
# (controller, policy, actuation, --controllers-per-process, --frames)
LOCKSTEP_CONTROLLERS = [
    ("fixed", None, "", 1, "every_second"),
    ("fixed", None, "gap_out,skip", 1, "every_second"),   # local actuation: the executor reads calls from the detectors
    ("maxpressure", None, "", 1, "every_second"),
    ("maxpressure", None, "", 1, "decisions"),   # frames only at the seconds a decision is due
    ("rl", "random", "", 1, "every_second"),
    ("rl", "random-global", "", 1, "every_second"),   # a global-scope policy: each node listens to the whole corridor
    ("rl", "random-global", "", 1, "decisions"),
    ("rl", "scratch_noactuation", "", 1, "every_second"),   # from scratch without actuation: it masks clip aliases (action_set.masking)
    ("rl", "scratch", "gap_out,skip,presence", 1, "every_second"),   # the default: trained with local actuation, stop-bar zones; bringup takes it from the manifest
    ("rl", "scratch", "gap_out,skip,presence", 5, "decisions"),   # the same, every controller node in one process, due frames only
]
POLICIES = Path(__file__).resolve().parents[1] / "params" / "policies"

EXACT_KEYS = ("att_s", "awt_s", "ad_s", "throughput_vph", "completed", "unfinished", "teleported",
              "backlog", "att_completed_s", "awt_completed_s", "ad_completed_s", "duration_s",
              "decisions", "missed_decisions", "clipped_plans", "seed")


@pytest.mark.parametrize("controller,policy,actuation,per_process,frames", LOCKSTEP_CONTROLLERS,
                         ids=[(p or c) + (f"-{a}" if a else "") + (f"-{n}-per-process" if n > 1 else "")
                              + ("-due-frames" if f == "decisions" else "") for c, p, a, n, f in LOCKSTEP_CONTROLLERS])
def test_lockstep_ros_run_reproduces_the_offline_metrics_exactly(controller, policy, actuation, per_process, frames,
                                                                  tmp_path, ros_domain_id):
    offline_log, ros_log = tmp_path / "offline_states.log", tmp_path / "ros_states.log"
    if policy and policy.startswith("random"):
        policy = str(make_policy(tmp_path / "policy", seed=7, scope="global" if policy.endswith("global") else "neighbor"))
    elif policy and policy.startswith("scratch"):
        policy = str(POLICIES / f"corridor_mappo_{policy}")
    offline = run_episode(EpisodeSpec("corridor.yaml", controller, "offpeak", SEED, DURATION_S,
                                      policy=policy, state_log=str(offline_log),
                                      actuation=tuple(actuation.split(",")) if actuation else ()))
    report_path = tmp_path / "report.json"
    options = ["--controller", controller, "--scenario", "offpeak", "--seed", str(SEED),
               "--duration", str(DURATION_S), "--mode", "lockstep", "--report", str(report_path),
               "--state-log", str(ros_log), "--controllers-per-process", str(per_process),
               "--frames", frames]
    if policy:
        options += ["--policy", policy]
    if actuation and controller != "rl":     # rl: bringup runs the policy's own
        options += ["--actuation", actuation]
    bringup = start_bringup(tmp_path, ros_domain_id, *options)
    assert finish(bringup) == 0, bringup.describe()
    report = read_report(report_path)
    [ros] = report["per_seed"]

    assert {k: ros[k] for k in EXACT_KEYS} == {k: offline[k] for k in EXACT_KEYS}
    assert ros == offline                     # nothing else differs either
    assert offline["decisions"] > 20 and offline["completed"] > 0
    if actuation:
        assert offline["gap_outs"] > 0 and offline["skips"] > 0
    assert report["missed_decisions"] == 0 and report["rejected_plans"] == {}
    assert ros_log.read_text() == offline_log.read_text()   # the same signal states, second by second
    out = bringup.stdout()
    assert "every controller reached finalized (5)" in out, out
    if per_process > 1:
        assert f"in {-(-5 // per_process)} processes" in out, out
    every = 5 * (DURATION_S + 1)                  # five intersections, t = 0 .. DURATION_S
    if frames == "every_second":
        assert report["frames_published"] == every, report["frames_published"]
    else:       # at most what each due controller reads (itself and up to two neighbours), fewer than every second's
        published = report["frames_published"]
        assert 0 < published <= 5 * offline["decisions"] and published < every, published
        assert "no controller node seen" not in out, out
