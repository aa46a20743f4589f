"""The corridor configuration: YAML in, typed frozen dataclasses out.

Every key is known: an unknown key, a missing required key or a bad value raises one
`ConfigError` naming the file, the key path and the value, before anything is built or started.
A bare file name that does not exist in the working directory (e.g. `corridor.yaml`) resolves
to the copy shipped in the repository's `params/` folder.

Two kinds of network share one schema (`network.kind`):
- `generated`: an east-west arterial built by netconvert from the `intersections` list;
- `sumo`: the user's own `.net.xml` plus route files (or a `.sumocfg` naming them and the
  simulated window); phases come from the net's TLS programs, and every traffic light of the net
  whose program has 2 or more green phases is an intersection unless `intersections` lists some
  (the others run their own programs: `NetworkConfig.uncontrolled`).

A route-file net needs no `demand:` block: its one scenario, `routes`, is the window
`simulation.begin_s`..`end_s` (or the `.sumocfg`'s) of the user's own traffic.
"""
from __future__ import annotations

import gzip
import hashlib
import math
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, NamedTuple

import yaml

from msgs_py.names import ros_name
from tsc_ros.baselines import MAXPRESSURE_QUEUES, MaxPressureSpec
from tsc_ros.errors import ConfigError
from tsc_ros.shipped import PARAMS_DIR

SHIPPED_POLICIES_DIR = PARAMS_DIR / "policies"
DEFAULT_POLICY_DIR = SHIPPED_POLICIES_DIR / "corridor_mappo_scratch"    # the shipped corridor policy
APPROACHES = ("N", "E", "S", "W")
OPPOSITE = {"N": "S", "S": "N", "E": "W", "W": "E"}     # the approach facing each
TURNS = ("L", "T", "R")
ROUTES_SCENARIO = "routes"      # the one scenario of a net whose traffic comes from route files


# --------------------------------------------------------------------------------------------
# dataclasses
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PhaseSpec:
    """One green phase of a cyclic plan. `movements` are tokens `<approach>.<turn>` such as
    `W.T` (from the west approach, through) or `N.*` (every turn of the north approach); they are
    used for generated networks and ignored for a user's net (its program gives the states)."""

    name: str
    min_green_s: int
    max_green_s: int
    initial_green_s: int
    movements: tuple[str, ...] = ()


@dataclass(frozen=True)
class IntersectionSpec:
    """A signalized intersection. `id` is the SUMO junction and traffic-light id."""

    id: str
    phases: tuple[PhaseSpec, ...]
    x_m: float = 0.0
    cross_lanes: int = 1
    cross_length_m: float = 200.0
    neighbours: tuple[str, ...] | None = None  # None: taken from the topology


@dataclass(frozen=True)
class GeneratedNetwork:
    arterial_lanes: int = 3
    arterial_speed_kmh: float = 50.0
    cross_speed_kmh: float = 40.0
    entry_length_m: float = 300.0


@dataclass(frozen=True)
class SumoNetwork:
    net_file: Path
    route_files: tuple[Path, ...] = ()
    sumocfg: Path | None = None          # where net_file, route_files and the window came from
    # loaded before tsc-ros's own (vehicle types, stops, polygons the routes refer to); their
    # traffic-light programs count as the net's (SUMO runs the last one loaded)
    additional_files: tuple[Path, ...] = ()
    # their traffic-light programs, in the order SUMO loads them, each with its file
    additional_programs: tuple[tuple[Path, "TlProgram"], ...] = ()


@dataclass(frozen=True)
class GridNetwork:
    """A rows x cols grid built by `netgenerate --grid` with traffic lights at every inner
    junction (ids A0, A1, ... column letter, row number) and their guessed programs; fringe
    links of `attach_length_m` feed it."""

    rows: int = 5
    cols: int = 5
    spacing_m: float = 200.0
    lanes: int = 2
    attach_length_m: float = 150.0
    speed_kmh: float = 50.0


@dataclass(frozen=True)
class SignalTiming:
    yellow_s: int = 3
    all_red_s: int = 2


@dataclass(frozen=True)
class DetectorSpec:
    range_m: float = 50.0
    # the stop-bar presence zone (local actuation `presence`), <= range_m; out of the repr, so out
    # of config_hash: a policy trained with `presence` records it in its manifest instead
    presence_m: float = field(default=30.0, repr=False)


DAY_S = 86400


@dataclass(frozen=True)
class ScenarioSpec:
    """A one-hour evaluation window of the 24-hour profile (`hour`: that hour's volume, constant
    however long the run), a window of the profile itself (`begin_s`, `duration_s`: the volume
    follows the profile hour by hour, e.g. the whole day), or, for a route-file net, its route
    files' traffic over the simulated window (all None)."""

    name: str
    hour: int | None
    begin_s: int | None = None        # a profile window: its time of day (s after 00:00)
    duration_s: int | None = None     # a profile window: its default length

    @property
    def follows_profile(self) -> bool:
        return self.begin_s is not None


def clock_text(seconds: float, with_seconds: bool = False) -> str:
    """Seconds after 00:00 as HH:MM (24:00 for the end of the day), or HH:MM:SS."""
    if with_seconds:
        whole = int(round(seconds))
        return f"{whole // 3600:02d}:{whole % 3600 // 60:02d}:{whole % 60:02d}"
    minutes = int(round(seconds / 60.0))
    return f"{minutes // 60:02d}:{minutes % 60:02d}"


def parse_clock(text: Any, where: str) -> int:
    """'HH:MM' (00:00 to 23:59) as seconds after 00:00; a ConfigError naming `where` otherwise."""
    parts = text.split(":") if isinstance(text, str) else []
    ok = len(parts) == 2 and all(p.isdigit() and len(p) == 2 for p in parts)
    hours, minutes = (int(parts[0]), int(parts[1])) if ok else (-1, -1)
    if not (0 <= hours <= 23 and 0 <= minutes <= 59):
        raise ConfigError(f"{where} {text!r}: expected a time of day HH:MM from 00:00 to 23:59")
    return hours * 3600 + minutes * 60


