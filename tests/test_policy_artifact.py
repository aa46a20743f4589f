"""The exported actor artifact: numpy inference equals torch, and bad artifacts are refused."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from trainer.mappo import Actor, actor_weights, export_actor
from tsc_ros.policy import (ACTOR_FILE, MANIFEST_FILE, NumpyActor, PolicyArtifactError,
                            PolicyMismatchError, load_artifact, pad_observation, read_manifest,
                            save_artifact, write_evaluation)

pytestmark = pytest.mark.unit

REPO = Path(__file__).resolve().parents[1]
INTERSECTIONS = ["int1", "int2", "int3"]
# int2 has more detector lanes than its neighbours: the others are padded to its length.
LAYOUT = {
    "int1": [{"name": "int1.queue_veh", "size": 4}, {"name": "int1.phase_onehot", "size": 2}],
    "int2": [{"name": "int2.queue_veh", "size": 6}, {"name": "int2.phase_onehot", "size": 3}],
    "int3": [{"name": "int3.queue_veh", "size": 4}, {"name": "int3.phase_onehot", "size": 2}],
}
OBS_DIM = 9
EXP2_S = [0.0, 1.0, -1.0, 2.0, -2.0, 4.0, -4.0, 8.0, -8.0]


def deployment_manifest() -> dict:
    return {
        "config_hash": "sha256:5e1d0c",
        "algo": "mappo",
        "intersections": list(INTERSECTIONS),
        "neighbours": {"int1": ["int2"], "int2": ["int1", "int3"], "int3": ["int2"]},
        "scope": "neighbor",
        "observation_layout": LAYOUT,
        "action_set": {"name": "exp2", "values_s": EXP2_S},
        "training_command": "python -m trainer.train params/corridor.yaml --seed 7",
        "seed": 7,
        "git_revision": "d863005",
        "evaluation": {},
    }


def trained_actor(seed: int = 3) -> Actor:
    torch.manual_seed(seed)
    actor = Actor(OBS_DIM, len(INTERSECTIONS), len(EXP2_S), hidden=(16, 8))
    # Queues scaled by 1/20 veh (std 20); padded positions stay mean 0, std 1.
    mean = np.zeros((3, OBS_DIM))
    std = np.ones((3, OBS_DIM))
    for agent, node in enumerate(INTERSECTIONS):
        n_queue = LAYOUT[node][0]["size"]
        mean[agent, :n_queue] = 5.0
        std[agent, :n_queue] = 20.0
    actor.set_input_normalisation(mean, std)
    # Larger weights than the init gives, so the check is not dominated by tiny logits.
    with torch.no_grad():
        for param in actor.parameters():
            param.add_(torch.randn_like(param) * 0.5)
    return actor


def random_observation(rng: np.random.Generator, agent: int) -> np.ndarray:
    size = sum(seg["size"] for seg in LAYOUT[INTERSECTIONS[agent]])
    return pad_observation(rng.integers(0, 30, size).astype(float), OBS_DIM)


@pytest.fixture
def artifact(tmp_path) -> tuple[Path, Actor]:
    actor = trained_actor()
    directory = export_actor(actor, tmp_path / "policy", deployment_manifest())
    return directory, actor


def test_numpy_forward_equals_torch_forward(artifact):
    directory, actor = artifact
    numpy_actor, _ = load_artifact(directory)
    rng = np.random.default_rng(0)
    for agent in range(len(INTERSECTIONS)):
        obs = np.stack([random_observation(rng, agent) for _ in range(32)])
        with torch.no_grad():
            expected = actor(torch.as_tensor(obs, dtype=torch.float32),
                             torch.full((32,), agent, dtype=torch.int64)).numpy()
        np.testing.assert_allclose(numpy_actor.logits(obs, agent), expected, atol=1e-5, rtol=0)
        for row in range(4):
            np.testing.assert_allclose(numpy_actor.logits(obs[row], agent), expected[row],
                                       atol=1e-5, rtol=0)
            assert numpy_actor.greedy_action(obs[row], agent) == int(expected[row].argmax())
    # the agent id matters: the same observation gives different logits for different agents
    obs = random_observation(rng, 0)
    assert not np.allclose(numpy_actor.logits(obs, 0), numpy_actor.logits(obs, 2))


def test_mixed_agent_batch_matches_per_agent_rows(artifact):
    numpy_actor, _ = load_artifact(artifact[0])
    rng = np.random.default_rng(1)
    agents = np.array([0, 1, 2, 1, 0])
    obs = np.stack([random_observation(rng, a) for a in agents])
    batch = numpy_actor.logits(obs, agents)
    for row, agent in enumerate(agents):
        np.testing.assert_allclose(batch[row], numpy_actor.logits(obs[row], int(agent)))


def test_one_observation_gives_the_bits_of_a_batch_of_one(artifact):
    """A single observation (a controller's decision) is checked in Python, not through the
    batch path's numpy calls; its logits are those of the batch of one, bit for bit, and it is
    refused as the batch path refuses."""
    numpy_actor, _ = load_artifact(artifact[0])
    rng = np.random.default_rng(2)
    for agent in range(len(INTERSECTIONS)):
        obs = random_observation(rng, agent)
        batch = numpy_actor.logits(obs[None, :], np.array([agent]))[0]
        assert numpy_actor.logits(obs, agent).tobytes() == batch.tobytes()
        assert numpy_actor.logits(obs, np.int64(agent)).tobytes() == batch.tobytes()
        assert numpy_actor.logits(list(obs), agent).tobytes() == batch.tobytes()
    for bad in (-1, len(INTERSECTIONS)):
        with pytest.raises(ValueError, match=f"agent_index {bad} outside 0..{len(INTERSECTIONS) - 1}"):
            numpy_actor.logits(np.zeros(OBS_DIM), bad)
    for bad in (True, 1.0):
        with pytest.raises(ValueError, match="agent_index must be an integer"):
            numpy_actor.logits(np.zeros(OBS_DIM), bad)
    obs = np.zeros(OBS_DIM)
    obs[3] = np.inf
    with pytest.raises(ValueError, match="NaN or infinite"):
        numpy_actor.logits(obs, 0)


def test_round_trip_keeps_weights_and_manifest(artifact):
    directory, actor = artifact
    _, manifest = load_artifact(directory)
    for key, value in deployment_manifest().items():
        assert manifest[key] == value
    assert manifest["obs_dim"] == OBS_DIM
    assert manifest["hidden_sizes"] == [16, 8]
    assert manifest["activation"] == "tanh"
    np.testing.assert_array_equal(manifest["normalisation"]["std"], actor.input_std.numpy())
    with np.load(directory / ACTOR_FILE, allow_pickle=False) as npz:
        stored = {name: npz[name] for name in npz.files}
    expected = actor_weights(actor)
    assert sorted(stored) == sorted(expected)
    for name in expected:
        np.testing.assert_array_equal(stored[name], expected[name])


def test_expected_values_that_match_are_accepted(artifact):
    directory, _ = artifact
    # tuples and lists compare equal: the comparison happens after a JSON round trip
    load_artifact(directory, expect={"config_hash": "sha256:5e1d0c",
                                     "intersections": tuple(INTERSECTIONS),
                                     "scope": "neighbor", "observation_layout": LAYOUT})


@pytest.mark.parametrize("key, value", [
    ("config_hash", "sha256:000000"),
    ("intersections", ["int2", "int1", "int3"]),
    ("scope", "local"),
    ("observation_layout", {**LAYOUT, "int3": [{"name": "int3.queue_veh", "size": 6}]}),
])
def test_mismatched_manifest_is_refused_naming_the_key(artifact, key, value):
    directory, _ = artifact
    with pytest.raises(PolicyMismatchError) as caught:
        load_artifact(directory, expect={key: value})
    message = str(caught.value)
    assert key in message and str(directory) in message
    assert repr(json.loads(json.dumps(value))) in message
    assert caught.value.key == key and isinstance(caught.value, ValueError)


def test_expect_with_an_unknown_key_is_an_error(artifact):
    with pytest.raises(KeyError, match="config_hsah"):
        load_artifact(artifact[0], expect={"config_hsah": "sha256:5e1d0c"})


@pytest.mark.parametrize("keep_fraction", [0.0, 0.5, 0.95])
def test_truncated_actor_npz_is_refused(artifact, keep_fraction):
    directory, _ = artifact
    path = directory / ACTOR_FILE
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep_fraction)])
    with pytest.raises(PolicyArtifactError, match=ACTOR_FILE):
        load_artifact(directory)


def test_corrupt_bytes_inside_actor_npz_are_refused(artifact):
    directory, _ = artifact
    path = directory / ACTOR_FILE
    data = bytearray(path.read_bytes())
    middle = len(data) // 3
    data[middle:middle + 64] = bytes(64)
    path.write_bytes(bytes(data))
    with pytest.raises(PolicyArtifactError, match=ACTOR_FILE):
        load_artifact(directory)


def _rewrite_npz(directory: Path, change) -> None:
    path = directory / ACTOR_FILE
    with np.load(path, allow_pickle=False) as npz:
        arrays = {name: npz[name] for name in npz.files}
    change(arrays)
    with open(path, "wb") as handle:
        np.savez(handle, **arrays)


def test_missing_array_is_refused(artifact):
    directory, _ = artifact
    _rewrite_npz(directory, lambda arrays: arrays.pop("layers.1.bias"))
    with pytest.raises(PolicyArtifactError, match=r"missing arrays \['layers.1.bias'\]"):
        load_artifact(directory)


def test_wrong_shape_is_refused(artifact):
    directory, _ = artifact

    def shrink(arrays):
        arrays["layers.0.weight"] = arrays["layers.0.weight"][:, :-1]
    _rewrite_npz(directory, shrink)
    with pytest.raises(PolicyArtifactError, match="layers.0.weight.*shape"):
        load_artifact(directory)


def test_non_finite_weights_are_refused_on_load(artifact):
    directory, _ = artifact

    def poison(arrays):
        arrays["layers.2.weight"][0, 0] = np.nan
    _rewrite_npz(directory, poison)
    with pytest.raises(PolicyArtifactError, match="layers.2.weight.*NaN or infinite"):
        load_artifact(directory)


def test_non_finite_weights_are_refused_on_save_and_nothing_is_written(tmp_path):
    actor = trained_actor()
    with torch.no_grad():
        actor.layers[1].bias[0] = float("inf")
    with pytest.raises(PolicyArtifactError, match="layers.1.bias.*NaN or infinite"):
        export_actor(actor, tmp_path / "policy", deployment_manifest())
    assert not (tmp_path / "policy").exists()


def test_missing_or_garbled_manifest_is_refused(artifact):
    directory, _ = artifact
    path = directory / MANIFEST_FILE
    text = path.read_text()
    path.write_text(text[: len(text) // 2])
    with pytest.raises(PolicyArtifactError, match=f"{MANIFEST_FILE}.*not valid JSON"):
        load_artifact(directory)
    manifest = json.loads(text)
    del manifest["scope"]
    path.write_text(json.dumps(manifest))
    with pytest.raises(PolicyArtifactError, match=r"lacks keys \['scope'\]"):
        load_artifact(directory)
    path.unlink()
    with pytest.raises(PolicyArtifactError, match=MANIFEST_FILE):
        load_artifact(directory)


@pytest.mark.parametrize("key, value, complaint", [
    ("normalization", {}, "unknown keys"),
    ("scope", "corridor", "'scope' must be one of"),
    ("obs_dim", "9", "'obs_dim' must be a positive integer"),
    ("neighbours", {"int1": ["int2"], "int2": ["int9"], "int3": []}, "'neighbours' of 'int2'"),
    ("format_version", 99, "'format_version' is 99"),
])
def test_malformed_manifest_is_refused_naming_the_key(artifact, key, value, complaint):
    directory, _ = artifact
    path = directory / MANIFEST_FILE
    manifest = json.loads(path.read_text())
    manifest[key] = value
    path.write_text(json.dumps(manifest))
    with pytest.raises(PolicyArtifactError, match=complaint):
        load_artifact(directory)


def test_normalisation_must_keep_padding_at_zero(tmp_path):
    actor = trained_actor()
    mean = actor.input_mean.numpy().copy()
    mean[0, OBS_DIM - 1] = 1.0   # int1 uses 6 of 9 features: position 8 is padding
    actor.set_input_normalisation(mean, actor.input_std.numpy())
    with pytest.raises(PolicyArtifactError, match="padded positions 6..8"):
        export_actor(actor, tmp_path / "policy", deployment_manifest())


def test_export_refuses_a_manifest_that_contradicts_the_actor(tmp_path):
    manifest = deployment_manifest()
    manifest["intersections"] = ["int1", "int2"]
    with pytest.raises(ValueError, match="2 intersections for an actor trained with 3 agents"):
        export_actor(trained_actor(), tmp_path / "policy", manifest)
    with pytest.raises(ValueError, match="obs_dim"):
        export_actor(trained_actor(), tmp_path / "policy", {**deployment_manifest(), "obs_dim": 12})


def test_evaluation_metrics_can_be_filled_after_export(artifact):
    directory, _ = artifact
    write_evaluation(directory, {"peak": {"att_s": 230.58, "awt_s": 44.1}})
    assert read_manifest(directory)["evaluation"]["peak"]["att_s"] == 230.58
    load_artifact(directory)


def test_save_artifact_accepts_plain_numpy_weights(tmp_path, artifact):
    directory, actor = artifact
    manifest = read_manifest(directory)
    weights = {name: value.astype(np.float64) for name, value in actor_weights(actor).items()}
    save_artifact(tmp_path / "copy", weights, manifest)
    copy, _ = load_artifact(tmp_path / "copy")
    original, _ = load_artifact(directory)
    obs = random_observation(np.random.default_rng(2), 1)
    np.testing.assert_allclose(copy.logits(obs, 1), original.logits(obs, 1), atol=1e-12)


def test_pad_observation_pads_with_zeros_and_refuses_longer_vectors():
    np.testing.assert_array_equal(pad_observation([3, 1], 4), [3.0, 1.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="5 features, more than obs_dim=4"):
        pad_observation([1, 2, 3, 4, 5], 4)


def test_numpy_actor_refuses_unpadded_or_non_finite_observations(artifact):
    numpy_actor, _ = load_artifact(artifact[0])
    with pytest.raises(ValueError, match="obs_dim=9"):
        numpy_actor.logits(np.zeros(6), 0)
    with pytest.raises(ValueError, match="NaN"):
        numpy_actor.logits(np.full(OBS_DIM, np.nan), 0)
    with pytest.raises(ValueError, match="agent_index"):
        numpy_actor.logits(np.zeros(OBS_DIM), 3)
    assert isinstance(numpy_actor, NumpyActor)


def test_policy_module_does_not_import_torch():
    code = ("import sys, tsc_ros.policy; "
            "assert 'torch' not in sys.modules, 'tsc_ros.policy pulled in torch'")
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    result = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env,
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
