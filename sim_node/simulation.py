"""The simulation core: one libsumo run of a scenario, stepped one second at a time.

`Simulation` owns libsumo (one per process), a `SignalExecutor` per intersection, the detectors
and the tripinfo metrics. It knows nothing of ROS or of learning: the offline evaluator, the RL
environment and the ROS sim node all drive it through the same three calls:

    frames = sim.observe()                 # DetectorFrames at the current second
    sim.submit(plan)                       # any number of GreenPlans
    frames = sim.advance()                 # one second on; frames at the new second

`frames` is a `Frames` mapping: a frame is built when it is first read (most seconds nobody
reads most of them: offline, only a due decision's frame and, for rl, its neighbours' are), and
`frames.decision_due(id)` answers without building one. Frames belong to their second: reading
one that was not built before the simulation moved on is an error, never a newer frame.

Signals are driven with `setRedYellowGreenState` from the executors, so SUMO never advances a
phase by itself (except in the `actuated` reference mode, where SUMO's own actuated controller
runs the configured phases with the configured yellow and all-red).
"""
from __future__ import annotations

import dataclasses
import shutil
import tempfile
import time
from xml.sax.saxutils import quoteattr
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import libsumo

from msgs_py.messages import DetectorFrame, GreenPlan
from tsc_ros.executor import Decision, SignalExecutor, SignalStart

from .config import ConfigError, NetworkConfig
from .demand import Demand, write_routes
from .invariants import STATE_LOG_COLUMNS
from .metrics import TripMetrics, read_tripinfo
from .network import SUMO_BIN
from .road_network import Network

_EDGE_VARS = (libsumo.constants.LAST_STEP_VEHICLE_NUMBER,
              libsumo.constants.LAST_STEP_VEHICLE_HALTING_NUMBER,
              libsumo.constants.VAR_PENDING_VEHICLES)
_ACTIVE: list["Simulation"] = []
_STEP_WALL_S = [0.0]      # wall s inside SUMO's step, every Simulation of this process together


def process_step_wall_s() -> float:
    """Wall s spent inside SUMO's own step (libsumo.simulationStep) by every Simulation of this
    process so far: the benches take differences of it around a run (`Simulation.step_wall_s` is
    one simulation's)."""
    return _STEP_WALL_S[0]


# The detector reads, as libsumo's SWIG functions themselves: libsumo.lanearea.getX(d) is a Python
# staticmethod around each, a call frame per read, and the core reads about 150 detector values
# per simulated second (a rollout's reward reads every intersection's every second)
_swig = libsumo._libsumo
_AREA_NUMBER = _swig.lanearea_getLastStepVehicleNumber
_AREA_HALTING = _swig.lanearea_getLastStepHaltingNumber
_AREA_SPEED = _swig.lanearea_getLastStepMeanSpeed
_LOOP_PASSED = _swig.inductionloop_getLastIntervalVehicleNumber
_VEHICLE_IDS = _swig.vehicle_getIDList
_VEHICLE_WAITING = _swig.vehicle_getWaitingTime


class GridlockWatch:
    """Whether some vehicle in the network has stood still for `after_s` simulated seconds:
    SUMO's waiting time of a vehicle (seconds at speed < 0.1 m/s since it last moved faster,
    not counting a stop of its route), the criterion SUMO's own `--time-to-teleport` jams a
    vehicle by, only observed instead of teleporting it.

    Per vehicle rather than network-wide (nothing arrives, nothing moves): a spillback that
    locks one junction's approaches while the rest of the network flows is a gridlock too, and a
    network-wide test never sees it while other vehicles keep arriving.

    Cheap: a waiting time grows by at most one second per second, so when the longest waiting
    time is W no vehicle can reach `after_s` before `after_s - W` more seconds; the vehicles are
    read only then, about (duration / after_s) times a run when traffic flows, and no more
    once the first standstill is found (the run is marked; `Simulation.standstills` at its end
    says whether it cleared, and where it did not)."""

    def __init__(self, after_s: float):
        self.after_s = float(after_s)
        self.next_check_s = self.after_s
        self.since_s: float | None = None     # the second the first vehicle found began standing
        self.lane: str | None = None

    def check(self, now_s: float) -> None:
        if self.since_s is not None or now_s < self.next_check_s:
            return
        ids = _VEHICLE_IDS()
        waits = list(map(_VEHICLE_WAITING, ids))
        longest = max(waits, default=0.0)
        if longest >= self.after_s:
            self.since_s = now_s - longest
            self.lane = libsumo.vehicle.getLaneID(ids[waits.index(longest)])
        else:
            self.next_check_s = now_s + max(1.0, self.after_s - longest)