@dataclass(frozen=True)
class PlanPeriodSpec:
    """One period of the day of the time-of-day fixed-time plans: from `begin_s` (time of day)
    until the next period's begin (the last one until the first's, the next day)."""

    name: str
    begin_s: int


@dataclass(frozen=True)
class DemandSpec:
    """Entry demand and turning ratios.

    `profile_vph[h]` is the total entering volume (veh/h) in hour h; `sources` gives each entry
    point's share of it (keys `W`, `E` for the arterial ends, `<intersection>.N` / `.S` for the
    cross streets of a generated network, or edge ids of a user's net); `turning[int][approach]`
    maps turns L/T/R to ratios summing to one.
    """

    profile_vph: tuple[float, ...]
    sources: dict[str, float]
    turning: dict[str, dict[str, dict[str, float]]]
    scenarios: dict[str, ScenarioSpec]
    default_turning: dict[str, float] = field(default_factory=lambda: {"L": 0.15, "T": 0.7, "R": 0.15})
    randomization_delta: float = 0.2


@dataclass(frozen=True)
class FixedTimeSpec:
    """Parameters of the fixed-time baseline (Webster cycle and a green wave)."""

    progression_speed_kmh: float = 45.0
    saturation_flow_vphpl: float = 1800.0
    lost_time_per_phase_s: float = 4.0
    permissive_left_pcu: float = 2.0   # a left turn yielding to opposing traffic, in through cars
    right_turn_pcu: float = 1.2
    min_cycle_s: int = 60
    max_cycle_s: int = 150
    # time-of-day plans of `fixed` on a window of the profile (scenario day): each period runs
    # Webster's plan of its busiest profile hour (the periods traffic engineers split a weekday in)
    periods: tuple[PlanPeriodSpec, ...] = (
        PlanPeriodSpec("night", 0), PlanPeriodSpec("am_peak", 6 * 3600), PlanPeriodSpec("midday", 10 * 3600),
        PlanPeriodSpec("pm_peak", 15 * 3600), PlanPeriodSpec("evening", 19 * 3600),
        PlanPeriodSpec("late_evening", 22 * 3600))


@dataclass(frozen=True)
class RewardSpec:
    """Weights of the per-second reward of an intersection (see tsc_ros.observation.reward)."""

    travel_time: float = 1.0     # per vehicle present within detector range
    waiting_time: float = 1.0    # per halting vehicle within range
    speed: float = 0.5           # per unit of count-weighted mean speed / arterial speed limit
    throughput: float = 1.0      # per vehicle crossing a stop line


@dataclass(frozen=True)
class SimulationSpec:
    step_length_s: float = 1.0
    time_to_teleport_s: int = -1
    # a vehicle standing still this long marks the run gridlocked (sim_node.simulation.GridlockWatch)
    gridlock_s: int = 300
    seed: int = 0
    begin_s: int = 0                  # SUMO time of the window's start (route files: their clock)
    end_s: int | None = None          # None: begin_s + the run's duration (default 3600 s)

    @property
    def window_s(self) -> int:
        """The default length of a run: end_s - begin_s, else one hour."""
        return 3600 if self.end_s is None else self.end_s - self.begin_s


@dataclass(frozen=True)
class NetworkConfig:
    path: Path
    name: str
    network: GeneratedNetwork | SumoNetwork | GridNetwork
    intersections: tuple[IntersectionSpec, ...]
    signal: SignalTiming
    detectors: DetectorSpec
    demand: DemandSpec
    fixed_time: FixedTimeSpec
    simulation: SimulationSpec
    reward: RewardSpec
    maxpressure: MaxPressureSpec
    config_hash: str     # of what a trained policy depends on: network, phases, signal, detectors
    text_hash: str       # of the whole file
    signal_given: bool = True   # signal: set in the file (a user's net: instead of its programs' intergreens)
    # a user's net without an `intersections` list: its traffic lights that are not intersections
    # (programs with fewer than 2 green phases), in file order; SUMO runs their own programs
    uncontrolled: tuple[str, ...] = ()
    # a user's net with an `intersections` list: its traffic lights left out of it, in file order;
    # SUMO runs their own programs
    unlisted: tuple[str, ...] = ()

    @property
    def ids(self) -> tuple[str, ...]:
        return tuple(i.id for i in self.intersections)

    @property
    def default_scenario(self) -> str:
        """What a run without --scenario runs: the first configured scenario (`peak` for the
        shipped configs), `routes` for a route-file net."""
        return next(iter(self.demand.scenarios))

    @property
    def route_demand(self) -> bool:
        """The traffic comes from the user's route files, not from demand.sources."""
        return not self.demand.sources

    def scenario(self, name: str | None, where: str = "--scenario") -> str:
        """`name` (None: the default scenario) if the config has it, else a ConfigError."""
        if name is None:
            return self.default_scenario
        if name not in self.demand.scenarios:
            hint = " (a route-file net runs its route files: scenario 'routes')" if self.route_demand else ""
            raise ConfigError(f"{self.path}: {where} {name!r}: not a scenario of this config "
                              f"(have {', '.join(self.demand.scenarios)}){hint}")
        return name

    def window(self, scenario: str, begin: str | int | None = None, duration_s: int | None = None,
               where: tuple[str, str] = ("--begin", "--duration")) -> tuple[int | None, int]:
        """The run's window of `scenario` (checked by `scenario`): (time of day of its begin, or
        None for a scenario that fixes its hour or a route-file net; its length in s). `begin`
        ('HH:MM' or seconds after 00:00) and `duration_s` override a profile window's own; a
        window must end by 24:00, and `begin` is refused for a scenario that fixes its hour.
        `where` names the options (or parameters) in the errors."""
        spec = self.demand.scenarios[scenario]
        if duration_s is not None and duration_s < 1:
            raise ConfigError(f"{where[1]} {duration_s}: out of range (must be >= 1 simulated s)")
        if not spec.follows_profile:
            if begin is not None:
                fixed = (f"fixes its hour ({spec.hour:02d}:00)" if spec.hour is not None
                         else "runs its route files over simulation.begin_s..end_s")
                raise ConfigError(f"{self.path}: {where[0]} {begin}: scenario {scenario!r} {fixed}; "
                                  f"{where[0]} needs a scenario that follows the 24-hour profile "
                                  f"({', '.join(n for n, s in self.demand.scenarios.items() if s.follows_profile) or 'none here'})")
            return None, self.simulation.window_s if duration_s is None else int(duration_s)
        begin_s = spec.begin_s if begin is None else (begin if isinstance(begin, int) else parse_clock(begin, where[0]))
        if duration_s is None:
            duration_s = spec.duration_s if begin is None else DAY_S - begin_s
        if begin_s + duration_s > DAY_S:
            raise ConfigError(f"{self.path}: {where[1]} {duration_s}: the window from {clock_text(begin_s)} "
                              f"would end at {clock_text(begin_s + duration_s)}, past the 24-hour profile "
                              f"(at most {DAY_S - begin_s} s from {clock_text(begin_s)})")
        return begin_s, int(duration_s)

    def intersection(self, ident: str) -> IntersectionSpec:
        for spec in self.intersections:
            if spec.id == ident:
                return spec
        raise KeyError(f"{self.path}: no intersection {ident!r} (have {', '.join(self.ids)})")


