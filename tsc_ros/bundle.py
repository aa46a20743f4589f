"""A controller bundle: what an intersection's computer needs to run its controller, in one
folder, with no simulator, no network file and no demand.

    DIR/bundle.json             the network's identity (config_hash), every intersection's layout
                                (so each has its neighbours'), the detectors' range and stop-bar
                                zone, the window's time-of-day fixed-time plans, MaxPressure's
                                settings and the local actuation the signals run
    DIR/policies/<name>/        the policy artifact (actor.npz, manifest.json), when one is bundled

The simulator writes one for a config, a window and a policy (`python -m sim_node.bundle`), the
offline paths build the same `Bundle` in memory, and every controller of every path comes from
`build_controller`, so what the field runs is what was evaluated.
"""
from __future__ import annotations

import functools
import json
import math
import os
import shutil
import tempfile
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from msgs_py.names import ros_name

from .baselines import MAXPRESSURE_QUEUES, MaxPressureSpec
from .decision import Controller, make_controller
from .errors import ConfigError
from .executor import ACTUATIONS, SignalStart
from .layout import IntersectionLayout, layout_data, layout_from_data
from .plans import NODE_CONTROLLERS, FixedTimePlan, PlanPeriod, check_controller
from .policy import ACTOR_FILE, MANIFEST_FILE

BUNDLE_FILE = "bundle.json"
BUNDLE_FORMAT = 1
POLICIES_FOLDER = "policies"


class BundleError(ConfigError):
    """A bundle that cannot be used: the file, the key and the value."""


@dataclass(frozen=True)
class Bundle:
    """Everything a controller is built from (a `tsc_ros.layout.SignalNetwork`)."""

    config_hash: str
    layouts: dict[str, IntersectionLayout]
    detector_range_m: float
    presence_m: float
    periods: tuple[PlanPeriod, ...]          # the first from stamp 0: the start plan
    maxpressure: MaxPressureSpec = MaxPressureSpec()
    actuation: tuple[str, ...] = ()          # the signals' local actuation (tsc_ros.executor.ACTUATIONS)
    policy_dir: Path | None = None           # the bundled (or, in memory, the given) policy artifact
    made_from: dict[str, Any] = field(default_factory=dict)   # config, scenario, begin: for people

    @property
    def ids(self) -> tuple[str, ...]:
        return tuple(self.layouts)

    @property
    def plan(self) -> FixedTimePlan:
        return self.periods[0].plan

    def intersection(self, name: str, where: str = "intersection") -> str:
        """The id of intersection `name`, which may be its ROS name (a namespace names it so)."""
        if name in self.layouts:
            return name
        by_ros_name = {ros_name(i): i for i in self.layouts}
        if name in by_ros_name:
            return by_ros_name[name]
        raise BundleError(f"{where}={name!r}: not an intersection of the bundle "
                          f"(intersections: {', '.join(self.layouts)})")


def build_controller(bundle: Bundle, intersection: str, kind: str, policy_dir: str | Path | None = None,
                     neighbours: tuple[str, ...] | None = None) -> tuple[IntersectionLayout, Controller]:
    """The layout (its neighbours replaced by `neighbours` when given) and the controller of kind
    `kind` for `intersection` (its id or ROS name); `policy_dir` (None: the bundle's) for rl,
    checked against the bundle's network and local actuation (what was trained is what runs)."""
    ident = bundle.intersection(intersection)
    layout = bundle.layouts[ident]
    if neighbours is not None:
        unknown = [n for n in neighbours if n not in bundle.layouts or n == ident]
        if unknown:
            raise BundleError(f"neighbours={list(neighbours)!r}: {', '.join(unknown)} is not another "
                              f"intersection of the bundle")
        layout = replace(layout, neighbours=tuple(neighbours))
    return layout, _make(bundle, kind, policy_dir)(layout)


def build_controllers(bundle: Bundle, kind: str, policy_dir: str | Path | None = None) -> dict[str, Controller]:
    """`build_controller` for every intersection of the bundle, the policy loaded once."""
    make = _make(bundle, kind, policy_dir)
    return {ident: make(layout) for ident, layout in bundle.layouts.items()}


def _make(bundle: Bundle, kind: str, policy_dir: str | Path | None):
    """A function of a layout giving its controller of kind `kind`."""
    check_controller(kind, "controller", NODE_CONTROLLERS)
    policy = None
    if kind == "rl":
        from .rl_decision import load_policy_for, require_actuation   # numpy only; no torch
        directory = policy_dir or bundle.policy_dir
        if not directory:
            raise BundleError("policy: controller rl needs a policy artifact, and the bundle holds none "
                              "(export it with --policy DIR, or give the node's policy parameter)")
        policy = load_policy_for(bundle, directory)
        require_actuation(policy, bundle.actuation)
    return lambda layout: make_controller(kind, layout, bundle.plan, policy, bundle.maxpressure, bundle.periods,
                                          bundle.detector_range_m)


# --------------------------------------------------------------------------------------------
# on disk
# --------------------------------------------------------------------------------------------
def _plan_data(plan: FixedTimePlan) -> dict[str, Any]:
    return {"cycle_s": plan.cycle_s,
            "starts": {i: {"greens_s": list(s.greens_s), "offset_s": s.offset_s} for i, s in plan.starts.items()},
            "critical_ratio": dict(plan.critical_ratio)}


def _period_data(period: PlanPeriod) -> dict[str, Any]:
    design = None if math.isnan(period.design_vph) else period.design_vph     # JSON has no NaN
    return {"name": period.name, "begin_s": period.begin_s, "clock_s": period.clock_s, "design_vph": design,
            "plan": _plan_data(period.plan)}