def _stretch(layout, lane: str, range_m: float) -> tuple[tuple[str, float, float], ...]:
    """The (lane, from, to) pieces the detector of incoming `lane` covers (`IntersectionLayout.
    detector_stretch`; a layout without one: the lane's own last `range_m` metres)."""
    pieces = layout.detector_stretch.get(lane)
    if pieces:
        return pieces
    length = layout.lane_lengths_m[lane]
    return ((lane, max(0.0, length - range_m), length),)


def _zone(pieces, zone_m: float) -> tuple[tuple[str, float, float], ...]:
    """The last `zone_m` metres before the stop line of a detector stretch `pieces` (stop-line
    piece first, each ending where the next lane downstream begins)."""
    out, left = [], zone_m
    for piece, start, end in pieces:
        if left <= 0:
            break
        take = min(end - start, left)
        out.append((piece, end - take, end))
        left -= take
    return tuple(out)


def _stretch_ids(layout, lane: str) -> list[str]:
    """SUMO ids of the lane-area detectors of incoming `lane`: `in:<lane>`, then `in:<lane>+k`
    for the k-th upstream piece."""
    n = len(layout.detector_stretch.get(lane) or ((lane,),))
    return [f"in:{lane}"] + [f"in:{lane}+{k}" for k in range(1, n)]


def _zone_detectors(layout, lane: str, range_m: float, presence_m: float) -> list[tuple[str, tuple[str, float, float]]]:
    """The presence-zone detectors of incoming `lane`, (SUMO id, piece): the last `presence_m`
    metres of its stretch, ids as `_stretch_ids` with `zone:` for `in:`."""
    pieces = _zone(_stretch(layout, lane, range_m), presence_m)
    return [("zone:" + d[3:], piece) for d, piece in zip(_stretch_ids(layout, lane), pieces)]


class SumoRefused(ConfigError):
    """SUMO refused the files of a run, at its start or when it loaded more of them mid-run (a
    route naming a vehicle type, stop or edge that no loaded file has): the config's path and
    SUMO's own words, in one line."""


def _close_quietly() -> None:
    try:
        libsumo.close()
    except (libsumo.TraCIException, libsumo.FatalTraCIError):
        pass


@dataclass
class _ActuatedView:
    """What SUMO's own actuated program runs at one intersection, read back every second."""

    greens_s: list[float]                     # the last green it ran, per phase
    phase_index: int = 0
    interval: str = "green"
    green_began_s: float = 0.0


@dataclass
class SimulationOptions:
    seed: int = 0
    start: dict[str, SignalStart] = field(default_factory=dict)  # missing: initial greens, offset 0
    acyclic: frozenset[str] = frozenset()     # intersections run in acyclic mode (MaxPressure)
    actuation: frozenset[str] = frozenset()   # local actuation of the cyclic executors
                                              # (tsc_ros.executor.ACTUATIONS: gap_out, skip,
                                              # presence)
    actuated: bool = False                    # SUMO's own actuated controllers (reference)
    state_log: Path | None = None             # executed signal states, one line per change (flushed
                                              # every simulated second: a killed run leaves what ran)
    approach_truth: bool = False              # subscribe every approach edge (`approach_truth()`):
                                              # training's privileged reward and critic input
    fcd_output: Path | None = None            # SUMO's floating car data (every vehicle every second)


