"""trainer.train end to end through its command line, on short episodes: it trains, exports an
artifact that loads and evaluates, a manifest for another corridor is refused, and --resume
continues a run exactly where an uninterrupted run would be."""
from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
from dataclasses import asdict, fields
from pathlib import Path

import numpy as np
import pytest

from sim_node.config import load_config
from sim_node.network import load_network
from tsc_ros.observation import observation_spec
from tsc_ros.policy import load_artifact
from tsc_ros.rl_decision import policy_expectations

REPO = Path(__file__).resolve().parents[1]
SMOKE_S = 300


def run(module: str, *args: str, check: bool = True) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    done = subprocess.run([sys.executable, "-m", module, *args], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=300)
    if check and done.returncode != 0:
        raise AssertionError(f"{module} {' '.join(args)} exited {done.returncode}:\n{done.stderr[-3000:]}")
    return done


def train(out: Path, *extra: str, check: bool = True) -> subprocess.CompletedProcess:
    return run("trainer.train", "corridor.yaml", "--algo", "mappo", "--scope", "neighbor",
               "--turning", "randomized", "--action-set", "exp2", "--out", str(out), *extra, check=check)


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("smoke") / "policy"
    # the options of the shipped policy's run (docs/training.md, run U), scaled down, plus run T's volume range
    train(out, "--episodes", "2", "--duration", str(SMOKE_S), "--workers", "2", "--eval-seeds", "1",
          "--eval-duration", str(SMOKE_S), "--obs-norm", "warmup", "--bc-episodes", "1",
          "--critic-warmup-updates", "1", "--critic-time", "--init-keep-prob", "0", "--bc-rule", "queue-floor",
          "--bc-volume-range", "0.3", "1.0", "--bc-smoothing", "0.02", "--bc-dagger", "1", "--bc-coef", "0.5",
          "--volume-range", "0.3", "1.0", "--hidden", "32", "32")
    return out


def test_training_writes_logs_curve_checkpoint_and_the_policy_artifact(trained):
    for name in ("actor.npz", "manifest.json", "training.csv", "learning_curve.png", "checkpoint.pt"):
        assert (trained / name).is_file(), name
    assert any((trained / "tb").iterdir()), "no TensorBoard events"
    rows = list(csv.DictReader(open(trained / "training.csv")))
    assert [int(r["episode"]) for r in rows] == [0, 1]
    assert [int(r["seed"]) for r in rows] == [1000, 1001]     # never the evaluation seeds 0..4
    assert all(float(r["att_s"]) > 0 and int(r["decisions"]) > 0 for r in rows)
    assert all(0.3 <= float(r["volume_scale"]) <= 1.0 for r in rows)       # --volume-range 0.3 1.0
    assert len({r["volume_scale"] for r in rows}) == 2


def test_exported_artifact_loads_for_the_corridor_with_its_evaluation(trained):
    cfg = load_config("corridor.yaml")
    network = load_network(cfg)
    spec = observation_spec(network.layouts, "neighbor", cfg.detectors.range_m)
    actor, manifest = load_artifact(trained, expect=policy_expectations(network, spec))
    assert actor.n_agents == 5 and actor.n_actions == 9
    assert manifest["training_command"].startswith("python -m trainer.train corridor.yaml")
    assert manifest["seed"] == 0 and manifest["git_revision"]
    evaluation = manifest["evaluation"]
    assert evaluation["train_episodes"] == 2 and evaluation["seeds"] == [0]
    for scenario in ("peak", "offpeak"):
        assert evaluation[scenario]["att_s"] > 0


def test_trainer_evaluate_runs_the_exported_policy(trained):
    done = run("trainer.evaluate", "corridor.yaml", "--controller", "rl", "--policy", str(trained),
               "--duration", str(SMOKE_S), "--seeds", "1", "--json", "-")
    result = json.loads(done.stdout[done.stdout.index("{"):])
    assert result["controller"] == "rl" and result["att_s"] > 0
    # the final evaluation written into the manifest is the same run (same seed, same duration)
    manifest = json.loads((trained / "manifest.json").read_text())
    assert manifest["evaluation"]["peak"]["att_s"] == pytest.approx(result["att_s"], rel=1e-9)


def test_a_manifest_for_another_corridor_is_refused_with_exit_code_2(trained, tmp_path):
    other = tmp_path / "other"
    shutil.copytree(trained, other)
    manifest = json.loads((other / "manifest.json").read_text())
    manifest["config_hash"] = "0123456789abcdef"
    (other / "manifest.json").write_text(json.dumps(manifest))
    done = run("trainer.evaluate", "corridor.yaml", "--controller", "rl", "--policy", str(other),
               "--duration", "60", "--seeds", "1", check=False)
    assert done.returncode == 2
    assert "config_hash" in done.stderr and "does not match" in done.stderr
    assert "0123456789abcdef" in done.stderr
    assert "Traceback" not in done.stderr


