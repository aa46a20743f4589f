"""A run that ends jammed says where: with teleporting off, vehicles that have stood still for
simulation.gridlock_s or more at the end are counted by the junction they stand before
(unsignalised ones marked), in the per-seed record and in trainer.evaluate's GRIDLOCK line; a run
that flows has none.

The jam here is made on purpose on the test city (tests/byo_nets.build_city): two cars park on
both lanes of the road east of the unsignalised node `split` for longer than the window, so the
eastbound traffic queues behind them, back over `split`, signal 202 and signal 101."""
from __future__ import annotations

import pytest

from byo_nets import BEGIN_S, build_city
from sim_node.episode import EpisodeSpec
from trainer.evaluate import main, run_episode


@pytest.fixture(scope="module")
def city(tmp_path_factory):
    folder = tmp_path_factory.mktemp("city")
    build_city(folder)
    (folder / "block.rou.xml").write_text(
        "<routes>\n"
        + "".join(f'  <vehicle id="parked{k}" depart="{BEGIN_S}" departLane="{k}" departPos="5">\n'
                  f'    <route edges="split_e"/>\n'
                  f'    <stop lane="split_e_{k}" endPos="40" duration="100000"/>\n'
                  f'  </vehicle>\n' for k in (0, 1))
        + "</routes>\n")
    flowing = folder / "city.yaml"
    flowing.write_text("network: {kind: sumo, sumocfg: city.sumocfg}\n")
    jammed = folder / "jammed.yaml"
    jammed.write_text("network: {kind: sumo, sumocfg: city.sumocfg, route_files: [city.rou.xml, block.rou.xml]}\n")
    return flowing, jammed


def test_a_jammed_run_counts_its_standing_vehicles_by_junction(city):
    flowing, jammed = city
    ok = run_episode(EpisodeSpec(str(flowing), "fixed", "", 0, 0))
    assert ok["stuck_at_end"] == 0 and ok["stuck_at"] == {}
    m = run_episode(EpisodeSpec(str(jammed), "fixed", "", 0, 0))
    at = m["stuck_at"]
    assert m["gridlock"] and m["stuck_at_end"] == sum(at.values()) > 20
    assert m["stuck_at_end"] <= m["unfinished"]         # the parked cars stop as planned: not counted
    # the queue stands on split_e before its dead end `e` (no signal: marked), and back through
    # signals 202 and 101 (their approaches: not marked)
    assert at.get("e (unsignalised)", 0) > 0 and at.get("202", 0) > 0 and at.get("101", 0) > 0
    assert set(at) <= {"e (unsignalised)", "split (unsignalised)", "202", "101"}
    assert list(at.values()) == sorted(at.values(), reverse=True)


def test_evaluate_says_where_the_jam_stands(city, capsys):
    _, jammed = city
    assert main([str(jammed), "--controller", "fixed", "--seeds", "1", "--workers", "1"]) == 0
    out = capsys.readouterr().out
    [line] = [line for line in out.splitlines() if line.startswith("GRIDLOCK")]
    assert "seed 0:" in line and "still standing at the end" in line and "before e (unsignalised)" in line
