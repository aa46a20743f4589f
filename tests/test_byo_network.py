"""Nothing in the core is specific to the shipped corridor: a grid made by netgenerate, with
its own guessed signal programs, runs through the same schema, executor and baselines."""
from __future__ import annotations

import subprocess
from pathlib import Path

import pytest
import yaml

from sim_node.config import load_config
from sim_node.invariants import check_state_log
from sim_node.network import SUMO_BIN, load_network
from trainer.evaluate import EpisodeSpec, run_episode


@pytest.fixture(scope="module")
def grid_config(tmp_path_factory) -> Path:
    work = tmp_path_factory.mktemp("grid")
    subprocess.run([str(SUMO_BIN / "netgenerate"), "--grid", "--grid.number", "3", "--grid.length", "200",
                    "--grid.attach-length", "150", "--default-junction-type", "traffic_light",
                    "--no-turnarounds", "true", "--seed", "1", "-o", "grid.net.xml"],
                   cwd=work, check=True, capture_output=True)
    fringe = ["left0A0", "left1A1", "left2A2", "right0C0", "right1C1", "right2C2",
              "bottom0A0", "bottom1B0", "bottom2C0", "top0A2", "top1B2", "top2C2"]
    config = {
        "name": "grid-3x3",
        "network": {"kind": "sumo", "net_file": "grid.net.xml"},
        "intersections": [{"id": f"{c}{r}"} for c in "ABC" for r in "012"],
        "demand": {"profile_vph": [1500] * 24, "sources": {e: 1 for e in fringe},
                   "default_turning": {"L": 0.2, "T": 0.6, "R": 0.2}},
    }
    path = work / "grid.yaml"
    path.write_text(yaml.safe_dump(config))
    return path


def test_phases_come_from_the_net_program_and_neighbours_from_topology(grid_config):
    network = load_network(load_config(grid_config))
    b1 = network.layouts["B1"]
    assert len(b1.phases) == 2 and all("y" not in p.green_state for p in b1.phases)
    assert b1.neighbours == ("A1", "B0", "B2", "C1")
    assert network.layouts["A0"].neighbours == ("A1", "B0")


@pytest.mark.parametrize("controller", ["fixed", "maxpressure"])
def test_baselines_run_safely_on_the_grid(grid_config, controller, tmp_path):
    log = tmp_path / "states.log"
    m = run_episode(EpisodeSpec(str(grid_config), controller, "peak", seed=1, duration_s=400, state_log=str(log)))
    assert m["completed"] > 50 and m["missed_decisions"] == 0
    cfg = load_config(grid_config)
    network = load_network(cfg)
    acyclic = network.layouts if controller == "maxpressure" else ()
    assert check_state_log(log, network.layouts, acyclic) == []


def test_grid_kind_builds_25_signals_with_fringe_sources():
    network = load_network(load_config("grid5x5.yaml"))
    assert len(network.layouts) == 25
    assert {len(l.neighbours) for l in network.layouts.values()} == {2, 3, 4}
    assert len(network.sources) == 20 and sum(network.source_shares().values()) == pytest.approx(1.0)


def test_the_reward_reference_speed_comes_from_the_network(grid_config):
    """The speed term of the reward divides by the network's speed limit: the configured arterial
    speed of a generated corridor, the fastest controlled incoming lane of any other net."""
    assert load_network(load_config("corridor.yaml")).speed_limit_mps == pytest.approx(50 / 3.6)
    assert load_network(load_config("grid5x5.yaml")).speed_limit_mps == pytest.approx(50 / 3.6, abs=0.01)   # the net stores 13.89
    assert load_network(load_config(grid_config)).speed_limit_mps == pytest.approx(13.89)   # netgenerate's default


def test_a_net_rebuilt_on_another_day_keeps_its_config_hash(grid_config, tmp_path):
    """netgenerate stamps its output with the time it ran: the same net regenerated must keep the
    hash its policies were trained for; a net that differs must not."""
    import gzip
    import shutil

    original = load_config(grid_config)
    text = (grid_config.parent / "grid.net.xml").read_text()
    assert "<!-- generated on" in text
    for name, content in (("same", text.replace("<!-- generated on", "<!-- generated on another day,")),
                          ("other", text.replace('speed="13.89"', 'speed="13.90"', 1))):
        folder = tmp_path / name
        folder.mkdir()
        (folder / "grid.net.xml").write_text(content)
        shutil.copy(grid_config, folder / "grid.yaml")
        hashed = load_config(folder / "grid.yaml").config_hash
        assert (hashed == original.config_hash) == (name == "same"), name
    zipped = tmp_path / "zipped"
    zipped.mkdir()
    (zipped / "grid.net.xml.gz").write_bytes(gzip.compress(text.encode()))
    (zipped / "grid.yaml").write_text(grid_config.read_text().replace("grid.net.xml", "grid.net.xml.gz"))
    assert load_config(zipped / "grid.yaml").config_hash == original.config_hash
