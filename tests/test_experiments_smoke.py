"""trainer.experiments runs end to end on a tiny budget and resumes without redoing cells."""
from __future__ import annotations

import json
import subprocess
from dataclasses import asdict
import sys


def test_experiments_write_tables_figures_and_resume(tmp_path):
    """The default: the paper's plain cyclic signal (no local actuation), every cell trained with
    two training seeds, each evaluated, the rows their mean; a rerun resumes every cell, and the
    same --out with another recipe is refused rather than reusing the wrong policies."""
    out = tmp_path / "results"
    cmd = [sys.executable, "-m", "trainer.experiments", "corridor.yaml", "--out", str(out),
           "--only", "table3,figures", "--episodes", "2", "--duration", "120", "--seeds", "2",
           "--workers", "1", "--train-arg=--episodes-per-update", "--train-arg=1"]
    first = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert first.returncode == 0, first.stderr[-2000:]
    assert first.stdout.count("trained 2 episodes") == 4          # ippo and mappo, two training seeds each
    readme = (out / "README.md").read_text()
    for heading in ("## Baselines", "Table 3", "## Figures", "## The paper's claims", "## Commands"):
        assert heading in readme
    assert "| ippo_neighbor_randomized_exp2 |" in readme and "| maxpressure |" in readme
    assert "python -m trainer.train corridor.yaml --algo mappo" in readme
    assert "trained 2 times" in readme and "the paper's plain cyclic signal" in readme
    commands = [line for line in readme.splitlines() if line.startswith("python -m trainer.train")]
    mappo = [c for c in commands if "--algo mappo" in c]
    assert len(mappo) == 2 and {c.split("--seed ")[1].split()[0] for c in mappo} == {"103", "1103"}
    for command in commands:                                       # the paper's setting, the shipped learning settings
        assert "--actuation none" in command and "--critic-lr 1e-3" in command
        assert "--bc-episodes" not in command and "--critic-time" not in command
    first_seed = json.loads((out / "eval" / "mappo_neighbor_randomized_exp2_peak_v1_n0.json").read_text())
    second_seed = json.loads((out / "eval" / "mappo_neighbor_randomized_exp2__t1_peak_v1_n0.json").read_text())
    assert "actuation" not in first_seed and all(r.get("gap_outs", 0) == 0 for r in first_seed["per_seed"])
    # the table's row is the mean of the two training seeds, evaluation seed by evaluation seed
    row = next(line for line in readme.splitlines() if line.startswith("| mappo_neighbor_randomized_exp2 |"))
    mean = sum(a["att_s"] + b["att_s"] for a, b in zip(first_seed["per_seed"], second_seed["per_seed"])) / 4
    assert row.split(" | ")[1].startswith(f"{mean:.1f} ± "), (row, mean)
    claims = [line for line in readme.splitlines() if "MAPPO (centralised critic) beats IPPO, peak" in line]
    assert claims and "(2 seeds x 2 training seeds)" in claims[0], claims
    assert (out / "figure8.png").stat().st_size > 0 and (out / "learning_curves.png").stat().st_size > 0
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0 and "trained" not in again.stdout      # every cell was resumed
    assert (out / "README.md").read_text() == readme
    other = subprocess.run([*cmd, "--recipe", "scratch"], capture_output=True, text=True, timeout=300)
    assert other.returncode == 2 and "holds a policy trained with" in other.stderr, other.stderr[-2000:]
    assert "give another --out" in other.stderr


def test_the_actuated_setting_evaluates_its_policies_with_their_actuation(tmp_path):
    out = tmp_path / "actuated"
    done = subprocess.run([sys.executable, "-m", "trainer.experiments", "corridor.yaml", "--out", str(out),
                           "--only", "table3", "--episodes", "2", "--duration", "120", "--seeds", "1",
                           "--workers", "1", "--recipe", "scratch", "--train-seeds", "1",
                           "--train-arg=--episodes-per-update", "--train-arg=1"],
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.count("trained 2 episodes") == 2
    readme = (out / "README.md").read_text()
    assert "--actuation gap_out,skip,presence" in readme and "with local actuation" in readme
    evaluated = json.loads((out / "eval" / "mappo_neighbor_randomized_exp2_peak_v1_n0.json").read_text())
    assert evaluated["actuation"] == ["gap_out", "skip", "presence"]
    assert sum(r["gap_outs"] for r in evaluated["per_seed"]) > 0
    assert "actuation" not in json.loads((out / "eval" / "maxpressure_peak_v1_n0.json").read_text())
    assert not list((out / "eval").glob("*__t1*"))


def test_experiments_refuse_an_unknown_part(tmp_path):
    done = subprocess.run([sys.executable, "-m", "trainer.experiments", "corridor.yaml", "--out", str(tmp_path),
                           "--only", "table9"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "table9" in done.stderr


def test_claim_verdicts_come_from_paired_per_seed_differences():
    from trainer.experiments import claims_table, paired

    def result(values):
        return {"att_s": sum(values) / len(values), "per_seed": [{"seed": k, "att_s": v} for k, v in enumerate(values)]}

    mappo, ippo = "mappo_neighbor_randomized_exp2", "ippo_neighbor_randomized_exp2"
    assert paired(result([10, 12, 14]), result([11, 13, 15]), "att_s") == (-1.0, 0.0, 3)
    cases = {"holds": ([100, 101, 102, 103, 104], [110, 111, 112, 113, 114]),
             "holds, within noise": ([100, 101, 102, 103, 104], [90, 112, 101, 115, 93]),
             "does not hold": ([110, 111, 112, 113, 114], [100, 101, 102, 103, 104])}
    for verdict, (a, b) in cases.items():
        results = {(mappo, "peak", 1.0, 0.0): result(a), (ippo, "peak", 1.0, 0.0): result(b)}
        [row] = [line for line in claims_table(results)[2:]]
        assert row.endswith(f"| {verdict} |") and "230.6 vs 298.4" in row, row


def test_recipes_flags():
    from trainer.experiments import recipe_args

    assert recipe_args("bc", "mappo")[-1] == "--critic-time" and "--critic-time" not in recipe_args("bc", "ippo")
    assert recipe_args("scratch", "mappo") == recipe_args("scratch", "ippo")
    assert "--bc-episodes" not in recipe_args("scratch", "mappo")
    from trainer.train_config import parse

    def parsed(*flags: str) -> dict:
        return asdict(parse(["corridor.yaml", *flags]))

    # trainer.train's defaults are the scratch recipe; paper is the same without local actuation;
    # plain keeps its former defaults reachable
    assert parsed(*recipe_args("scratch", "mappo")) == parsed()
    assert parsed(*recipe_args("paper", "mappo")) == {**parsed(), "actuation": "none"}
    plain = parsed(*recipe_args("plain", "mappo"))
    assert ((plain["gamma"], plain["lr"], plain["critic_lr"], plain["update_epochs"], plain["action_mask"],
             plain["actuation"]) == (0.99, 5e-4, 5e-4, 5, "none", "none"))
