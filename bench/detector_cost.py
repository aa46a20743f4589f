"""What reading the detectors costs, per detector model and read pattern, against a bare loop.

    python bench/detector_cost.py [--config corridor.yaml] [--duration 1200] [--repeats 3] [--split]

Every run is bench/sim_speed.py's bare loop (SUMO runs the fixed-time plan as its own static
programs, so every run moves the same traffic) plus one way of reading what a frame carries
(per incoming lane: vehicles, halting ones, their mean speed and stop-line departures; per
outgoing lane: vehicles within range) at the seconds a read pattern reads:

- models:
  - `sumo`: the core's model, SUMO's lane-area detectors over each stretch and an induction loop
    at each stop line in the net (`sim_node.simulation.write_detectors`), read with their getters;
    SUMO updates them every step whether anything reads them or not;
  - `lanes`: no detector in the net; at a read, each stretch's vehicles from its lanes' vehicle
    lists and each vehicle's position, length and speed (libsumo getters), and the departures
    from each incoming lane's vehicle list kept every second (a vehicle on it a second ago and
    on no incoming lane of its edge now). An approximation of the `sumo` model for its cost:
    vehicles still partly on a piece after their front has left it are not counted, and the
    mean speed is the end-of-step one;
  - `loops+lanes`: as `lanes`, with the departures from the `sumo` model's stop-line induction
    loops (the only detectors in the net) instead of per-second vehicle lists;
  - `context`: a context subscription per junction (every vehicle within the detector range plus
    the longest lane, its lane, position, length and speed), read at the read seconds and
    sorted into stretches as `lanes` does; SUMO assembles it every step;
- patterns:
  - `decisions`: only the due intersection's frame at each second a decision falls due (what
    the offline core reads with the fixed-time controller, recorded from one core run);
  - `every_second`: every intersection every second (a training rollout's reward, the ROS sim
    node's frames by default).

With `--split`, what SUMO itself spends on each kind of the `sumo` model's detectors instead,
nothing read: the bare loop plus only the lane-area detectors over the incoming stretches
(`in:`), only those over the outgoing lanes (`out:`), only the stop-line loops (`stop:`), only
the presence zones of local actuation `presence` (`zone:`, in the net when a run actuates with
it, the shipped recipe's), the stretches with SUMO's jam detection off (`jamThreshold` and
`timeThreshold` out of reach: whether that part of the detectors' work is what costs), and all
of them (without the zones, with them, and with them and jam detection off). Printed per case: the stepping loop's CPU time over the
bare loop's (median of the paired runs) and the ceiling it puts on the core / bare ratio, 1 /
(1 + that): the core pays at least its detectors.

Runs alternate (bare, then each model and pattern, per repeat) so machine load hits them alike.
Printed: simulated s per CPU-s of this process (median over repeats) and each run's ratio to
the bare run of its repeat (median of the paired ratios), against the speed issue's 0.9 for the
core. The counts each model read are printed too, summed over the run, so the approximation's
distance from the `sumo` model shows.
"""
from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

import libsumo

from sim_node.closed_loop import run_closed_loop
from sim_node.demand import write_routes
from sim_node.network import SUMO_BIN
from sim_node.simulation import Simulation, SimulationOptions, _stretch, _stretch_ids, write_detectors
from tsc_ros.decision import make_controller

from sim_speed import scenario_bench, static_programs    # bench/ is on sys.path

CORE_TARGET = 0.9
MODELS = ("sumo", "lanes", "loops+lanes", "context")
# --split: the `sumo` model's detectors by kind (the id prefixes of write_detectors), none read
SPLIT = {"stretches (in:)": ("in:",), "outgoing (out:)": ("out:",), "stop-line loops (stop:)": ("stop:",),
         "presence zones (zone:)": ("zone:",), "stretches, jam detection off": ("in:", "nojam"),
         "all but the zones (fixed time's net)": ("in:", "out:", "stop:"),
         "all (the shipped recipe's net)": ("in:", "out:", "stop:", "zone:"),
         "all, jam detection off": ("in:", "out:", "stop:", "zone:", "nojam")}
