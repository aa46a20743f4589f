"""The simulation core drives SUMO's signals itself, counts every vehicle, and is reproducible."""
from __future__ import annotations

import json
import subprocess
import sys

import libsumo
import pytest

from sim_node.closed_loop import run_closed_loop
from sim_node.config import load_config
from sim_node.demand import scenario_demand
from sim_node.fixed_time import start_plan
from sim_node.invariants import check_state_log
from sim_node.network import load_network
from sim_node.simulation import Simulation, SimulationOptions
from trainer.evaluate import EpisodeSpec, run_episode
from tsc_ros.decision import answer_due, make_controller


@pytest.fixture(scope="module")
def corridor():
    cfg = load_config("corridor.yaml")
    return cfg, load_network(cfg)


def test_sumo_never_advances_a_phase_by_itself(corridor, tmp_path):
    cfg, network = corridor
    plan = start_plan(network, "peak")
    controllers = {i: make_controller("fixed", network.layouts[i], plan) for i in network.layouts}
    log = tmp_path / "states.log"
    demand = scenario_demand(cfg, network, "peak", duration_s=400, seed=3)
    with Simulation(network, demand, SimulationOptions(seed=3, start=plan.starts, state_log=log)) as sim:
        frames = sim.observe()
        decisions = 0
        while not sim.done:
            for p in answer_due(controllers, network.layouts, frames):
                assert sim.submit(p) is None
                decisions += 1
            frames = sim.advance()
            for ident, executor in sim.executors.items():
                assert libsumo.trafficlight.getRedYellowGreenState(ident) == executor.state
    assert decisions > 20
    assert check_state_log(log, network.layouts) == []


def test_every_vehicle_is_counted_including_backlog(corridor):
    cfg, network = corridor
    m = run_episode(EpisodeSpec("corridor.yaml", "fixed", "peak", seed=0, duration_s=600, volume_scale=2.5))
    assert m["backlog"] > 0 and m["unfinished"] > 0 and m["completed"] > 0
    # the insertion delay of the backlog is in the headline means, not only in completed trips
    assert m["att_s"] != m["att_completed_s"]
    assert m["throughput_vph"] == pytest.approx(m["completed"] * 3600 / 600)


def test_same_seed_same_metrics_and_other_seed_differs():
    spec = EpisodeSpec("corridor.yaml", "maxpressure", "peak", seed=5, duration_s=300)
    a, b = run_episode(spec), run_episode(spec)
    c = run_episode(EpisodeSpec("corridor.yaml", "maxpressure", "peak", seed=6, duration_s=300))
    assert a == b and a["att_s"] != c["att_s"]


def test_evaluate_cli_writes_the_documented_json():
    done = subprocess.run([sys.executable, "-m", "trainer.evaluate", "corridor.yaml", "--controller", "actuated",
                           "--scenario", "offpeak", "--seeds", "2", "--duration", "300", "--json", "-"],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout[done.stdout.index("{"):])
    for key in ("scenario", "controller", "seeds", "att_s", "awt_s", "ad_s", "throughput_vph", "completed",
                "unfinished", "teleported", "backlog", "per_seed"):
        assert key in result
    assert result["seeds"] == [0, 1] and len(result["per_seed"]) == 2
    assert result["att_s"] == pytest.approx(sum(r["att_s"] for r in result["per_seed"]) / 2)
    assert "actuated" in done.stdout.splitlines()[2]


def test_frames_under_sumo_actuated_report_the_phase_sumo_runs(corridor):
    """The actuated reference: SUMO switches phases itself, and the frames follow it (cyclic
    order, green/yellow/all-red, elapsed since the green began, the greens it ran within
    [gmin, gmax]); no decision is ever due."""
    cfg, network = corridor
    demand = scenario_demand(cfg, network, "offpeak", duration_s=600, seed=2)
    per_phase = 3 if cfg.signal.all_red_s > 0 else 2     # the corridor: green, yellow, all-red per phase
    seen = {i: set() for i in network.layouts}
    with Simulation(network, demand, SimulationOptions(seed=2, actuated=True)) as sim:
        previous = dict(sim.observe())
        while not sim.done:
            sumo_phase = {i: libsumo.trafficlight.getPhase(i) for i in network.layouts}
            frames = sim.advance()
            for ident, f in frames.items():
                layout = network.layouts[ident]
                assert not f.decision_due
                k, step = divmod(sumo_phase[ident], per_phase)
                assert (f.phase_index, f.interval) == (k, ("green", "yellow", "all_red")[step])
                p = previous[ident]
                if f.phase_index == p.phase_index:
                    assert f.elapsed_s == p.elapsed_s + 1
                else:
                    assert f.phase_index == (p.phase_index + 1) % len(layout.phases) and f.elapsed_s == 1
                if p.interval == "green" and f.interval == "yellow":
                    ran = f.green_s[f.phase_index]
                    ph = layout.phases[f.phase_index]
                    assert ran == p.elapsed_s and ph.min_green_s <= ran <= ph.max_green_s
                    seen[ident].add(f.phase_index)
            previous = dict(frames)      # kept past the step: built now, while they are current
    assert all(seen[i] == set(range(len(network.layouts[i].phases))) for i in network.layouts)


