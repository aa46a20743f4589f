"""The trained actor at inference time, and the artifact it is loaded from. numpy only.

Details: docs/internals.md, "Module notes", `tsc_ros/policy.py`."""
from __future__ import annotations

import json
import math
import os
import tempfile
import zipfile
import zlib
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from .actions import ACTION_BASES
from .executor import ACTUATIONS

FORMAT_VERSION = 1
ACTOR_FILE = "actor.npz"
MANIFEST_FILE = "manifest.json"
SCOPES = ("local", "neighbor", "global")
ALGOS = ("mappo", "ippo")
MASKINGS = ("none", "aliases")
ACTIVATIONS = ("tanh",)
MANIFEST_KEYS = (
    "format_version", "config_hash", "algo", "intersections", "neighbours", "scope",
    "observation_layout", "obs_dim", "normalisation", "action_set", "hidden_sizes", "activation",
    "training_command", "seed", "git_revision", "evaluation",
)
OPTIONAL_MANIFEST_KEYS = ("training",)


class PolicyArtifactError(ValueError):
    """An artifact file that cannot be used as it is: missing, truncated, corrupt or malformed."""


class PolicyMismatchError(ValueError):
    """An artifact that is valid but was trained for something else than what the caller runs."""

    def __init__(self, artifact: Path | str, key: str, expected: Any, found: Any, why: str | None = None) -> None:
        self.artifact = str(artifact)
        self.key = key
        self.expected = expected
        self.found = found
        self.why = why
        super().__init__(
            f"policy artifact {self.artifact}: " + (why or f"manifest key {key!r} does not match: "
                                                         f"expected {expected!r}, found {found!r}"))

    def __reduce__(self):
        # the default reduce re-calls __init__ with the message only, so the error could not
        # cross a process pool (trainer.evaluate's seed workers) and broke the pool instead
        return (type(self), (self.artifact, self.key, self.expected, self.found, self.why))


# ---------------------------------------------------------------------------------------------
# Observation padding (the caller's job before the actor sees an observation)
# ---------------------------------------------------------------------------------------------

def pad_observation(vec: Any, obs_dim: int) -> np.ndarray:
    """Pad an intersection's observation vector with zeros to the common length `obs_dim`.

    Returns a new float64 array of shape (obs_dim,). Refuses (ValueError) a vector that is not
    1-D or is longer than `obs_dim`: cutting features off would silently feed the actor a
    different observation than it was trained on.
    """
    vec = np.asarray(vec, dtype=np.float64)
    if vec.ndim != 1:
        raise ValueError(f"observation must be a 1-D vector, got shape {vec.shape}")
    if vec.shape[0] > obs_dim:
        raise ValueError(
            f"observation has {vec.shape[0]} features, more than obs_dim={obs_dim}: "
            "the policy was trained for a smaller intersection")
    padded = np.zeros(obs_dim, dtype=np.float64)
    padded[: vec.shape[0]] = vec
    return padded


# ---------------------------------------------------------------------------------------------
# The actor's forward pass
# ---------------------------------------------------------------------------------------------

def layer_shapes(obs_dim: int, n_agents: int, hidden_sizes: Any, n_actions: int
                 ) -> dict[str, tuple[int, ...]]:
    """Names and shapes of the arrays in actor.npz for the given sizes (see module docstring)."""
    widths = [obs_dim + n_agents, *hidden_sizes, n_actions]
    shapes: dict[str, tuple[int, ...]] = {}
    for i, (fan_in, fan_out) in enumerate(zip(widths[:-1], widths[1:])):
        shapes[f"layers.{i}.weight"] = (fan_out, fan_in)
        shapes[f"layers.{i}.bias"] = (fan_out,)
    return shapes


