"""What a signal's computer and the signal executor know of the road, without SUMO: one
`IntersectionLayout` per signalized intersection (incoming and outgoing lanes, which
traffic-light link serves which movement, the signal state and intergreen of each green phase,
the signalized neighbours), and its plain-data form (`layout_data`, `layout_from_data`) that
network descriptions and controller bundles carry.
"""
from __future__ import annotations

import functools
from dataclasses import asdict, dataclass, field
from collections.abc import Mapping
from typing import Any, Protocol

@dataclass(frozen=True)
class Link:
    """One traffic-light link (a lane-to-lane connection) of an intersection."""

    index: int
    in_lane: str
    out_lane: str
    in_edge: str
    out_edge: str
    approach: str      # compass side the traffic comes from: N/E/S/W
    turn: str          # L/T/R (U-turns count as L)


INTERGREEN_INTERVALS = ("yellow", "all_red")


@dataclass(frozen=True)
class Step:
    """One step of an intergreen: `interval` is `yellow` (the change interval: some movement of
    the ending phase still shows y or G) or `all_red` (the red clearance: no movement that ends or
    starts may go; one green on both sides of the change keeps its green), for `duration_s`."""

    interval: str
    state: str
    duration_s: int


def standard_transition(green_state: str, yellow_s: int, all_red_s: int) -> tuple[Step, ...]:
    """Yellow on every movement of the phase for `yellow_s`, then all red for `all_red_s` (a step
    of 0 s is left out)."""
    steps = []
    if yellow_s > 0:
        steps.append(Step("yellow", "".join("y" if c in "Gg" else "r" for c in green_state), int(yellow_s)))
    if all_red_s > 0:
        steps.append(Step("all_red", "r" * len(green_state), int(all_red_s)))
    return tuple(steps)


@dataclass(frozen=True)
class PhaseLayout:
    name: str
    green_state: str             # SUMO state string while this phase is green
    min_green_s: int
    max_green_s: int
    initial_green_s: int
    served_links: tuple[int, ...]  # link indices with G or g
    # the intergreen after this green, to the next phase of the cycle: the configured yellow and
    # all-red, or a user net's own program steps (its yellows, reds and short clearance steps)
    transition: tuple[Step, ...] = ()

    @property
    def transition_s(self) -> int:
        return sum(step.duration_s for step in self.transition)

    @property
    def clearance_s(self) -> tuple[int, int]:
        """(yellow, all-red) seconds of the intergreen: its change interval (the steps that end
        a movement: a yellow, a short clearance, a red while a continuing movement keeps its
        green) and its red clearance, without the steps that only start movements (an overlap
        step after the phase's main green, a leading green of the next phase), which are green
        time, not clearance."""
        yellow = all_red = 0
        before = self.green_state
        for step in self.transition:
            if step.interval == "all_red":
                all_red += step.duration_s
            elif "y" in step.state.lower() or not _starts_only(before, step.state):
                yellow += step.duration_s
            before = step.state
        return yellow, all_red


def _starts_only(before: str, state: str) -> bool:
    """Whether `state`, after `before`, gives some head green and takes none's green away."""
    kept = all(b in "Gg" for a, b in zip(before, state) if a in "Gg")
    return kept and any(b in "Gg" and a not in "Gg" for a, b in zip(before, state))