_NO_JAMS = ' jamThreshold="1e9" timeThreshold="1e9"/>'
PATTERNS = ("decisions", "every_second")
_CTX_VARS = (libsumo.constants.VAR_LANE_ID, libsumo.constants.VAR_LANEPOSITION,
             libsumo.constants.VAR_LENGTH, libsumo.constants.VAR_SPEED)
_HALTING_MPS = 0.1      # the detectors' speedThreshold


def due_reads(network, demand, plan) -> dict[int, list[str]]:
    """Second -> the intersections whose decision falls due then, from one core run."""
    controllers = {i: make_controller("fixed", network.layouts[i], plan) for i in network.layouts}
    reads: dict[int, list[str]] = {}
    with Simulation(network, demand, SimulationOptions(seed=0, start=plan.starts)) as sim:
        def observe(frames) -> None:
            due = [i for i in network.layouts if frames.decision_due(i)]
            if due:
                reads[int(sim.now_s)] = due

        run_closed_loop(sim, controllers, network.layouts, observe=observe)
    return reads


class SumoModel:
    def __init__(self, network):
        self.layouts = network.layouts
        self.ins = {i: [_stretch_ids(lay, lane) for lane in lay.in_lanes] for i, lay in self.layouts.items()}
        self.loops = {i: [f"stop:{lane}" for lane in lay.in_lanes] for i, lay in self.layouts.items()}
        self.outs = {i: [f"out:{lane}" for lane in lay.out_lanes] for i, lay in self.layouts.items()}

    def each_second(self) -> None:
        pass

    def read(self, ident: str) -> int:
        area, loop = libsumo.lanearea, libsumo.inductionloop
        counts = [sum(area.getLastStepVehicleNumber(d) for d in dets) for dets in self.ins[ident]]
        for dets, n in zip(self.ins[ident], counts):
            sum(area.getLastStepHaltingNumber(d) for d in dets)
            if n:
                [area.getLastStepMeanSpeed(d) for d in dets]
        [loop.getLastIntervalVehicleNumber(d) for d in self.loops[ident]]
        return sum(counts) + sum(area.getLastStepVehicleNumber(d) for d in self.outs[ident])


class LanesModel:
    """Stretch pieces read from lane vehicle lists at a read; departures from per-second lists."""

    def __init__(self, network):
        cfg = network.config
        self.layouts = network.layouts
        self.pieces = {i: [_stretch(lay, lane, cfg.detectors.range_m) for lane in lay.in_lanes]
                       for i, lay in self.layouts.items()}
        self.out_pieces = {i: [(lane, 0.0, min(cfg.detectors.range_m, lay.lane_lengths_m[lane]))
                               for lane in lay.out_lanes] for i, lay in self.layouts.items()}
        self.in_lanes = [lane for lay in self.layouts.values() for lane in lay.in_lanes]
        self.on_lane: dict[str, tuple[str, ...]] = {lane: () for lane in self.in_lanes}
        self.departed: dict[str, int] = {lane: 0 for lane in self.in_lanes}

    def each_second(self) -> None:
        ids = libsumo.lane.getLastStepVehicleIDs
        now = {lane: ids(lane) for lane in self.in_lanes}
        present = set().union(*now.values())
        for lane, before in self.on_lane.items():
            self.departed[lane] = sum(1 for v in before if v not in present)
        self.on_lane = now

    def _piece(self, lane: str, start: float, end: float) -> tuple[int, int, float]:
        vehicle = libsumo.vehicle
        n = halted = 0
        speed = 0.0
        for v in libsumo.lane.getLastStepVehicleIDs(lane):
            front = vehicle.getLanePosition(v)
            if front > start and front - vehicle.getLength(v) < end:
                v_mps = vehicle.getSpeed(v)
                n += 1
                halted += v_mps < _HALTING_MPS
                speed += v_mps
        return n, halted, speed

    def _vehicles(self, ident: str) -> int:
        """Read every incoming stretch and outgoing piece of `ident`; the vehicles on them."""
        return sum(self._piece(*piece)[0] for pieces in [*self.pieces[ident], self.out_pieces[ident]]
                   for piece in pieces)

    def read(self, ident: str) -> int:
        [self.departed[lane] for lane in self.layouts[ident].in_lanes]
        return self._vehicles(ident)