def state_log_header(cfg: NetworkConfig, executors: dict[str, SignalExecutor], actuated: bool,
                     clock_start_s: int | None = None) -> str:
    """The state log's comment lines: what `python -m sim_node.invariants` needs to check it
    without options (the config, and which signals ran acyclic or skipped), the scenario's time
    of day at t = 0 (for the pictures' axes), then the columns."""
    acyclic = [i for i, e in executors.items() if e.acyclic]
    skipping = [i for i, e in executors.items() if e.skipping]
    rows = [("config", str(cfg.path)), ("config_hash", cfg.config_hash),
            ("signals", "sumo_actuated" if actuated else "executor"),
            ("acyclic", ",".join(acyclic)), ("skipping", ",".join(skipping)),
            ("clock_start_s", "" if clock_start_s is None else str(clock_start_s))]
    return "".join(f"# {key}: {value}".rstrip() + "\n" for key, value in rows) + STATE_LOG_COLUMNS + "\n"


DETECTOR_INTERVAL_S = 3600
"""The lane-area detectors' aggregation interval (their output goes to NUL: the core reads only
each second's values). SUMO keeps a record per vehicle that passed a lane-area detector until
its interval ends: with an interval as long as the run (it was 86400 s) those records grow with
the traffic for the whole run (about 2 MB a day on the corridor's 92 detectors, bench/core_memory.py);
an hour bounds them."""


def write_detectors(network: Network, range_m: float, path: Path, presence_m: float | None = None) -> Path:
    """The detectors of every intersection as a SUMO additional file: lane-area detectors over
    each incoming lane's stretch (`_stretch`) and the first `range_m` metres of each outgoing
    lane, and a 1-s induction loop at each stop line; with `presence_m`, also lane-area
    detectors `zone:<lane>[+k]` over the last `presence_m` metres of each incoming stretch (the
    stop-bar presence zones of local actuation `presence`)."""
    rows = ["<additional>"]
    for layout in network.layouts.values():
        for lane in layout.in_lanes:
            length = layout.lane_lengths_m[lane]
            areas = list(zip(_stretch_ids(layout, lane), _stretch(layout, lane, range_m)))
            if presence_m is not None:
                areas += _zone_detectors(layout, lane, range_m, presence_m)
            for det, (piece, start, end) in areas:
                rows.append(f'  <laneAreaDetector id={quoteattr(det)} lane={quoteattr(piece)} pos="{start:.2f}" '
                            f'endPos="{end:.2f}" period="{DETECTOR_INTERVAL_S}" file="NUL" speedThreshold="0.1"/>')
            rows.append(f'  <inductionLoop id={quoteattr("stop:" + lane)} lane={quoteattr(lane)} '
                        f'pos="{max(0.0, length - 0.5):.2f}" period="1" file="NUL"/>')
        for lane in layout.out_lanes:
            length = layout.lane_lengths_m[lane]
            rows.append(f'  <laneAreaDetector id={quoteattr("out:" + lane)} lane={quoteattr(lane)} pos="0" '
                        f'endPos="{min(range_m, length):.2f}" period="{DETECTOR_INTERVAL_S}" file="NUL" '
                        'speedThreshold="0.1"/>')
    rows.append("</additional>")
    path.write_text("\n".join(rows) + "\n")
    return path


class Readings(NamedTuple):
    """One second's readings of an intersection's incoming detectors (`Simulation.readings`), as
    its DetectorFrame carries them, in `IntersectionLayout.in_lanes` order (departures: one per
    stop-line loop)."""
    counts: tuple[int, ...]
    halting: tuple[int, ...]
    speeds_mps: tuple[float, ...]
    departures: tuple[int, ...]


