"""Where each intersection's signal controller (ASC) is and how to log in: the field file.

A YAML file, readable by its owner alone (it holds keys), named by the bridge node's
`asc_file` parameter (bringup writes one into the run directory for the virtual ASCs):

    user: tsc-field            # SNMPv3 USM user, authPriv (HMAC-SHA-96, AES-128)
    auth_key: ...              # 8 characters or more
    priv_key: ...
    ascs:
      int1: {host: 127.0.0.1, port: 16101}
      int2: {host: 10.1.2.3}   # port 161 unless given
      int3:
        host: 10.1.2.4
        nema: {structure: dual_ring, nema_phases: [[2, 6], [4, 8], [1, 5]]}

`nema`: which NEMA phases of the cabinet time each of the intersection's phases (in the
layout's cyclic order; docs/field.md, "Phases -> NEMA"); without it the mapping is derived
from the layout (`ntcip.default_mapping`). It is checked against the layout where the layout is
known (the bridge, the sim node's virtual ASCs).

(`community: ...` instead of user and keys selects SNMPv2c, no authentication nor privacy; only
when asked for.) Anything wrong is one `FieldFileError` naming the file, the key and the value.
"""
from __future__ import annotations

import ipaddress
import os
import stat
from dataclasses import dataclass
from pathlib import Path

import yaml

from . import ntcip
from .snmp import SnmpCredentials

SNMP_PORT = 161


class FieldFileError(ValueError):
    """A field file that cannot be used: the message names the file, the key and the value."""


@dataclass(frozen=True)
class AscTarget:
    host: str
    port: int
    nema: dict | None = None       # {"structure": ..., "nema_phases": [[...], ...]}; None: derived


@dataclass(frozen=True)
class FieldTargets:
    credentials: SnmpCredentials
    ascs: dict[str, AscTarget]

    def target(self, ident: str, where: str) -> AscTarget:
        if ident not in self.ascs:
            raise FieldFileError(f"{where}: key ascs.{ident}: missing (ASCs given: {', '.join(self.ascs) or 'none'})")
        return self.ascs[ident]

    def mapping(self, ident: str, layout, where: str) -> "ntcip.NemaMapping":
        """The NEMA mapping of `ident`'s ASC: the file's `nema`, checked against `layout`, or the
        one derived from the layout; MappingError names `where`, the key and the value."""
        nema = self.target(ident, where).nema
        if nema is None:
            return ntcip.default_mapping(layout)
        return ntcip.mapping_from_data(nema, layout, f"{where}: key ascs.{ident}.nema")


def load_targets(path: str | Path) -> FieldTargets:
    path = Path(path)
    where = f"field file {path}"
    try:
        info = path.stat()
    except OSError as error:
        raise FieldFileError(f"{where}: {error.strerror}") from None
    if not stat.S_ISREG(info.st_mode):
        raise FieldFileError(f"{where}: not a regular file")
    if info.st_mode & 0o077:
        # keys readable by the group or the world are keys given away
        raise FieldFileError(f"{where}: mode {stat.S_IMODE(info.st_mode):04o}: readable by others than its owner "
                             f"(chmod 600 {path})")
    if info.st_uid != os.getuid():
        raise FieldFileError(f"{where}: owned by uid {info.st_uid}, not by this user ({os.getuid()})")
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as error:
        raise FieldFileError(f"{where}: not readable YAML: {str(error).splitlines()[0]}") from None
    if not isinstance(data, dict):
        raise FieldFileError(f"{where}: expected a mapping with user, auth_key, priv_key and ascs")
    known = {"user", "auth_key", "priv_key", "community", "ascs"}
    for key in data:
        if key not in known:
            raise FieldFileError(f"{where}: key {key}: unknown (expected {', '.join(sorted(known))})")
    for key in ("user", "auth_key", "priv_key", "community"):
        if key in data and not isinstance(data[key], str):
            raise FieldFileError(f"{where}: key {key}: expected a string, got {type(data[key]).__name__}")
    community = data.get("community")
    if community is not None and any(k in data for k in ("user", "auth_key", "priv_key")):
        raise FieldFileError(f"{where}: key community: give either community (SNMPv2c) or user, auth_key and "
                             "priv_key (SNMPv3), not both")
    if community is None:
        for key in ("user", "auth_key", "priv_key"):
            if not data.get(key):
                raise FieldFileError(f"{where}: key {key}: missing or empty (SNMPv3 authPriv needs user, auth_key "
                                     "and priv_key)")
        for key in ("auth_key", "priv_key"):
            if len(data[key]) < 8:
                # the value is a secret: its length only
                raise FieldFileError(f"{where}: key {key}: {len(data[key])} characters; SNMPv3 keys have 8 or more")
        credentials = SnmpCredentials(data["user"], data["auth_key"], data["priv_key"])
    else:
        if not community:
            raise FieldFileError(f"{where}: key community: empty")
        credentials = SnmpCredentials(community=community)
    ascs = data.get("ascs")
    if not isinstance(ascs, dict) or not ascs:
        raise FieldFileError(f"{where}: key ascs: expected a mapping of intersection -> {{host, port}}, got {ascs!r}")
    targets = {}
    for ident, entry in ascs.items():
        key = f"ascs.{ident}"
        if not isinstance(entry, dict) or "host" not in entry or set(entry) - {"host", "port", "nema"}:
            raise FieldFileError(f"{where}: key {key}: {entry!r}: expected {{host: ADDRESS, port: N, nema: ...}} "
                                 "(port and nema optional)")
        host = entry["host"]
        try:
            ipaddress.ip_address(host)
        except (ValueError, TypeError):
            raise FieldFileError(f"{where}: key {key}.host: {host!r}: expected an IP address") from None
        port = entry.get("port", SNMP_PORT)
        if isinstance(port, bool) or not isinstance(port, int) or not 1 <= port <= 65535:
            raise FieldFileError(f"{where}: key {key}.port: {port!r}: expected an integer 1..65535")
        nema = entry.get("nema")
        if nema is not None:
            nema = _nema_shape(nema, f"{where}: key {key}.nema")
        targets[str(ident)] = AscTarget(host, port, nema)
    return FieldTargets(credentials, targets)


