"""Bringup: a whole network on ROS 2, the sim node plus the controller processes (started from
the run's controller bundle), their lifecycle driven to active, watched, restarted and stopped;
the report, the recording and the run's figures at the end. What it does in order, its process
layout and its failure handling: docs/internals.md, "Bringup"."""
from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import rclpy
import yaml
from rclpy.executors import SingleThreadedExecutor
from rclpy.signals import SignalHandlerOptions

from msgs_py.names import check_namespace, green_plan_topic, ros_name, under
from msgs_py.plan_auth import PlanKeyError, key_file_name, read_plan_key, write_plan_key
from sim_node.config import ConfigError, load_config, resolve_policy_dir, uncontrolled_note
from sim_node.config import DEFAULT_POLICY_DIR as DEFAULT_POLICY
from sim_node.episode import EpisodeSpec, run_info
from sim_node.metrics import format_hours, format_table
from sim_node.network import load_network
from tsc_ros.bundle import Bundle, build_controllers, write_bundle
from tsc_ros.lifecycle import ManagedNode
from tsc_ros.parameters import param
from tsc_ros.plans import NODE_CONTROLLERS, run_actuation
from tsc_ros.ros_environment import FASTDDS_PROFILE, RosEnvironmentError, apply_ros_environment, ros_environment
from tsc_ros.ros_teardown import close_node

from .bundle import network_bundle
from .parameters import FRAMES, MODES, SIM_PARAMETERS, format_reads
from .road_network import Network
MAX_RESTARTS = 3
MAX_CONTROLLER_PROCESSES = 32     # by default (--controllers-per-process unset): see the docstring
# The shutdown transition asked, no answer yet: SIGINT (the node runs the same transition itself).
SHUTDOWN_ANSWER_S = 10.0
# Stop asked (transition or signal) to SIGKILL. A node that has not finished its teardown by
# tsc_ros.controller.TEARDOWN_REPORT_S prints its threads' tracebacks before this kill.
STOP_TIMEOUT_S = 20.0
_POLL_S = 0.05


class BringupError(ValueError):
    """Bad command-line input (the message names the option and value)."""


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m tsc_ros.bringup", description=__doc__.split("\n\n")[0])
    ap.add_argument("config", help="corridor YAML (a bare name resolves to the shipped params/)")
    ap.add_argument("--controller", choices=NODE_CONTROLLERS, default=None,
                    help="default: rl with the shipped policy if present, else fixed")
    ap.add_argument("--policy", default=None, metavar="DIR", help="policy artifact for rl")
    ap.add_argument("--actuation", default=None, metavar="gap_out,skip",
                    help="local actuation of the cyclic signals (fixed, rl): gap_out, skip, presence (with gap_out), "
                         "comma-separated "
                         "(default: none; for rl, what the policy was trained with)")
    ap.add_argument("--mode", choices=MODES, default=param(SIM_PARAMETERS, "mode").default)
    ap.add_argument("--frames", choices=FRAMES, default=param(SIM_PARAMETERS, "frames").default,
                    help="lockstep: decisions publishes detector frames only at the seconds a decision is due "
                         "(what the controllers read; faster), every_second (default) all of them")
    ap.add_argument("--rate", type=float, default=1.0, metavar="X",
                    help="realtime: simulated seconds per wall second (default 1)")
    ap.add_argument("--scenario", default=None,
                    help="a scenario of the config (default: its first, peak for the corridor; 'routes' for a route-file net)")
    ap.add_argument("--begin", default=None, metavar="HH:MM",
                    help="a scenario that follows the profile (day): the window's begin (default: the scenario's)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--duration", type=int, default=None, metavar="S",
                    help="simulated seconds (default: the config's window, simulation.end_s - begin_s, else 3600)")
    ap.add_argument("--report", default=None, metavar="PATH",
                    help="JSON report (default: report.json in the run directory)")
    ap.add_argument("--restart", action=argparse.BooleanOptionalAction, default=True,
                    help="restart a controller that exits during the run (default: on)")
    ap.add_argument("--plan-timeout", type=float, default=param(SIM_PARAMETERS, "plan_timeout_s").default, metavar="S",
                    help="lockstep: wall seconds to block for a plan once the next tick needs it, before it counts as missed")
    ap.add_argument("--controllers-per-process", type=int, default=None, metavar="N",
                    help="run the controller nodes of N intersections in one process (default: a process "
                         "each, as on the field's controller computers, up to "
                         f"{MAX_CONTROLLER_PROCESSES} processes; more cuts the wake-ups per frame)")
    ap.add_argument("--handshake-timeout", type=float, default=60.0, metavar="S",
                    help="wall seconds the sim node waits for every controller before stepping")
    ap.add_argument("--metrics-period", type=int, default=param(SIM_PARAMETERS, "metrics_period_s").default, metavar="S",
                    help="simulated seconds between /network/metrics messages (0: off)")
    ap.add_argument("--figures-period", type=int, default=3600, metavar="S",
                    help="simulated s per row of the report's ros_per_period (decisions, misses, latency; default 3600)")
    ap.add_argument("--state-log", default=None, metavar="PATH", help="executed signal states, one line per change")
    ap.add_argument("--timing-log", default=None, metavar="DIR",
                    help="per-decision timing logs of the sim node and every controller (DIR/sim_node.txt, "
                         "DIR/controller_<id>.txt; where the decision latency goes: tsc_ros.latency)")
    ap.add_argument("--record", default=None, metavar="RUN.mcap", help="record every topic into this MCAP bag")
    ap.add_argument("--plan-keys", default=None, metavar="DIR",
                    help="the intersections' plan keys, DIR/<ROS name>.key (mode 0600; msgs_py.plan_auth); "
                         "default: a fresh key per intersection in the run directory")
    ap.add_argument("--fcd", default=None, metavar="FCD.xml", help="SUMO floating car data of the run")
    ap.add_argument("--pin", action=argparse.BooleanOptionalAction, default=True,
                    help="give the sim node a CPU of its own, the controllers the others (default: on "
                         "when this process may use two or more CPUs)")
    ap.add_argument("--domain", type=int, default=None, metavar="N",
                    help="ROS domain id (default: TSC_ROS_DOMAIN_ID, else an exported ROS_DOMAIN_ID, else a free one derived from the pid)")
    ap.add_argument("--namespace", default="/", metavar="NS",
                    help="the run's ROS namespace (default /): its topics under it (/NS/int3/green_plan), /clock and "
                         "/diagnostics remapped to /NS/clock and /NS/diagnostics, so runs share a domain side by side")
    ap.add_argument("--nema", default=None, metavar="FILE.yaml",
                    help="--field: per intersection the NEMA phases of its cabinet (docs/field.md, 'Phases -> "
                         "NEMA'); default: derived from the layout")
    ap.add_argument("--field", choices=("ntcip",), default=None,
                    help="ntcip: virtual ASCs in the sim node, a field bridge per intersection over SNMP (docs/field.md)")
    ap.add_argument("--backup-time", type=int, default=5, metavar="S",
                    help="--field: the ASCs' unitBackupTime, s without a command before they run their own plan")
    ap.add_argument("--snmp-timeout", type=float, default=0.5, metavar="S",
                    help="--field: wall s per SNMP request before the bridge reports the link failed (default 0.5)")
    return ap