class Frames(Mapping[str, DetectorFrame]):
    """The detector frames of one simulated second, by intersection, each built on first read."""

    __slots__ = ("_sim", "stamp_s", "_built")

    def __init__(self, sim: "Simulation"):
        self._sim, self.stamp_s = sim, sim.now_s
        self._built: dict[str, DetectorFrame] = {}

    def __getitem__(self, ident: str) -> DetectorFrame:
        frame = self._built.get(ident)
        if frame is None:
            sim = self._sim
            if ident not in sim.executors:
                raise KeyError(ident)
            if sim.now_s != self.stamp_s or sim._closed:
                raise RuntimeError(f"the frame of {ident} at t = {self.stamp_s:g} s was not read before "
                                   f"the simulation moved on (t = {sim.now_s:g} s)")
            frame = self._built[ident] = sim._frame(ident)
        return frame

    def __contains__(self, ident) -> bool:
        # every intersection has a frame at every second; Mapping's own would build it to know
        return ident in self._sim.executors

    def __iter__(self) -> Iterator[str]:
        return iter(self._sim.ids)

    def __len__(self) -> int:
        return len(self._sim.ids)

    def decision_due(self, ident: str) -> bool:
        """Whether `ident` has a decision due at this second (no frame is built)."""
        if self._sim.now_s != self.stamp_s:
            raise RuntimeError(f"frames of t = {self.stamp_s:g} s asked after the simulation moved on")
        return self._sim._due_now(ident)


