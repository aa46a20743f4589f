"""The messages the stack exchanges, as plain validated dataclasses.

Building, validating and comparing these needs no ROS: the offline trainer, the simulation core
and the tests use them directly. `msgs_py.ros_codec` maps them onto standard common_interfaces
types for the ROS path.

Conventions: times are simulated seconds; phase indices count the green phases of an
intersection's cycle from 0; a decision id is a per-intersection counter that starts at 1.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from dataclasses import fields as dataclass_fields

INTERVALS = ("green", "yellow", "all_red")


class MessageError(ValueError):
    """A message whose content cannot be right (wrong lengths, non-finite numbers, bad ids)."""


@dataclass(frozen=True)
class DetectorFrame:
    """One intersection's detector snapshot for one simulated second.

    Per incoming lane `lane_ids[k]`, within the detector range of the stop line:
    `counts[k]` vehicles present, `halting[k]` of them stopped (speed < 0.1 m/s),
    `speeds_mps[k]` their mean speed (0.0 when the range is empty), and `departures[k]` vehicles
    that crossed the stop line during the last second. `out_counts[k]` is the number of vehicles
    on outgoing lane `out_lane_ids[k]` within the same range of the junction. `phase_index` is the green phase in force or, during
    its yellow and all-red, the phase being left; `elapsed_s` counts from that phase's green
    start. `decision_due` is true on the second the green of the current phase ended: the
    controller then owes a plan for `next_phase_index` naming `decision_id`. `green_s[p]` is the
    green the signal last ran (or will run) for phase p: the base Delta-t adjusts (under local
    actuation, the green planned for p: gap-out may have ended it earlier). With local actuation's
    skip, `next_phase_index` is the phase the cycle goes to, past those without a call.
    """

    intersection: str
    stamp_s: float
    phase_index: int
    interval: str
    elapsed_s: float
    decision_due: bool
    decision_id: int
    next_phase_index: int
    green_s: tuple[float, ...]
    lane_ids: tuple[str, ...]
    counts: tuple[int, ...]
    halting: tuple[int, ...]
    speeds_mps: tuple[float, ...]
    departures: tuple[int, ...]
    out_lane_ids: tuple[str, ...] = ()
    out_counts: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        if not self.intersection:
            raise MessageError("DetectorFrame.intersection is empty")
        if self.interval not in INTERVALS:
            raise MessageError(f"DetectorFrame.interval={self.interval!r}: expected one of {INTERVALS}")
        n_phases = len(self.green_s)
        for name in ("phase_index", "next_phase_index"):
            value = getattr(self, name)
            if not 0 <= value < max(n_phases, 1):
                raise MessageError(f"DetectorFrame.{name}={value} outside 0..{n_phases - 1}")
        # every decoded frame is checked (controllers: each one they read): builtins over whole
        # tuples keep it cheap; the core builds its own with `unchecked`
        n_lanes = len(self.lane_ids)
        for name in ("counts", "halting", "speeds_mps", "departures"):
            if len(getattr(self, name)) != n_lanes:
                raise MessageError(
                    f"DetectorFrame {self.intersection}: {len(getattr(self, name))} {name} for "
                    f"{n_lanes} lanes")
        if len(self.out_counts) != len(self.out_lane_ids):
            raise MessageError(
                f"DetectorFrame {self.intersection}: {len(self.out_counts)} outgoing counts for "
                f"{len(self.out_lane_ids)} outgoing lanes")
        for name in ("counts", "halting", "departures", "out_counts"):
            if min(getattr(self, name), default=0) < 0:
                raise MessageError(f"DetectorFrame {self.intersection}: negative value in {name}")
        speeds = self.speeds_mps
        if speeds and (min(speeds) < 0.0 or not math.isfinite(sum(speeds))):
            raise MessageError(f"DetectorFrame {self.intersection}: speeds_mps must be finite and >= 0")
        for name in ("stamp_s", "elapsed_s"):
            if not math.isfinite(getattr(self, name)):
                raise MessageError(f"DetectorFrame.{name} is not finite")
        if self.decision_id < 0:
            raise MessageError(f"DetectorFrame.decision_id={self.decision_id} is negative")

    @classmethod
    def unchecked(cls, **fields) -> "DetectorFrame":
        """A frame of every field in `fields`, without `__post_init__`'s checks: for the
        simulation core, whose readings meet them by construction (tests/test_simulation checks
        every frame of a run against them). Anything from elsewhere (decoded bytes, a user's
        frame, `dataclasses.replace`) goes through the constructor and is checked."""
        if fields.keys() != _FRAME_FIELDS:
            raise TypeError(f"DetectorFrame.unchecked needs exactly the fields {sorted(_FRAME_FIELDS)}")
        frame = object.__new__(cls)
        frame.__dict__.update(fields)
        return frame


_FRAME_FIELDS = frozenset(f.name for f in dataclass_fields(DetectorFrame))


@dataclass(frozen=True)
class GreenPlan:
    """A controller's answer to one decision: the green to run for the next phase.

    `green_s` is what the controller asks for; the signal executor clips it into
    [gmin, gmax] and ignores a plan that names another intersection, phase or decision.
    `delta_s` is the adjustment the controller chose (informative; 0 for controllers that set
    greens directly). Validation here is deliberately light: a rogue plan must reach the executor,
    whose job is to survive it. `auth` is the plan's authentication tag (msgs_py.plan_auth; empty:
    unsigned), which covers every other field; the offline path never sets it.
    """

    intersection: str
    stamp_s: float
    decision_id: int
    phase_index: int
    green_s: float
    delta_s: float = 0.0
    controller: str = ""
    auth: str = ""


@dataclass(frozen=True)
class NetworkMetrics:
    """Running network-wide figures the sim node publishes (see sim_node.metrics)."""

    stamp_s: float
    values: dict[str, float] = field(default_factory=dict)
