"""trainer.green_search: the searched greens are the ones that run, the search only keeps what
lowers its metric, and bad input is one error."""
import json

import pytest

from byo_nets import build_left_turns
from sim_node.episode import EpisodeSpec, prepare_episode
from trainer.evaluate import run_episode
from trainer.green_search import main


@pytest.fixture(scope="module")
def left_turns(tmp_path_factory):
    return build_left_turns(tmp_path_factory.mktemp("left_turns_search"))


def test_an_episodes_greens_replace_the_plans_and_are_the_greens_that_run(left_turns, tmp_path):
    log = tmp_path / "state.log"
    greens = (("A0", (60, 6, 12, 9)),)
    episode = prepare_episode(EpisodeSpec(str(left_turns), "fixed", "", 0, 300, greens=greens))
    assert episode.plan.starts["A0"].greens_s == (60, 6, 12, 9)
    assert episode.plan.starts["B0"].greens_s == (31, 6, 31, 6)          # the other signal's own program
    run_episode(EpisodeSpec(str(left_turns), "fixed", "", 0, 300, state_log=str(log), greens=greens))
    ran = {}
    for line in log.read_text().splitlines():
        if line.startswith("#") or len(line.split()) != 6:     # comments, the closing summary
            continue
        _, ident, phase, interval, green, _ = line.split()
        if interval == "green":
            ran.setdefault((ident, int(phase)), set()).add(int(green))
    assert ran[("A0", 0)] == {60} and ran[("A0", 2)] == {12} and ran[("B0", 0)] == {31}


@pytest.mark.parametrize("greens, words", [
    ((("Z9", (31, 6, 31, 6)),), "'Z9' is not controlled"),
    ((("A0", (31, 6, 31)),), "3 values for 4 phases"),
    ((("A0", (31, 6, 61, 6)),), "phase2 = 61 s outside [10, 60]"),
])
def test_greens_a_signal_cannot_run_are_refused_naming_it(left_turns, greens, words):
    with pytest.raises(ValueError, match=words.replace("[", r"\[").replace("]", r"\]")):
        prepare_episode(EpisodeSpec(str(left_turns), "fixed", "", 0, 300, greens=greens))


def test_the_search_keeps_only_what_lowers_the_metric_and_reports_on_other_seeds(left_turns, tmp_path, capsys):
    out = tmp_path / "search.json"
    assert main([str(left_turns), "--group", "phase", "--passes", "1", "--seeds", "1", "--report-seeds", "1",
                 "--factors", "max,0.5", "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["selection_seeds"] == [100] and result["report"]["seeds"] == [0]
    assert result["start_greens"] == {"A0": [31, 6, 31, 6], "B0": [31, 6, 31, 6]}
    best, current = result["start_score"], result["start_greens"]
    assert result["trials"][1]["variable"] == "every green"        # the cycle as a whole first
    for trial in result["trials"][1:]:
        assert trial["greens"] != current                           # a candidate the clip leaves as it is is not run
        assert trial["kept"] == (trial["score"] < best and not trial["gridlocked"])
        if trial["kept"]:
            best, current = trial["score"], trial["greens"]
    assert result["best_score"] == best <= result["start_score"] and result["best_greens"] == current
    for ident, greens in current.items():
        assert all(low <= g <= 60 for g, low in zip(greens, (10, 6, 10, 6)))   # each phase's [gmin, gmax]
    # the best greens, run alone on the report seed, give the reported figure
    again = run_episode(EpisodeSpec(str(left_turns), "fixed", "", 0, 0, actuation=("gap_out", "skip", "presence"),
                                    greens=tuple(sorted((i, tuple(g)) for i, g in result["best_greens"].items()))))
    assert again["ad_s"] == pytest.approx(result["report"]["best"][0])
    assert "report seeds 0-0" in capsys.readouterr().out


@pytest.mark.parametrize("argv, words", [
    (["--factors", "max,zero"], "--factors 'max,zero': 'zero'"),
    (["--passes", "0"], "--passes = 0"),
    (["--report-seeds", "101"], "--report-seeds = 101"),
    (["--actuation", "gap_out,hold"], "--actuation='gap_out,hold'"),
])
def test_bad_options_exit_2_naming_the_option(left_turns, argv, words, capsys):
    assert main([str(left_turns), *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and words in err and err.count("\n") == 1