# --------------------------------------------------------------------------------------------
# strict reading
# --------------------------------------------------------------------------------------------
class _Section:
    """A mapping read key by key; `done()` rejects keys nobody asked for."""

    def __init__(self, path: Path, where: str, raw: Any):
        self.path, self.where = path, where
        if raw is None:
            raw = {}
        if not isinstance(raw, dict):
            self.fail(where, raw, "must be a mapping")
        self.raw: dict = raw
        self.used: set[str] = set()

    def key(self, name: str) -> str:
        return f"{self.where}.{name}" if self.where else name

    def fail(self, key: str, value: Any, why: str):
        raise ConfigError(f"{self.path}: {key} = {value!r}: {why}")

    def has(self, name: str) -> bool:
        return name in self.raw

    def get(self, name: str, convert: Callable[[str, Any], Any], default: Any = ...):
        self.used.add(name)
        if name not in self.raw:
            if default is ...:
                raise ConfigError(f"{self.path}: {self.key(name)} is required")
            return default
        return convert(self.key(name), self.raw[name])

    def sub(self, name: str, required: bool = False) -> "_Section":
        self.used.add(name)
        if required and name not in self.raw:
            raise ConfigError(f"{self.path}: {self.key(name)} is required")
        return _Section(self.path, self.key(name), self.raw.get(name))

    def done(self) -> None:
        unknown = sorted(set(self.raw) - self.used, key=str)
        if unknown:
            key = unknown[0]
            raise ConfigError(
                f"{self.path}: {self.key(str(key))} = {self.raw[key]!r}: unknown key "
                f"(known here: {', '.join(sorted(self.used)) or 'none'})")

    # value converters ------------------------------------------------------------------
    def number(self, lo: float | None = None, hi: float | None = None, integer: bool = False,
               lo_open: bool = False):
        def convert(key: str, value: Any):
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                self.fail(key, value, "must be a number")
            if not math.isfinite(value):
                self.fail(key, value, "must be finite")
            if integer and value != int(value):
                self.fail(key, value, "must be a whole number of seconds/units")
            if lo is not None and (value <= lo if lo_open else value < lo):
                self.fail(key, value, f"must be {'>' if lo_open else '>='} {lo}")
            if hi is not None and value > hi:
                self.fail(key, value, f"must be <= {hi}")
            return int(value) if integer else float(value)
        return convert

    def text(self, key: str, value: Any) -> str:
        if not isinstance(value, str) or not value.strip():
            self.fail(key, value, "must be a non-empty string")
        return value


def resolve_policy_dir(path: str | Path | None, cfg: "NetworkConfig | None" = None) -> Path:
    """The policy artifact `path` names (None: the shipped corridor policy). With `cfg`, a
    shipped policy of another network is refused saying whose it is and what to pass (what a
    brought net meets first when --policy is left out), before the artifact is loaded."""
    directory = Path(path) if path else DEFAULT_POLICY_DIR
    if cfg is None or directory.resolve().parent != SHIPPED_POLICIES_DIR.resolve():
        return directory
    from tsc_ros.policy import PolicyMismatchError, read_manifest
    trained_for = read_manifest(directory).get("config_hash")
    if trained_for != cfg.config_hash:
        raise PolicyMismatchError(
            directory, "config_hash", cfg.config_hash, trained_for,
            f"a shipped policy, trained for another network (the shipped corridor, params/corridor.yaml), "
            f"not for {cfg.path}; pass --policy DIR with a policy trained for this net "
            f"(python -m trainer.train {cfg.path}{' --turning static' if cfg.route_demand else ''} --out DIR), "
            f"or another --controller (manifest config_hash {trained_for!r}, this network's {cfg.config_hash!r})")
    return directory


def resolve_config_path(path: str | Path) -> Path:
    """`corridor.yaml` given bare and absent from the working directory means the shipped one."""
    candidate = Path(path)
    if candidate.exists():
        return candidate.resolve()
    if candidate.parent == Path(".") and (PARAMS_DIR / candidate.name).exists():
        return (PARAMS_DIR / candidate.name).resolve()
    raise ConfigError(f"{path}: no such file (nor in {PARAMS_DIR})")


def net_content(path: Path) -> bytes:
    """What a SUMO XML file holds, for hashing: its bytes (decompressed when gzipped) without XML
    comments. netconvert, netgenerate and randomTrips open their files with a comment naming when
    they ran, so the same net rebuilt on another day hashes the same (a policy trained for it
    still loads; the benchmark keeps its cells)."""
    data = Path(path).read_bytes()
    if data[:2] == b"\x1f\x8b":
        data = gzip.decompress(data)
    return re.sub(rb"<!--.*?-->", b"", data, flags=re.S)