class LoopsLanesModel(LanesModel):
    """`LanesModel` with the departures from the stop-line loops."""

    def each_second(self) -> None:
        pass

    def read(self, ident: str) -> int:
        [libsumo.inductionloop.getLastIntervalVehicleNumber(f"stop:{lane}") for lane in self.layouts[ident].in_lanes]
        return self._vehicles(ident)


def write_loops(network, path: Path) -> Path:
    """Only the stop-line induction loops of `write_detectors`."""
    rows = ["<additional>"]
    for layout in network.layouts.values():
        for lane in layout.in_lanes:
            pos = max(0.0, layout.lane_lengths_m[lane] - 0.5)
            rows.append(f'  <inductionLoop id="stop:{lane}" lane="{lane}" pos="{pos:.2f}" period="1" file="NUL"/>')
    path.write_text("\n".join(rows + ["</additional>"]) + "\n")
    return path


class ContextModel(LanesModel):
    """The vehicles near each junction from a context subscription, sorted into stretch pieces."""

    def __init__(self, network):
        super().__init__(network)
        longest = max(max(lay.lane_lengths_m.values()) for lay in self.layouts.values())
        for ident in self.layouts:
            libsumo.junction.subscribeContext(ident, libsumo.constants.CMD_GET_VEHICLE_VARIABLE,
                                              network.config.detectors.range_m + longest, _CTX_VARS)

    def read(self, ident: str) -> int:
        lane_var, pos_var, len_var, speed_var = _CTX_VARS
        by_lane: dict[str, list] = {}
        for values in libsumo.junction.getContextSubscriptionResults(ident).values():
            by_lane.setdefault(values[lane_var], []).append(values)
        total = 0
        for pieces in [*self.pieces[ident], self.out_pieces[ident]]:
            for lane, start, end in pieces:
                for values in by_lane.get(lane, ()):
                    front = values[pos_var]
                    if front > start and front - values[len_var] < end:
                        total += 1
                        values[speed_var] < _HALTING_MPS
        [self.departed[lane] for lane in self.layouts[ident].in_lanes]
        return total


def write_kinds(network, kinds: tuple[str, ...], path: Path) -> Path:
    """The `sumo` model's detectors of the id prefixes in `kinds` (presence zones included), with
    "nojam" in `kinds` their jam detection out of reach."""
    cfg = network.config.detectors
    rows = write_detectors(network, cfg.range_m, path, cfg.presence_m).read_text().splitlines()[1:-1]
    kept = [r for r in rows if any(f'id="{k}' in r for k in kinds if k != "nojam")]
    if "nojam" in kinds:
        kept = [r.replace("/>", _NO_JAMS) for r in kept]
    path.write_text("\n".join(["<additional>", *kept, "</additional>"]) + "\n")
    return path


