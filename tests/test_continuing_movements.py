"""A movement green in both the phase a signal leaves and the phase it enters stays green through
the change (MaxPressure's acyclic changes, local actuation's skips), as netconvert's own programs
keep a left that runs on from the permissive to the protected phase; the invariant checker flags
a green -> yellow -> green on such a movement; the safety invariants still hold whatever a
controller sends. The net: tests/byo_nets.build_left_turns (protected lefts, green in two
consecutive phases).
"""
from __future__ import annotations

import random
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest

from byo_nets import build_left_turns
from msgs_py.messages import GreenPlan
from sim_node.config import load_config
from sim_node.invariants import Segment, check_segments, check_state_log, read_state_log, segments_from_seconds
from sim_node.network import load_network
from trainer.evaluate import EpisodeSpec, run_episode
from tsc_ros.executor import SignalExecutor
from tsc_ros.layout import IntersectionLayout, Link, PhaseLayout, Step, standard_transition

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def left_turns(tmp_path_factory) -> Path:
    return build_left_turns(tmp_path_factory.mktemp("left_turns"))


def changes(log: Path, layouts) -> list[tuple[str, int, int, list[Segment]]]:
    """Every change of phase in a state log: (intersection, phase left, phase entered, the
    intergreen segments between their greens)."""
    per, _ = read_state_log(log)
    out = []
    for ident, segs in per.items():
        greens = [k for k, s in enumerate(segs) if s.interval == "green"]
        for a, b in zip(greens, greens[1:]):
            out.append((ident, segs[a].phase_index, segs[b].phase_index, segs[a + 1:b]))
    return out


def stopped_continuing(layout: IntersectionLayout, p: int, q: int, between: list[Segment]) -> list[tuple[int, str]]:
    """(link, state shown) where a link green in phases p and q showed no green between them."""
    return [(i, s.state[i]) for s in between for i in layout.continuing_links(p, q) if s.state[i] not in "Gg"]


def test_the_nets_programs_keep_their_lefts_green_into_the_protected_phase(left_turns):
    layouts = load_network(load_config(left_turns)).layouts
    for layout in layouts.values():
        assert len(layout.phases) == 4
        assert layout.continuing_links(0, 1) and layout.continuing_links(2, 3)
        # the program's own change 0 -> 1 is the rule's: what ends turns yellow, the lefts stay g
        assert layout.transition_between(0, 1) == layout.phases[0].transition


def test_maxpressure_never_shows_yellow_on_a_movement_green_before_and_after_a_change(left_turns, tmp_path):
    network = load_network(load_config(left_turns))
    log = tmp_path / "maxpressure.log"
    m = run_episode(EpisodeSpec(str(left_turns), "maxpressure", "", 0, 0, state_log=str(log)))
    assert m["completed"] > 300 and m["missed_decisions"] == 0
    seen = [c for c in changes(log, network.layouts) if network.layouts[c[0]].continuing_links(c[1], c[2])]
    assert len(seen) >= 10, seen            # changes between phases that share a green movement
    assert any(c[2] != (c[1] + 1) % 4 for c in seen)      # also against the cycle (1 -> 0, 3 -> 2)
    for ident, p, q, between in seen:
        assert between, (ident, p, q)       # an intergreen ran, whole, though nothing had to end
        assert stopped_continuing(network.layouts[ident], p, q, between) == [], (ident, p, q, between)
    assert check_state_log(log, network.layouts, acyclic=network.layouts) == []
    # the log's header says the run was acyclic: the command line needs no options
    done = subprocess.run([sys.executable, "-m", "sim_node.invariants", str(log)], capture_output=True,
                          text=True, timeout=120, cwd=tmp_path)
    assert done.returncode == 0 and done.stdout.strip() == "0 violations", done


def north_south_only(config: Path) -> Path:
    """The net with traffic only on A0's north-south road (the east-west one empty, as a side
    road at night): after A0's protected lefts, skip passes over the empty east-west phases
    back to the through phase, where the lefts are green again."""
    folder = config.parent
    flows = [("sn", "bottom0A0", "A0top0", 500), ("ns", "top0A0", "A0bottom0", 500),
             ("sw", "bottom0A0", "A0left0", 150), ("ne", "top0A0", "B0right0", 150)]
    rows = "".join(f'<flow id="{i}" begin="0" end="900" from="{a}" to="{b}" period="exp({v / 3600:.6f})" '
                   f'departLane="best"/>' for i, a, b, v in flows)
    (folder / "ns.rou.xml").write_text(f"<routes>{rows}</routes>\n")
    path = folder / "ns.yaml"
    path.write_text(config.read_text().replace("l.rou.xml", "ns.rou.xml"))
    return path


def test_a_skip_keeps_a_movement_green_in_both_phases_green(left_turns, tmp_path):
    config = north_south_only(left_turns)
    network = load_network(load_config(config))
    layout = network.layouts["A0"]
    log = tmp_path / "skip.log"
    m = run_episode(EpisodeSpec(str(config), "fixed", "", 0, 0, state_log=str(log), actuation=("gap_out", "skip")))
    assert m["skips"] > 5
    skipped = [c for c in changes(log, network.layouts) if c[0] == "A0" and c[2] != (c[1] + 1) % 4]
    kept = [c for c in skipped if layout.continuing_links(c[1], c[2])]
    assert len(kept) >= 5, skipped          # from the protected lefts back to the through phase
    for ident, p, q, between in skipped:
        assert stopped_continuing(layout, p, q, between) == [], (ident, p, q, between)
    assert check_state_log(log, network.layouts, skipping=network.layouts) == []
    done = subprocess.run([sys.executable, "-m", "sim_node.invariants", str(log)], capture_output=True,
                          text=True, timeout=120, cwd=tmp_path)
    assert done.returncode == 0 and done.stdout.strip() == "0 violations", done