def load_config(path: str | Path) -> NetworkConfig:
    path = resolve_config_path(path)
    text = path.read_text()
    try:
        raw = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" line {mark.line + 1} column {mark.column + 1}" if mark else ""
        raise ConfigError(f"{path}:{where} malformed YAML: {getattr(exc, 'problem', exc)}") from None
    top = _Section(path, "", raw)
    name = top.get("name", top.text, default=path.stem)
    signal = _read_signal(top.sub("signal"))
    network, window = _read_network(top.sub("network", required=True), path)
    intersections, uncontrolled, unlisted = _read_intersections(top, network)
    names: dict[str, str] = {}
    for spec in intersections:
        other = names.setdefault(ros_name(spec.id), spec.id)
        if other != spec.id:
            raise ConfigError(f"{path}: intersections: ids {other!r} and {spec.id!r} both map to the "
                              f"ROS name {ros_name(spec.id)!r}; rename one traffic light")
    ids = {i.id for i in intersections}
    for spec in intersections:
        for n in spec.neighbours or ():
            if n not in ids:
                raise ConfigError(f"{path}: intersections.{spec.id}.neighbours = {n!r}: not an intersection id")
    detectors = _read_detectors(top.sub("detectors"))
    demand = _read_demand(top.sub("demand", required=not isinstance(network, SumoNetwork)),
                          intersections, network)
    fixed = _read_fixed(top.sub("fixed_time"))
    sim = _read_sim(top.sub("simulation"), window)
    reward = _read_reward(top.sub("reward"))
    maxpressure = _read_maxpressure(top.sub("maxpressure"))
    top.done()
    structure = hashlib.sha256(repr((network if isinstance(network, GeneratedNetwork) else None,
                                     intersections, signal, detectors)).encode())
    signal_given = bool(top.raw.get("signal"))
    if isinstance(network, SumoNetwork):
        structure.update(net_content(network.net_file))
        if network.additional_programs:       # their programs are the net's
            structure.update(repr([program for _, program in network.additional_programs]).encode())
    if not isinstance(network, GeneratedNetwork) and signal_given:
        structure.update(b"signal: configured intergreens")
    return NetworkConfig(path, name, network, intersections, signal, detectors, demand, fixed, sim,
                          reward, maxpressure, structure.hexdigest()[:16], hashlib.sha256(text.encode()).hexdigest()[:16],
                          signal_given, uncontrolled, unlisted)


def _read_reward(s: _Section) -> RewardSpec:
    w = s.number(0, 100)
    out = RewardSpec(travel_time=s.get("travel_time", w, 1.0), waiting_time=s.get("waiting_time", w, 1.0),
                     speed=s.get("speed", w, 0.5), throughput=s.get("throughput", w, 1.0))
    s.done()
    return out


def _read_maxpressure(s: _Section) -> MaxPressureSpec:
    def queue(key, value):
        if value not in MAXPRESSURE_QUEUES:
            s.fail(key, value, f"must be one of {', '.join(MAXPRESSURE_QUEUES)}")
        return value

    out = MaxPressureSpec(queue=s.get("queue", queue, "vehicles"),
                          extension_s=s.get("extension_s", s.number(1, 60, integer=True), 5),
                          max_wait_s=s.get("max_wait_s", s.number(10, 3600, integer=True), 120),
                          exit_full_share=s.get("exit_full_share", s.number(0, 1), 0.9),
                          jam_spacing_m=s.get("jam_spacing_m", s.number(3, 30), 7.5),
                          discharge_headway_s=s.get("discharge_headway_s", s.number(0, 10), 2.0))
    s.done()
    return out


def _read_signal(s: _Section) -> SignalTiming:
    out = SignalTiming(yellow_s=s.get("yellow_s", s.number(1, 10, integer=True), 3),
                       all_red_s=s.get("all_red_s", s.number(0, 10, integer=True), 2))
    s.done()
    return out


def _read_network(s: _Section, cfg_path: Path) -> tuple[GeneratedNetwork | SumoNetwork | GridNetwork,
                                                           tuple[int | None, int | None]]:
    """The network, and the simulated window (begin, end) a `.sumocfg` gives (else Nones)."""
    kind = s.get("kind", s.text, "generated")
    window: tuple[int | None, int | None] = (None, None)
    if kind == "generated":
        out = GeneratedNetwork(
            arterial_lanes=s.get("arterial_lanes", s.number(3, 3, integer=True), 3),
            arterial_speed_kmh=s.get("arterial_speed_kmh", s.number(10, 130), 50.0),
            cross_speed_kmh=s.get("cross_speed_kmh", s.number(10, 130), 40.0),
            entry_length_m=s.get("entry_length_m", s.number(50, 5000), 300.0))
    elif kind == "sumo":
        def existing(key, value, base: Path = cfg_path.parent):
            p = Path(s.text(key, value))
            p = p if p.is_absolute() else (base / p)
            if not p.exists():
                s.fail(key, value, f"no such file ({p})")
            return p.resolve()

        def files(key, value):
            if isinstance(value, str):
                value = [value]
            if not isinstance(value, list):
                s.fail(key, value, "must be a file or a list of files")
            return tuple(existing(f"{key}[{i}]", v) for i, v in enumerate(value))

        sumocfg = s.get("sumocfg", existing, None)
        net_file, route_files, additional = None, (), ()
        if sumocfg is not None:
            net_file, route_files, additional, window = _read_sumocfg(s, sumocfg)
        net_file = s.get("net_file", existing, ... if net_file is None else net_file)
        route_files = s.get("route_files", files, route_files)
        additional = s.get("additional_files", files, additional)
        key, added = s.key("additional_files" if "additional_files" in s.raw else "sumocfg"), []
        for path in additional:
            try:
                programs, _, waut = _read_signals(path)
            except (ET.ParseError, OSError, EOFError) as error:
                s.fail(key, str(path), f"not an XML file SUMO can load: {error}")
            if waut is not None:      # it would take the signals from the executor mid-run
                s.fail(key, str(path), f"defines a WAUT ({waut!r}), switches between traffic-light programs; "
                       "tsc-ros runs the signals itself: remove it")
            added += [(path, program) for program in programs]
        out = SumoNetwork(net_file=net_file, route_files=route_files, sumocfg=sumocfg,
                          additional_files=additional, additional_programs=tuple(added))
    elif kind == "grid":
        out = GridNetwork(rows=s.get("rows", s.number(1, 26, integer=True), 5),
                          cols=s.get("cols", s.number(1, 26, integer=True), 5),
                          spacing_m=s.get("spacing_m", s.number(50, 2000), 200.0),
                          lanes=s.get("lanes", s.number(1, 4, integer=True), 2),
                          attach_length_m=s.get("attach_length_m", s.number(20, 2000), 150.0),
                          speed_kmh=s.get("speed_kmh", s.number(10, 130), 50.0))
    else:
        s.fail(s.key("kind"), kind, "must be 'generated', 'sumo' or 'grid'")
    s.done()
    return out, window


