"""Local actuation of cyclic signals (tsc_ros.executor: gap_out, skip): what it does, and that
the safety invariants hold under it whatever the calls and the plans."""
from __future__ import annotations

import random
from dataclasses import replace

import pytest

from msgs_py.messages import GreenPlan
from sim_node.invariants import check_segments, segments_from_seconds
from tsc_ros.executor import SignalExecutor
from tsc_ros.layout import Step
from test_executor import three_phase_layout

from sim_node.config import ConfigError
from tsc_ros.plans import parse_actuation


def own_program_layout():
    """The three-phase layout with a net's own intergreen after phase 0 (two yellow steps), so
    that its generic transition (one yellow, then all red) differs from it."""
    layout = three_phase_layout()
    own = (Step("yellow", "yyrrrr", 2), Step("yellow", "yrrrrr", 1), Step("all_red", "rrrrrr", 2))
    return replace(layout, phases=(replace(layout.phases[0], transition=own), *layout.phases[1:]))


def drive(executor, seconds, calls_at, answer=lambda d, t: None):
    """Run `executor` for `seconds` with calls_at(t) as each second's calls; returns the
    executed (phase, interval, state) per second and the decisions that fell due."""
    executed, decisions = [], []
    for t in range(seconds):
        decision = executor.poll(float(t), calls_at(t))
        if decision is not None:
            decisions.append(decision)
            plan = answer(decision, t)
            if plan is not None:
                executor.submit(plan)
        state = executor.tick()
        executed.append((executor.phase_index, executor.interval, state))
    return executed, decisions


def greens(executed):
    return [(s.phase_index, s.end_s - s.start_s) for s in segments_from_seconds(executed) if s.interval == "green"]


def test_gap_out_ends_a_green_at_gmin_when_its_lanes_are_empty_and_another_phase_waits():
    ex = SignalExecutor(three_phase_layout(), actuation={"gap_out"})
    executed, _ = drive(ex, 120, lambda t: (False, True, True))
    assert greens(executed)[:3] == [(0, 15), (1, 8), (2, 20)]    # phase 0 gapped out at gmin 15
    assert ex.gap_outs >= 1
    assert check_segments(three_phase_layout(), segments_from_seconds(executed)) == []


def test_gap_out_keeps_the_green_when_nobody_else_waits_or_its_own_lanes_are_busy():
    for calls in ((False, False, False), (True, True, True)):
        ex = SignalExecutor(three_phase_layout(), actuation={"gap_out"})
        executed, _ = drive(ex, 80, lambda t: calls)
        assert greens(executed)[:3] == [(0, 30), (1, 8), (2, 20)]
        assert ex.gap_outs == 0


def test_gap_out_keeps_the_planned_green_as_the_base_of_delta_t():
    ex = SignalExecutor(three_phase_layout(), actuation={"gap_out"})
    drive(ex, 120, lambda t: (False, True, True))
    assert ex.greens_s[0] == 30          # ran 15 s, planned 30: Delta-t adjusts 30 next time


def test_skip_passes_over_a_phase_without_a_call_through_the_generic_intergreen():
    layout = own_program_layout()
    ex = SignalExecutor(layout, actuation={"skip"})
    executed, decisions = drive(ex, 300, lambda t: (True, False, True))
    order = [p for p, _ in greens(executed)]
    assert order[:5] == [0, 2, 0, 2, 0]
    assert {d.next_phase_index for d in decisions} == {0, 2} and ex.skips >= 3
    segs = segments_from_seconds(executed)
    after_0 = [s for k, s in enumerate(segs) if k and segs[k - 1].interval == "green" and segs[k - 1].phase_index == 0]
    assert {(s.interval, s.state, s.end_s - s.start_s) for s in after_0[:-1]} == {("yellow", "yyrrrr", 3)}
    assert check_segments(layout, segs, skipping=True) == []
    # the same run is not a plain cycle, and the configured intergreen was not what ran after 0
    assert check_segments(layout, segs) != []


def test_skip_never_passes_over_a_phase_with_a_call_and_goes_on_when_nobody_calls():
    for calls in ((True, True, True), (False, False, False)):
        ex = SignalExecutor(own_program_layout(), actuation={"skip"})
        executed, _ = drive(ex, 300, lambda t: calls)
        assert [p for p, _ in greens(executed)][:6] == [0, 1, 2, 0, 1, 2]
        assert ex.skips == 0
        assert check_segments(own_program_layout(), segments_from_seconds(executed)) == []