class NumpyActor:
    """The shared decentralised actor: padded observation + agent one-hot -> action logits.

    `weights` maps the actor.npz names to arrays; `obs_mean` and `obs_std` have shape
    (n_agents, obs_dim). Forward pass, identical to `trainer.mappo.Actor`:
    x = (obs - obs_mean[agent]) / obs_std[agent]; h = [x, one_hot(agent)];
    h = tanh(W_i h + b_i) for each hidden layer; logits = W_last h + b_last.
    Computed in float64.
    """

    def __init__(self, weights: Mapping[str, np.ndarray], obs_mean: Any, obs_std: Any) -> None:
        self.obs_mean = np.array(obs_mean, dtype=np.float64)
        self.obs_std = np.array(obs_std, dtype=np.float64)
        if self.obs_mean.ndim != 2 or self.obs_mean.shape != self.obs_std.shape:
            raise ValueError(
                f"obs_mean and obs_std must both have shape (n_agents, obs_dim), got "
                f"{self.obs_mean.shape} and {self.obs_std.shape}")
        if not (np.all(np.isfinite(self.obs_mean)) and np.all(np.isfinite(self.obs_std))
                and np.all(self.obs_std > 0)):
            raise ValueError("obs_mean must be finite and obs_std finite and positive")
        self.n_agents, self.obs_dim = self.obs_mean.shape
        n_layers = sum(1 for name in weights if name.endswith(".weight"))
        self._layers: list[tuple[np.ndarray, np.ndarray]] = []
        fan_in = self.obs_dim + self.n_agents
        for i in range(n_layers):
            try:
                weight = np.array(weights[f"layers.{i}.weight"], dtype=np.float64)
                bias = np.array(weights[f"layers.{i}.bias"], dtype=np.float64)
            except KeyError as missing:
                raise ValueError(f"actor weights lack {missing}") from None
            if weight.ndim != 2 or weight.shape[1] != fan_in or bias.shape != (weight.shape[0],):
                raise ValueError(
                    f"layers.{i}: weight {weight.shape} / bias {bias.shape} do not chain from "
                    f"{fan_in} inputs")
            self._layers.append((weight, bias))
            fan_in = weight.shape[0]
        if not self._layers:
            raise ValueError("actor weights hold no layers")
        self.n_actions = fan_in
        self._one_hot = np.eye(self.n_agents)     # the agent-identity inputs, one row per agent

    def logits(self, obs: Any, agent_index: Any) -> np.ndarray:
        """Action logits. obs (obs_dim,) -> (n_actions,); obs (B, obs_dim) -> (B, n_actions).

        `agent_index` is an int, or for a batch an int array of shape (B,). Raises ValueError on
        a wrong length (pad first), an unknown agent index or a non-finite observation.
        """
        obs = np.asarray(obs, dtype=np.float64)
        if obs.ndim == 1 and obs.shape[0] == self.obs_dim and _is_int(agent_index):
            # one observation (a controller's decision): the same checks in Python, a handful of
            # numpy calls fewer; the same arithmetic as a batch of one, so the same logits
            if not 0 <= agent_index < self.n_agents:
                raise ValueError(f"agent_index {agent_index!r} outside 0..{self.n_agents - 1}")
            if not np.isfinite(obs).all():
                raise ValueError("observation holds NaN or infinite values")
            return self.forward(obs[None, :], np.array((agent_index,)))[0]
        single = obs.ndim == 1
        obs = np.atleast_2d(obs)
        if obs.ndim != 2 or obs.shape[1] != self.obs_dim:
            raise ValueError(
                f"observation shape {obs.shape}: expected (obs_dim,) or (B, obs_dim) with "
                f"obs_dim={self.obs_dim} (pad with pad_observation)")
        if not np.all(np.isfinite(obs)):
            raise ValueError("observation holds NaN or infinite values")
        index = np.broadcast_to(np.asarray(agent_index), (obs.shape[0],))
        if not np.issubdtype(index.dtype, np.integer):
            raise ValueError(f"agent_index must be an integer, got {agent_index!r}")
        if np.any(index < 0) or np.any(index >= self.n_agents):
            raise ValueError(f"agent_index {agent_index!r} outside 0..{self.n_agents - 1}")
        out = self.forward(obs, index)
        return out[0] if single else out

    def forward(self, obs: np.ndarray, agent_index: np.ndarray) -> np.ndarray:
        """`logits` of a batch without its checks: obs (B, obs_dim) finite, agent_index (B,) ints
        in range, as the training rollout's own observation builder gives them (the same
        arithmetic, so the same logits to the last bit)."""
        hidden = (np.asarray(obs, dtype=np.float64) - self.obs_mean[agent_index]) / self.obs_std[agent_index]
        hidden = np.concatenate([hidden, self._one_hot[agent_index]], axis=1)
        for weight, bias in self._layers[:-1]:
            hidden = np.tanh(hidden @ weight.T + bias)
        weight, bias = self._layers[-1]
        return hidden @ weight.T + bias

    def greedy_action(self, obs: Any, agent_index: int, mask: Any = None) -> int:
        """Index of the highest logit for one padded observation (ties: the lowest index),
        among the actions `mask` allows (a bool per action; None: all)."""
        if np.ndim(obs) != 1:
            raise ValueError(f"greedy_action takes one observation, got shape {np.shape(obs)}")
        logits = self.logits(obs, int(agent_index))
        if mask is not None:
            mask = np.asarray(mask, dtype=bool)
            if mask.shape != logits.shape or not mask.any():
                raise ValueError(f"mask of shape {mask.shape} for {logits.shape[0]} actions, or nothing allowed")
            logits = np.where(mask, logits, -np.inf)
        return int(np.argmax(logits))