def _nema_shape(nema, where: str) -> dict:
    """`nema` as {structure, nema_phases} when it has that shape (the layout checks the rest)."""
    if not isinstance(nema, dict) or "nema_phases" not in nema or set(nema) - {"structure", "nema_phases"}:
        raise FieldFileError(f"{where}: {nema!r}: expected {{structure: {ntcip.DUAL_RING}|{ntcip.SINGLE_RING}, "
                             "nema_phases: [[2, 6], ...]}")
    structure = nema.get("structure", ntcip.DUAL_RING)
    if structure not in (ntcip.DUAL_RING, ntcip.SINGLE_RING):
        raise FieldFileError(f"{where}.structure: {structure!r}: expected {ntcip.DUAL_RING} or {ntcip.SINGLE_RING}")
    phases = nema["nema_phases"]
    if (not isinstance(phases, list) or not phases
            or not all(isinstance(p, list) and p and all(isinstance(n, int) and not isinstance(n, bool) for n in p)
                       for p in phases)):
        raise FieldFileError(f"{where}.nema_phases: {phases!r}: expected a list, per phase, of NEMA phase numbers")
    return {"structure": structure, "nema_phases": [list(p) for p in phases]}


def write_targets(path: str | Path, credentials: SnmpCredentials, ascs: dict[str, AscTarget]) -> Path:
    """Write a field file readable by its owner alone (created so: never world-readable, not
    even for an instant)."""
    path = Path(path)
    data: dict = ({"community": credentials.community} if credentials.community is not None else
                  {"user": credentials.user, "auth_key": credentials.auth_key, "priv_key": credentials.priv_key})
    data["ascs"] = {i: {"host": t.host, "port": t.port, **({"nema": t.nema} if t.nema is not None else {})}
                    for i, t in ascs.items()}
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as out:
        os.fchmod(out.fileno(), 0o600)
        yaml.safe_dump(data, out, sort_keys=False)
    return path


def load_nema_file(path: str | Path, layouts) -> dict[str, dict]:
    """A YAML file of intersection -> {structure, nema_phases} (the `nema` entries of a field
    file, for runs whose field file is written for them: virtual ASCs), each checked against
    `layouts`; FieldFileError or MappingError name the file, the key and the value."""
    path = Path(path)
    where = f"NEMA mapping file {path}"
    try:
        data = yaml.safe_load(path.read_text())
    except OSError as error:
        raise FieldFileError(f"{where}: {error.strerror}") from None
    except yaml.YAMLError as error:
        raise FieldFileError(f"{where}: not readable YAML: {str(error).splitlines()[0]}") from None
    if not isinstance(data, dict) or not data:
        raise FieldFileError(f"{where}: expected a mapping of intersection -> {{structure, nema_phases}}")
    out = {}
    for ident, entry in data.items():
        ident = str(ident)
        if ident not in layouts:
            raise FieldFileError(f"{where}: key {ident}: not a signal of the network ({', '.join(layouts)})")
        shaped = _nema_shape(entry, f"{where}: key {ident}")
        ntcip.mapping_from_data(shaped, layouts[ident], f"{where}: key {ident}")
        out[ident] = shaped
    return out