def test_a_two_phase_signal_never_skips():
    layout = three_phase_layout()
    two = replace(layout, phases=(layout.phases[0], layout.phases[2]))
    ex = SignalExecutor(two, actuation={"skip"})
    executed, _ = drive(ex, 200, lambda t: (True, False))
    assert [p for p, _ in greens(executed)][:4] == [0, 1, 0, 1]


def test_a_plan_for_a_skipped_phase_is_out_of_order_and_the_decision_names_the_phase_after():
    ex = SignalExecutor(three_phase_layout(), actuation={"skip"})
    calls = (True, False, True)
    for t in range(30):
        assert ex.poll(float(t), calls) is None
        ex.tick()
    decision = ex.poll(30.0, calls)
    assert decision.next_phase_index == 2
    assert ex.submit(GreenPlan("x1", 30.0, decision.decision_id, 1, 10.0)) == "out_of_order"
    assert ex.submit(GreenPlan("x1", 30.0, decision.decision_id, 2, 33.0)) is None


def test_fuzzed_calls_and_plans_never_break_the_invariants():
    """Random calls every second and rogue plans (NaN, huge, wrong phase, duplicates, none):
    greens within [gmin, gmax], intergreens whole (the generic one on every skip), and the
    order a cycle with skips."""
    rng = random.Random(20261217)
    layout = own_program_layout()
    ex = SignalExecutor(layout, offset_s=7, actuation={"gap_out", "skip"})
    executed = []
    t = 0
    while ex.decisions < 5000:
        calls = tuple(rng.random() < 0.6 for _ in layout.phases)
        decision = ex.poll(float(t), calls)
        if decision is not None:
            for _ in range(rng.randint(0, 2)):
                phase = rng.choice([decision.next_phase_index, decision.next_phase_index, 0, 1, 2, 7])
                green = rng.choice([float("nan"), 1e12, -5.0, rng.uniform(0, 90)])
                ex.submit(GreenPlan("x1", float(t), decision.decision_id, phase, green))
        state = ex.tick()
        executed.append((ex.phase_index, ex.interval, state))
        t += 1
    assert check_segments(layout, segments_from_seconds(executed), skipping=True) == []
    assert ex.gap_outs > 100 and ex.skips > 100 and ex.misses > 0


def test_actuation_is_refused_with_acyclic_control_unknown_names_and_missing_calls():
    with pytest.raises(ValueError, match="cyclic control"):
        SignalExecutor(three_phase_layout(), acyclic=True, actuation={"skip"})
    with pytest.raises(ValueError, match="unknown 'rest'"):
        SignalExecutor(three_phase_layout(), actuation={"rest"})
    ex = SignalExecutor(three_phase_layout(), actuation={"gap_out"})
    t = 0
    while not ex.needs_calls:       # before the minimum green no call is read, so none is needed
        assert ex.poll(float(t)) is None
        ex.tick()
        t += 1
    assert t == three_phase_layout().phases[0].min_green_s
    with pytest.raises(ValueError, match="calls"):
        ex.poll(float(t))
    assert parse_actuation("skip,gap_out", "--actuation") == ("gap_out", "skip")
    assert parse_actuation("none", "--actuation") == ()
    with pytest.raises(ConfigError, match="--actuation='gap'"):
        parse_actuation("gap", "--actuation")


# -- the policy carries its actuation; evaluate and bringup run it only so -----------------------

def _policy_with(tmp_path, actuation):
    import sys
    from pathlib import Path
    sys.path.insert(0, str(Path(__file__).parent / "faults"))
    from fault_helpers import make_policy, rewrite_manifest
    directory = make_policy(tmp_path / "policy", seed=3)
    if actuation is not None:
        rewrite_manifest(directory, lambda m: m["action_set"].__setitem__("actuation", actuation))
    return directory


def test_a_policy_loads_with_its_actuation_and_a_bad_one_is_refused(tmp_path):
    from sim_node.config import load_config
    from sim_node.network import load_network
    from tsc_ros.policy import PolicyArtifactError
    from tsc_ros.rl_decision import load_policy_for
    network = load_network(load_config("corridor.yaml"))
    assert load_policy_for(network, _policy_with(tmp_path / "a", None)).actuation == ()
    assert load_policy_for(network, _policy_with(tmp_path / "b", ["skip", "gap_out"])).actuation == ("gap_out", "skip")
    with pytest.raises(PolicyArtifactError, match="actuation"):
        load_policy_for(network, _policy_with(tmp_path / "c", ["rest"]))


