"""The benchmark on its suite of nets: the nets build and have signals to control, one small net
runs end to end into the table, a second run reuses every cell, bad options are refused."""
from __future__ import annotations

import copy
import json
import re
from pathlib import Path

import pytest

from sim_node.config import load_config
from sim_node.network import load_network
from trainer import benchmark
from trainer.benchmark_nets import SUITE, build, describe


def _without_headers(path: Path) -> str:
    """SUMO's files open with a comment naming the date they were made: what follows is the net."""
    return re.sub(r"<!--.*?-->", "", path.read_text(), flags=re.S)


def test_the_suite_builds_and_every_net_has_signals_to_control(tmp_path):
    assert len(SUITE) >= 6 and not any("corridor" in name for name in SUITE)
    loads = {net.load for net in SUITE.values()}
    assert {"light", "saturated", "the game's own"} <= loads
    for net in SUITE.values():
        described = describe(build(net, tmp_path))
        assert described["controlled"] >= 1, net.name
        assert all(greens >= 2 for greens in described["green_phases"].values()), net.name

    crossings = load_config(build(SUITE["lefts-crossings"], tmp_path))
    assert 'function="crossing"' in Path(crossings.network.net_file).read_text()
    assert any(Path(f).name == "walks.rou.xml" for f in crossings.network.route_files)

    def green_in_two_phases(yaml_path: Path) -> bool:
        layouts = load_network(load_config(yaml_path)).layouts.values()
        return any(set(a.served_links) & set(b.served_links)
                   for layout in layouts for a, b in zip(layout.phases, layout.phases[1:]))
    assert green_in_two_phases(build(SUITE["left-turns"], tmp_path))
    assert green_in_two_phases(build(SUITE["lefts-crossings"], tmp_path))    # its protected lefts


def test_a_net_is_built_the_same_from_its_seeds_and_its_folder_is_reused(tmp_path):
    net = SUITE["left-turns"]
    first, second = build(net, tmp_path / "a"), build(net, tmp_path / "b")
    for name in ("net.net.xml", "trips.rou.xml", "net.yaml"):
        assert _without_headers(first.parent / name) == _without_headers(second.parent / name)
    stamp = (first.parent / "net.net.xml").stat().st_mtime_ns
    assert build(net, tmp_path / "a") == first and (first.parent / "net.net.xml").stat().st_mtime_ns == stamp
    # the cells' key reads the files' content, not the date SUMO's tools stamp them with: a net
    # rebuilt on another day keeps its results
    assert (first.parent / "net.net.xml").read_bytes() != (second.parent / "net.net.xml").read_bytes()  # the stamps
    assert benchmark.net_key(first) == benchmark.net_key(second)
    stamped = tmp_path / "c.xml"
    stamped.write_text("<!-- generated on 2031-01-01 -->\n<net/>\n")
    other_day = tmp_path / "d.xml"
    other_day.write_text("<!-- generated on 2032-02-02 -->\n<net/>\n")
    assert benchmark.content_digest(stamped) == benchmark.content_digest(other_day)
    other_day.write_text("<!-- generated on 2032-02-02 -->\n<net x='1'/>\n")
    assert benchmark.content_digest(stamped) != benchmark.content_digest(other_day)


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    argv = ["--nets", "fkk_in", "--seeds", "2", "--time-budget", "0.05", "--out", str(out), "--workers", "1"]
    assert benchmark.main(argv) == 0
    return out, argv