def _read_sumocfg(s: _Section, path: Path) -> tuple[Path, tuple[Path, ...], tuple[Path, ...],
                                                    tuple[int | None, int | None]]:
    """net-file, route-files, additional-files and begin/end of a SUMO configuration file
    (paths relative to it). Options of it that tsc-ros sets itself (step length, outputs) are
    not read."""
    key = s.key("sumocfg")
    try:
        root = ET.parse(path).getroot()
    except (ET.ParseError, OSError) as error:
        s.fail(key, str(path), f"not a SUMO configuration file: {error}")

    def option(name: str) -> str | None:
        for elem in root.iter(name):
            if elem.get("value") is not None:
                return elem.get("value")
        return None

    net = option("net-file")
    if net is None:
        s.fail(key, str(path), "names no <net-file value=...>")
    resolve = lambda v: (Path(v) if Path(v).is_absolute() else path.parent / v).resolve()
    net_file = resolve(net)
    routes = tuple(resolve(v.strip()) for v in (option("route-files") or "").split(",") if v.strip())
    additional = tuple(resolve(v.strip()) for v in (option("additional-files") or "").split(",") if v.strip())
    for f in (net_file, *routes, *additional):
        if not f.exists():
            s.fail(key, str(path), f"names {f.name}, which does not exist ({f})")

    def seconds(name: str) -> int | None:
        v = option(name)
        if v is None:
            return None
        try:
            value = float(v.split(":")[-1]) + sum(float(x) * m for x, m in zip(reversed(v.split(":")[:-1]), (60, 3600, 86400)))
        except ValueError:
            s.fail(key, str(path), f"<{name} value={v!r}> is not a time in seconds")
        if value != int(value):
            s.fail(key, str(path), f"<{name} value={v!r}> must be a whole second")
        return int(value)

    return net_file, routes, additional, (seconds("begin"), seconds("end"))


CLEARANCE_MAX_S = 6     # a program step with greens, no yellow, that only ends movements of the
                        # step before it and lasts at most this long is an intergreen, not a phase


def program_state(state: str) -> str:
    """A program step's signal state with SUMO's other letters as the executor reads them: `s`
    (stop), `o` and `u` (off, red-yellow) as red, `O` (off, no signal) as green."""
    return state.replace("s", "r").replace("o", "r").replace("O", "G").replace("u", "r")


def green_links(state: str) -> set[int]:
    """The link indices a signal state shows green (priority or not)."""
    return {i for i, c in enumerate(state) if c in "Gg"}


def program_green_steps(steps: list[tuple[str, float]], vehicle_links: set[int] | None = None) -> list[int]:
    """The indices of the green phases of a traffic-light program given as its steps' (state,
    duration), states as `program_state` gives them, and the signal indices of its vehicle links
    (None: every index). A step is an intergreen step when it
    - shows yellow;
    - gives no vehicle link green (all red, or pedestrians only: an exclusive pedestrian phase is
      run whole, as part of the intergreen);
    - is a short clearance (no yellow, at most CLEARANCE_MAX_S, its greens a strict subset of the
      step before: it only ends movements);
    - is a leading green (its greens a strict subset of the next step's, which is green and
      lasts at least as long: it starts some of the next phase's movements early, as real
      programs do before a main green or a protected turn), run whole at the end of the
      intergreen before that phase;
    - or is a lagging green (an overlap step: its greens a strict superset of the step before,
      a green phase or a lagging green itself, which lasts longer: it starts movements while
      the phase's own run on, as a lagging left or an overlap in German and US timing plans
      does before the phase's yellow), run whole at the start of the intergreen after that
      phase; a phase's adjustable green is its main step, the overlap runs as programmed;
    every other step is a green phase."""
    n = len(steps)
    greens = [green_links(state) for state, _ in steps]

    def is_green(k: int) -> bool:
        state, duration = steps[k]
        if "y" in state.lower() or not (greens[k] if vehicle_links is None else greens[k] & vehicle_links):
            return False
        return not (duration <= CLEARANCE_MAX_S and greens[k] < greens[(k - 1) % n])

    green = [is_green(k) for k in range(n)]
    lagging = [False] * n
    changed = True
    while changed:          # a leading green before a leading green before a phase: each in turn
        changed = False
        for k in range(n):
            after = (k + 1) % n
            if green[k] and green[after] and greens[k] < greens[after] and steps[k][1] <= steps[after][1]:
                green[k], changed = False, True
    changed = True
    while changed:          # an overlap after an overlap after a phase: each in turn
        changed = False
        for k in range(n):
            before = (k - 1) % n
            if (green[k] and (green[before] or lagging[before]) and greens[before] < greens[k]
                    and steps[k][1] < steps[before][1]):
                green[k], lagging[k], changed = False, True, True
    return [k for k in range(n) if green[k]]