def test_the_checker_flags_green_yellow_green_on_a_continuing_movement(left_turns):
    """The yellow on every movement of the phase left (what ran before), from the protected left
    (phase 1) back to the through phase (0), where the lefts are green again: flagged naming the
    links, in acyclic mode and with skip; the rule's intergreen passes."""
    layout = load_network(load_config(left_turns)).layouts["A0"]
    lefts = layout.phases[1].green_state
    old_yellow = standard_transition(lefts, 3, 2)
    assert "y" in old_yellow[0].state

    def run_of(intergreen):
        segs, t = [Segment(0, "green", layout.phases[0].green_state, 0, 20), Segment(0, "yellow",
                   layout.phases[0].transition[0].state, 20, 23), Segment(1, "green", lefts, 23, 33)], 33
        for st in intergreen:
            segs.append(Segment(1, st.interval, st.state, t, t + st.duration_s))
            t += st.duration_s
        return segs + [Segment(0, "green", layout.phases[0].green_state, t, t + 20)]

    links = ", ".join(map(str, layout.continuing_links(1, 0)))
    for mode in ({"acyclic": True}, {"skipping": True}):
        bad = check_segments(layout, run_of(old_yellow), end_s=10_000, **mode)
        assert any(f"signal links {links} green in phase 1 and in phase 0 after it show yyyy" in v for v in bad), bad
        assert check_segments(layout, run_of(layout.transition_between(1, 0)), end_s=10_000, **mode) == []
    # in cyclic mode 1 -> 0 is out of order whatever the intergreen
    assert any("the cycle says 2" in v for v in check_segments(layout, run_of(layout.transition_between(1, 0))))


def shared_left_layout() -> IntersectionLayout:
    """Three phases without SUMO: through with a permissive left (g), the left protected (G), the
    cross street; the left (link 1) is green in phases 0 and 1."""
    links = tuple(Link(k, f"in{k}", f"out{k}", f"e{k}", f"o{k}", "WWNN"[k], "TLTL"[k]) for k in range(4))
    phases = tuple(PhaseLayout(name, state, gmin, gmax, g0, tuple(i for i, c in enumerate(state) if c in "Gg"),
                               standard_transition(state, 3, 2))
                   for name, state, gmin, gmax, g0 in (("through", "Ggrr", 10, 40, 20), ("left", "rGrr", 5, 15, 6),
                                                       ("cross", "rrGG", 8, 30, 15)))
    own = (Step("yellow", "ygrr", 3),)           # the program's own change 0 -> 1 keeps the left
    phases = (replace(phases[0], transition=own), *phases[1:])
    return IntersectionLayout("x", links, tuple(l.in_lane for l in links), tuple(l.out_lane for l in links),
                              {}, phases, ())


def test_transition_between_ends_what_ends_and_keeps_the_letter_of_the_phase_left():
    layout = shared_left_layout()
    assert layout.transition_between(1, 0) == (Step("yellow", "rGrr", 3), Step("all_red", "rGrr", 2))
    assert layout.transition_between(0, 1) == (Step("yellow", "ygrr", 3),)      # g until the through clears
    assert layout.transition_between(0, 2) == (Step("yellow", "yyrr", 3),)
    assert layout.intergreen(0, 1, own_program=True) == layout.phases[0].transition
    assert layout.intergreen(1, 0, own_program=True) == layout.transition_between(1, 0)


@pytest.mark.parametrize("acyclic", [True, False])
def test_fuzzed_plans_keep_the_invariants_with_a_shared_movement(acyclic):
    """Plans at any time, for any phase, with any green, late or missing: the executed states keep
    phase order, greens in [gmin, gmax], whole intergreens, and the shared left never stops
    between two phases that both give it green."""
    rng = random.Random(32 + acyclic)
    layout = shared_left_layout()
    ex = SignalExecutor(layout, offset_s=13, acyclic=acyclic, actuation=() if acyclic else ("gap_out", "skip"))
    executed, t = [], 0
    while ex.decisions < 5000:
        calls = tuple(rng.random() < 0.5 for _ in layout.phases)
        decision = ex.poll(float(t), calls if ex.needs_calls else None)
        if decision is not None or rng.random() < 0.1:         # also plans late, during the intergreen
            for _ in range(rng.randint(0, 2)):
                ex.submit(GreenPlan("x", float(t), ex.decision_id + rng.choice([0, 0, -1]),
                                    rng.choice([0, 1, 2, ex.next_phase_index, -1]),
                                    rng.choice([rng.uniform(-10, 80), float("nan"), 1e12])))
        state = ex.tick()
        executed.append((ex.phase_index, ex.interval, state))
        t += 1
    segs = segments_from_seconds(executed)
    assert check_segments(layout, segs, acyclic=acyclic, skipping=not acyclic) == []
    greens = [k for k, s in enumerate(segs) if s.interval == "green"]
    kept = 0
    for a, b in zip(greens, greens[1:]):
        p, q = segs[a].phase_index, segs[b].phase_index
        if {p, q} == {0, 1} and (acyclic or q != (p + 1) % 3):
            kept += 1
            assert all(s.state[1] in "Gg" for s in segs[a + 1:b]), segs[a:b + 1]
    assert kept > 50
    assert ex.rejections and ex.misses > 0
