"""The ROS 2 environment every tsc-ros process runs in: loopback-only DDS on an isolated domain.

Details: docs/internals.md, "Module notes", `tsc_ros/ros_environment.py`."""
from __future__ import annotations

import os
import sys
from collections.abc import Mapping
from pathlib import Path

from .shipped import PARAMS_DIR

FASTDDS_PROFILE = PARAMS_DIR / "fastdds_localhost.xml"
"""The loopback-only Fast DDS profile the project ships."""

RMW_IMPLEMENTATION = "rmw_fastrtps_cpp"
DISCOVERY_RANGE = "SYSTEM_DEFAULT"
DOMAIN_ID_VARIABLE = "TSC_ROS_DOMAIN_ID"
"""An explicit domain id for tsc-ros processes; wins over the pid-derived one."""

DOMAIN_ID_MIN = 0
DOMAIN_ID_MAX = 101
"""Explicit domain ids must lie in 0..101: above 101 the RTPS ports of 32 participants
(7400 + 250 * domain + 10 + 2 * participant) reach the Linux ephemeral port range (32768+)."""

PID_DOMAIN_MIN = 1
PID_DOMAIN_MAX = 101
"""Derived domain ids lie in 1..101: 0 is every stock ROS install's default domain."""

DOMAIN_PORT_SPAN = 250
"""RTPS ports of domain d are 7400 + 250 * d + [0, 250) (PB + DG * d, DG = 250)."""

_SET_VARIABLES = (
    "FASTRTPS_DEFAULT_PROFILES_FILE",
    "RMW_IMPLEMENTATION",
    "ROS_AUTOMATIC_DISCOVERY_RANGE",
    "ROS_DOMAIN_ID",
    DOMAIN_ID_VARIABLE,
)
_REMOVED_VARIABLES = (
    "ROS_LOCALHOST_ONLY",
    "ROS_STATIC_PEERS",
    "ROS_DISCOVERY_SERVER",
    "ROS_SUPER_CLIENT",
    "FASTDDS_ENVIRONMENT_FILE",
    "FASTDDS_BUILTIN_TRANSPORTS",
    "FASTDDS_DEFAULT_PROFILES_FILE",
    "RMW_FASTRTPS_USE_QOS_FROM_XML",
)


class RosEnvironmentError(RuntimeError):
    """The loopback ROS environment cannot be built (missing profile, bad domain id, too late)."""


PROFILE_VARIABLE = "TSC_ROS_DDS_PROFILE"
"""A Fast DDS profile of the user's own (a run across hosts: tsc_ros.dds_profile) instead of the
loopback one."""


def fastdds_profile_path(base: Mapping[str, str] | None = None) -> Path:
    """The Fast DDS profile: the file `TSC_ROS_DDS_PROFILE` names in `base` (default
    ``os.environ``), else the loopback one; raises if the file is not there.

    Without a profile Fast DDS falls back to multicast discovery on every interface, so a
    missing file is an error, never a silent fallback.
    """
    chosen = (os.environ if base is None else base).get(PROFILE_VARIABLE)
    if chosen:
        path = Path(chosen)
        if not path.is_file():
            raise RosEnvironmentError(f"{PROFILE_VARIABLE}={chosen}: no such file (python -m tsc_ros.dds_profile "
                                      "writes one for a run across hosts)")
        return path.resolve()
    if not FASTDDS_PROFILE.is_file():
        raise RosEnvironmentError(
            f"Fast DDS loopback profile {FASTDDS_PROFILE} not found: the source tree's params/ or an "
            "installed distribution's share/tsc-ros/params holds it (tsc_ros.shipped)")
    return FASTDDS_PROFILE


def parse_domain_id(text: str, source: str) -> int:
    """`text` as a domain id in DOMAIN_ID_MIN..DOMAIN_ID_MAX; `source` names it in the error."""
    try:
        domain_id = int(text)
    except ValueError:
        raise RosEnvironmentError(f"{source}={text!r} is not an integer domain id") from None
    return _checked_domain_id(domain_id, source)


def _checked_domain_id(domain_id: int, source: str) -> int:
    if isinstance(domain_id, bool) or not isinstance(domain_id, int):
        raise RosEnvironmentError(f"{source}={domain_id!r} is not an integer domain id")
    if not DOMAIN_ID_MIN <= domain_id <= DOMAIN_ID_MAX:
        raise RosEnvironmentError(
            f"{source}={domain_id} outside {DOMAIN_ID_MIN}..{DOMAIN_ID_MAX}")
    return domain_id


def _bound_udp_ports() -> set[int]:
    """Local ports of every UDP socket of this network namespace (from /proc/net/udp{,6})."""
    ports: set[int] = set()
    for table in ("/proc/net/udp", "/proc/net/udp6"):
        try:
            with open(table) as lines:
                next(lines)  # column header
                for line in lines:
                    local_address = line.split(None, 2)[1]
                    ports.add(int(local_address.rsplit(":", 1)[1], 16))
        except FileNotFoundError:
            continue
    return ports


def _domain_in_use(domain_id: int, bound_ports: set[int]) -> bool:
    first_port = 7400 + DOMAIN_PORT_SPAN * domain_id
    return any(first_port <= port < first_port + DOMAIN_PORT_SPAN for port in bound_ports)


