"""Observations and rewards: pure functions of `DetectorFrame`s.

The RL environment (training) and the ROS controller node (deployment) both call these, so an
actor sees exactly the same vector in both places. Nothing here needs SUMO, ROS or torch.

Local observation of intersection i (padded so every intersection has the same length):

    [ phase one-hot (max_phases) | elapsed_s / 60 | green_s[p] / 60 per phase (max_phases)
      | vehicles within range per incoming lane / lane capacity (max_lanes) ]

where lane capacity = detector range / 7.5 m (a jam-density car). The previous greens are there
because the action adjusts the next phase's previous green. `neighbor` scope appends, for each
neighbour slot (max_neighbours, in the order of the layout's sorted neighbour list), a presence
flag (1.0 when a fresh frame of that neighbour is at hand) followed by its local observation
(zeros when absent). `global` appends every other intersection in corridor order the same way.
The critic's state is the concatenation of every intersection's local observation.
"""
from __future__ import annotations

import operator
from dataclasses import dataclass
from typing import Mapping

import numpy as np

from msgs_py.messages import DetectorFrame

SCOPES = ("local", "neighbor", "global")
TIME_SCALE_S = 60.0
JAM_SPACING_M = 7.5


@dataclass(frozen=True)
class ObservationSpec:
    """The fixed layout of observation vectors for one corridor and scope."""

    scope: str
    intersections: tuple[str, ...]
    neighbours: dict[str, tuple[str, ...]]
    n_phases: dict[str, int]
    n_lanes: dict[str, int]
    max_phases: int
    max_lanes: int
    max_slots: int              # other intersections an observation includes
    lane_capacity: float        # vehicles a detector range holds

    @property
    def local_dim(self) -> int:
        return 2 * self.max_phases + 1 + self.max_lanes

    @property
    def obs_dim(self) -> int:
        return self.local_dim + self.max_slots * (1 + self.local_dim)

    @property
    def state_dim(self) -> int:
        return len(self.intersections) * self.local_dim

    def slots(self, ident: str) -> tuple[str, ...]:
        if self.scope == "local":
            return ()
        if self.scope == "neighbor":
            return self.neighbours[ident]
        return tuple(i for i in self.intersections if i != ident)

    def layout(self) -> list[dict]:
        """Named segments of the observation vector, for the policy manifest."""
        local = [{"name": "phase_onehot", "size": self.max_phases},
                 {"name": "elapsed_s/60", "size": 1},
                 {"name": "green_s/60 per phase", "size": self.max_phases},
                 {"name": "lane_count/lane_capacity", "size": self.max_lanes}]
        out = [{"name": "self", "segments": local}]
        for k in range(self.max_slots):
            out.append({"name": f"slot{k}", "segments": [{"name": "present", "size": 1}, *local]})
        return out

    def as_dict(self) -> dict:
        return {"scope": self.scope, "intersections": list(self.intersections),
                "neighbours": {k: list(v) for k, v in self.neighbours.items()},
                "n_phases": dict(self.n_phases), "n_lanes": dict(self.n_lanes),
                "max_phases": self.max_phases, "max_lanes": self.max_lanes, "max_slots": self.max_slots,
                "lane_capacity": self.lane_capacity, "obs_dim": self.obs_dim, "state_dim": self.state_dim,
                "layout": self.layout()}


def observation_spec(layouts: Mapping, scope: str, detector_range_m: float) -> ObservationSpec:
    """`layouts`: intersection id -> IntersectionLayout, in corridor order."""
    if scope not in SCOPES:
        raise ValueError(f"observation scope {scope!r}: expected one of {', '.join(SCOPES)}")
    ids = tuple(layouts)
    neighbours = {i: tuple(sorted(layouts[i].neighbours)) for i in ids}
    n_phases = {i: len(layouts[i].phases) for i in ids}
    n_lanes = {i: len(layouts[i].in_lanes) for i in ids}
    if scope == "local":
        slots = 0
    elif scope == "neighbor":
        slots = max((len(v) for v in neighbours.values()), default=0)
    else:
        slots = len(ids) - 1
    return ObservationSpec(scope, ids, neighbours, n_phases, n_lanes, max(n_phases.values()),
                           max(n_lanes.values()), slots, detector_range_m / JAM_SPACING_M)