# ---------------------------------------------------------------------------------------------
# Manifest validation
# ---------------------------------------------------------------------------------------------

def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: Any) -> bool:
    return (_is_int(value) or isinstance(value, float)) and math.isfinite(value)


def _is_str_list(value: Any) -> bool:
    return isinstance(value, list) and all(isinstance(item, str) and item for item in value)


def validate_manifest(manifest: Any, source: Path | str) -> None:
    """Check a manifest against the schema in the module docstring.

    Raises PolicyArtifactError naming `source` (the manifest file) and the offending key.
    """
    def bad(key: str, what: str) -> PolicyArtifactError:
        return PolicyArtifactError(f"{source}: manifest key {key!r} {what}")

    if not isinstance(manifest, dict):
        raise PolicyArtifactError(f"{source}: manifest is not a JSON object")
    missing = [key for key in MANIFEST_KEYS if key not in manifest]
    if missing:
        raise PolicyArtifactError(f"{source}: manifest lacks keys {missing}")
    unknown = sorted(set(manifest) - set(MANIFEST_KEYS) - set(OPTIONAL_MANIFEST_KEYS))
    if unknown:
        raise PolicyArtifactError(f"{source}: manifest has unknown keys {unknown}")

    if manifest["format_version"] != FORMAT_VERSION or not _is_int(manifest["format_version"]):
        raise bad("format_version",
                  f"is {manifest['format_version']!r}; this reader knows {FORMAT_VERSION}")
    for key in ("config_hash", "training_command", "git_revision"):
        if not isinstance(manifest[key], str) or not manifest[key]:
            raise bad(key, f"must be a non-empty string, found {manifest[key]!r}")
    for key, allowed in (("algo", ALGOS), ("scope", SCOPES), ("activation", ACTIVATIONS)):
        if manifest[key] not in allowed:
            raise bad(key, f"must be one of {allowed}, found {manifest[key]!r}")
    if not _is_int(manifest["seed"]):
        raise bad("seed", f"must be an integer, found {manifest['seed']!r}")
    for key in ("evaluation", *(k for k in OPTIONAL_MANIFEST_KEYS if k in manifest)):
        if not isinstance(manifest[key], dict):
            raise bad(key, f"must be a JSON object, found {manifest[key]!r}")

    intersections = manifest["intersections"]
    if not _is_str_list(intersections) or not intersections:
        raise bad("intersections", f"must be a non-empty list of ids, found {intersections!r}")
    if len(set(intersections)) != len(intersections):
        raise bad("intersections", f"repeats an id: {intersections!r}")
    known = set(intersections)

    neighbours = manifest["neighbours"]
    if not isinstance(neighbours, dict) or set(neighbours) != known:
        raise bad("neighbours", f"must map exactly the intersections {intersections} to lists")
    for node, adjacent in neighbours.items():
        if not _is_str_list(adjacent) or not set(adjacent) <= known - {node}:
            raise bad("neighbours", f"of {node!r} must be other known intersections, "
                                    f"found {adjacent!r}")

    obs_dim = manifest["obs_dim"]
    if not _is_int(obs_dim) or obs_dim <= 0:
        raise bad("obs_dim", f"must be a positive integer, found {obs_dim!r}")

    layout = manifest["observation_layout"]
    if not isinstance(layout, dict) or set(layout) != known:
        raise bad("observation_layout", f"must have one entry per intersection {intersections}")
    used = []
    for node in intersections:
        segments = layout[node]
        if not isinstance(segments, list) or not all(
                isinstance(seg, dict) and set(seg) == {"name", "size"}
                and isinstance(seg["name"], str) and seg["name"]
                and _is_int(seg["size"]) and seg["size"] > 0 for seg in segments):
            raise bad("observation_layout",
                      f"of {node!r} must be a list of {{'name': str, 'size': int > 0}}, "
                      f"found {segments!r}")
        total = sum(seg["size"] for seg in segments)
        if total > obs_dim:
            raise bad("observation_layout", f"of {node!r} sums to {total} > obs_dim={obs_dim}")
        used.append(total)

    norm = manifest["normalisation"]
    if not isinstance(norm, dict) or set(norm) != {"mean", "std"}:
        raise bad("normalisation", "must be an object with exactly 'mean' and 'std'")
    for part in ("mean", "std"):
        rows = norm[part]
        if (not isinstance(rows, list) or len(rows) != len(intersections)
                or not all(isinstance(row, list) and len(row) == obs_dim
                           and all(_is_number(v) for v in row) for row in rows)):
            raise bad("normalisation", f"{part!r} must be {len(intersections)} lists of "
                                       f"{obs_dim} finite numbers")
    for agent, (node, n_used) in enumerate(zip(intersections, used)):
        mean_row, std_row = norm["mean"][agent], norm["std"][agent]
        if any(v <= 0 for v in std_row):
            raise bad("normalisation", f"'std' of {node!r} has a value <= 0")
        if any(v != 0 for v in mean_row[n_used:]) or any(v != 1 for v in std_row[n_used:]):
            raise bad("normalisation", f"of {node!r} must be mean 0, std 1 on the padded "
                                       f"positions {n_used}..{obs_dim - 1}")

    action_set = manifest["action_set"]
    if (not isinstance(action_set, dict)
            or set(action_set) - {"masking", "actuation", "presence_m", "base"} != {"name", "values_s"}
            or not isinstance(action_set["name"], str) or not action_set["name"]):
        raise bad("action_set", "must be an object {'name': str, 'values_s': [seconds][, 'masking': str]"
                                "[, 'actuation': [names]][, 'presence_m': metres][, 'base': str]}")
    if action_set.get("base", "previous") not in ACTION_BASES:
        raise bad("action_set", f"'base' must be one of {ACTION_BASES}, found {action_set['base']!r}")
    if action_set.get("masking", "none") not in MASKINGS:
        raise bad("action_set", f"'masking' must be one of {MASKINGS}, found {action_set['masking']!r}")
    actuation = action_set.get("actuation", [])
    if (not isinstance(actuation, list) or len(set(map(str, actuation))) != len(actuation)
            or not set(map(str, actuation)) <= set(ACTUATIONS)):
        raise bad("action_set", f"'actuation' must be a list of distinct names from {ACTUATIONS}, found {actuation!r}")
    if ("presence" in actuation) != ("presence_m" in action_set) or (
            "presence_m" in action_set and not (_is_number(action_set["presence_m"]) and action_set["presence_m"] > 0)):
        raise bad("action_set", "'presence_m' (metres > 0) must be given exactly when 'actuation' has 'presence', "
                                f"found {action_set.get('presence_m')!r}")
    values_s = action_set["values_s"]
    if (not isinstance(values_s, list) or not values_s
            or not all(_is_number(v) for v in values_s) or len(set(values_s)) != len(values_s)):
        raise bad("action_set", f"'values_s' must be distinct finite seconds, found {values_s!r}")

    hidden = manifest["hidden_sizes"]
    if not isinstance(hidden, list) or not hidden or not all(
            _is_int(h) and h > 0 for h in hidden):
        raise bad("hidden_sizes", f"must be a non-empty list of positive ints, found {hidden!r}")


