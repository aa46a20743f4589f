"""The sim node's parameters (`SIM_PARAMETERS`, declared by sim_node.node; bringup and
trainer.evaluate check their options against the same entries) and the `reads` setting."""
from __future__ import annotations

from collections.abc import Iterable, Mapping

from tsc_ros.parameters import Param, ParameterError
from tsc_ros.plans import NEIGHBOUR_READERS, NODE_CONTROLLERS

MODES = ("lockstep", "realtime")
FRAMES = ("every_second", "decisions")

SIM_PARAMETERS = (
    Param("config", "corridor.yaml", "corridor YAML (a bare name resolves to the shipped params/)"),
    Param("controller", "fixed", "the controllers' kind: for the report, the start plan and the acyclic set",
          choices=NODE_CONTROLLERS),
    Param("policy", "", "policy artifact directory of controller rl (for the report)"),
    Param("actuation", "", "local actuation of the cyclic signals: gap_out, skip, presence, comma-separated "
          "('': none); for rl, the one its policy was trained with: the controllers refuse a policy trained "
          "with another (their parameter actuation; bringup sets both)"),
    Param("scenario", "", "demand scenario of the config ('': its first, 'routes' for a route-file net)"),
    Param("seed", 0, "seeds SUMO and the turning-ratio draw", lo=0),
    Param("duration", 0, "simulated seconds to run (0: the scenario's window, else simulation.end_s - begin_s, else 3600)", lo=0),
    Param("begin", "", "a scenario that follows the profile (day): the window's begin HH:MM ('': the scenario's)"),
    Param("volume_scale", 1.0, "factor on every entry flow", lo=0.0, lo_open=True),
    Param("turning_noise", 0.0, "turning-ratio randomization delta", lo=0.0, hi=1.0),
    Param("mode", "lockstep", "lockstep: wait for every due plan; realtime: keep the rate", choices=MODES),
    Param("rate", 1.0, "realtime: simulated s per wall s", lo=0.0, lo_open=True, live=True),
    Param("frame_deadline_s", 0.0, "wall s: the detector frames offered with this deadline (DDS deadline QoS; "
          "each missed period counted in the report); controllers may request it or longer (0: none; bringup "
          "sets 2 frame periods in realtime)", lo=0.0, hi=3600.0),
    Param("frames", "every_second", "which seconds' detector frames go out: every_second, or decisions "
          "(lockstep only: just the seconds at which a decision is due, with /clock and the frames the due "
          "intersections' controllers read)",
          choices=FRAMES),
    Param("reads", "", "the other intersections each controller reads, as id=id,id;id=... (id= for none); "
          "an id not listed reads what a controller of the run's kind reads: its config neighbours for rl, "
          "nothing for fixed and maxpressure; the handshake waits for these subscriptions and frames: "
          "decisions sends these frames; bringup sets it from the controllers it starts", live=True),
    Param("plan_timeout_s", 2.0, "lockstep: wall s to block for a plan once the next tick needs it, before it counts as missed",
          lo=0.0, lo_open=True, live=True),
    Param("handshake_timeout_s", 30.0, "wall s to wait for every controller before the first second",
          lo=0.0, lo_open=True),
    Param("settle_s", 0.25, "wall s the node spins after the handshake before the first second, so the "
                            "new DDS streams finish their start-up (0: none)", lo=0.0),
    Param("metrics_period_s", 10, "simulated s between /network/metrics messages (0: off)", lo=0, live=True),
    Param("report", "", "JSON report written at the end ('': none)"),
    Param("figures_period_s", 3600, "simulated s per row of the report's ros_per_period and per "
                                    "'period done' log line", lo=1),
    Param("state_log", "", "executed signal states, one line per change ('': none)"),
    Param("fcd_output", "", "SUMO's floating car data, every vehicle every second ('': none)"),
    Param("timing_log", "", "one line per decision answered: intersection, decision id, when its due frame "
                            "went out and when the plan was taken (tsc_ros.latency; '': none)"),
    Param("plan_keys", "", "directory of the intersections' plan key files, <ROS name>.key each (msgs_py.plan_auth, "
          "mode 0600): every plan must be signed with its intersection's key, else it is rejected as "
          "unauthenticated; the files are reread when they change ('': plans are not authenticated, and the "
          "node says so; bringup always sets it)"),
    Param("key_rotation_window_s", 60.0, "wall s a replaced plan key is still accepted next to its successor",
          lo=0.0),
    Param("recorder", False, "wait in the handshake for a recorder (sim_node.recorder) on every topic too"),
    Param("field", "", "'': the sim node runs the controllers' plans; ntcip: a virtual ASC per intersection times "
          "its signal and serves NTCIP 1202 over SNMP on 127.0.0.1 (sim_node.field), the field bridges "
          "(tsc_ros.field.bridge_node) command them and publish the frames", choices=("", "ntcip")),
    Param("asc_file", "", "field: the field file (tsc_ros.field.targets): each ASC's port on 127.0.0.1 and the "
                          "SNMP credentials its agent takes"),
    Param("backup_time_s", 5, "field: the ASCs' unitBackupTime until a bridge sets it", lo=1, hi=65535),
    Param("command_wait_s", 3.0, "field, lockstep: wall s to wait for every bridge's control SET of a second "
          "before stepping without it (above the bridges' plan_timeout_s plus two SNMP timeouts)",
          lo=0.0, lo_open=True, live=True),
    Param("muted_ascs", [], "field: intersections whose ASC drops every SNMP request (a link fault, for tests "
                            "and drills)", live=True),
    Param("move_dds_timer", False, "move the DDS middleware's timer thread off the CPUs the node is pinned to, "
          "onto the machine's others (sim_node.threads: there its wake-ups do not preempt the simulation); "
          "bringup sets it when it pins the node to a CPU of its own"),
)


def format_reads(reads: Mapping[str, Iterable[str]]) -> str:
    """The sim node's `reads` parameter for intersection -> the others its controller reads."""
    return ";".join(f"{ident}={','.join(others)}" for ident, others in reads.items())


def reads_by_intersection(reads: Mapping[str, frozenset[str]], neighbours: Mapping[str, Iterable[str]],
                          kind: str) -> dict[str, frozenset[str]]:
    """The other intersections each one's controller reads: its entry of `reads` (the `reads`
    parameter, parsed), else what a controller of kind `kind` reads (tsc_ros.decision.watched):
    its `neighbours` for the kinds of NEIGHBOUR_READERS, nothing for the others."""
    default = kind in NEIGHBOUR_READERS
    return {i: reads[i] if i in reads else frozenset(n if default else ()) for i, n in neighbours.items()}


def parse_reads(text: str, ids: tuple[str, ...]) -> dict[str, frozenset[str]]:
    """The `reads` parameter, ``id=id,id;id=...`` (`format_reads`), as intersection -> the
    others it reads; ParameterError naming the parameter and the entry for anything else."""
    reads: dict[str, frozenset[str]] = {}
    for entry in filter(None, (e.strip() for e in text.split(";"))):
        reader, sep, others = (part.strip() for part in entry.partition("="))
        names = [n.strip() for n in others.split(",") if n.strip()]
        unknown = [n for n in (reader, *names) if n not in ids]
        if not sep or unknown or reader in names or reader in reads:
            raise ParameterError(f"parameter reads: entry {entry!r}: expected id=id,id,... with distinct "
                                 f"intersections of the config ({', '.join(ids)}), each reader once"
                                 + (f"; unknown {', '.join(unknown)}" if unknown else ""))
        reads[reader] = frozenset(names)
    return reads