def local_features(spec: ObservationSpec, frame: DetectorFrame) -> np.ndarray:
    ident = frame.intersection
    if len(frame.counts) != spec.n_lanes.get(ident, -1) or len(frame.green_s) != spec.n_phases.get(ident, -1):
        raise ValueError(f"frame of {ident}: {len(frame.counts)} lanes / {len(frame.green_s)} phases, "
                         f"the observation layout expects {spec.n_lanes.get(ident)} / {spec.n_phases.get(ident)}")
    out = np.zeros(spec.local_dim, dtype=np.float32)
    p = spec.max_phases
    out[frame.phase_index] = 1.0
    out[p] = frame.elapsed_s / TIME_SCALE_S
    out[p + 1:p + 1 + len(frame.green_s)] = np.asarray(frame.green_s, dtype=np.float32) / TIME_SCALE_S
    base = 2 * p + 1
    out[base:base + len(frame.counts)] = np.asarray(frame.counts, dtype=np.float32) / spec.lane_capacity
    return out


def _features(spec: ObservationSpec, frames: Mapping[str, DetectorFrame], ident: str,
              memo: dict[str, np.ndarray] | None) -> np.ndarray:
    if memo is None:
        return local_features(spec, frames[ident])
    out = memo.get(ident)
    if out is None:
        out = memo[ident] = local_features(spec, frames[ident])
    return out


def build_observation(spec: ObservationSpec, ident: str, frames: Mapping[str, DetectorFrame],
                      memo: dict[str, np.ndarray] | None = None) -> np.ndarray:
    """The actor's input for `ident`: its own frame must be present; a missing other frame
    gives a zero slot with presence 0. `memo`: the local features of `frames` computed so far,
    by intersection (one dict per set of frames: every agent's observation and the critic's
    state of one second then compute each intersection's features once)."""
    parts = [_features(spec, frames, ident, memo)]
    slots = spec.slots(ident)
    for k in range(spec.max_slots):
        other = slots[k] if k < len(slots) else None
        if other is not None and other in frames:
            parts.append(_PRESENT)
            parts.append(_features(spec, frames, other, memo))
        else:
            parts.append(np.zeros(1 + spec.local_dim, dtype=np.float32))
    return np.concatenate(parts)


_PRESENT = np.ones(1, dtype=np.float32)     # a filled slot's presence flag (concatenate copies it)
_PRESENT.flags.writeable = False


def global_state(spec: ObservationSpec, frames: Mapping[str, DetectorFrame],
                 memo: dict[str, np.ndarray] | None = None) -> np.ndarray:
    return np.concatenate([_features(spec, frames, i, memo) for i in spec.intersections])


def reward_terms(frame: DetectorFrame, speed_limit_mps: float) -> tuple[float, float, float, float]:
    """What one second's reward weighs: vehicles within range, halting ones, their count-weighted
    mean speed (m/s; the speed limit with no vehicle) and stop-line departures. `frame` is a
    DetectorFrame or anything with its counts, halting, speeds_mps and departures (the training
    env passes `sim_node.simulation.Readings`, the same readings without the frame built)."""
    vehicles = float(sum(frame.counts))
    mean_speed = (sum(map(operator.mul, frame.counts, frame.speeds_mps)) / vehicles) if vehicles else speed_limit_mps
    return vehicles, float(sum(frame.halting)), mean_speed, float(sum(frame.departures))


def reward(frame: DetectorFrame, weights, speed_limit_mps: float) -> float:
    """One second's reward of an intersection, from its own detectors (`frame` as `reward_terms`'s).

    Each vehicle within range accrues a second of travel time and each halting one a second of
    waiting (so their sums are the travel and waiting time spent near the stop line this second),
    the count-weighted mean speed rewards keeping traffic moving, and each stop-line crossing is
    throughput. `weights` is a RewardSpec (travel_time, waiting_time, speed, throughput).
    """
    vehicles, halting, mean_speed, moved = reward_terms(frame, speed_limit_mps)
    return (-weights.travel_time * vehicles - weights.waiting_time * halting
            + weights.speed * mean_speed / speed_limit_mps + weights.throughput * moved)