def test_evaluate_runs_a_policy_with_its_own_actuation_and_refuses_another(tmp_path, capsys):
    from trainer.evaluate import main
    policy = str(_policy_with(tmp_path, ["gap_out", "skip"]))
    out = tmp_path / "r.json"
    assert main(["corridor.yaml", "--controller", "rl", "--policy", policy, "--scenario", "offpeak",
                 "--seeds", "1", "--duration", "300", "--json", str(out)]) == 0
    import json
    result = json.loads(out.read_text())
    assert result["actuation"] == ["gap_out", "skip"] and result["per_seed"][0]["gap_outs"] > 0
    assert main(["corridor.yaml", "--controller", "rl", "--policy", policy, "--actuation", "none",
                 "--seeds", "1", "--duration", "60"]) == 2
    assert "trained with actuation gap_out,skip" in capsys.readouterr().err
    assert main(["corridor.yaml", "--controller", "maxpressure", "--actuation", "skip",
                 "--seeds", "1", "--duration", "60"]) == 2
    assert "not maxpressure" in capsys.readouterr().err


def test_bringup_passes_the_policy_actuation_to_the_sim_node(tmp_path):
    from sim_node.bringup import _parser, node_parameters, validate
    parse_args = _parser().parse_args
    policy = str(_policy_with(tmp_path, ["gap_out", "skip"]))
    plan = validate(parse_args(["corridor.yaml", "--controller", "rl", "--policy", policy]), lambda _: None)
    assert plan.actuation == ("gap_out", "skip")
    params = node_parameters(plan, tmp_path / "report.json", tmp_path / "net.json")
    assert params["/sim_node"]["ros__parameters"]["actuation"] == "gap_out,skip"
    with pytest.raises(ConfigError, match="trained with actuation"):
        validate(parse_args(["corridor.yaml", "--controller", "rl", "--policy", policy, "--actuation", "skip"]),
                 lambda _: None)


# -- presence: the stop-bar zone, not the whole detector range, holds a green -----------------

def test_presence_gap_out_follows_the_hold_not_the_call():
    """With `presence`, a green whose lanes still have vehicles in range (a call) gaps out when
    nothing is in its stop-bar zone or halting (no hold), and keeps running while held."""
    gmins = [p.min_green_s for p in three_phase_layout().phases]
    for hold, expected in ((False, list(enumerate(gmins))), (True, [(0, 30), (1, 8), (2, 20)])):
        ex = SignalExecutor(three_phase_layout(), actuation={"gap_out", "presence"})
        executed = []
        for t in range(120):
            ex.poll(float(t), (True, True, True), hold if ex.needs_hold else None)
            state = ex.tick()
            executed.append((ex.phase_index, ex.interval, state))
        assert greens(executed)[:3] == expected
        assert check_segments(three_phase_layout(), segments_from_seconds(executed)) == []


def test_presence_needs_gap_out_and_a_hold_every_second_gap_out_may_fire():
    with pytest.raises(ValueError, match="needs gap_out"):
        SignalExecutor(three_phase_layout(), actuation={"skip", "presence"})
    with pytest.raises(ConfigError, match="needs gap_out"):
        parse_actuation("presence", "--actuation")
    assert parse_actuation("presence,skip,gap_out", "--actuation") == ("gap_out", "skip", "presence")
    ex = SignalExecutor(three_phase_layout(), actuation={"gap_out", "presence"})
    for t in range(15):                      # before gmin nothing can gap out: no hold needed
        assert not ex.needs_hold
        ex.poll(float(t), (True, True, True))
        ex.tick()
    assert ex.needs_hold
    with pytest.raises(ValueError, match="hold"):
        ex.poll(15.0, (True, True, True))


def test_the_presence_zone_is_the_last_metres_of_the_detector_stretch():
    from sim_node.simulation import _zone
    assert _zone((("a", 40.0, 100.0),), 30.0) == (("a", 70.0, 100.0),)
    assert _zone((("a", 0.0, 20.0), ("b", 50.0, 130.0)), 30.0) == (("a", 0.0, 20.0), ("b", 120.0, 130.0))
    assert _zone((("a", 0.0, 30.0), ("b", 50.0, 130.0)), 30.0) == (("a", 0.0, 30.0),)


