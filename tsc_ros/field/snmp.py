"""The SNMP link to one signal controller (pysnmp 7, asyncio): SNMPv3 USM authPriv (HMAC-SHA,
AES-128) unless a community string is configured explicitly; GET and SET of integer objects,
each answered fully or refused with one line (`FieldError`), and the link's figures."""
from __future__ import annotations

import asyncio
import math
import time
from dataclasses import dataclass, field

from .ntcip import OID


class FieldError(RuntimeError):
    """The field link failed; the message is one line naming the controller and the cause."""


class LinkError(FieldError):
    """No answer in time (controller unreachable, slow or down)."""


class RefusedError(FieldError):
    """The controller refused the request (credentials, an error status)."""


class ResponseError(FieldError):
    """An answer that cannot be right (another object, a wrong type, a value out of range)."""


@dataclass(frozen=True)
class SnmpCredentials:
    """SNMPv3 USM user with authPriv (SHA, AES-128) by default; `community` (SNMPv2c, no
    authentication nor privacy) only when set explicitly."""

    user: str = ""
    auth_key: str = field(default="", repr=False)
    priv_key: str = field(default="", repr=False)
    community: str | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if self.community is None and (not self.user or len(self.auth_key) < 8 or len(self.priv_key) < 8):
            raise ValueError("SNMPv3 credentials need a user and auth and priv keys of 8 characters or more "
                             "(or an explicit community string)")


@dataclass
class LinkFigures:
    """What the link did: requests, failures and each answered request's round trip (s)."""

    requests: int = 0
    failures: int = 0
    round_trips_s: list[float] = field(default_factory=list)
    last_error: str = ""

    def percentile_ms(self, q: float) -> float:
        if not self.round_trips_s:
            return math.nan
        ordered = sorted(self.round_trips_s)
        return 1000.0 * ordered[min(len(ordered) - 1, int(q * len(ordered)))]

    def as_dict(self) -> dict:
        return {"requests": self.requests, "failures": self.failures,
                "rtt_p50_ms": round(self.percentile_ms(0.5), 3), "rtt_p99_ms": round(self.percentile_ms(0.99), 3)}