@dataclass(frozen=True)
class IntersectionLayout:
    id: str
    # the vehicle links, by signal index; a state may have other signal heads between and after
    # them (pedestrian crossings, indices a user's net leaves unused), which are no movement
    links: tuple[Link, ...]
    in_lanes: tuple[str, ...]
    out_lanes: tuple[str, ...]
    lane_lengths_m: dict[str, float]
    phases: tuple[PhaseLayout, ...]
    neighbours: tuple[str, ...]
    position_m: tuple[float, float] = (0.0, 0.0)   # junction centre in network coordinates
    # what each incoming lane's detector covers: (lane, from m, to m) pieces, the controlled lane
    # first, then lanes upstream of it until the configured range or another junction (a lane
    # split by a short lane before the stop line still sees its queue); {} = the last range_m
    # metres of the lane itself
    detector_stretch: dict[str, tuple[tuple[str, float, float], ...]] = field(default_factory=dict)
    # a user net's own program: the SUMO time (mod its cycle) at which its first green phase,
    # phase 0 here, begins; the fixed-time baseline of a route-file net runs that program
    program_start_s: int = 0

    @functools.cached_property
    def _link_at(self) -> dict[int, Link]:
        return {link.index: link for link in self.links}

    def link(self, index: int) -> Link:
        """The vehicle link of signal index `index` (KeyError for another signal head)."""
        return self._link_at[index]

    def yellow_state(self, phase_index: int) -> str:
        return "".join("y" if c in "Gg" else "r" for c in self.phases[phase_index].green_state)

    def all_red_state(self) -> str:
        return "r" * len(self.phases[0].green_state)

    @functools.cached_property
    def _served_in_lanes(self) -> tuple[tuple[int, ...], ...]:
        pos = {lane: k for k, lane in enumerate(self.in_lanes)}
        return tuple(tuple(sorted({pos[self.link(k).in_lane] for k in phase.served_links}))
                     for phase in self.phases)

    def served_in_lanes(self, phase_index: int) -> tuple[int, ...]:
        """Indices into `in_lanes` of the incoming lanes phase `phase_index` gives green to."""
        return self._served_in_lanes[phase_index]

    def phase_calls(self, counts) -> tuple[bool, ...]:
        """Per phase, whether `counts` (vehicles in detector range per incoming lane, in
        `in_lanes` order) has a vehicle on a lane the phase serves: its *call*."""
        return tuple([any(counts[i] for i in lanes) for lanes in self._served_in_lanes])

    def transition_between(self, phase_index: int, next_phase_index: int) -> tuple[Step, ...]:
        """The intergreen from `phase_index`'s green to `next_phase_index`'s when the program has
        none of its own for that change (acyclic control, a skip): the movements that end show
        yellow for as long as the phase's own change interval, then red for as long as its
        all-red (`PhaseLayout.clearance_s`: an overlap or leading green of the program's own
        intergreen is no clearance and not run here); a movement green in both phases keeps its green throughout, as SUMO's programs
        and NEMA controllers keep a through or a left that runs on. It keeps the letter of the
        phase it leaves (netconvert: GGgg -> yygg -> rrGG): a permissive g becomes protected only
        once the movements it yields to have cleared, and a protected G runs on while nothing
        that conflicts with it has started (those start with the next green, where it turns g).
        Signal heads that are no vehicle link follow the same rule by their letters."""
        yellow_s, all_red_s = self.phases[phase_index].clearance_s
        leaving = self.phases[phase_index].green_state
        entering = self.phases[next_phase_index].green_state
        kept = [a if a in "Gg" and b in "Gg" else None for a, b in zip(leaving, entering)]
        out = []
        if yellow_s > 0:
            out.append(Step("yellow", "".join(k or ("y" if a in "Gg" else "r") for k, a in zip(kept, leaving)),
                            int(yellow_s)))
        if all_red_s > 0:
            out.append(Step("all_red", "".join(k or "r" for k in kept), int(all_red_s)))
        return tuple(out)

    def intergreen(self, phase_index: int, next_phase_index: int, *, own_program: bool) -> tuple[Step, ...]:
        """The intergreen the executor runs, and the invariant checker expects, from
        `phase_index`'s green to `next_phase_index`'s: the phase's own `transition` towards its
        successor when the program's cycle runs (`own_program`: cyclic control), else
        `transition_between` (acyclic control, and a skip past the successor)."""
        if own_program and next_phase_index == (phase_index + 1) % len(self.phases):
            return self.phases[phase_index].transition
        return self.transition_between(phase_index, next_phase_index)

    def continuing_links(self, phase_index: int, next_phase_index: int) -> tuple[int, ...]:
        """Signal indices green in both phases: they never show yellow or red between them
        (outside a program's own cyclic transition)."""
        return tuple(i for i, (a, b) in enumerate(zip(self.phases[phase_index].green_state,
                                                      self.phases[next_phase_index].green_state))
                     if a in "Gg" and b in "Gg")

    @property
    def in_edges(self) -> tuple[str, ...]:
        """The incoming edges (approaches) in link order, each once."""
        return tuple(dict.fromkeys(l.in_edge for l in self.links))

    def edge_length_m(self, edge: str) -> float:
        """Summed length of the controlled incoming lanes of `edge` (lane-metres of queue room)."""
        return sum(self.lane_lengths_m[lane] for lane in dict.fromkeys(
            l.in_lane for l in self.links if l.in_edge == edge))


def layout_data(layout: IntersectionLayout) -> dict[str, Any]:
    """`layout` as plain data (JSON-ready)."""
    return asdict(layout)


def layout_from_data(lay: dict[str, Any]) -> IntersectionLayout:
    """The layout `layout_data` gave; KeyError, TypeError or ValueError when `lay` is malformed."""
    return IntersectionLayout(
        id=lay["id"], links=tuple(Link(**link) for link in lay["links"]),
        in_lanes=tuple(lay["in_lanes"]), out_lanes=tuple(lay["out_lanes"]),
        lane_lengths_m={lane: float(m) for lane, m in lay["lane_lengths_m"].items()},
        phases=tuple(PhaseLayout(**{**p, "served_links": tuple(p["served_links"]),
                                    "transition": tuple(Step(**step) for step in p["transition"])})
                     for p in lay["phases"]),
        neighbours=tuple(lay["neighbours"]), position_m=tuple(lay["position_m"]),
        detector_stretch={lane: tuple((str(a), float(b), float(c)) for a, b, c in pieces)
                          for lane, pieces in lay["detector_stretch"].items()},
        program_start_s=int(lay["program_start_s"]))


class SignalNetwork(Protocol):
    """What a controller needs of a network: the intersections' layouts, the identity of the
    network's structure (`config_hash`, which a policy's manifest names) and its detectors'
    range and stop-bar presence zone (m). A controller bundle (tsc_ros.bundle) is one; so is the
    simulator's network."""

    layouts: Mapping[str, IntersectionLayout]
    config_hash: str
    detector_range_m: float
    presence_m: float