class Simulation:
    def __init__(self, network: Network, demand: Demand, options: SimulationOptions | None = None):
        self.network, self.demand = network, demand
        self.options = options or SimulationOptions()
        cfg: NetworkConfig = network.config
        self.cfg = cfg
        self.duration_s = demand.duration_s
        # `now_s` and every stamp (frames, plans, the state log, /clock) count from the window's
        # begin: SUMO's own clock reads demand.begin_s + now_s
        self.ids = tuple(network.layouts)
        self.executors: dict[str, SignalExecutor] = {}
        for ident, layout in network.layouts.items():
            start = self.options.start.get(ident)
            self.executors[ident] = SignalExecutor(
                layout, greens_s=start.greens_s if start else None, offset_s=start.offset_s if start else 0,
                acyclic=ident in self.options.acyclic,
                actuation=frozenset() if ident in self.options.acyclic else self.options.actuation)
        self._workdir = Path(tempfile.mkdtemp(prefix="tsc-sim-"))
        self._tripinfo = self._workdir / "tripinfo.xml"
        self._teleported = 0
        self._closed = False
        self._metrics: TripMetrics | None = None
        self._start_sumo()

    # -- lifecycle -----------------------------------------------------------------------
    def _sumo_command(self) -> list[str]:
        cfg = self.cfg
        routes = [str(f) for f in getattr(cfg.network, "route_files", ())]
        if cfg.demand.sources:
            routes = [str(write_routes(self.network, self.demand, self._workdir / "routes.rou.xml"))]
        # the user's own first (vehicle types and stops their routes use, their programs), then ours
        additional = [*(str(f) for f in getattr(cfg.network, "additional_files", ())), str(self._write_detectors())]
        if self.options.actuated:
            additional.append(str(self._write_actuated_programs()))
        begin = self.demand.begin_s
        scale = ["--scale", f"{self.demand.scale:g}"] if self.demand.scale != 1.0 else []
        return [str(SUMO_BIN / "sumo"), "--net-file", str(self.network.net_file),
                "--route-files", ",".join(routes), "--additional-files", ",".join(additional),
                "--step-length", "1", "--begin", str(begin), "--end", str(begin + self.duration_s),
                *scale,
                "--seed", str(int(self.options.seed)),
                "--time-to-teleport", str(cfg.simulation.time_to_teleport_s),
                "--tripinfo-output", str(self._tripinfo),
                "--tripinfo-output.write-unfinished", "true",
                "--tripinfo-output.write-undeparted", "true",
                "--no-step-log", "true", "--no-warnings", "true", "--duration-log.disable", "true",
                "--collision.action", "warn",
                *(["--fcd-output", str(self.options.fcd_output)] if self.options.fcd_output else [])]

    def _start_sumo(self) -> None:
        if _ACTIVE:
            raise RuntimeError("libsumo runs one simulation per process: close the other one first")
        try:
            libsumo.start(self._sumo_command())
        except (libsumo.TraCIException, libsumo.FatalTraCIError) as error:
            _close_quietly()
            shutil.rmtree(self._workdir, ignore_errors=True)
            raise SumoRefused(f"{self.cfg.path}: SUMO could not load the run: {error}") from None
        _ACTIVE.append(self)
        self.now_s = 0.0
        self.gridlock = GridlockWatch(self.cfg.simulation.gridlock_s)
        self.step_wall_s = 0.0       # wall s inside SUMO's own step (libsumo.simulationStep) so far
        self._lanearea_ids: dict[str, tuple[list[str], list[str]]] = {}
        for ident, layout in self.network.layouts.items():
            ins = [_stretch_ids(layout, lane) for lane in layout.in_lanes]
            outs = [f"out:{lane}" for lane in layout.out_lanes]
            self._lanearea_ids[ident] = (ins, outs)
            # no subscriptions: SUMO would assemble their results every step; a frame reads its
            # detectors when it is built (a direct read costs about what a subscription read does)
        self._loop_ids = {i: [f"stop:{lane}" for lane in lay.in_lanes] for i, lay in self.network.layouts.items()}
        self._single_ids = {i: [d for d, in ins] if all(len(d) == 1 for d in ins) else None
                            for i, (ins, _) in self._lanearea_ids.items()}
        # presence zones per incoming lane (their pieces), where local actuation `presence` runs
        ranges = self.cfg.detectors.range_m, self.cfg.detectors.presence_m
        self._zone_ids = {i: [[d for d, _ in _zone_detectors(lay, lane, *ranges)] for lane in lay.in_lanes]
                          for i, lay in self.network.layouts.items() if "presence" in self.executors[i].actuation}
        if self.options.approach_truth:
            for layout in self.network.layouts.values():
                for edge in layout.in_edges:
                    libsumo.edge.subscribe(edge, _EDGE_VARS)
        self._state_log = open(self.options.state_log, "w") if self.options.state_log else None
        if self._state_log:
            self._state_log.write(state_log_header(self.cfg, self.executors, self.options.actuated,
                                                   self.demand.clock_start_s))
        self._last_state: dict[str, str] = {}
        self._last_logged: dict[str, tuple[int, str, str]] = {}
        self._decisions: dict[str, Decision] = {}
        self._counts_now: dict[str, list[int]] = {}     # this second's `_in_counts`, by intersection
        self._readings_now: dict[str, Readings] = {}    # this second's `readings`, by intersection
        self._actuated = {i: _ActuatedView([float(g) for g in e.greens_s])
                          for i, e in self.executors.items()} if self.options.actuated else {}
        if not self.options.actuated:
            self._poll()

    @property
    def closed(self) -> bool:
        return self._closed

    def standstills(self, min_s: float) -> dict[str, int]:
        """Vehicles that have stood still (below 0.1 m/s, a planned stop not counted) for `min_s`
        or longer at this second, by the junction they stand before (or in), marked
        ` (unsignalised)` when no signal controls their way through it: with teleporting off a
        jam that does not dissolve stays, and its junction says where it locked (a queue left by
        a gap-out across an unsignalised junction's box, a junction blocked by both its
        streams). Nonzero only for jams: a red does not hold a vehicle `min_s`."""
        out: dict[str, int] = {}
        for vehicle in libsumo.vehicle.getIDList():
            if libsumo.vehicle.getWaitingTime(vehicle) < min_s:
                continue
            lane = libsumo.vehicle.getLaneID(vehicle)
            if lane.startswith(":"):          # on a junction's internal lane ":<junction>_<k>_<m>"
                junction, ahead_m = lane[1:].rsplit("_", 2)[0], 0.0
            else:
                junction = libsumo.edge.getToJunction(libsumo.lane.getEdgeID(lane))
                ahead_m = libsumo.lane.getLength(lane) - libsumo.vehicle.getLanePosition(vehicle)
            signals = libsumo.vehicle.getNextTLS(vehicle)
            if not (signals and signals[0][2] <= ahead_m + 1.0):
                junction += " (unsignalised)"
            out[junction] = out.get(junction, 0) + 1
        return dict(sorted(out.items(), key=lambda jn: (-jn[1], jn[0])))

    def close(self) -> TripMetrics:
        """End the run and return its metrics (idempotent)."""
        if not self._closed:
            # whether the gridlock cleared, and where not: read before SUMO closes, once (only if
            # there was one: no vehicle can stand that long at the end of a run without it)
            standing = self.standstills(self.gridlock.after_s) if self.gridlock.since_s is not None else {}
            self._release(libsumo.close)
            self._metrics = dataclasses.replace(
                read_tripinfo(self._tripinfo, int(self.now_s), self._teleported, self.demand.begin_s,
                              self.demand.clock_s),
                gridlock=self.gridlock.since_s is not None, gridlock_s=self.gridlock.since_s,
                gridlock_lane=self.gridlock.lane, stuck_at_end=sum(standing.values()), stuck_at=standing)
            shutil.rmtree(self._workdir, ignore_errors=True)
        return self._metrics

    def _release(self, close_sumo) -> None:
        """SUMO closed by `close_sumo`, the process free for another simulation, the state log
        ended: what `close` does, and what a run SUMO stopped mid-way gets (no metrics)."""
        self._closed = True
        try:
            close_sumo()
        finally:
            _ACTIVE.remove(self)
            if self._state_log:
                self._state_log.write(f"END {self.now_s:.0f}\n")
                self._state_log.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    @property
    def done(self) -> bool:
        return self.now_s >= self.duration_s

    # -- the per-second protocol ---------------------------------------------------------
    def observe(self) -> "Frames":
        return Frames(self)

    @property
    def decisions_due(self) -> dict[str, Decision]:
        """Decisions owed and not yet answered, by intersection."""
        return {i: d for i, d in self._decisions.items() if self.executors[i].due is d}

    def submit(self, plan: GreenPlan) -> str | None:
        """Hand a plan to its intersection's executor; returns the rejection kind or None."""
        executor = self.executors.get(plan.intersection)
        if executor is None:
            return "wrong_intersection"
        return executor.submit(plan)

    def advance(self, states: Mapping[str, str] | None = None) -> dict[str, DetectorFrame]:
        """One simulated second on. `states`: the signal state of each named signal for this
        second instead of what its executor shows (a replay of a state log, as
        `python -m sim_node.repeatability --forced` runs one); the executors then stand still,
        no decision falls due, and a signal not named keeps the state it showed last."""
        if self._closed:
            raise RuntimeError("the simulation is closed")
        if self.done:
            raise RuntimeError(f"the simulation reached its end ({self.duration_s} s)")
        if states is not None:
            for ident, state in states.items():
                if state != self._last_state.get(ident):
                    libsumo.trafficlight.setRedYellowGreenState(ident, state)
                    self._last_state[ident] = state
        elif self.options.actuated:
            self._read_actuated()
        else:
            self._apply_states()
        began = time.perf_counter()
        try:
            libsumo.simulationStep()
        except (libsumo.TraCIException, libsumo.FatalTraCIError) as error:
            self._release(_close_quietly)
            shutil.rmtree(self._workdir, ignore_errors=True)
            raise SumoRefused(f"{self.cfg.path}: SUMO stopped the run at t = {self.now_s + 1:g} s "
                              f"(simulated s from the window's begin): {error}") from None
        took = time.perf_counter() - began
        self.step_wall_s += took
        _STEP_WALL_S[0] += took
        self.now_s += 1.0
        self._counts_now, self._readings_now = {}, {}
        self._teleported += libsumo.simulation.getStartingTeleportNumber()
        self.gridlock.check(self.now_s)
        if not self.options.actuated and states is None:
            self._poll()
        return Frames(self)

    def _apply_states(self) -> None:
        changed = False
        for ident, executor in self.executors.items():
            state = executor.tick()
            if state != self._last_state.get(ident):
                libsumo.trafficlight.setRedYellowGreenState(ident, state)
                self._last_state[ident] = state
            # a change of interval is logged even when the state stays: an intergreen in which
            # nothing ends shows the green it follows, yet runs its whole length
            shown = (executor.phase_index, executor.interval, state)
            if self._state_log and shown != self._last_logged.get(ident):
                self._last_logged[ident] = shown
                changed = True
                self._state_log.write(f"{self.now_s:.0f} {ident} {executor.phase_index} "
                                      f"{executor.interval} {executor.greens_s[executor.phase_index]} {state}\n")
        if changed and self._state_log:
            self._state_log.flush()      # whole lines, once a second: a killed run leaves what ran

    def _poll(self) -> None:
        for ident, executor in self.executors.items():
            # the detectors are read for the calls only at the seconds the executor reads them
            calls = executor.layout.phase_calls(self._in_counts(ident)) if executor.needs_calls else None
            hold = self._hold(ident) if executor.needs_hold else None
            decision = executor.poll(self.now_s, calls, hold)
            if decision is not None:
                self._decisions[ident] = decision

    def approach_truth(self) -> dict[str, tuple[tuple[int, ...], tuple[int, ...], tuple[int, ...]]]:
        """Ground truth no detector gives (needs `SimulationOptions.approach_truth`): per
        intersection and incoming edge (`IntersectionLayout.in_edges` order), the vehicles on the
        whole edge, those of them halting, and the vehicles waiting to be inserted on it (the
        entry backlog), as (vehicles, halting, pending) tuples. Training only: the reward and
        the critic may see it, a deployed actor never does."""
        if not self.options.approach_truth:
            raise RuntimeError("approach_truth() needs SimulationOptions(approach_truth=True)")
        edges = libsumo.edge.getAllSubscriptionResults()
        n_var, h_var, p_var = _EDGE_VARS
        out = {}
        for ident, layout in self.network.layouts.items():
            values = [edges[e] for e in layout.in_edges]
            out[ident] = (tuple([int(v[n_var]) for v in values]), tuple([int(v[h_var]) for v in values]),
                          tuple([len(v[p_var]) for v in values]))
        return out

    # -- detectors -----------------------------------------------------------------------
    def _write_detectors(self) -> Path:
        presence = self.cfg.detectors.presence_m if "presence" in self.options.actuation else None
        return write_detectors(self.network, self.cfg.detectors.range_m, self._workdir / "detectors.add.xml", presence)

    def _due_now(self, ident: str) -> bool:
        due = self.executors[ident].due
        return not self.options.actuated and due is not None and due.stamp_s == self.now_s

    def _in_counts(self, ident: str) -> list[int]:
        """Vehicles within detector range per incoming lane of `ident` (a frame's `counts`), read
        once per simulated second (local actuation's calls and the frame share the reading)."""
        counts = self._counts_now.get(ident)
        if counts is None:
            number = _AREA_NUMBER
            singles = self._single_ids[ident]
            if singles is not None:
                counts = list(map(number, singles))
            else:
                counts = [sum(number(d) for d in dets) for dets in self._lanearea_ids[ident][0]]
            self._counts_now[ident] = counts
        return counts

    def _hold(self, ident: str) -> bool:
        """Whether the current green of `ident` is held under presence gap-out: a vehicle in the
        presence zone of a lane its phase serves, or halting within detector range on one."""
        executor = self.executors[ident]
        zones, stretches = self._zone_ids[ident], self._lanearea_ids[ident][0]
        for i in executor.layout.served_in_lanes(executor.phase_index):
            if any(_AREA_NUMBER(d) for d in zones[i]):
                return True
            if any(_AREA_HALTING(d) for d in stretches[i]):
                return True
        return False

    def readings(self, ident: str) -> "Readings":
        """What the incoming detectors of `ident` read at this second: a frame's counts, halting,
        speeds_mps and departures, without the frame (the training reward reads them every second;
        a frame is built only when something reads it). Read once per simulated second: the
        training reward and a frame of the same second share the reading."""
        cached = self._readings_now.get(ident)
        if cached is not None:
            return cached
        number, halted, speed_of = _AREA_NUMBER, _AREA_HALTING, _AREA_SPEED
        singles = self._single_ids[ident]
        if singles is not None:          # one detector per lane (the common case), read in bulk
            counts = self._in_counts(ident)
            halting = tuple(map(halted, singles))
            # SUMO: -1 empty, NaN on a sub-metre piece (neither passes >= 0)
            speeds = [(v if (v := speed_of(d)) >= 0.0 else 0.0) if n else 0.0 for d, n in zip(singles, counts)]
        else:
            counts, halting, speeds = [], [], []
            for dets in self._lanearea_ids[ident][0]:   # a stretch of lanes: sums, and the mean speed over its vehicles
                ns = [number(d) for d in dets]
                counts.append(sum(ns))
                halting.append(sum(halted(d) for d in dets))
                timed = [(speed_of(d), k) for d, k in zip(dets, ns) if k]
                timed = [(x, k) for x, k in timed if x >= 0.0]
                weight = sum(k for _, k in timed)
                speeds.append(sum(x * k for x, k in timed) / weight if weight else 0.0)
        passed = _LOOP_PASSED
        readings = self._readings_now[ident] = Readings(
            tuple(counts), tuple(halting), tuple(speeds), tuple(map(passed, self._loop_ids[ident])))
        return readings

    def _frame(self, ident: str) -> DetectorFrame:
        """The DetectorFrame of `ident` at this second, read from its detectors."""
        number = _AREA_NUMBER
        executor = self.executors[ident]
        outs = self._lanearea_ids[ident][1]
        layout = executor.layout
        counts, halting, speeds, departures = self.readings(ident)
        if self.options.actuated:
            view = self._actuated[ident]
            phase, interval, elapsed = view.phase_index, view.interval, self.now_s - view.green_began_s
            next_phase, green_s = (phase + 1) % len(layout.phases), tuple(view.greens_s)
        else:
            phase, interval, elapsed = executor.phase_index, executor.interval, float(executor.elapsed_s)
            next_phase, green_s = executor.next_phase_index, tuple([float(g) for g in executor.greens_s])
        return DetectorFrame.unchecked(      # the checks of the constructor hold by construction
            intersection=ident, stamp_s=self.now_s, phase_index=phase,
            interval=interval, elapsed_s=elapsed, decision_due=self._due_now(ident),
            decision_id=executor.decision_id, next_phase_index=next_phase,
            green_s=green_s,
            lane_ids=layout.in_lanes, counts=counts, halting=halting,
            speeds_mps=speeds, departures=departures,
            out_lane_ids=layout.out_lanes, out_counts=tuple([number(det) for det in outs]))

    # -- SUMO's actuated reference -------------------------------------------------------
    def _read_actuated(self) -> None:
        """Before a step: the phase SUMO's actuated program runs during it (each green, then its
        intergreen steps, as `_write_actuated_programs` wrote them), so the frame after the step
        reports it as the executor's frames report theirs; no decision is ever due."""
        for ident, view in self._actuated.items():
            k, interval = self._actuated_steps[ident][libsumo.trafficlight.getPhase(ident)]
            if interval == "green" and (view.phase_index != k or view.interval != "green"):
                view.green_began_s = self.now_s            # this step is the green's first second
            elif interval != "green" and view.interval == "green":
                view.greens_s[k] = self.now_s - view.green_began_s    # the green SUMO just ended
            view.phase_index, view.interval = k, interval

    def _write_actuated_programs(self) -> Path:
        """SUMO's actuated program per intersection: each phase's green within [gmin, gmax],
        extended by the gaps of its own detectors, then the phase's intergreen steps."""
        rows = ["<additional>"]
        self._actuated_steps: dict[str, list[tuple[int, str]]] = {}
        for ident, layout in self.network.layouts.items():
            steps = self._actuated_steps[ident] = []
            rows.append(f'  <tlLogic id={quoteattr(ident)} type="actuated" programID="tsc_actuated" offset="0">')
            rows.append('    <param key="detector-gap" value="2.0"/>')
            rows.append('    <param key="max-gap" value="3.0"/>')
            for k, phase in enumerate(layout.phases):
                rows.append(f'    <phase duration="{phase.initial_green_s}" minDur="{phase.min_green_s}" '
                            f'maxDur="{phase.max_green_s}" state="{phase.green_state}"/>')
                steps.append((k, "green"))
                for step in phase.transition:
                    rows.append(f'    <phase duration="{step.duration_s}" state="{step.state}"/>')
                    steps.append((k, step.interval))
            rows.append("  </tlLogic>")
        rows.append("</additional>")
        path = self._workdir / "actuated.add.xml"
        path.write_text("\n".join(rows) + "\n")
        return path