class TlProgram(NamedTuple):
    """One `tlLogic` of a net or additional file, as written: its phases' (state, duration,
    minDur, maxDur), the durations in seconds (None where not given)."""
    id: str
    program_id: str
    offset: str
    type: str
    phases: tuple[tuple[str, float, float | None, float | None], ...]


def _read_signals(path: Path) -> tuple[list[TlProgram], dict[str, set[int]], str | None]:
    """In one pass over a `.net.xml` (or `.gz`) or additional file: its road traffic-light
    programs in file order (rail signals and crossings are no intersections), per traffic light
    the signal indices of its vehicle links (connections between two edges' lanes; a pedestrian
    crossing's comes from a walking area, an internal lane), and the id of its first WAUT (a
    switch between programs; None if none). Read without SUMO."""
    def seconds(value: str | None) -> float | None:
        return None if value is None else float(value)

    programs, vehicle, waut = [], {}, None
    opener = gzip.open if path.suffix == ".gz" else open
    with opener(path, "rb") as handle:
        for _, elem in ET.iterparse(handle, events=("end",)):
            if elem.tag == "tlLogic" and elem.get("id") and not elem.get("type", "").startswith("rail"):
                programs.append(TlProgram(elem.get("id"), elem.get("programID", "0"), elem.get("offset", "0"),
                                          elem.get("type", "static"),
                                          tuple((p.get("state", ""), float(p.get("duration", 0)),
                                                 seconds(p.get("minDur")), seconds(p.get("maxDur")))
                                                for p in elem.iter("phase"))))
            elif elem.tag == "connection" and elem.get("tl") and not elem.get("from", ":").startswith(":"):
                try:
                    vehicle.setdefault(elem.get("tl"), set()).add(int(elem.get("linkIndex", "-1")))
                except ValueError:
                    pass        # SUMO refuses such a net itself, saying why
            elif elem.tag.upper() == "WAUT" and waut is None:
                waut = elem.get("id", "")
            if elem.tag not in ("phase", "param"):
                elem.clear()
    return programs, vehicle, waut


def net_signals(network: SumoNetwork) -> tuple[dict[str, list[tuple[str, float]]], dict[str, set[int]]]:
    """The road traffic lights a user's net defines programs for, in file order, each with the
    steps (state as `program_state` gives it, duration) of the program SUMO runs: the last one
    of the net and then of its additional files, in the order SUMO loads them; and each one's
    vehicle link indices (`_read_signals`)."""
    in_net, vehicle, _ = _read_signals(network.net_file)
    programs: dict[str, list[tuple[str, float]]] = {}
    for program in [*in_net, *(program for _, program in network.additional_programs)]:
        programs[program.id] = [(program_state(state), duration) for state, duration, _, _ in program.phases]
    return programs, vehicle


def uncontrolled_note(cfg: "NetworkConfig") -> str | None:
    """The line the command-line tools print when the net has traffic lights that are not
    intersections (`NetworkConfig.uncontrolled`), else None."""
    def shown(ids: tuple[str, ...]) -> str:
        return ", ".join(ids[:12]) + (f", ... ({len(ids)} in all)" if len(ids) > 12 else "")

    if cfg.uncontrolled:
        return (f"{cfg.path.name}: {len(cfg.uncontrolled)} of the net's traffic lights run their own programs, "
                f"uncontrolled (fewer than 2 green phases: no green to choose): {shown(cfg.uncontrolled)}")
    if cfg.unlisted:
        return (f"{cfg.path.name}: {len(cfg.unlisted)} of the net's traffic lights are not listed under "
                f"intersections and run their own programs, uncontrolled: {shown(cfg.unlisted)}")
    return None


def _read_phase(s: _Section, default_gmin: int, default_gmax: int) -> PhaseSpec:
    gmin = s.get("min_green_s", s.number(1, 600, integer=True), default_gmin)
    gmax = s.get("max_green_s", s.number(1, 600, integer=True), default_gmax)
    if gmin > gmax:
        s.fail(s.key("min_green_s"), gmin, f"is greater than max_green_s = {gmax}")
    initial = s.get("initial_green_s", s.number(1, 600, integer=True), gmin)
    if not gmin <= initial <= gmax:
        s.fail(s.key("initial_green_s"), initial, f"must lie in [min_green_s, max_green_s] = [{gmin}, {gmax}]")

    def movements(key, value):
        if not isinstance(value, list) or not value:
            s.fail(key, value, "must be a non-empty list like [W.T, W.R]")
        for token in value:
            parts = str(token).split(".")
            if len(parts) != 2 or parts[0] not in APPROACHES or parts[1] not in (*TURNS, "*"):
                s.fail(key, token, "a movement is <N|E|S|W>.<L|T|R|*>")
        return tuple(str(t) for t in value)

    out = PhaseSpec(name=s.get("name", s.text, ""), min_green_s=gmin, max_green_s=gmax,
                    initial_green_s=initial, movements=s.get("movements", movements, ()))
    s.done()
    return out