def test_the_benchmark_runs_end_to_end_into_the_table(small_run):
    out, _ = small_run
    report = json.loads((out / "benchmark.json").read_text())
    table = (out / "benchmark.md").read_text()
    (row,) = report["nets"]
    assert row["net"] == "fkk_in" and row["controlled"] == 2
    for cell, label, _ in benchmark.CELLS:
        assert row["cells"][cell]["seeds"] == [0, 1], cell
        assert label in table
    assert row["cells"]["start"]["actuation"] == benchmark.ACTUATION.split(",")
    assert row["cells"]["learned"]["actuation"] == benchmark.ACTUATION.split(",")
    d = row["learned_minus_start"]["ad_s"]
    per_seed = [a["ad_s"] - b["ad_s"] for a, b in zip(row["cells"]["learned"]["per_seed"],
                                                        row["cells"]["start"]["per_seed"])]
    assert d["n"] == 2 and d["mean"] == pytest.approx(sum(per_seed) / 2)
    assert d["se"] == pytest.approx(abs(per_seed[0] - per_seed[1]) / 2)
    assert "--time-budget 0.05" in row["training"]["command"] and row["training"]["stop"]["reason"]
    line = next(l for l in table.splitlines() if l.startswith("| fkk_in"))
    assert line.count("|") == len(benchmark.CELLS) + 8
    repeat = row["repeatability"]
    assert [r["seed"] for r in repeat["seeds"]] == [0, 1] and all(len(r["runs"]) == 3 for r in repeat["seeds"])
    assert repeat["repeated_seeds"] == sum(r["repeated"] for r in repeat["seeds"])
    shown = f"{repeat['repeated_seeds']}/2"
    assert (f"| {shown} |" if repeat["repeated_seeds"] == 2 else f"| **{shown}** |") in line
    assert line.count("(gl 0/2)") + line.count("GRIDLOCK") == len(benchmark.CELLS)
    assert row["training"]["command"] in table
    # every cell's command reruns it: the learned one names its policy, none names the cell's file
    assert row["cells"]["learned"]["command"].endswith(f"--policy {row['training']['policy']}")
    assert not any("--json" in c["command"] for c in (*row["cells"].values(), repeat))


def test_a_gridlocked_seed_is_marked_in_its_cell_not_averaged_away(small_run):
    out, _ = small_run
    report = json.loads((out / "benchmark.json").read_text())
    marked = copy.deepcopy(report)
    record = marked["nets"][0]["cells"]["maxpressure"]["per_seed"][1]
    record.update(gridlock=True, gridlock_s=120.0, gridlock_lane="some_lane_0", stuck_at_end=3)
    line = next(l for l in benchmark.markdown(marked).splitlines() if l.startswith("| fkk_in"))
    cells = [c.strip() for c in line.strip("|").split("|")]
    assert cells[6].startswith("**") and "GRIDLOCK 1/2 (seed 1)" in cells[6]      # MaxPressure's column
    # a 180-s window holds no 300-s standstill: the other cells are as run
    assert all(cell.endswith("(gl 0/2)") for k, cell in enumerate(cells[4:9]) if k != 2)
    assert "maxpressure routes seed 1: a vehicle stood still from t = 120 s on lane some_lane_0" \
        in benchmark.markdown(marked)


def test_a_second_run_reuses_every_cell_and_the_training(small_run, capsys):
    out, argv = small_run
    results = sorted((out / "cells").rglob("*.json")) + sorted((out / "training").rglob("*.json"))
    stamps = {p: p.stat().st_mtime_ns for p in results}
    capsys.readouterr()
    assert benchmark.main(argv) == 0
    printed = capsys.readouterr().out
    assert "training:" not in printed and "] fixed:" not in printed
    assert {p: p.stat().st_mtime_ns for p in results} == stamps
    report = json.loads((out / "benchmark.json").read_text())
    assert all(c["cached"] for c in report["nets"][0]["cells"].values()) and report["nets"][0]["training"]["cached"]


@pytest.mark.parametrize("option, value, words", [
    ("--nets", "fkk_in,nosuch", "--nets 'nosuch': not a net of the suite"),
    ("--nets", ",", "--nets ',': names no net"),
    ("--seeds", "0", "--seeds 0: out of range 1..100"),
    ("--seeds", "101", "--seeds 101: out of range"),
    ("--time-budget", "0", "--time-budget 0: must be a positive number"),
    ("--time-budget", "inf", "--time-budget inf: must be a positive number"),
    ("--workers", "3", "--workers 3: must be 1 or 2"),
])
def test_a_bad_option_is_one_error_naming_it(option, value, words, tmp_path, capsys):
    assert benchmark.main([option, value, "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and words in err[0], err
    assert not any(tmp_path.iterdir())