class SnmpClient:
    """GET/SET of INTEGER objects at host:port. `timeout_s` bounds each request (no retries:
    the bridge decides what a missing answer means, and reports it at once)."""

    def __init__(self, host: str, port: int, credentials: SnmpCredentials, *, timeout_s: float = 0.5,
                 retries: int = 0):
        from pysnmp.hlapi.v3arch import asyncio as hlapi      # the field path's own dependency

        self._hlapi = hlapi
        self.name = f"{host}:{port}"
        self.address = (host, int(port))
        self.timeout_s, self.retries = float(timeout_s), int(retries)
        self.figures = LinkFigures()
        self._engine = hlapi.SnmpEngine()
        if credentials.community is not None:
            self._auth = hlapi.CommunityData(credentials.community, mpModel=1)
        else:
            self._auth = hlapi.UsmUserData(credentials.user, credentials.auth_key, credentials.priv_key,
                                           authProtocol=hlapi.usmHMACSHAAuthProtocol,
                                           privProtocol=hlapi.usmAesCfb128Protocol)
        self._target = None
        self._names_of: dict[tuple, list] = {}

    async def _request(self, generator, var_binds) -> list:
        # the command generators themselves, with ready ObjectNames: hlapi's get_cmd/set_cmd
        # resolve every OID against the MIB view, most of a request's CPU time here
        import asyncio

        from pysnmp.hlapi.v3arch.asyncio.cmdgen import LCD

        hlapi = self._hlapi
        if self._target is None:
            self._target = await hlapi.UdpTransportTarget.create(self.address, timeout=self.timeout_s,
                                                                 retries=self.retries)
            if self.address[0].startswith("127."):
                self._target.set_local_address(("127.0.0.1", 0))    # loopback stays loopback, both ends
        self.figures.requests += 1
        future = asyncio.get_running_loop().create_future()

        def done(_engine, _handle, indication, status, index, answer, _context):
            if not future.done():
                future.set_result((indication, status, index, answer))

        began = time.perf_counter()
        try:
            address, params = LCD.configure(self._engine, self._auth, self._target, b"")
            generator.send_varbinds(self._engine, address, None, b"", var_binds, done)
            indication, status, index, answer = await future
        except Exception as error:       # pysnmp raises its own kinds on a broken transport
            self._fail(LinkError(f"{self.name}: {type(error).__name__}: {error}"))
        took = time.perf_counter() - began
        if indication:
            text = str(indication)
            kind = LinkError if "timeout" in text.lower() else RefusedError
            self._fail(kind(f"{self.name}: {text}"))
        if int(status):
            what = answer[int(index) - 1][0] if 0 < int(index) <= len(answer) else "?"
            self._fail(RefusedError(f"{self.name}: {status.prettyPrint()} at {what}"))
        self.figures.round_trips_s.append(took)
        return list(answer)

    def _fail(self, error: FieldError):
        self.figures.failures += 1
        self.figures.last_error = str(error)
        raise error

    def _integers(self, oids: list[OID], answer: list) -> list[int]:
        from pyasn1.type import univ

        if len(answer) != len(oids):
            self._fail(ResponseError(f"{self.name}: {len(answer)} objects answered for {len(oids)} asked"))
        values = []
        for oid, (name, value) in zip(oids, answer):
            if tuple(name) != tuple(oid):
                self._fail(ResponseError(f"{self.name}: answered {name} for {'.'.join(map(str, oid))}"))
            if not isinstance(value, univ.Integer):
                self._fail(ResponseError(f"{self.name}: {'.'.join(map(str, oid))} = {value.prettyPrint()!r}: "
                                         f"not an INTEGER ({type(value).__name__})"))
            values.append(int(value))
        return values

    def _names(self, oids: tuple[OID, ...]) -> list:
        names = self._names_of.get(oids)
        if names is None:
            from pysnmp.proto import rfc1902
            names = self._names_of[oids] = [rfc1902.ObjectName(o) for o in oids]
        return names

    async def get(self, oids) -> list[int]:
        from pysnmp.entity.rfc3413 import cmdgen
        from pysnmp.proto import rfc1902

        oids = tuple(tuple(o) for o in oids)
        answer = await self._request(cmdgen.GetCommandGenerator(),
                                     [(name, rfc1902.Null("")) for name in self._names(oids)])
        return self._integers(list(oids), answer)

    async def set(self, pairs) -> None:
        """SET every (oid, value) in one PDU (the agent applies all or none) and check the echo."""
        from pysnmp.entity.rfc3413 import cmdgen
        from pysnmp.proto import rfc1902

        pairs = [(tuple(o), int(v)) for o, v in pairs]
        oids = tuple(o for o, _ in pairs)
        answer = await self._request(cmdgen.SetCommandGenerator(),
                                     [(name, rfc1902.Integer32(v)) for name, (_, v) in zip(self._names(oids), pairs)])
        echoed = self._integers(list(oids), answer)
        for (oid, value), back in zip(pairs, echoed):
            if back != value:
                self._fail(ResponseError(f"{self.name}: SET {'.'.join(map(str, oid))} = {value} echoed {back}"))

    def close(self) -> None:
        self._engine.close_dispatcher()


def close_loop(loop: asyncio.AbstractEventLoop, timeout_s: float = 2.0) -> None:
    """Close an SNMP side's event loop: what is still pending on it (a stop waiter, pysnmp's
    timer task that closing its dispatcher cancelled) is cancelled and ends here rather than as
    "Task was destroyed but it is pending!"; bounded by `timeout_s`, since a task that ignores
    its cancellation must not hold the exit."""
    pending = asyncio.all_tasks(loop)
    for task in pending:
        task.cancel()
    if pending:
        loop.run_until_complete(asyncio.wait(pending, timeout=timeout_s))
    loop.close()