def _rows(out: Path) -> list[dict]:
    timing = {"rollout_wall_s", "elapsed_s"}
    return [{k: v for k, v in r.items() if k not in timing} for r in csv.DictReader(open(out / "training.csv"))]


def test_resume_continues_exactly_like_an_uninterrupted_run(tmp_path, capsys):
    # in-process (`--workers 1` rolls out in this process): the CLI path is the same main()
    from trainer.train import main

    def train_here(out: Path, *extra: str) -> int:
        return main(["corridor.yaml", "--out", str(out), "--duration", "120", "--workers", "1",
                     "--episodes-per-update", "1", "--eval-seeds", "0", *extra])

    straight, resumed = tmp_path / "straight", tmp_path / "resumed"
    assert train_here(straight, "--episodes", "2") == 0
    assert train_here(resumed, "--episodes", "1") == 0
    capsys.readouterr()
    # settings other than --episodes/--workers/--eval-seeds must match the checkpoint
    assert train_here(resumed, "--episodes", "2", "--resume", "--lr", "1e-3") == 2
    assert "lr" in capsys.readouterr().err
    # a fresh run into a run directory is refused rather than overwriting it
    assert train_here(resumed, "--episodes", "2") == 2
    assert "--resume" in capsys.readouterr().err
    assert train_here(resumed, "--episodes", "2", "--resume") == 0
    assert _rows(resumed) == _rows(straight)
    with np.load(straight / "actor.npz") as a, np.load(resumed / "actor.npz") as b:
        assert sorted(a.files) == sorted(b.files)
        for name in a.files:
            np.testing.assert_array_equal(a[name], b[name])


@pytest.mark.parametrize("option", [["--bc-smoothing", "1.5"], ["--volume-range", "0", "1"], ["--bc-coef", "-1"],
                                    ["--bc-volume-range", "0.9", "0.5"], ["--time-budget", "0"],
                                    ["--time-budget", "-2"], ["--lr", "0"], ["--gamma", "1.5"]])