def _read_intersections(top: _Section, network) -> tuple[tuple[IntersectionSpec, ...], tuple[str, ...], tuple[str, ...]]:
    """The intersections, the traffic lights of a user's net that are not among them when the
    config lists none (`NetworkConfig.uncontrolled`), and those it leaves out of its list
    (`NetworkConfig.unlisted`)."""
    plans_section = top.sub("phase_plans")
    plans_raw = plans_section.raw
    plans_section.used.update(plans_raw)
    defaults = top.sub("signal_defaults")
    gmin = defaults.get("min_green_s", defaults.number(1, 600, integer=True), 10)
    gmax = defaults.get("max_green_s", defaults.number(1, 600, integer=True), 60)
    defaults.done()
    top.used.add("intersections")
    raw = top.raw.get("intersections")
    if raw is None and isinstance(network, GridNetwork):     # every junction of the grid
        raw = [{"id": f"{chr(ord('A') + c)}{r}"} for c in range(network.cols) for r in range(network.rows)]
    uncontrolled: list[str] = []
    listed = raw is not None
    if raw is None and isinstance(network, SumoNetwork):
        # every traffic light of the net whose program has a green to choose: one with a single
        # green phase (a signal at a crossing of one road, a guessed one at a bend) runs its own
        programs, vehicle = net_signals(network)
        chosen = [ident for ident, steps in programs.items()
                  if len(program_green_steps(steps, vehicle.get(ident, set()))) >= 2]
        raw, kept = [{"id": ident} for ident in chosen], set(chosen)
        uncontrolled = [ident for ident in programs if ident not in kept]
        if not programs:
            top.fail("network.net_file", str(network.net_file), "the net has no traffic light")
        if not raw:
            top.fail("network.net_file", str(network.net_file),
                     f"none of the net's {len(programs)} traffic lights has a program with 2 or more green phases")
    if not isinstance(raw, list) or not raw:
        top.fail("intersections", raw, "must be a non-empty list")
    out, seen = [], set()
    for index, item in enumerate(raw):
        s = _Section(top.path, f"intersections[{index}]", item)
        ident = s.get("id", s.text)
        if ident in seen:
            s.fail(s.key("id"), ident, "duplicate intersection id")
        seen.add(ident)
        plan_name = s.get("phase_plan", s.text, None)
        if plan_name is not None:
            if plan_name not in plans_raw:
                s.fail(s.key("phase_plan"), plan_name, f"no such plan under phase_plans (have {', '.join(plans_raw)})")
            phase_items, phase_where = plans_raw[plan_name], f"phase_plans.{plan_name}"
        else:
            phase_items, phase_where = s.raw.get("phases"), f"{s.where}.phases"
        s.used.add("phases")
        phases: tuple[PhaseSpec, ...] = ()
        if phase_items is not None:
            if not isinstance(phase_items, list) or not phase_items:
                s.fail(phase_where, phase_items, "must be a non-empty list of phases")
            phases = tuple(_read_phase(_Section(top.path, f"{phase_where}[{k}]", p), gmin, gmax)
                           for k, p in enumerate(phase_items))
        elif isinstance(network, GeneratedNetwork):
            s.fail(s.key("phase_plan"), None, "a generated network needs phase_plan or phases")

        def names(key, value):
            if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
                s.fail(key, value, "must be a list of intersection ids")
            return tuple(value)

        def lanes(key, value):
            return s.number(1, 2, integer=True)(key, value)

        out.append(IntersectionSpec(
            id=ident, phases=phases,
            x_m=s.get("x_m", s.number(), 0.0),
            cross_lanes=s.get("cross_lanes", lanes, 1),
            cross_length_m=s.get("cross_length_m", s.number(30, 5000), 200.0),
            neighbours=s.get("neighbours", names, None)))
        if isinstance(network, GeneratedNetwork):
            for k, phase in enumerate(phases):
                if not phase.movements:
                    raise ConfigError(f"{top.path}: {phase_where}[{k}].movements is required for a generated network")
        s.done()
    if isinstance(network, GeneratedNetwork):
        xs = [i.x_m for i in out]
        if any(b - a < 50 for a, b in zip(xs, xs[1:])):
            top.fail("intersections[*].x_m", xs, "must increase from west to east, at least 50 m apart")
    unlisted: tuple[str, ...] = ()
    if listed and isinstance(network, SumoNetwork):
        unlisted = tuple(ident for ident in net_signals(network)[0] if ident not in seen)
    return tuple(out), tuple(uncontrolled), unlisted


def _read_detectors(s: _Section) -> DetectorSpec:
    range_m = s.get("range_m", s.number(5, 1000), 50.0)
    presence_m = s.get("presence_m", s.number(1, 1000), min(30.0, range_m))
    if presence_m > range_m:
        s.fail(s.key("presence_m"), presence_m, f"must not exceed range_m ({range_m:g})")
    out = DetectorSpec(range_m=range_m, presence_m=presence_m)
    s.done()
    return out


def _ratios(s: _Section, key: str, value: Any, allowed: tuple[str, ...]) -> dict[str, float]:
    if not isinstance(value, dict) or not value:
        s.fail(key, value, f"must map turns ({'/'.join(allowed)}) to ratios")
    out = {}
    for turn, ratio in value.items():
        if turn not in allowed:
            s.fail(f"{key}.{turn}", ratio, f"unknown turn (use {'/'.join(allowed)})")
        out[turn] = s.number(0, 1)(f"{key}.{turn}", ratio)
    total = sum(out.values())
    if abs(total - 1.0) > 1e-6:
        s.fail(key, value, f"turning ratios must sum to 1 (they sum to {total:.6g})")
    return out


