"""Learning does not regress: a short from-scratch MAPPO run with the shipped policy's learner
settings beats the policy it starts from.

The net is tests/byo_nets.py's two-signal city with a heavy main road (1800 veh/h each way) and
light side streets, whose own programs split the greens about evenly. With `--init-keep-prob
0.5` the untrained greedy policy keeps every green, i.e. runs the net's own programs, which is
what `--controller fixed` runs; 60 training episodes of the 900-s window must cut its ATT by
at least 15 %. Measured on evaluation seed 0 (fixed: 130.6 s), with rollouts sampling on the
numpy actor: 83.5 and 89.5 s after 60 episodes with training seeds 0 and 1; after 40 episodes
124.0, 99.2, 87.1, 86.1 and 89.7 s with training seeds 0-4 (40 is too few to be safe from an
unlucky draw; 16 did not move the greedy policy off its keep prior).
"""
from __future__ import annotations

import json

from byo_nets import build_city, city_yaml
from trainer.evaluate import main as evaluate
from trainer.train import main as train

# on the plain cyclic signal: with the default gap_out,skip,presence the learning margin on this net
# is too thin for a test (docs/training.md, "A learning regression test")
RECIPE = ["--algo", "mappo", "--scope", "neighbor", "--action-set", "exp2", "--gamma", "0.995", "--lr", "3e-4",
          "--critic-lr", "1e-3", "--update-epochs", "15", "--init-keep-prob", "0.5", "--action-mask", "aliases",
          "--actuation", "none"]


def test_a_short_from_scratch_run_beats_the_policy_it_starts_from(tmp_path):
    build_city(tmp_path, main_vph=1800, side_vph=150)
    config = str(city_yaml(tmp_path))
    run = tmp_path / "run"
    assert train([config, *RECIPE, "--turning", "static", "--episodes", "60", "--workers", "2",
                  "--seed", "0", "--eval-seeds", "0", "--out", str(run)]) == 0
    att = {}
    for controller, extra in (("fixed", []), ("rl", ["--policy", str(run)])):
        out = tmp_path / f"{controller}.json"
        assert evaluate([config, "--controller", controller, "--seeds", "1", "--json", str(out), *extra]) == 0
        att[controller] = json.loads(out.read_text())["att_s"]
    assert att["rl"] < 0.85 * att["fixed"], att