def _expected_shapes(manifest: dict) -> dict[str, tuple[int, ...]]:
    return layer_shapes(manifest["obs_dim"], len(manifest["intersections"]),
                        manifest["hidden_sizes"], len(manifest["action_set"]["values_s"]))


def _check_weights(weights: Mapping[str, np.ndarray], manifest: dict, source: Path | str
                   ) -> dict[str, np.ndarray]:
    expected = _expected_shapes(manifest)
    missing = [name for name in expected if name not in weights]
    if missing:
        raise PolicyArtifactError(f"{source}: missing arrays {missing}")
    unknown = sorted(set(weights) - set(expected))
    if unknown:
        raise PolicyArtifactError(f"{source}: unexpected arrays {unknown}")
    checked = {}
    for name, shape in expected.items():
        array = np.asarray(weights[name])
        if not np.issubdtype(array.dtype, np.floating):
            raise PolicyArtifactError(f"{source}: array {name!r} has dtype {array.dtype}, "
                                      "expected floating point")
        if array.shape != shape:
            raise PolicyArtifactError(f"{source}: array {name!r} has shape {array.shape}, "
                                      f"expected {shape} from the manifest")
        if not np.all(np.isfinite(array)):
            raise PolicyArtifactError(f"{source}: array {name!r} holds NaN or infinite values")
        checked[name] = array
    return checked