def _read_demand(s: _Section, intersections, network) -> DemandSpec:
    def profile(key, value):
        if not isinstance(value, list) or len(value) != 24:
            s.fail(key, value, "must list 24 hourly volumes (veh/h)")
        return tuple(s.number(0, 100000)(f"{key}[{h}]", v) for h, v in enumerate(value))

    def shares(key, value):
        if value == "fringe" and not generated:    # every edge entering from a dead end
            return {"fringe": 1.0}
        if not isinstance(value, dict) or not value:
            s.fail(key, value, "must map entry points to shares of the entering volume")
        out = {str(k): s.number(0, lo_open=True)(f"{key}.{k}", v) for k, v in value.items()}
        total = sum(out.values())
        return {k: v / total for k, v in out.items()}

    ids = {i.id for i in intersections}

    def turning(key, value):
        if value is None:
            return {}
        if not isinstance(value, dict):
            s.fail(key, value, "must map intersection ids to approaches to turn ratios")
        out = {}
        for ident, approaches in value.items():
            if ident not in ids:
                s.fail(f"{key}.{ident}", approaches, "not an intersection id")
            if not isinstance(approaches, dict):
                s.fail(f"{key}.{ident}", approaches, "must map approaches (N/E/S/W) to turn ratios")
            out[ident] = {}
            for approach, ratios in approaches.items():
                if approach not in APPROACHES:
                    s.fail(f"{key}.{ident}.{approach}", ratios, "unknown approach (use N/E/S/W)")
                out[ident][approach] = _ratios(s, f"{key}.{ident}.{approach}", ratios, TURNS)
        return out

    def scenarios(key, value):
        if not isinstance(value, dict) or not value:
            s.fail(key, value, "must map scenario names to {hour: H} or {begin: HH:MM, duration_s: S}")
        out = {}
        for name, spec in value.items():
            sec = _Section(s.path, f"{key}.{name}", spec)
            if sec.has("hour") or not (sec.has("begin") or sec.has("duration_s")):
                out[name] = ScenarioSpec(name=str(name), hour=sec.get("hour", sec.number(0, 23, integer=True)))
            else:       # a window of the profile
                begin = sec.get("begin", lambda k, v: parse_clock(v, f"{s.path}: {k} ="), 0)
                duration = sec.get("duration_s", sec.number(1, DAY_S - begin, integer=True), DAY_S - begin)
                out[name] = ScenarioSpec(name=str(name), hour=None, begin_s=begin, duration_s=duration)
            sec.done()
        return out

    generated = isinstance(network, GeneratedNetwork)
    required = ... if generated else None
    prof = s.get("profile_vph", profile, required)
    if not generated and s.has("sources") and not s.has("profile_vph"):
        raise ConfigError(f"{s.path}: demand.profile_vph is required with demand.sources")
    out = DemandSpec(
        profile_vph=prof or (),
        sources=s.get("sources", shares, required) or {},
        turning=s.get("turning", turning, {}),
        scenarios=s.get("scenarios", scenarios,
                        {"peak": ScenarioSpec("peak", 9), "offpeak": ScenarioSpec("offpeak", 21),
                         "day": ScenarioSpec("day", None, 0, DAY_S)}
                        if generated or s.has("sources") else {ROUTES_SCENARIO: ScenarioSpec(ROUTES_SCENARIO, None)}),
        default_turning=s.get("default_turning", lambda k, v: _ratios(s, k, v, TURNS),
                              {"L": 0.15, "T": 0.7, "R": 0.15}),
        randomization_delta=s.get("randomization_delta", s.number(0, 1), 0.2))
    s.done()
    if not out.sources and s.has("scenarios"):
        s.fail(s.key("scenarios"), s.raw["scenarios"], "needs demand.sources: a route-file net's one "
               f"scenario is {ROUTES_SCENARIO!r}, its window simulation.begin_s..end_s")
    if isinstance(network, SumoNetwork) and not out.sources and not network.route_files:
        raise ConfigError(f"{s.path}: network.route_files (or a network.sumocfg naming them) or "
                          "demand.sources is required: nothing would drive on the net")
    if isinstance(network, SumoNetwork) and out.sources and network.route_files:
        s.fail(s.key("sources"), s.raw["sources"], "network.route_files already give the traffic: "
               "use demand.sources or route files, not both")
    if generated:
        valid = {"W", "E"} | {f"{i}.{side}" for i in ids for side in ("N", "S")}
        for src in out.sources:
            if src not in valid:
                raise ConfigError(f"{s.path}: demand.sources.{src}: unknown entry point "
                                  f"(use W, E or <intersection>.N/.S)")
    return out


def _read_fixed(s: _Section) -> FixedTimeSpec:
    def _periods(key: str, value: Any) -> tuple[PlanPeriodSpec, ...]:
        """fixed_time.periods: {name: HH:MM, ...}, the begin of each period of the day."""
        if not isinstance(value, dict) or not value:
            s.fail(key, value, "must map period names to their begin (HH:MM)")
        out = sorted((PlanPeriodSpec(str(name), parse_clock(begin, f"{s.path}: {key}.{name} ="))
                      for name, begin in value.items()), key=lambda p: p.begin_s)
        for a, b in zip(out, out[1:]):
            if a.begin_s == b.begin_s:
                s.fail(key, value, f"periods {a.name!r} and {b.name!r} both begin at {clock_text(a.begin_s)}")
        return tuple(out)

    out = FixedTimeSpec(
        progression_speed_kmh=s.get("progression_speed_kmh", s.number(5, 130), 45.0),
        saturation_flow_vphpl=s.get("saturation_flow_vphpl", s.number(300, 3000), 1800.0),
        lost_time_per_phase_s=s.get("lost_time_per_phase_s", s.number(0, 20), 4.0),
        permissive_left_pcu=s.get("permissive_left_pcu", s.number(1, 10), 2.0),
        right_turn_pcu=s.get("right_turn_pcu", s.number(1, 5), 1.2),
        min_cycle_s=s.get("min_cycle_s", s.number(20, 600, integer=True), 60),
        max_cycle_s=s.get("max_cycle_s", s.number(20, 600, integer=True), 150),
        periods=s.get("periods", _periods, FixedTimeSpec.periods))
    if out.min_cycle_s > out.max_cycle_s:
        s.fail(s.key("min_cycle_s"), out.min_cycle_s, f"is greater than max_cycle_s = {out.max_cycle_s}")
    s.done()
    return out


def _read_sim(s: _Section, window: tuple[int | None, int | None] = (None, None)) -> SimulationSpec:
    """`begin_s`/`end_s` default to the `.sumocfg`'s begin/end when the network names one."""
    begin = s.get("begin_s", s.number(0, 10 * 86400, integer=True), window[0] if window[0] is not None else 0)
    end = s.get("end_s", s.number(0, 10 * 86400, integer=True), window[1])
    if end is not None and end <= begin:
        s.fail(s.key("end_s"), end, f"must be after begin_s = {begin}")
    out = SimulationSpec(
        step_length_s=s.get("step_length_s", s.number(1, 1), 1.0),
        time_to_teleport_s=s.get("time_to_teleport_s", s.number(-1, integer=True), -1),
        gridlock_s=s.get("gridlock_s", s.number(10, 10 * 86400, integer=True), 300),
        seed=s.get("seed", s.number(0, 2**31 - 1, integer=True), 0),
        begin_s=begin, end_s=end)
    s.done()
    return out