def run(network, demand, plan, model: str | None, pattern: str | None, reads, seed: int,
        kinds: tuple[str, ...] = ()) -> tuple[float, int]:
    """(simulated s per CPU-s from SUMO's start to its close, vehicles read); `kinds`: the
    bare loop plus those of the `sumo` model's detectors (write_kinds), nothing read."""
    work = Path(tempfile.mkdtemp(prefix="bench-detectors-"))
    routes = write_routes(network, demand, work / "routes.rou.xml")
    additional = [str(static_programs(network, plan, work / "programs.add.xml"))]
    if model == "sumo":
        additional.append(str(write_detectors(network, network.config.detectors.range_m, work / "detectors.add.xml")))
    elif model == "loops+lanes":
        additional.append(str(write_loops(network, work / "loops.add.xml")))
    elif kinds:
        additional.append(str(write_kinds(network, kinds, work / "kinds.add.xml")))
    began = time.process_time()
    libsumo.start([str(SUMO_BIN / "sumo"), "--net-file", str(network.net_file), "--route-files", str(routes),
                   "--additional-files", ",".join(additional), "--step-length", "1", "--begin", "0",
                   "--end", str(demand.duration_s), "--seed", str(seed), "--time-to-teleport", "-1",
                   "--no-step-log", "true", "--no-warnings", "true", "--duration-log.disable", "true",
                   "--collision.action", "warn"])
    reader = ({"sumo": SumoModel, "lanes": LanesModel, "loops+lanes": LoopsLanesModel,
               "context": ContextModel}[model](network) if model else None)
    ids = list(network.layouts)
    seen = 0
    for t in range(1, demand.duration_s + 1):
        libsumo.simulationStep()
        if reader is None:
            continue
        reader.each_second()
        for ident in (ids if pattern == "every_second" else reads.get(t, ())):
            seen += reader.read(ident)
    libsumo.close()
    return demand.duration_s / (time.process_time() - began), seen


def split(args, cfg, network, demand, plan) -> None:
    """--split: the `sumo` model's detectors by kind, each alone in the bare loop, nothing read."""
    cases = {"bare": (), **SPLIT}
    speed = {name: [] for name in cases}
    for k in range(args.repeats):
        for name, kinds in cases.items():
            speed[name].append(run(network, demand, plan, None, None, {}, seed=k, kinds=kinds)[0])
    counts = {name: len(write_kinds(network, kinds, Path(tempfile.mkdtemp()) / "k.add.xml").read_text().splitlines()) - 2
              for name, kinds in SPLIT.items()}
    print(f"{cfg.name}, scenario {args.scenario}, {args.duration} simulated s, {args.repeats} alternating repeats; "
          f"SUMO's detectors by kind, nothing read")
    print(f"{'detectors in the net':<38} {'how many':>8} {'sim-s per CPU-s':>15} {'CPU over bare':>14} "
          f"{'ceiling on core / bare':>23}")
    bare = speed["bare"]
    print(f"{'none (the bare loop)':<38} {0:8d} {statistics.median(bare):15.0f}")
    for name in SPLIT:
        extra = statistics.median(b / a - 1.0 for a, b in zip(speed[name], bare))
        print(f"{name:<38} {counts[name]:8d} {statistics.median(speed[name]):15.0f} {extra * 100:13.1f}% "
              f"{1.0 / (1.0 + extra):23.3f}")
    print(f"(the core's target: >= {CORE_TARGET} of the bare loop; the core runs fixed time's net)")


def main() -> None:
    args, cfg, network, demand, plan = scenario_bench(__doc__, 1200, extra=[(("--split",), {"action": "store_true"})])
    if args.split:
        split(args, cfg, network, demand, plan)
        return
    reads = due_reads(network, demand, plan)
    cases = [(None, None)] + [(m, p) for m in MODELS for p in PATTERNS]
    speed = {case: [] for case in cases}
    seen = {case: 0 for case in cases}
    for k in range(args.repeats):
        for case in cases:
            s, n = run(network, demand, plan, *case, reads, seed=k)
            speed[case].append(s)
            seen[case] += n
    print(f"{cfg.name}, scenario {args.scenario}, {args.duration} simulated s, {args.repeats} alternating repeats; "
          f"decisions pattern: {sum(len(v) for v in reads.values())} reads")
    print(f"{'model':<12} {'pattern':<13} {'sim-s per CPU-s':>15} {'/ bare (paired)':>16} {'vehicles read':>14}")
    bare = speed[None, None]
    for case in cases:
        model, pattern = case
        ratio = statistics.median(a / b for a, b in zip(speed[case], bare))
        print(f"{model or 'bare':<12} {pattern or '':<13} {statistics.median(speed[case]):15.0f} {ratio:16.3f} "
              f"{seen[case] // args.repeats:14d}")
    print(f"(the core's target: >= {CORE_TARGET} of the bare loop)")


if __name__ == "__main__":
    main()