def test_frames_are_built_when_read_and_belong_to_their_second(corridor):
    """A frame is read from the detectors when first asked for (so seconds nobody reads cost no
    frame), `decision_due` needs none, and a frame of a past second is never handed out."""
    cfg, network = corridor
    demand = scenario_demand(cfg, network, "peak", duration_s=200, seed=0)
    plan = start_plan(network, "peak")
    with Simulation(network, demand, SimulationOptions(seed=0, start=plan.starts)) as sim:
        for _ in range(150):
            frames = sim.advance()
        due = [i for i in frames if frames.decision_due(i)]
        assert frames._built == {}                       # asking built nothing
        frame = frames["int3"]
        assert list(frames._built) == ["int3"] and frames["int3"] is frame
        assert frame.stamp_s == sim.now_s and frame.decision_due == ("int3" in due)
        assert sum(frame.counts) > 0 and sum(frame.halting) <= sum(frame.counts)
        kept, unread = dict(frames), sim.observe()       # every frame built while current; none
        sim.advance()
        assert kept["int1"].stamp_s == sim.now_s - 1 and frames["int2"] is kept["int2"]
        with pytest.raises(RuntimeError, match="int2 at t = 150 s was not read before"):
            unread["int2"]
        with pytest.raises(RuntimeError, match="moved on"):
            unread.decision_due("int2")
        # the detectors are read once a second: the training reward's readings and a frame of the
        # same second share them, and the next second reads afresh
        readings = sim.readings("int4")
        assert sim.readings("int4") is readings
        now = sim.observe()["int4"]
        assert (now.counts, now.halting, now.speeds_mps, now.departures) == tuple(readings)
        sim.advance()
        assert sim.readings("int4") is not readings


@pytest.mark.parametrize("options", [dict(actuation=frozenset({"gap_out", "skip", "presence"})), dict(actuated=True)],
                         ids=["local-actuation", "sumo-actuated"])
def test_every_frame_the_core_builds_passes_the_frame_checks(corridor, options):
    """The core builds its frames without DetectorFrame's checks (DetectorFrame.unchecked, a
    frame every intersection every second in a ROS run); every one of a congested run passes
    them: the constructor gives the same frame."""
    from msgs_py.messages import DetectorFrame

    cfg, network = corridor
    demand = scenario_demand(cfg, network, "peak", duration_s=400, seed=2)
    plan = start_plan(network, "peak")
    controllers = {i: make_controller("fixed", network.layouts[i], plan) for i in network.layouts}
    built = 0
    with Simulation(network, demand, SimulationOptions(seed=2, start=plan.starts, **options)) as sim:
        def observe(frames) -> None:
            nonlocal built
            if sim.done:
                return
            for frame in frames.values():
                assert DetectorFrame(**vars(frame)) == frame
                built += 1

        run_closed_loop(sim, controllers, network.layouts, observe=observe)
    assert built == 5 * 400
    with pytest.raises(TypeError, match="exactly the fields"):
        DetectorFrame.unchecked(intersection="int1")


def test_no_detector_aggregates_longer_than_an_hour_on_a_day_long_run():
    """SUMO keeps a record per vehicle that passed a lane-area detector until the detector's
    interval ends; the core reads only each second's values, so the interval is kept short (an
    hour) whatever the run's length: the records stay bounded (bench/core_memory.py)."""
    import xml.etree.ElementTree as ET

    from sim_node.episode import prepare_episode
    from sim_node.simulation import Simulation

    episode = prepare_episode(EpisodeSpec("corridor.yaml", "fixed", "day", 0, 0, actuation=("gap_out", "presence")))
    assert episode.demand.duration_s == 86400
    with Simulation(episode.network, episode.demand, episode.options) as sim:
        detectors = list(ET.parse(sim._workdir / "detectors.add.xml").getroot())
    assert {d.tag for d in detectors} == {"laneAreaDetector", "inductionLoop"}
    assert all(d.get("file") == "NUL" and 1 <= int(d.get("period")) <= 3600 for d in detectors)