@dataclass(frozen=True)
class RunPlan:
    """What bringup will start, all validated."""

    config: Path
    ids: tuple[str, ...]
    controller: str
    policy: Path | None
    args: argparse.Namespace
    network: Network
    actuation: tuple[str, ...] = ()     # the signals' local actuation (the rl policy's own)
    bundle: Bundle | None = None        # what the controllers run from (written into the run directory)


def validate(args: argparse.Namespace, say) -> RunPlan:
    """Everything checked before anything starts; raises ConfigError/BringupError."""
    cfg = load_config(args.config)
    if note := uncontrolled_note(cfg):
        say(note)
    args.scenario = cfg.scenario(args.scenario)
    args.namespace = check_namespace(args.namespace, "--namespace")
    for ident in cfg.ids:      # every ROS name is valid before anything starts
        green_plan_topic(ident)
    for option, name in (("--duration", "duration"), ("--seed", "seed"), ("--rate", "rate"),
                         ("--plan-timeout", "plan_timeout_s"), ("--handshake-timeout", "handshake_timeout_s"),
                         ("--metrics-period", "metrics_period_s"), ("--figures-period", "figures_period_s")):
        value = getattr(args, option[2:].replace("-", "_"))
        if value is not None:         # the sim node's own range for the parameter the option sets
            param(SIM_PARAMETERS, name).check(value, option)
    if args.frames == "decisions" and args.mode != "lockstep":
        raise BringupError(f"--frames {args.frames}: only with --mode lockstep (realtime frames go out every second)")
    if args.controllers_per_process is None:
        args.controllers_per_process = -(-len(cfg.ids) // MAX_CONTROLLER_PROCESSES)
        if args.controllers_per_process > 1:
            say(f"{len(cfg.ids)} intersections: {args.controllers_per_process} controller nodes per process, "
                f"{-(-len(cfg.ids) // args.controllers_per_process)} processes (at most {MAX_CONTROLLER_PROCESSES} "
                "by default; --controllers-per-process sets it)")
    if args.controllers_per_process < 1:
        raise BringupError(f"--controllers-per-process {args.controllers_per_process}: must be at least 1")
    _, args.duration = cfg.window(args.scenario, args.begin, args.duration or None)   # None or 0: the window's
    if args.plan_keys:
        for ident in cfg.ids:
            try:
                read_plan_key(Path(args.plan_keys) / key_file_name(ros_name(ident)))
            except PlanKeyError as error:
                raise BringupError(f"--plan-keys {args.plan_keys}: {error}") from None
    for name, value in (("--record", args.record), ("--fcd", args.fcd), ("--state-log", args.state_log)):
        if value is not None and not Path(value).resolve().parent.is_dir():
            raise BringupError(f"{name} {value}: directory {Path(value).resolve().parent} does not exist")
    if args.timing_log is not None and not Path(args.timing_log).resolve().is_dir():
        raise BringupError(f"--timing-log {args.timing_log}: not a directory")
    network = load_network(cfg)
    controller, policy = args.controller, Path(args.policy) if args.policy else None
    if controller is None:
        if DEFAULT_POLICY.is_dir():
            controller, policy = "rl", policy or DEFAULT_POLICY
            say(f"controller rl with the shipped policy {DEFAULT_POLICY}")
        else:
            controller = "fixed"
            say(f"no shipped policy at {DEFAULT_POLICY}: controller fixed")
    trained: tuple[str, ...] = ()
    if controller == "rl":
        if policy is None:
            if not DEFAULT_POLICY.is_dir():
                raise BringupError(f"--controller rl needs --policy DIR (no shipped policy at {DEFAULT_POLICY})")
            policy = DEFAULT_POLICY
        if not policy.is_dir():
            raise BringupError(f"--policy {policy}: not a directory")
        from tsc_ros.rl_decision import load_policy_for
        trained = load_policy_for(network, resolve_policy_dir(policy, cfg)).actuation    # refuses a policy of another net
        policy = policy.resolve()
    args.nema_mappings = None
    if args.nema is not None and not args.field:
        raise BringupError(f"--nema {args.nema}: only with --field ntcip (it numbers the cabinets' phases)")
    if args.field:
        # the ASC runs its own actuation; plans only say when and where to go
        if args.actuation:
            raise BringupError(f"--actuation {args.actuation}: not with --field {args.field} (the ASC actuates)")
        if trained:
            raise BringupError(f"--field {args.field}: the policy {policy} was trained with local actuation "
                               f"({','.join(trained)}); the field path runs a policy trained without it")
        if args.frames != "every_second":
            raise BringupError(f"--frames {args.frames}: not with --field (the bridges read their ASC every second)")
        if args.nema is not None:
            from tsc_ros.field.ntcip import MappingError
            from tsc_ros.field.targets import FieldFileError, load_nema_file
            try:
                args.nema_mappings = load_nema_file(args.nema, network.layouts)
            except (FieldFileError, MappingError) as error:
                raise BringupError(f"--nema: {error}") from None
        if not 1 <= args.backup_time <= 65535:
            raise BringupError(f"--backup-time {args.backup_time}: expected 1..65535 s")
        if not 0.01 <= args.snmp_timeout <= 10.0:
            raise BringupError(f"--snmp-timeout {args.snmp_timeout}: expected 0.01..10 s")
    actuation = run_actuation(controller, args.actuation, trained)
    bundle = network_bundle(network, args.scenario, args.begin, None, actuation, policy)
    return RunPlan(cfg.path, tuple(network.layouts), controller, policy, args, network, actuation, bundle)


def controller_reads(plan: RunPlan) -> str:
    """The sim node's `reads` parameter: the other intersections each controller node will read
    (tsc_ros.decision.watched of the controller it builds; an rl policy of global scope reads
    every intersection), as id=id,id;..."""
    from tsc_ros.decision import watched
    controllers = build_controllers(plan.bundle, plan.controller)
    return format_reads({i: watched(plan.network.layouts[i], c) for i, c in controllers.items()})


def timing_log_path(directory: str | None, name: str) -> str:
    """The `timing_log` parameter of node `name` (sim_node, controller_<ROS name>) under --timing-log."""
    return str(Path(directory).resolve() / f"{name}.txt") if directory else ""


def node_parameters(plan: RunPlan, report: Path, bundle_dir: Path, pinned: bool = False,
                    keys_dir: Path | None = None) -> dict:
    """The ros__parameters YAML content for every node of the run; the controllers run from the
    bundle in `bundle_dir` (tsc_ros.bundle), not from the config; `pinned`: the sim node gets a
    CPU of its own, and moves its DDS timer thread off it (`move_dds_timer`); `keys_dir`: the
    plan keys (`plan_keys`), each controller signing with its own file of it."""
    args = plan.args
    sim = {"config": str(plan.config), "controller": plan.controller, "policy": str(plan.policy or ""),
           "actuation": ",".join(plan.actuation),
           "scenario": args.scenario, "begin": args.begin or "", "seed": args.seed, "duration": args.duration,
           "mode": args.mode, "frames": args.frames, "reads": controller_reads(plan), "rate": float(args.rate),
           "plan_timeout_s": float(args.plan_timeout),
           "handshake_timeout_s": float(args.handshake_timeout), "metrics_period_s": args.metrics_period,
           "figures_period_s": args.figures_period, "report": str(report),
           "state_log": str(Path(args.state_log).resolve()) if args.state_log else "",
           "fcd_output": str(Path(args.fcd).resolve()) if args.fcd else "", "recorder": bool(args.record),
           "timing_log": timing_log_path(args.timing_log, "sim_node"), "move_dds_timer": pinned,
           "plan_keys": str(keys_dir) if keys_dir is not None else "",
           "frame_deadline_s": frame_deadline_s(args)}
    ns = args.namespace
    params = {under(ns, "sim_node"): {"ros__parameters": sim}}
    if args.record:
        params[under(ns, "recorder")] = {"ros__parameters": {
            "config": str(plan.config), "output": str(Path(args.record).resolve()),
            "metrics": args.metrics_period > 0, "run_info": json.dumps(run_info(EpisodeSpec(
                str(plan.config), plan.controller, args.scenario, args.seed, args.duration,
                policy=str(plan.policy) if plan.policy else None, actuation=plan.actuation,
                begin=args.begin), args.mode))}}
    # a controller exits when its frames stop for this long (the sim node is gone): above the
    # longest gap between frames of a live sim node, a lockstep wait or a realtime second
    sim_timeout_s = max(10.0, 3.0 * float(args.plan_timeout), 5.0 / float(args.rate))
    if args.field:
        # the frames come from the bridge, which publishes none while its ASC does not answer:
        # silence then means a link down, not the sim node gone (bringup stops the controllers)
        sim_timeout_s = 0.0
    for ident in plan.ids:
        params[under(ns, f"{ros_name(ident)}/controller")] = {"ros__parameters": {
            "intersection": ident, "bundle": str(bundle_dir), "controller": plan.controller,
            "use_sim_time": True, "timing_log": timing_log_path(args.timing_log, "controller_" + ros_name(ident)),
            "sim_timeout_s": sim_timeout_s, "autostart": False, "frame_deadline_s": frame_deadline_s(args),
            "plan_key": str(keys_dir / key_file_name(ros_name(ident))) if keys_dir is not None else ""}}
    if args.field:
        asc_file = bundle_dir.parent / FIELD_FILE
        # realtime: a bridge's cycle (GET, plan, SET) has to fit in its second
        plan_timeout_s = float(args.plan_timeout) if args.mode == "lockstep" else 0.5 / float(args.rate)
        # lockstep: a request slowed by a loaded machine is resent rather than lost (the second's
        # command would be missing, and the run no longer the offline one); realtime reports at once
        retries = LOCKSTEP_SNMP_RETRIES if args.mode == "lockstep" else 0
        sim.update({"field": args.field, "asc_file": str(asc_file), "backup_time_s": args.backup_time,
                    "command_wait_s": plan_timeout_s + 2.0 * (retries + 1) * args.snmp_timeout + 1.0})
        for ident in plan.ids:
            params[under(ns, f"{ros_name(ident)}/field_bridge")] = {"ros__parameters": {
                "intersection": ident, "bundle": str(bundle_dir), "controller": plan.controller,
                "asc_file": str(asc_file), "backup_time_s": args.backup_time, "timeout_s": float(args.snmp_timeout),
                "plan_timeout_s": plan_timeout_s, "retries": retries, "tick": "clock", "use_sim_time": True,
                "handshake_timeout_s": float(args.handshake_timeout),
                "report": str(bridge_report_path(bundle_dir.parent, ident)), "recorder": bool(args.record),
                "plan_key": str(keys_dir / key_file_name(ros_name(ident))) if keys_dir is not None else ""}}
    return params


def frame_deadline_s(args) -> float:
    """The frames' deadline (DDS deadline QoS, offered by the sim node and requested by the
    controllers): two frame periods in realtime, so a stalled detector feed is a WARN of every
    controller reading it within about two seconds at 1x; none in lockstep (the sim node waits
    for plans, as long as they take) nor on the field path (the bridges publish the frames)."""
    if args.mode != "realtime" or args.field:
        return 0.0
    return 2.0 / float(args.rate)


def plan_keys(plan: RunPlan, run_dir: Path) -> Path:
    """The directory of the run's plan keys: --plan-keys, each intersection's file checked, else
    one fresh key per intersection written into the run directory (0700, its files 0600)."""
    if plan.args.plan_keys:
        return Path(plan.args.plan_keys).resolve()       # validate checked its files
    directory = run_dir / "keys"
    directory.mkdir(mode=0o700)
    for ident in plan.ids:
        write_plan_key(directory / key_file_name(ros_name(ident)))
    return directory


FIELD_FILE = "field.yaml"
LOCKSTEP_SNMP_RETRIES = 2


def bridge_report_path(run_dir: Path, ident: str) -> Path:
    return run_dir / f"field_bridge_{ros_name(ident)}.json"


def write_field_file(run_dir: Path, ids: tuple[str, ...], nema: dict[str, dict] | None = None) -> Path:
    """The run's field file: a free loopback port per virtual ASC and fresh SNMPv3 keys, which
    live as long as the run directory (mode 600), and the `--nema` mappings."""
    import secrets

    from tsc_ros.field.snmp import SnmpCredentials
    from tsc_ros.field.targets import AscTarget, write_targets

    from .field import free_udp_ports
    credentials = SnmpCredentials("tsc-field", secrets.token_hex(16), secrets.token_hex(16))
    ports = free_udp_ports(len(ids))
    return write_targets(run_dir / FIELD_FILE, credentials,
                         {i: AscTarget("127.0.0.1", port, (nema or {}).get(i)) for i, port in zip(ids, ports)})


def merge_bridge_reports(report: Path, run_dir: Path, ids: tuple[str, ...]) -> tuple[dict, list[str]]:
    """The sim node's report with every bridge's figures under field.bridges, and the bridges'
    decisions, misses and clipped plans as the run's (what sim_node.field reports); rewritten
    in place. Returns it and the bridges whose figures are missing."""
    result = json.loads(report.read_text())
    bridges, missing = {}, []
    for ident in ids:
        path = bridge_report_path(run_dir, ident)
        if path.is_file():
            bridges.update(json.loads(path.read_text()))
        else:
            missing.append(ident)
    field = result.setdefault("field", {})
    field["bridges"] = bridges
    if not missing:
        [seed] = result["per_seed"]
        seed["decisions"] = result["decisions"] = sum(b["decisions"] for b in bridges.values())
        seed["missed_decisions"] = result["missed_decisions"] = sum(b["missed_decisions"] for b in bridges.values())
        seed["clipped_plans"] = sum(b["clipped_plans"] for b in bridges.values())
        seed["asc_ended_greens"] = sum(b["asc_ended_greens"] for b in bridges.values())
        seed["backup_entries"] = {i: a["backup_entries"] for i, a in field.get("ascs", {}).items()}
    report.write_text(json.dumps(result, indent=2) + "\n")
    return result, missing


def descendants(pid: int) -> list[int]:
    """Every live process below `pid` (children, their children, ...), from /proc (what bringup started: tests and
    bench/soak.py sample them)."""
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as stat:
                # the name field may hold spaces; the parent pid is the 2nd field after ')'
                ppid = int(stat.read().rsplit(")", 1)[1].split()[1])
        except (FileNotFoundError, ProcessLookupError, IndexError, ValueError):
            continue
        children.setdefault(ppid, []).append(int(entry))
    found, frontier = [], [pid]
    while frontier:
        for child in children.get(frontier.pop(), []):
            found.append(child)
            frontier.append(child)
    return found


@dataclass
class Child:
    name: str
    argv: list[str]
    popen: subprocess.Popen | None = None
    reader: threading.Thread | None = None
    restarts: int = 0
    given_up: bool = False          # exited, restarts used up or off: left down
    # its nodes all reached finalized, but the process did not end and was killed: stuck in its
    # DDS teardown (a hang report says where), after its work was done, so no failure of the run
    killed_when_done: bool = False
    cpus: set[int] | None = None    # CPU affinity (None: inherit)
    failures: list[str] = field(default_factory=list)
    # the lifecycle nodes it runs (a controller process: one, or several with
    # --controllers-per-process): driven to active, at the end to finalized
    managed: list[ManagedNode] = field(default_factory=list)

    def reached(self) -> bool:
        """Every managed node of the child is at its goal."""
        return all(node.reached for node in self.managed)


class Bringup:
    """Starts, watches and stops the children of one run."""

    def __init__(self, env: dict[str, str], run_dir: Path, restart: bool, node=None):
        self.env, self.run_dir, self.restart = env, run_dir, restart
        self.node = node                # the lifecycle manager's rclpy node
        self.executor = None
        if node is not None:
            self.executor = SingleThreadedExecutor(context=node.context)
            self.executor.add_node(node)
        self.children: list[Child] = []
        self._print_lock = threading.Lock()
        self.stop_signal: int | None = None

    def manage(self, child: Child, name: str) -> None:
        """`child` runs the managed node `name` (among others): bring it to active once it is up."""
        child.managed.append(ManagedNode(self.node, name))
        child.managed[-1].bring_up()

    def pause(self) -> None:
        """One poll interval, spent answering the lifecycle services' responses."""
        if self.executor is None:
            time.sleep(_POLL_S)
            return
        self.executor.spin_once(timeout_sec=_POLL_S)
        for child in self.children:
            if child.popen.poll() is not None:
                continue
            for managed in child.managed:
                was = managed.reached, managed.error
                managed.step()
                name = child.name if len(child.managed) == 1 else managed.name.lstrip("/")
                if managed.error is not None and was[1] is None:
                    child.failures.append(managed.error if len(child.managed) == 1 else f"{name} {managed.error}")
                    self.say(f"{name} {managed.error}")
                elif managed.reached and not was[0]:
                    self.say(f"{name} {managed.state}")

    def say(self, text: str) -> None:
        with self._print_lock:
            print(f"[bringup] {text}", flush=True)

    def _pump(self, child: Child, stream) -> None:
        for line in stream:
            with self._print_lock:
                sys.stdout.write(f"[{child.name}] {line}" if line.endswith("\n") else f"[{child.name}] {line}\n")
                sys.stdout.flush()
        stream.close()

    def start(self, child: Child) -> None:
        child.popen = subprocess.Popen(child.argv, env=self.env, cwd=self.run_dir, stdin=subprocess.DEVNULL,
                                       stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                       # own process group: a terminal's Ctrl-C reaches bringup only,
                                       # which stops the children in order. Same session on purpose:
                                       # with the kernel's autogroup scheduling a session per child
                                       # slowed lockstep runs by a third.
                                       bufsize=1, process_group=0)
        if child.cpus:
            # set before the interpreter has started any thread, so every thread inherits it
            try:
                os.sched_setaffinity(child.popen.pid, child.cpus)
            except OSError as error:
                self.say(f"cannot pin {child.name} to CPUs {sorted(child.cpus)}: {error}")
        child.reader = threading.Thread(target=self._pump, args=(child, child.popen.stdout), daemon=True)
        child.reader.start()
        for managed in child.managed:
            managed.restart()
        if child not in self.children:
            self.children.append(child)

    def stop_all(self) -> None:
        """The shutdown transition to every running managed child, SIGINT to the others (rclpy
        shuts down cleanly) and to a managed one that does not answer within
        SHUTDOWN_ANSWER_S, SIGKILL to whatever still runs after STOP_TIMEOUT_S."""
        running = [c for c in self.children if c.popen.poll() is None]
        for child in running:
            if child.managed:
                for managed in child.managed:
                    managed.shut_down()
            else:
                child.popen.send_signal(signal.SIGINT)
        asked = time.monotonic()
        deadline = asked + STOP_TIMEOUT_S
        signalled = {id(c) for c in running if not c.managed}
        while any(c.popen.poll() is None for c in running) and time.monotonic() < deadline:
            self.pause()
            for child in running:
                if (id(child) not in signalled and child.popen.poll() is None
                        and time.monotonic() - asked > SHUTDOWN_ANSWER_S and not child.reached()):
                    self.say(f"{child.name} did not answer the shutdown transition within "
                             f"{SHUTDOWN_ANSWER_S:g} s: SIGINT")
                    child.popen.send_signal(signal.SIGINT)
                    signalled.add(id(child))
        for child in running:
            if child.popen.poll() is None:
                done = bool(child.managed) and child.reached()
                why = ("reached finalized but its process did not end" if done else "did not stop")
                self.say(f"{child.name} {why} within {STOP_TIMEOUT_S:g} s: killing it"
                         + (" (stuck tearing its DDS entities down; its hang report is above)" if done else ""))
                child.popen.kill()
                child.popen.wait(timeout=STOP_TIMEOUT_S)
                if done:
                    child.killed_when_done = True
                else:
                    child.failures.append("killed at shutdown")
            elif child.managed and not child.reached():
                if child.popen.returncode == 0 and all(m.goal == "finalized" for m in child.managed):
                    # a controller process ends with 0 only once every node of it is finalized
                    # (tsc_ros.controller.main); the last answers went with it (a process of
                    # several, whose last nodes finalized as it closed)
                    for managed in child.managed:
                        managed.state = "finalized"
                else:
                    child.failures.append("did not reach finalized")
        for child in self.children:
            if child.reader is not None:
                child.reader.join(timeout=STOP_TIMEOUT_S)

    def watch(self, sim: Child, controllers: list[Child]) -> None:
        """Until the sim node exits or a stop signal arrives; restarts controllers that exit."""
        while self.stop_signal is None and sim.popen.poll() is None:
            for child in controllers:
                code = child.popen.poll()
                if code is None or child.given_up or sim.popen.poll() is not None:
                    continue
                child.failures.append(f"exited with status {code} during the run")
                if self.restart and child.restarts < MAX_RESTARTS:
                    child.restarts += 1
                    self.say(f"{child.name} exited with status {code}; restarting it "
                             f"({child.restarts} of {MAX_RESTARTS})")
                    child.reader.join(timeout=1.0)
                    self.start(child)
                else:
                    child.given_up = True
                    self.say(f"{child.name} exited with status {code}; not restarting it")
            self.pause()


def batched(items: tuple[str, ...], n: int) -> list[tuple[str, ...]]:
    """`items` in consecutive groups of `n` (the last may be shorter)."""
    return [items[k:k + n] for k in range(0, len(items), n)]


def run_remaps(namespace: str) -> list[str]:
    """The ROS arguments that move a run's global topics into its namespace (none in /)."""
    if namespace == "/":
        return []
    return ["-r", f"/clock:={under(namespace, 'clock')}", "-r", f"/diagnostics:={under(namespace, 'diagnostics')}"]


def controller_children(ids: tuple[str, ...], per_process: int, python: str,
                        params_file: Path, namespace: str = "/") -> list[tuple[Child, tuple[str, ...]]]:
    """The controller processes with the intersections each runs: one per intersection
    (namespaced by the ROS arguments), or one per `per_process` intersections in the config's
    order (tsc_ros.controller --namespaces); each node at `<namespace>/<intersection>`."""
    remaps = run_remaps(namespace)
    if per_process == 1:
        return [(Child(f"{ros_name(i)}/controller", [python, "-m", "tsc_ros.controller", "--ros-args",
                                                     "-r", f"__ns:={under(namespace, ros_name(i))}", *remaps,
                                                     "--params-file", str(params_file)]),
                 (i,)) for i in ids]
    return [(Child(f"controllers[{','.join(map(ros_name, group))}]",
                   [python, "-m", "tsc_ros.controller", "--namespaces",
                    ",".join(under(namespace, ros_name(i)) for i in group),
                    "--ros-args", *remaps, "--params-file", str(params_file)]), group)
            for group in batched(ids, per_process)]


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    messages: list[str] = []
    try:
        plan = validate(args, messages.append)
    except (ConfigError, BringupError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    try:
        env = ros_environment(args.domain)
    except RosEnvironmentError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    env["PYTHONUNBUFFERED"] = "1"
    env["RCUTILS_COLORIZED_OUTPUT"] = "0"
    run_dir = Path(tempfile.mkdtemp(prefix="tsc-bringup-"))
    report = Path(args.report).resolve() if args.report else run_dir / "report.json"
    if report.exists():
        report.unlink()      # a stale report must not pass for this run's
    bundle_dir = write_bundle(plan.bundle, run_dir / "bundle")
    keys_dir = plan_keys(plan, run_dir)
    params_file = run_dir / "params.yaml"
    if args.field:
        write_field_file(run_dir, plan.ids, args.nema_mappings)
    cpus = sorted(os.sched_getaffinity(0))
    pinned = args.pin and len(cpus) >= 2
    params_file.write_text(yaml.safe_dump(node_parameters(plan, report, bundle_dir, pinned, keys_dir),
                                          sort_keys=False))

    # bringup itself is on the graph too: the lifecycle manager of the controllers
    apply_ros_environment(int(env["ROS_DOMAIN_ID"]))
    context = rclpy.Context()
    rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
    manager = rclpy.create_node("bringup", context=context)
    bringup = Bringup(env, run_dir, args.restart, manager)
    for text in messages:
        bringup.say(text)
    domain = env["ROS_DOMAIN_ID"]
    transport = ("loopback only" if env["FASTRTPS_DEFAULT_PROFILES_FILE"] == str(FASTDDS_PROFILE)
                 else f"DDS profile {env['FASTRTPS_DEFAULT_PROFILES_FILE']}")
    bringup.say(f"run directory {run_dir} (params.yaml); ROS domain {domain}, {transport}; "
                f"watch with: TSC_ROS_DOMAIN_ID={domain} python -m tsc_ros.echo "
                f"{green_plan_topic(plan.ids[0], args.namespace)}")
    previous = {s: signal.signal(s, lambda signum, _: setattr(bringup, "stop_signal", signum))
                for s in (signal.SIGINT, signal.SIGTERM)}
    python = sys.executable
    ns = args.namespace
    groups = controller_children(plan.ids, args.controllers_per_process, python, params_file, ns)
    controllers = [child for child, _ in groups]
    # the run's own nodes in its namespace (nothing added in /), its global topics remapped there
    in_ns = (["-r", f"__ns:={ns}"] if ns != "/" else []) + run_remaps(ns)
    sim = Child("sim_node", [python, "-m", "sim_node", "--ros-args", *in_ns, "--params-file", str(params_file)])
    recorder = (Child("recorder", [python, "-m", "sim_node.recorder", "--ros-args", *in_ns,
                                   "--params-file", str(params_file)])
                if args.record else None)
    helpers = [recorder] if recorder else []
    bridges = [Child(f"{ros_name(i)}/field_bridge",
                     [python, "-m", "tsc_ros.field.bridge_node", "--ros-args", "-r", f"__ns:={under(ns, ros_name(i))}",
                      *run_remaps(ns), "--params-file", str(params_file)]) for i in plan.ids] if args.field else []
    if pinned:
        # Every frame the sim node publishes wakes the controllers that read it; sharing its CPU
        # with them, the sim node loses about as much time to their wake-ups as it spends
        # simulating. On a CPU of its own it only ever waits for a plan it asked for.
        sim.cpus = {cpus[0]}
        for child in (*controllers, *helpers, *bridges):
            child.cpus = set(cpus[1:])
        bringup.say(f"sim_node on CPU {cpus[0]} (its DDS timer thread off it), controllers on CPU "
                    f"{', '.join(map(str, cpus[1:]))}")
    try:
        for child, idents in groups:
            for ident in idents:
                bringup.manage(child, under(ns, f"{ros_name(ident)}/controller"))
        for child in (*helpers, *controllers, *bridges, sim):
            bringup.start(child)
        bringup.say(f"started sim_node and {len(plan.ids)} {plan.controller} controllers "
                    + (f"in {len(controllers)} processes " if len(controllers) != len(plan.ids) else "")
                    + (f"and {len(bridges)} NTCIP field bridges (virtual ASCs in the sim node) " if bridges else "")
                    + f"({args.mode}{f' at {args.rate:g}x' if args.mode == 'realtime' else ''})")
        bringup.watch(sim, [*controllers, *bridges])
    finally:
        bringup.stop_all()
        for s, handler in previous.items():
            signal.signal(s, handler)
        close_node(bringup.executor, manager, context)
    finalized = [m.name for c in controllers for m in c.managed if m.reached and m.goal == "finalized"]
    if len(finalized) == len(plan.ids):
        bringup.say(f"every controller reached finalized ({len(finalized)})")

    if bringup.stop_signal is not None:
        bringup.say(f"stopped by signal {signal.Signals(bringup.stop_signal).name}")
        if args.report:
            shutil.rmtree(run_dir, ignore_errors=True)
        return 128 + bringup.stop_signal
    failed = []
    if sim.popen.returncode < 0:
        failed.append(f"sim_node was killed by {signal.Signals(-sim.popen.returncode).name} "
                      f"(status {sim.popen.returncode}): the run did not finish")
    elif sim.popen.returncode != 0:
        failed.append(f"sim_node exited with status {sim.popen.returncode}")
    for child in bridges:
        if child.popen.returncode != 0 and not child.given_up:
            child.failures.append(f"exited with status {child.popen.returncode} at shutdown")
        if child.failures:
            failed.append(f"{child.name} {'; '.join(dict.fromkeys(child.failures))}"
                          + (f" ({child.restarts} restarts)" if child.restarts else ""))
    for child in helpers:
        if child.popen.returncode != 0:
            failed.append(f"{child.name} exited with status {child.popen.returncode}")
    for child in controllers:
        if child.popen.returncode != 0 and not child.given_up and not child.killed_when_done:
            child.failures.append(f"exited with status {child.popen.returncode} at shutdown")
        if child.failures:
            failed.append(f"{child.name} {'; '.join(dict.fromkeys(child.failures))}"
                          + (f" ({child.restarts} restarts)" if child.restarts else ""))
    if report.is_file() and sim.popen.returncode == 0:
        result = json.loads(report.read_text())
        if args.field:
            result, missing = merge_bridge_reports(report, run_dir, plan.ids)
            failed += [f"{ros_name(i)}/field_bridge wrote no figures at {bridge_report_path(run_dir, i)}"
                       for i in missing]
        print(format_table([result]))
        if len(result.get("per_hour", ())) > 1:
            hourly = result["figures_period_s"] == 3600
            print(format_hours(result, result["ros_per_period"] if hourly else None))
        latency = ("n/a" if result["decision_latency_count"] == 0 else
                   f"median {result['decision_latency_median_ms']:.2f} ms, p99 {result['decision_latency_p99_ms']:.2f} ms")
        print(f"{result['mode']}: {result['missed_decisions']} missed of {result['decisions']} decisions, "
              f"rejected plans {result['rejected_plans'] or 'none'}, decision latency {latency}, "
              f"{result['sim_s_per_wall_s']:.0f} simulated s per wall s")
        if args.field:
            from .field import print_link
            print_link({"transport": f"SNMPv3 authPriv, {args.field}",
                        "link": {i: b for i, b in result["field"]["bridges"].items()}})
            ascs = result["field"].get("ascs", {})
            print(f"field: {sum(a['backup_entries'] for a in ascs.values())} ASC backup entries, "
                  f"{result['field'].get('uncommanded_seconds', 0)} lockstep ASC seconds without their bridge's SET")
        print(f"report: {report}")
        if recorder is not None and recorder.popen.returncode == 0:
            print(f"recorded: {Path(args.record).resolve()}")
    elif sim.popen.returncode == 0:
        failed.append(f"sim_node wrote no report at {report}")
    for text in failed:
        print(f"error: {text}", file=sys.stderr)
    if args.report:
        shutil.rmtree(run_dir, ignore_errors=True)    # the report lives elsewhere; nothing to keep
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