def bundle_data(bundle: Bundle, policy: str | None) -> dict[str, Any]:
    """The content of bundle.json; `policy` the artifact's folder relative to the bundle."""
    return {"format": BUNDLE_FORMAT, "config_hash": bundle.config_hash, "made_from": bundle.made_from,
            "detector_range_m": bundle.detector_range_m, "presence_m": bundle.presence_m,
            "actuation": list(bundle.actuation), "maxpressure": asdict(bundle.maxpressure),
            "periods": [_period_data(p) for p in bundle.periods], "policy": policy,
            "layouts": {ident: layout_data(layout) for ident, layout in bundle.layouts.items()}}


def write_bundle(bundle: Bundle, directory: str | Path) -> Path:
    """Write `bundle` into `directory` (made or replaced whole: a reader never sees half a
    bundle), its policy copied in; returns the directory."""
    directory = Path(directory).resolve()
    directory.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{directory.name}.", dir=directory.parent))
    try:
        policy = None
        if bundle.policy_dir is not None:
            policy = f"{POLICIES_FOLDER}/{Path(bundle.policy_dir).resolve().name}"
            (staging / policy).mkdir(parents=True)
            for name in (ACTOR_FILE, MANIFEST_FILE):       # the artifact, not what lies beside it
                shutil.copy2(Path(bundle.policy_dir) / name, staging / policy / name)
        with open(staging / BUNDLE_FILE, "w") as out:
            json.dump(bundle_data(bundle, policy), out, indent=1)
            out.write("\n")
        if directory.exists():
            if not (directory / BUNDLE_FILE).is_file():
                raise BundleError(f"{directory}: exists and is no bundle (no {BUNDLE_FILE}); not replaced")
            old = Path(tempfile.mkdtemp(prefix=f".{directory.name}.old.", dir=directory.parent))
            os.replace(directory, old / "bundle")
            os.replace(staging, directory)
            shutil.rmtree(old)
        else:
            os.replace(staging, directory)
    finally:
        if staging.exists():
            shutil.rmtree(staging)
    return directory


def read_bundle(directory: str | Path) -> Bundle:
    """The bundle in `directory`; BundleError naming the file, the key and the value when it is
    missing or malformed. Read once per process and change of the file (several controller
    nodes of one process share it)."""
    path = Path(directory).resolve() / BUNDLE_FILE
    try:
        mtime_ns = path.stat().st_mtime_ns
    except OSError:
        raise BundleError(f"{directory}: no controller bundle ({BUNDLE_FILE} missing); write one with "
                          "python -m sim_node.bundle CONFIG --out DIR") from None
    return _read(path, mtime_ns)


@functools.lru_cache(maxsize=8)
def _read(path: Path, mtime_ns: int) -> Bundle:
    try:
        raw = json.loads(path.read_text())
    except (OSError, ValueError) as error:
        raise BundleError(f"{path}: not a controller bundle: {error}") from None

    def fail(key: str, value: Any, why: str):
        raise BundleError(f"{path}: {key} = {value!r}: {why}")

    if not isinstance(raw, dict) or raw.get("format") != BUNDLE_FORMAT:
        fail("format", raw.get("format") if isinstance(raw, dict) else raw, f"expected {BUNDLE_FORMAT}")
    key = "layouts"
    try:
        layouts = {ident: layout_from_data(lay) for ident, lay in raw["layouts"].items()}
        if not layouts:
            fail("layouts", {}, "no intersection")
        key = "periods"
        periods = tuple(_period_from(p, layouts) for p in raw["periods"])
        if not periods or periods[0].begin_s != 0:
            fail("periods", [p.begin_s for p in periods], "expected periods from begin_s 0 on")
        key = "maxpressure"
        maxpressure = MaxPressureSpec(**raw["maxpressure"])
        if maxpressure.queue not in MAXPRESSURE_QUEUES:
            fail("maxpressure.queue", maxpressure.queue, f"expected one of {', '.join(MAXPRESSURE_QUEUES)}")
        key = "actuation"
        actuation = tuple(raw["actuation"])
        if any(a not in ACTUATIONS for a in actuation):
            fail("actuation", list(actuation), f"expected names of {', '.join(ACTUATIONS)}")
        key = "policy"
        policy = raw["policy"]
        if policy is not None:
            policy = path.parent / policy
            if not policy.is_dir():
                fail("policy", raw["policy"], f"no such folder in {path.parent}")
        key = "config_hash"
        bundle = Bundle(str(raw["config_hash"]), layouts, float(raw["detector_range_m"]), float(raw["presence_m"]),
                        periods, maxpressure, actuation, policy, dict(raw.get("made_from") or {}))
    except KeyError as error:
        fail(str(error.args[0]), None, f"missing (in {key})")
    except (TypeError, ValueError, AttributeError) as error:
        if isinstance(error, BundleError):
            raise
        fail(key, "...", f"malformed: {error}")
    return bundle


def _period_from(p: dict[str, Any], layouts: dict[str, IntersectionLayout]) -> PlanPeriod:
    plan = p["plan"]
    starts = {i: SignalStart(tuple(int(g) for g in s["greens_s"]), int(s["offset_s"]))
              for i, s in plan["starts"].items()}
    for ident, layout in layouts.items():
        if ident not in starts or len(starts[ident].greens_s) != len(layout.phases):
            raise ValueError(f"plan of period {p.get('name')!r}: no greens for each phase of {ident}")
    design = p["design_vph"]
    return PlanPeriod(str(p["name"]), int(p["begin_s"]), None if p["clock_s"] is None else int(p["clock_s"]),
                      float("nan") if design is None else float(design),
                      FixedTimePlan(int(plan["cycle_s"]), starts,
                                    {i: float(y) for i, y in plan["critical_ratio"].items()}))