def pick_domain_id(environ: Mapping[str, str] | None = None, pid: int | None = None, *,
                   isolated: bool = False, lane: tuple[int, int] = (0, 1)) -> int:
    """The domain id a new tsc-ros run should use.

    An explicit ``TSC_ROS_DOMAIN_ID`` in `environ` (default ``os.environ``) wins, then the
    ``ROS_DOMAIN_ID`` a user exported (as every ROS tool honours it, so `ros2 topic list` in the
    same shell sees the run), each validated to 0..101 (set but empty counts as unset, as
    everywhere in this module); `isolated` (the test suite) passes over ``ROS_DOMAIN_ID``. With
    neither, the id is derived from `pid` (default: this process): ``1 + pid % 101``, moved on
    (cyclically within 1..101) past domains that already have RTPS ports bound on this host, so
    concurrent runs (other test sessions, a running bringup) do not hear each other.

    `lane` (index, count) splits the derived ids among `count` sibling processes that derive from
    one `pid` at the same instant (the workers of one parallel test session, given their parent's
    pid): lane i takes only ids ``1 + i + k * count``, so siblings never share a domain.

    Two unrelated runs that pick at the same instant, before either has created a participant,
    can still pick the same domain; export TSC_ROS_DOMAIN_ID when that matters.
    """
    environ = os.environ if environ is None else environ
    for variable in (DOMAIN_ID_VARIABLE,) if isolated else (DOMAIN_ID_VARIABLE, "ROS_DOMAIN_ID"):
        explicit = environ.get(variable, "")
        if explicit != "":
            return parse_domain_id(explicit, variable)
    index, count = lane
    if not (isinstance(index, int) and isinstance(count, int) and 0 <= index < count <= PID_DOMAIN_MAX):
        raise RosEnvironmentError(f"lane={lane!r}: needs 0 <= index < count <= {PID_DOMAIN_MAX}")
    pid = os.getpid() if pid is None else pid
    candidates = list(range(PID_DOMAIN_MIN + index, PID_DOMAIN_MAX + 1, count))
    start = pid % len(candidates)
    bound_ports = _bound_udp_ports()
    for offset in range(len(candidates)):
        domain_id = candidates[(start + offset) % len(candidates)]
        if not _domain_in_use(domain_id, bound_ports):
            return domain_id
    raise RosEnvironmentError(
        f"every domain {PID_DOMAIN_MIN}..{PID_DOMAIN_MAX} of lane {index} of {count} has RTPS ports "
        f"bound on this host; set {DOMAIN_ID_VARIABLE}")


def caller_domain_id(environ: Mapping[str, str] | None = None) -> int | None:
    """The domain a watching tool should join: ``TSC_ROS_DOMAIN_ID``, else ``ROS_DOMAIN_ID``.

    None when neither is set (or both are empty): a watcher must be told which running system
    to watch.
    """
    environ = os.environ if environ is None else environ
    for variable in (DOMAIN_ID_VARIABLE, "ROS_DOMAIN_ID"):
        text = environ.get(variable)
        if text is not None and text != "":
            return parse_domain_id(text, variable)
    return None


def ros_environment(domain_id: int | None = None,
                    base: Mapping[str, str] | None = None, *, isolated: bool = False,
                    lane: tuple[int, int] = (0, 1), pid: int | None = None) -> dict[str, str]:
    """A copy of `base` (default ``os.environ``) set up for loopback-only ROS on `domain_id`.

    `domain_id` None means `pick_domain_id(base, pid, isolated=isolated, lane=lane)`. Pass the result as ``env=``
    to a subprocess.
    """
    base = os.environ if base is None else base
    profile = fastdds_profile_path(base)
    if domain_id is None:
        domain_id = pick_domain_id(base, pid, isolated=isolated, lane=lane)
    else:
        domain_id = _checked_domain_id(domain_id, "domain_id")
    environment = {key: value for key, value in base.items() if key not in _REMOVED_VARIABLES}
    environment["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(profile)
    environment["RMW_IMPLEMENTATION"] = RMW_IMPLEMENTATION
    environment["ROS_AUTOMATIC_DISCOVERY_RANGE"] = DISCOVERY_RANGE
    environment["ROS_DOMAIN_ID"] = str(domain_id)
    environment[DOMAIN_ID_VARIABLE] = str(domain_id)
    return environment


def apply_ros_environment(domain_id: int | None = None, *, isolated: bool = False,
                          lane: tuple[int, int] = (0, 1), pid: int | None = None) -> int:
    """Set up ``os.environ`` of this process for loopback-only ROS; returns the domain id.

    Must run before ``rclpy.init()``: rcl reads the domain and discovery range at init and Fast DDS
    loads its profile once, when the process creates its first participant.
    """
    rclpy = sys.modules.get("rclpy")
    if rclpy is not None and rclpy.ok():
        raise RosEnvironmentError(
            "apply_ros_environment() called after rclpy.init(): the running context keeps the "
            "environment it was initialised with")
    environment = ros_environment(domain_id, isolated=isolated, lane=lane, pid=pid)
    for variable in _REMOVED_VARIABLES:
        os.environ.pop(variable, None)
    for variable in _SET_VARIABLES:
        os.environ[variable] = environment[variable]
    return int(environment["ROS_DOMAIN_ID"])
