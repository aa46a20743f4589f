"""The trained policy as a controller: load an exported actor for a corridor and answer decisions.

This module owns the deployment side of a trained policy: finding the artifact (the shipped
`params/policies/corridor_mappo_scratch/` by default), checking its manifest against
the corridor it is about to control, and the `RLController` that turns a decision's detector
frames into a `GreenPlan`. numpy only: it must never import torch (the controller nodes run
without it), and it builds observations with `tsc_ros.observation`, the function the training
environment calls, so the actor sees exactly what it was trained on.

`observation_layout(spec)` is the manifest's description of the observation vector; the trainer
writes it with the same function, and loading compares the two, so a policy trained for another
corridor, scope or neighbour topology is refused (`PolicyMismatchError`, message names the key).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

from msgs_py.messages import DetectorFrame, GreenPlan

from .actions import ACTION_SETS, GreenBase, frame_action_mask, plan_from_action
from .executor import SignalStart
from .executor import ACTUATIONS
from .layout import IntersectionLayout, SignalNetwork
from .observation import ObservationSpec, build_observation, observation_spec
from .plans import ACYCLIC_CONTROLLERS, NEIGHBOUR_READERS
from .policy import NumpyActor, PolicyMismatchError, load_artifact, pad_observation, read_manifest

def observation_layout(spec: ObservationSpec) -> dict[str, list[dict]]:
    """Per intersection, the named segments of its observation vector in order.

    Segment names say whose features they are (`int3.lane_count/lane_capacity`); a neighbour
    slot an intersection does not fill is named `none`. Every vector has `spec.obs_dim` entries.
    """
    local = [seg for part in spec.layout()[:1] for seg in part["segments"]]
    out = {}
    for ident in spec.intersections:
        slots = spec.slots(ident)
        segments = [{"name": f"{ident}.{s['name']}", "size": s["size"]} for s in local]
        for k in range(spec.max_slots):
            who = slots[k] if k < len(slots) else "none"
            segments.append({"name": f"{who}.present", "size": 1})
            segments += [{"name": f"{who}.{s['name']}", "size": s["size"]} for s in local]
        out[ident] = segments
    return out


def policy_expectations(network: SignalNetwork, spec: ObservationSpec) -> dict:
    """The manifest values a policy must carry to control `network` with observation `spec`."""
    return {
        "config_hash": network.config_hash,
        "intersections": list(spec.intersections),
        "neighbours": {i: list(spec.neighbours[i]) for i in spec.intersections},
        "scope": spec.scope,
        "observation_layout": observation_layout(spec),
        "obs_dim": spec.obs_dim,
    }


@dataclass(frozen=True)
class LoadedPolicy:
    """An artifact checked against a corridor: the actor, its manifest, the observation spec
    rebuilt from the corridor's layouts and the manifest's scope, and the action set (s)."""

    directory: Path
    actor: NumpyActor
    manifest: dict
    spec: ObservationSpec
    deltas_s: tuple[float, ...]
    masking: str = "none"       # the manifest's action_set.masking
    actuation: tuple[str, ...] = ()   # the manifest's action_set.actuation: the signal's local
                                      # actuation the policy was trained with (it must run with it)
    base: str = "previous"      # the manifest's action_set.base: what Delta-t adjusts (tsc_ros.actions)

    def agent_index(self, ident: str) -> int:
        return self.manifest["intersections"].index(ident)


def load_policy_for(network: SignalNetwork, policy_dir: str | Path) -> LoadedPolicy:
    """Load the policy artifact in `policy_dir` for `network`.

    Refuses, with PolicyMismatchError naming the manifest key, an artifact trained for another
    corridor structure (config hash), other intersections or neighbours, or another
    observation layout; refuses an unknown or altered action set. File problems raise
    PolicyArtifactError naming the file.
    """
    directory = Path(policy_dir)
    manifest = read_manifest(directory)
    spec = observation_spec(network.layouts, manifest["scope"], network.detector_range_m)
    actor, manifest = load_artifact(directory, expect=policy_expectations(network, spec))
    name, values = manifest["action_set"]["name"], manifest["action_set"]["values_s"]
    if name not in ACTION_SETS:
        raise PolicyMismatchError(directory, "action_set", f"one of {sorted(ACTION_SETS)}", name)
    if [float(v) for v in ACTION_SETS[name]] != [float(v) for v in values]:
        raise PolicyMismatchError(directory, "action_set", list(ACTION_SETS[name]), values)
    trained = set(manifest["action_set"].get("actuation", []))
    if "presence" in trained:     # its greens were learnt with this stop-bar presence zone
        zone, here = manifest["action_set"].get("presence_m"), network.presence_m
        if zone is None or float(zone) != float(here):
            raise PolicyMismatchError(directory, "action_set.presence_m", here, zone)
    return LoadedPolicy(directory, actor, manifest, spec, tuple(float(v) for v in values),
                        manifest["action_set"].get("masking", "none"),
                        tuple(a for a in ACTUATIONS if a in trained),
                        manifest["action_set"].get("base", "previous"))


def require_actuation(policy: LoadedPolicy, signals: tuple[str, ...], where: str = "") -> None:
    """What was trained is what runs: ValueError unless `signals`, the local actuation the
    signals run, is the one `policy` was trained with (offline episodes and controller nodes
    alike; `where` names the setting in the message)."""
    if tuple(signals) != policy.actuation:
        raise ValueError(f"policy {policy.directory}: trained with local actuation "
                         f"{','.join(policy.actuation) or 'none'}, the signals run {','.join(signals) or 'none'}"
                         + (f" ({where})" if where else ""))


class RLController:
    """Answers one intersection's decisions with the policy's greedy Delta-t for the next green.

    Its plans name the controller and the policy: `rl:<the artifact directory's name>`
    (`rl:corridor_mappo_scratch` for the shipped one), so a policy swap shows in them.
    The observation comes from the intersection's own frame and its neighbours' frames, laid out
    as the policy's observation spec says (a neighbour whose frame is missing fills its slot
    with zeros and presence 0, as in training). Cyclic: it never picks the phase.
    """

    name = "rl"
    acyclic = name in ACYCLIC_CONTROLLERS
    reads_neighbours = name in NEIGHBOUR_READERS

    def __init__(self, layout: IntersectionLayout, policy: LoadedPolicy,
                 periods: tuple[tuple[float, SignalStart], ...] = ()):
        if not isinstance(policy, LoadedPolicy):
            raise TypeError("RLController needs the policy from tsc_ros.rl_decision.load_policy_for")
        if layout.id not in policy.spec.intersections:
            raise PolicyMismatchError(policy.directory, "intersections", layout.id,
                                      policy.manifest["intersections"])
        self.layout, self.policy = layout, policy
        self.base = GreenBase(policy.base, periods if policy.base == "program" else ())
        self.label = f"{self.name}:{policy.directory.name}"
        self.agent_index = policy.agent_index(layout.id)
        # the other intersections the observation has slots for: the neighbours (`neighbor`
        # scope), every other intersection (`global`), none (`local`); a ROS node subscribes to these
        self.reads: tuple[str, ...] = policy.spec.slots(layout.id)

    def observation(self, frame: DetectorFrame, neighbours: Mapping[str, DetectorFrame]):
        frames = {**neighbours, frame.intersection: frame}
        return pad_observation(build_observation(self.policy.spec, frame.intersection, frames),
                               self.policy.actor.obs_dim)

    def action(self, frame: DetectorFrame, neighbours: Mapping[str, DetectorFrame]) -> int:
        mask = None
        if self.policy.masking == "aliases":
            mask = frame_action_mask(frame, self.layout.phases, self.policy.deltas_s, self.base)
        return self.policy.actor.greedy_action(self.observation(frame, neighbours), self.agent_index, mask)

    def plan(self, frame: DetectorFrame, neighbours: Mapping[str, DetectorFrame] | None = None) -> GreenPlan:
        delta_s = self.policy.deltas_s[self.action(frame, neighbours or {})]
        return plan_from_action(frame, delta_s, self.label, self.base)
