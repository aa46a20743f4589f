"""trainer.exploration: the random policy's cost per action base, on the same seeds and actions."""
from __future__ import annotations

import json
import subprocess
import sys

from trainer.exploration import KEEP, explore

ACTUATION = ("gap_out", "skip", "presence")


def test_a_policy_that_always_keeps_runs_the_plan_on_every_base():
    runs = [explore("corridor.yaml", "peak", b, 1.0, 100, ACTUATION, 240) for b in (KEEP, "previous", "program")]
    assert runs[0] == runs[1] == runs[2]


def test_exploring_changes_the_trips_and_the_cli_prints_each_base_against_keeping(tmp_path):
    out = tmp_path / "explore.json"
    done = subprocess.run([sys.executable, "-m", "trainer.exploration", "corridor.yaml", "--keep-prob", "0",
                           "--seeds", "2", "--duration", "240", "--json", str(out)],
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    lines = done.stdout.splitlines()
    assert lines[0].startswith("corridor.yaml (peak, 240 s): keep with p 0.0, seeds 100..101"), lines
    assert [line[:18].strip() for line in lines[2:]] == ["keep", "random, previous", "random, program"], lines
    assert "AD against keeping" in lines[1] and " s" in lines[3] and "±" in lines[3] and "±" in lines[4], lines
    runs = json.loads(out.read_text())["runs"]
    assert runs["previous"] != runs[KEEP] and runs["program"] != runs[KEEP] and runs["program"] != runs["previous"]
    assert all(m["decisions"] > 0 for b in runs.values() for m in b)


def test_a_keep_probability_out_of_range_exits_2():
    done = subprocess.run([sys.executable, "-m", "trainer.exploration", "corridor.yaml", "--keep-prob", "1.5"],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "--keep-prob = 1.5: out of range" in done.stderr