def test_presence_zone_detectors_end_every_green_the_whole_range_would_hold(tmp_path):
    """On the corridor: a zone detector over the last presence_m metres of every incoming lane,
    more gap-outs than with the whole range holding the greens, and the invariants kept."""
    import xml.etree.ElementTree as ET
    from sim_node.config import load_config
    from sim_node.episode import EpisodeSpec, prepare_episode
    from trainer.evaluate import run_episode
    from sim_node.invariants import check_state_log
    from sim_node.network import load_network
    cfg = load_config("corridor.yaml")
    network = load_network(cfg)
    counts = {}
    for actuation in (("gap_out", "skip"), ("gap_out", "skip", "presence")):
        log = tmp_path / f"{len(actuation)}.log"
        m = run_episode(EpisodeSpec("corridor.yaml", "fixed", "peak", 2, 600, state_log=str(log), actuation=actuation))
        assert check_state_log(log, network.layouts, (), network.layouts) == []
        counts[actuation[-1]] = m["gap_outs"]
    assert counts["presence"] > counts["skip"] > 0
    from sim_node.simulation import Simulation
    episode = prepare_episode(EpisodeSpec("corridor.yaml", "fixed", "peak", 2, 10, actuation=("gap_out", "presence")))
    with Simulation(episode.network, episode.demand, episode.options) as sim:
        zones = {d.get("id"): float(d.get("endPos")) - float(d.get("pos"))
                 for d in ET.parse(sim._workdir / "detectors.add.xml").getroot()
                 if d.get("id", "").startswith("zone:")}
    lanes = [lane for lay in network.layouts.values() for lane in lay.in_lanes]
    assert sorted(zones) == sorted(f"zone:{lane}" for lane in lanes)
    assert all(v == pytest.approx(min(cfg.detectors.presence_m, network.layouts[next(
        i for i, lay in network.layouts.items() if d[5:] in lay.in_lanes)].lane_lengths_m[d[5:]]), abs=0.01)
        for d, v in zones.items())


def test_a_policy_with_presence_carries_its_zone_and_runs_only_with_it(tmp_path):
    _policy_with(tmp_path / "path", None)      # puts tests/faults on the path
    from fault_helpers import rewrite_manifest
    from sim_node.config import load_config
    from sim_node.network import load_network
    from tsc_ros.policy import PolicyArtifactError, PolicyMismatchError
    from tsc_ros.rl_decision import load_policy_for
    network = load_network(load_config("corridor.yaml"))
    directory = _policy_with(tmp_path / "a", ["gap_out", "skip", "presence"])
    with pytest.raises(PolicyArtifactError, match="presence_m"):          # a zone is required
        load_policy_for(network, directory)
    rewrite_manifest(directory, lambda m: m["action_set"].__setitem__("presence_m", 45.0))
    with pytest.raises(PolicyMismatchError, match="presence_m"):          # and must be the config's
        load_policy_for(network, directory)
    rewrite_manifest(directory, lambda m: m["action_set"].__setitem__("presence_m", 30.0))
    assert load_policy_for(network, directory).actuation == ("gap_out", "skip", "presence")
    other = _policy_with(tmp_path / "b", ["gap_out"])
    rewrite_manifest(other, lambda m: m["action_set"].__setitem__("presence_m", 30.0))
    with pytest.raises(PolicyArtifactError, match="presence_m"):          # and only with presence
        load_policy_for(network, other)


def test_training_with_presence_records_the_zone_and_the_policy_runs_with_it(tmp_path):
    import json
    from sim_node.config import load_config
    from sim_node.network import load_network
    from trainer.train import main
    from tsc_ros.rl_decision import load_policy_for
    out = tmp_path / "run"
    assert main(["corridor.yaml", "--out", str(out), "--duration", "120", "--workers", "1", "--episodes-per-update",
                 "1", "--eval-seeds", "0", "--episodes", "1", "--actuation", "presence,gap_out,skip"]) == 0
    action_set = json.loads((out / "manifest.json").read_text())["action_set"]
    assert action_set["actuation"] == ["gap_out", "skip", "presence"] and action_set["presence_m"] == 30.0
    policy = load_policy_for(load_network(load_config("corridor.yaml")), out)
    assert policy.actuation == ("gap_out", "skip", "presence")


def test_an_offline_episode_refuses_a_policy_trained_with_other_actuation(tmp_path):
    """The offline episode and the controller node share one check (tsc_ros.rl_decision.require_actuation)."""
    from sim_node.episode import EpisodeSpec, prepare_episode
    from sim_node.episode import episode_controllers
    policy = str(_policy_with(tmp_path, ["gap_out", "skip"]))
    spec = EpisodeSpec("corridor.yaml", "rl", "offpeak", 0, 60, policy=policy)
    with pytest.raises(ValueError, match="trained with local actuation gap_out,skip, the signals run none$"):
        episode_controllers(prepare_episode(spec))
    assert len(episode_controllers(prepare_episode(replace(spec, actuation=("gap_out", "skip"))))) == 5
