"""sim_node.repeatability: a run compared with its repeats trip for trip and signal state for
signal state, on a net SUMO repeats; a repeat that differs is reported; bad input is one error."""
import json

import pytest

from byo_nets import build_left_turns
from sim_node import repeatability


@pytest.fixture(scope="module")
def left_turns(tmp_path_factory):
    return build_left_turns(tmp_path_factory.mktemp("left_turns_repeat"))


def test_a_net_sumo_repeats_is_reported_repeated_with_every_runs_figures(left_turns, tmp_path, capsys):
    out = tmp_path / "repeat.json"
    assert repeatability.main([str(left_turns), "--actuation", "gap_out,skip,presence", "--seeds", "2",
                               "--runs", "2", "--duration", "300", "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["repeated_seeds"] == 2 and result["actuation"] == ["gap_out", "skip", "presence"]
    for seed in result["seeds"]:
        first, second = seed["runs"]
        assert second["same_as_first"] and {k: first[k] for k in repeatability.COMPARED} == \
            {k: second[k] for k in repeatability.COMPARED}
        assert first["completed"] > 0
    assert "2 of 2 seeds repeated over 2 runs each" in capsys.readouterr().out


def test_a_replay_of_a_runs_signal_states_gives_its_trips(left_turns, tmp_path, capsys):
    """--forced: the repeats run no controller, only the first run's states, and on a net SUMO
    repeats they give its trips exactly (the executors' states are what SUMO ran)."""
    out = tmp_path / "forced.json"
    assert repeatability.main([str(left_turns), "--actuation", "gap_out,skip,presence", "--seeds", "1", "--runs", "2",
                               "--duration", "300", "--forced", "--json", str(out)]) == 0
    (seed,) = json.loads(out.read_text())["seeds"]
    assert seed["repeated"] and seed["runs"][1]["same_as_first"]
    assert "the repeats replaying its signal states: 1 of 1 seeds repeated" in capsys.readouterr().out


def test_a_state_log_becomes_the_states_of_each_second():
    log = "# config: x\n# t_s intersection phase_index interval green_s state\n0 A 0 green 31 GGrr\n" \
          "0 B 1 green 20 rrGG\n31 A 0 yellow 31 yyrr\nEND 300\n"
    assert repeatability.state_schedule(log) == {0: {"A": "GGrr", "B": "rrGG"}, 31: {"A": "yyrr"}}


def test_a_repeat_with_other_trips_or_other_signal_states_is_not_repeated(monkeypatch):
    figures = {k: 1.0 for k in repeatability.COMPARED}
    answers = iter([(figures, "0 A green\n"), (figures, "0 A green\n"), (figures | {"ad_s": 2.0}, "0 A green\n"),
                    (figures, "0 A green\n"), (figures, "0 A yellow\n")])
    monkeypatch.setattr(repeatability, "run_once", lambda spec: next(answers))

    class Spec:
        seed = 4

    ballast: list = []
    trips = repeatability.check_seed(Spec(), 3, ballast)
    assert [r["same_as_first"] for r in trips["runs"]] == [True, True, False] and not trips["repeated"]
    states = repeatability.check_seed(Spec(), 2, ballast)
    assert [r["same_as_first"] for r in states["runs"]] == [True, False]
    assert ballast                        # the heap was laid out otherwise before every repeat


@pytest.mark.parametrize("argv, words", [
    (["--runs", "1"], "--runs = 1"),
    (["--seeds", "0"], "--seeds = 0"),
    (["--controller", "maxpressure", "--actuation", "gap_out"], "--actuation='gap_out'"),
])
def test_bad_input_is_one_error(left_turns, argv, words, capsys):
    assert repeatability.main([str(left_turns), *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and words in err and err.count("\n") == 1
