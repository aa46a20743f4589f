"""The invariant checker that every fault scenario relies on can fail: a real state log passes, and
each kind of tampering with it (a shortened yellow, a green below gmin, a green beyond gmax, a
skipped all-red, phases out of cycle order, a wrong signal state, a log cut before its END line)
is reported, by `check_state_log` and by `python -m sim_node.invariants` (exit 1, "N violations").
The check of a log cut by a killed sim node (tests/faults/fault_helpers.cut_log_violations: up to
its last complete line) passes on a real cut log and still fails on a tampered one.
"""
from __future__ import annotations

import sys
from pathlib import Path

import pytest

from fault_helpers import cut_log_violations, invariant_violations, run_quiet
from sim_node.config import load_config
from sim_node.network import load_network
from trainer.evaluate import EpisodeSpec, run_episode

IDENT = "int3"      # three phases: gmin/gmax 15/70, 6/30, 10/45


@pytest.fixture(scope="module")
def clean_log(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("invariants") / "state.log"
    run_episode(EpisodeSpec("corridor.yaml", "fixed", "peak", 0, duration_s=400, state_log=str(path)))
    return path


def rows(path: Path) -> list[list[str]]:
    return [line.split() for line in path.read_text().splitlines()]


def write(path: Path, table: list[list[str]]) -> Path:
    path.write_text("\n".join(" ".join(r) for r in table) + "\n")
    return path


def int3_rows(table) -> list[int]:
    """Indices of int3's change lines after t = 0 (complete segments only: not the first one)."""
    return [k for k, r in enumerate(table) if len(r) == 6 and r[1] == IDENT and r[0] != "0"]


def first(table, interval: str, phase: str | None = None) -> int:
    for k in int3_rows(table)[1:-3]:
        if table[k][3] == interval and (phase is None or table[k][2] == phase):
            return k
    raise AssertionError(f"no {interval} of {IDENT} in the log")


def shift(table, k: int, seconds: int) -> None:
    table[k][0] = str(int(table[k][0]) + seconds)


def tamper_short_yellow(table):
    k = first(table, "all_red")
    shift(table, k, -1)                                     # yellow before it loses a second


def tamper_green_below_gmin(table):
    k = first(table, "yellow", phase="1")                   # phase 1: gmin 6 s
    mine = int3_rows(table)
    start = int(table[mine[mine.index(k) - 1]][0])          # its green's start
    table[k][0] = str(start + 2)                            # the green lasted 2 s


def tamper_green_beyond_gmax(table):
    # move everything after one green of phase 0 (gmax 70 s) 60 s later
    k = first(table, "yellow", phase="0")
    for j in int3_rows(table):
        if j >= k:
            shift(table, j, 60)
    table[-1][1] = str(int(table[-1][1]) + 60)              # END


def tamper_skip_all_red(table):
    k = first(table, "all_red")
    del table[k]


def tamper_out_of_order(table):
    k = first(table, "green", phase="2")
    table[k][2] = "1"                                       # phase 1 again instead of 2
    table[k][5] = load_network(load_config("corridor.yaml")).layouts[IDENT].phases[1].green_state


def tamper_wrong_state(table):
    k = first(table, "yellow")
    table[k][5] = table[k][5].replace("y", "G")             # "yellow" that shows green


TAMPERING = {
    "short_yellow": (tamper_short_yellow, "yellow of 2 s, configured 3 s"),
    "green_below_gmin": (tamper_green_below_gmin, "green of 2 s outside [6, 30]"),
    "green_beyond_gmax": (tamper_green_beyond_gmax, "outside [15, 70]"),
    "skipped_all_red": (tamper_skip_all_red, "(expected all_red of phase"),
    "out_of_order": (tamper_out_of_order, "the cycle says"),
    "wrong_state": (tamper_wrong_state, "is not the configured"),
}


def test_a_real_state_log_has_no_violations(clean_log):
    assert invariant_violations(clean_log) == []
    done = run_quiet([sys.executable, "-m", "sim_node.invariants", str(clean_log), "--config", "corridor.yaml"], 60)
    assert done.returncode == 0 and done.stdout.strip().endswith("0 violations"), done


@pytest.mark.parametrize("kind", sorted(TAMPERING))
def test_the_checker_reports_a_tampered_log(clean_log, tmp_path, kind):
    tamper, expected = TAMPERING[kind]
    table = rows(clean_log)
    tamper(table)
    bad = write(tmp_path / f"{kind}.log", table)
    violations = invariant_violations(bad)
    assert violations, f"{kind}: the checker found nothing wrong"
    assert any(expected in v for v in violations), violations
    assert all(v.startswith(IDENT) for v in violations), violations     # only the tampered signal
    done = run_quiet([sys.executable, "-m", "sim_node.invariants", str(bad), "--config", "corridor.yaml"], 60)
    assert done.returncode == 1, done
    assert done.stdout.strip().endswith(f"{len(violations)} violations"), done.stdout


def test_a_log_cut_before_its_end_is_refused(clean_log, tmp_path):
    table = rows(clean_log)[:-1]                             # no END line: the run did not finish
    bad = write(tmp_path / "cut.log", table)
    with pytest.raises(ValueError, match="no END line"):
        invariant_violations(bad)
    done = run_quiet([sys.executable, "-m", "sim_node.invariants", str(bad), "--config", "corridor.yaml"], 60)
    assert done.returncode == 2 and "no END line" in done.stderr, done


def test_the_check_of_a_cut_log_passes_when_clean_and_fails_when_tampered(clean_log, tmp_path):
    text = clean_log.read_text()
    cut = tmp_path / "cut.log"
    cut.write_text(text[: int(len(text) * 0.6)])              # killed mid-line
    violations, checked = cut_log_violations(cut)
    assert violations == [] and checked > 20, violations
    table = rows(clean_log)
    tamper_short_yellow(table)
    tampered = "\n".join(" ".join(r) for r in table) + "\n"
    bad = tmp_path / "cut_bad.log"
    bad.write_text(tampered[: int(len(tampered) * 0.6)])
    violations, _ = cut_log_violations(bad)
    assert any("yellow of 2 s" in v for v in violations), violations