def test_out_of_range_training_options_exit_2_naming_the_option(option, tmp_path):
    done = subprocess.run([sys.executable, "-m", "trainer.train", "corridor.yaml", "--episodes", "1",
                           "--out", str(tmp_path / "run"), *option], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and f"{option[0]} = " in done.stderr and "out of range" in done.stderr
    assert not (tmp_path / "run").exists()                   # nothing half-done


def test_dagger_rounds_without_a_clone_to_refine_exit_2(tmp_path):
    done = subprocess.run([sys.executable, "-m", "trainer.train", "corridor.yaml", "--episodes", "1",
                           "--out", str(tmp_path / "run"), "--bc-dagger", "2"], capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 2 and "--bc-dagger 2 needs --bc-episodes" in done.stderr
    assert not (tmp_path / "run").exists()


def test_a_teacher_clone_with_the_program_base_exits_2(tmp_path):
    done = subprocess.run([sys.executable, "-m", "trainer.train", "corridor.yaml", "--episodes", "1",
                           "--out", str(tmp_path / "run"), "--bc-episodes", "2", "--action-base", "program"],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "--bc-episodes 2 needs --action-base previous" in done.stderr
    assert not (tmp_path / "run").exists()


def test_a_program_based_policy_trains_exports_its_base_and_evaluates_as_trained(tmp_path):
    """--action-base program end to end: the manifest says so, the trainer's own evaluation (the
    deployed controller's path) loads it, and trainer.evaluate gives the same trips."""
    out = tmp_path / "run"
    done = subprocess.run([sys.executable, "-m", "trainer.train", "corridor.yaml", "--episodes", "2", "--duration", "120",
                           "--eval-seeds", "1", "--eval-duration", "120", "--workers", "1", "--hidden", "16", "16",
                           "--action-base", "program", "--out", str(out)], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["action_set"]["base"] == "program"
    assert manifest["training"]["options"]["action_base"] == "program"
    evaluated = subprocess.run([sys.executable, "-m", "trainer.evaluate", "corridor.yaml", "--controller", "rl",
                                "--policy", str(out), "--seeds", "1", "--duration", "120", "--json", "-"],
                               capture_output=True, text=True, timeout=600)
    assert evaluated.returncode == 0, evaluated.stderr[-2000:]
    again = json.loads(evaluated.stdout[evaluated.stdout.index("{"):])
    trained = manifest["evaluation"]["peak"]
    assert {k: again[k] for k in ("att_s", "ad_s", "completed")} == {k: trained[k] for k in ("att_s", "ad_s", "completed")}


def test_one_worker_and_two_workers_train_the_same_policy(tmp_path):
    """Rollouts depend only on the episode seed and the weights, so `--workers 1` with two episodes
    per update gives the same transitions, updates and actor as `--workers 2` (the from-scratch
    recipe's options, scaled down: the critic's own learning rate, the action mask, the
    privileged reward and critic state)."""
    recipe = ("--episodes", "4", "--duration", "120", "--episodes-per-update", "2", "--eval-seeds", "0",
              "--critic-lr", "1e-3", "--update-epochs", "3", "--init-keep-prob", "0.5",
              "--action-mask", "aliases", "--reward", "approach", "--critic-state", "approach",
              "--critic-time", "--hidden", "16", "16")
    one, two = tmp_path / "one", tmp_path / "two"
    train(one, *recipe, "--workers", "1")
    train(two, *recipe, "--workers", "2")
    assert _rows(one) == _rows(two) and len(_rows(one)) == 4
    with np.load(one / "actor.npz") as a, np.load(two / "actor.npz") as b:
        for name in a.files:
            np.testing.assert_array_equal(a[name], b[name])
    manifest = json.loads((one / "manifest.json").read_text())
    assert manifest["action_set"]["masking"] == "aliases"


def test_select_every_exports_the_best_check_and_resumes_with_its_checks(tmp_path):
    """--select-every: greedy checks on the selection seeds (never report seeds) between updates;
    the exported actor is the best check's; a resumed run keeps the checks and ends as the
    straight run does."""
    import torch

    common = ("--duration", "120", "--eval-duration", "120", "--workers", "1", "--episodes-per-update", "2",
              "--eval-seeds", "0", "--select-every", "2", "--select-seeds", "1", "--select-scenarios", "peak,offpeak",
              "--init-keep-prob", "0.5",
              "--lr", "3e-3", "--seed", "3")
    straight = tmp_path / "straight"
    done = train(straight, "--episodes", "6", *common)
    checks = list(csv.DictReader(open(straight / "selection.csv")))
    assert [int(c["episode"]) for c in checks] == [0, 2, 4, 6]        # the untrained start, then every 2
    assert {"peak_att_s", "offpeak_att_s", "score_att_s", "peak_gridlocked_seeds", "offpeak_gridlocked_seeds"
            } <= set(checks[0])
    scores = [float(c["score_att_s"]) for c in checks]
    for c in checks:
        assert float(c["score_att_s"]) == pytest.approx((float(c["peak_att_s"]) + float(c["offpeak_att_s"])) / 2,
                                                        rel=1e-5)
    manifest = json.loads((straight / "manifest.json").read_text())
    chosen = manifest["evaluation"]["selection"]
    assert chosen["seeds"] == [100] and chosen["checks"] == 4 and chosen["every_episodes"] == 2
    assert chosen["scenarios"] == ["peak", "offpeak"]
    assert chosen["episode"] == int(checks[int(np.argmin(scores))]["episode"])
    assert f"episode {chosen['episode']}" in done.stdout
    # the artifact holds the best check's weights
    best = torch.load(straight / "checkpoint.pt", weights_only=False)["best"]
    weights = np.load(straight / "actor.npz")
    for name in ("layers.0.weight", "layers.2.bias"):
        np.testing.assert_array_equal(weights[name], best["actor"][name].numpy().astype(np.float32))
    # interrupted after 4 episodes and resumed: the same checks and the same exported actor
    resumed = tmp_path / "resumed"
    train(resumed, "--episodes", "4", *common)
    train(resumed, "--episodes", "6", "--resume", *common)
    assert (resumed / "selection.csv").read_text() == (straight / "selection.csv").read_text()
    again = np.load(resumed / "actor.npz")
    for name in weights.files:
        np.testing.assert_array_equal(again[name], weights[name])


def test_select_every_must_fit_the_updates_and_seeds_need_it(tmp_path):
    done = train(tmp_path / "a", "--episodes", "4", "--workers", "1", "--episodes-per-update", "2",
                 "--select-every", "3", check=False)
    assert done.returncode == 2 and "--select-every 3" in done.stderr and "multiple" in done.stderr
    done = train(tmp_path / "b", "--episodes", "4", "--select-seeds", "3", check=False)
    assert done.returncode == 2 and "--select-seeds needs --select-every" in done.stderr
    done = train(tmp_path / "c", "--episodes", "2", "--select-every", "2", "--select-scenarios", "peak,rush", check=False)
    assert done.returncode == 2 and "--select-scenarios='peak,rush'" in done.stderr and "offpeak" in done.stderr
    assert not any((tmp_path / d).exists() for d in "abc")


def test_the_defaults_are_the_shipped_policys_recipe():
    """No option: run ZP's command as its manifest records it (params/policies/corridor_mappo_scratch)."""
    from trainer.train_config import parse, resolve

    def resolved(*argv: str) -> dict:
        args = parse(list(argv))
        return asdict(resolve(args, load_config(args.config)))

    manifest = json.loads((REPO / "params/policies/corridor_mappo_scratch/manifest.json").read_text())
    first = manifest["training_command"].split(" && ")[0].split()[3:]        # after "python -m trainer.train"
    # ZP's command but where it wrote and its final evaluation (it had none: run separately)
    config, flags = first[0], first[1:]
    for option in ("--out", "--eval-seeds"):
        at = flags.index(option)
        flags = flags[:at] + flags[at + 2:]
    assert "--actuation" in flags and "--episodes" in flags
    assert resolved(config, *flags) == resolved(config)
    plain = resolved(config, "--gamma", "0.99", "--lr", "5e-4", "--critic-lr", "5e-4", "--update-epochs", "5",
                     "--action-mask", "none", "--actuation", "none")
    assert (plain["gamma"], plain["lr"], plain["critic_lr"], plain["update_epochs"]) == (0.99, 5e-4, 5e-4, 5)


def test_the_recipes_batch_of_two_episodes_per_update_holds_on_one_core():
    """ZP trained 2 episodes per update on 2 workers; one worker (the benchmark's) must not halve
    the batch, which doubles the gradient's noise; more workers give one episode each."""
    from trainer.train_config import parse

    per_update = {w: parse(["corridor.yaml", "--workers", str(w)]).episodes_per_update for w in (1, 2)}
    assert per_update == {1: 2, 2: 2}
    ray = parse(["corridor.yaml", "--backend", "ray", "--workers", "4"])
    assert ray.episodes_per_update == 4
    assert parse(["corridor.yaml", "--workers", "1", "--episodes-per-update", "1"]).episodes_per_update == 1
    budget = parse(["corridor.yaml", "--workers", "1", "--episodes-per-update", "4", "--time-budget", "5"])
    assert budget.select_every == 52                    # the checks fall between updates


def test_a_time_budget_stops_training_and_exports_the_best_selection_check(tmp_path):
    """--time-budget without --episodes: episodes until the budget is spent, the stop checked
    between updates; the artifact is the best selection check's (one is made at the stop), and the
    manifest records the budget, the reason, the episodes done and every resolved option."""
    from trainer.train_config import TrainConfig

    out = tmp_path / "budget"
    done = train(out, "--time-budget", "0.05", "--duration", "120", "--eval-duration", "120", "--workers", "1",
                 "--episodes-per-update", "1", "--eval-seeds", "0", "--select-seeds", "1", "--select-scenarios", "peak",
                 "--hidden", "16", "16")
    manifest = json.loads((out / "manifest.json").read_text())
    stop = manifest["training"]["stop"]
    rows = list(csv.DictReader(open(out / "training.csv")))
    assert stop["reason"] == "time_budget" and stop["time_budget_min"] == 0.05
    assert stop["episodes"] == len(rows) == stop["updates"] >= 1
    assert stop["wall_s"] >= 0.05 * 60 and manifest["evaluation"]["train_episodes"] == len(rows)
    assert "the time budget of 0.05 min was spent" in done.stdout
    checks = list(csv.DictReader(open(out / "selection.csv")))
    assert int(checks[-1]["episode"]) == len(rows)                  # the check at the stop
    chosen = manifest["evaluation"]["selection"]
    best = min(checks, key=lambda c: float(c["score_att_s"]))
    assert chosen["episode"] == int(best["episode"]) and chosen["every_episodes"] == 50
    cfg = load_config("corridor.yaml")
    network = load_network(cfg)
    actor, _ = load_artifact(out, expect=policy_expectations(network, observation_spec(network.layouts, "neighbor",
                                                                                       cfg.detectors.range_m)))
    assert actor.n_agents == 5
    # every option as the run resolved it, the recipe's defaults included
    options = manifest["training"]["options"]
    assert set(options) == {f.name for f in fields(TrainConfig)} - {"resume"}
    assert (options["lr"], options["critic_lr"], options["update_epochs"], options["gamma"], options["action_mask"],
            options["actuation"], options["turning"], options["episodes"], options["time_budget"]) == (
        3e-4, 1e-3, 15, 0.995, "aliases", "gap_out,skip,presence", "randomized", None, 0.05)
    assert manifest["action_set"]["actuation"] == ["gap_out", "skip", "presence"]