def _actor_from(weights: Mapping[str, np.ndarray], manifest: dict) -> NumpyActor:
    norm = manifest["normalisation"]
    return NumpyActor(weights, norm["mean"], norm["std"])


# ---------------------------------------------------------------------------------------------
# Reading and writing artifacts
# ---------------------------------------------------------------------------------------------

def _write_atomically(path: Path, write) -> None:
    """Write via a temporary file in the same directory, so a crash never leaves half a file."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        os.fchmod(fd, 0o644)   # mkstemp's 0600 would hide the policy from other users' nodes
        with os.fdopen(fd, "wb") as handle:
            write(handle)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _to_json(value: Any, depth: int = 0) -> str:
    """Indented JSON that keeps scalar lists and small flat objects on one line, so the
    normalisation rows and layout segments stay readable."""
    flat = json.dumps(value, allow_nan=False)
    scalars = (str, int, float, bool, type(None))
    if not isinstance(value, (dict, list)) or (
            isinstance(value, list) and all(isinstance(v, scalars) for v in value)) or (
            isinstance(value, dict) and len(flat) <= 80
            and all(isinstance(v, scalars) for v in value.values())):
        return flat
    pad, inner = "  " * depth, "  " * (depth + 1)
    if isinstance(value, list):
        items = [inner + _to_json(v, depth + 1) for v in value]
        return "[\n" + ",\n".join(items) + "\n" + pad + "]" if items else "[]"
    items = [f"{inner}{json.dumps(str(k))}: {_to_json(v, depth + 1)}" for k, v in value.items()]
    return "{\n" + ",\n".join(items) + "\n" + pad + "}" if items else "{}"


def _write_manifest(path: Path, manifest: dict) -> None:
    ordered = {key: manifest[key] for key in (*MANIFEST_KEYS, *OPTIONAL_MANIFEST_KEYS) if key in manifest}
    text = _to_json(ordered) + "\n"
    _write_atomically(path, lambda handle: handle.write(text.encode("utf-8")))


def save_artifact(directory: Path | str, weights: Mapping[str, np.ndarray], manifest: dict
                  ) -> Path:
    """Write actor.npz and manifest.json into `directory` (created if needed); return it.

    Validates first, so an invalid manifest or weights of the wrong shape or with non-finite
    values raise PolicyArtifactError and nothing is written. Each file is replaced atomically.
    The written artifact is read back with `load_artifact` as a final check.
    """
    directory = Path(directory)
    validate_manifest(manifest, directory / MANIFEST_FILE)
    checked = _check_weights(weights, manifest, directory / ACTOR_FILE)
    directory.mkdir(parents=True, exist_ok=True)
    _write_atomically(directory / ACTOR_FILE, lambda handle: np.savez(handle, **checked))
    _write_manifest(directory / MANIFEST_FILE, manifest)
    load_artifact(directory)
    return directory


def read_manifest(directory: Path | str) -> dict:
    """Read and validate `directory`/manifest.json; PolicyArtifactError if missing or garbled."""
    path = Path(directory) / MANIFEST_FILE
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise PolicyArtifactError(f"{path}: cannot read the manifest ({err})") from err
    try:
        manifest = json.loads(text)
    except json.JSONDecodeError as err:
        raise PolicyArtifactError(f"{path}: manifest is not valid JSON ({err})") from err
    validate_manifest(manifest, path)
    return manifest


def load_artifact(directory: Path | str, expect: Mapping[str, Any] | None = None
                  ) -> tuple[NumpyActor, dict]:
    """Load an artifact: returns the NumpyActor and the validated manifest.

    `expect` maps manifest keys to the values the caller runs with (e.g. config_hash,
    intersections, scope, observation_layout); each is compared after a JSON round trip (so
    tuples equal lists) and the first difference raises PolicyMismatchError. A key that is not
    a manifest key raises KeyError, so a typo in `expect` cannot disable a check. Any problem
    with the files raises PolicyArtifactError naming the file.
    """
    directory = Path(directory)
    manifest = read_manifest(directory)
    path = directory / ACTOR_FILE
    if not path.is_file():
        raise PolicyArtifactError(f"{path}: actor weights file is missing")
    try:
        loaded = np.load(path, allow_pickle=False)
        if not isinstance(loaded, np.lib.npyio.NpzFile):
            raise PolicyArtifactError(f"{path}: not an .npz archive of named arrays")
        with loaded as npz:
            arrays = {name: npz[name] for name in npz.files}
    except PolicyArtifactError:
        raise
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zlib.error) as err:
        raise PolicyArtifactError(f"{path}: truncated or corrupt ({type(err).__name__}: {err})"
                                  ) from err
    weights = _check_weights(arrays, manifest, path)
    for key, value in (expect or {}).items():
        if key not in MANIFEST_KEYS:
            raise KeyError(f"expect names {key!r}, which is not a manifest key {MANIFEST_KEYS}")
        expected = json.loads(json.dumps(value))
        if manifest[key] != expected:
            raise PolicyMismatchError(directory, key, expected, manifest[key])
    return _actor_from(weights, manifest), manifest


def write_evaluation(directory: Path | str, evaluation: dict) -> dict:
    """Replace the manifest's evaluation metrics (filled after export); returns the manifest."""
    directory = Path(directory)
    manifest = read_manifest(directory)
    manifest["evaluation"] = json.loads(json.dumps(evaluation, allow_nan=False))
    validate_manifest(manifest, directory / MANIFEST_FILE)
    _write_manifest(directory / MANIFEST_FILE, manifest)
    return manifest
