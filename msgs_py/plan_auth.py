"""Green plan authentication: per-intersection keys, the bytes a plan's HMAC covers, signing and
verifying (docs/ros.md, "Plan authentication").

Details: docs/internals.md, "Module notes", `msgs_py/plan_auth.py`."""
from __future__ import annotations

import hashlib
import hmac
import os
import secrets
import stat
import struct
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from pathlib import Path

from msgs_py.messages import GreenPlan

AUTH_KEY = "auth"
"""The KeyValue key of a plan's authentication tag."""
AUTH_SCHEME = "hmac-sha256"
_VERSION = b"tsc-ros/green_plan/v1"
_KEY_BYTES = 32
_LENGTH = struct.Struct(">I")
_HEX = frozenset("0123456789abcdef")

# why a plan failed authentication (the sim node's rejection kind is "unauthenticated")
UNSIGNED, MALFORMED_TAG, UNKNOWN_KEY, BAD_SIGNATURE, REPLAYED = (
    "unsigned", "malformed_tag", "unknown_key", "bad_signature", "replayed")
REASONS = (UNSIGNED, MALFORMED_TAG, UNKNOWN_KEY, BAD_SIGNATURE, REPLAYED)


class PlanKeyError(ValueError):
    """A key file that cannot be used (the message names the file and what is wrong)."""


def canonical_plan_bytes(plan: GreenPlan) -> bytes:
    """The bytes a plan's HMAC covers (module docstring): every field but `auth`."""
    texts = (plan.intersection, str(int(plan.decision_id)), str(int(plan.phase_index)),
             repr(float(plan.green_s)), repr(float(plan.delta_s)), repr(float(plan.stamp_s)), plan.controller)
    out = bytearray(_VERSION)
    for text in texts:
        data = text.encode()
        out += _LENGTH.pack(len(data)) + data
    return bytes(out)


@dataclass(frozen=True)
class PlanKey:
    secret: bytes
    key_id: str
    path: Path | None = None


def make_key(secret: bytes, path: Path | None = None) -> PlanKey:
    if len(secret) != _KEY_BYTES:
        raise PlanKeyError(f"plan key of {len(secret)} bytes: expected {_KEY_BYTES}")
    key_id = hashlib.sha256(b"tsc-ros plan key id\x00" + secret).hexdigest()[:16]
    return PlanKey(secret, key_id, path)


def _mac(plan: GreenPlan, key: PlanKey) -> str:
    return hmac.new(key.secret, canonical_plan_bytes(plan), hashlib.sha256).hexdigest()


def plan_tag(plan: GreenPlan, key: PlanKey) -> str:
    """The `auth` text of `plan` under `key`."""
    return f"{AUTH_SCHEME}:{key.key_id}:{_mac(plan, key)}"


def sign_plan(plan: GreenPlan, key: PlanKey) -> GreenPlan:
    """`plan` with its `auth` tag set."""
    return replace(plan, auth=plan_tag(plan, key))


def read_plan_key(path: str | Path) -> PlanKey:
    """The key in key file `path`; PlanKeyError naming the file if it is missing, readable by
    group or others, or does not hold exactly one line of 64 hex digits."""
    path = Path(path)
    try:
        info = path.stat()
    except FileNotFoundError:
        raise PlanKeyError(f"plan key file {path}: no such file") from None
    except OSError as error:
        raise PlanKeyError(f"plan key file {path}: {error.strerror}") from None
    if not stat.S_ISREG(info.st_mode):
        raise PlanKeyError(f"plan key file {path}: not a regular file")
    mode = stat.S_IMODE(info.st_mode)
    if mode & 0o077:
        raise PlanKeyError(f"plan key file {path} has mode {mode:04o}: group or others may access it; "
                           f"it must be readable by its owner only (chmod 600 {path})")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as error:
        raise PlanKeyError(f"plan key file {path}: cannot be read ({error})") from None
    lines = [line.strip() for line in text.splitlines() if line.strip() and not line.strip().startswith("#")]
    if len(lines) != 1:
        raise PlanKeyError(f"plan key file {path}: {len(lines)} key lines, expected one line of "
                           f"{2 * _KEY_BYTES} hex digits")
    try:
        secret = bytes.fromhex(lines[0])
    except ValueError:
        secret = b""
    if len(secret) != _KEY_BYTES:
        raise PlanKeyError(f"plan key file {path}: the key line is not {2 * _KEY_BYTES} hex digits")
    return make_key(secret, path)


def write_plan_key(path: str | Path, secret: bytes | None = None) -> PlanKey:
    """Write a key file (mode 0600; a fresh random key unless `secret`), replacing any file at
    `path` atomically: a reader sees the old key or the new one, never a part."""
    path = Path(path)
    key = make_key(secrets.token_bytes(_KEY_BYTES) if secret is None else secret, path)
    aside = path.with_name(f".{path.name}.{os.getpid()}.new")
    fd = os.open(aside, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        os.fchmod(fd, 0o600)          # whatever the umask
        os.write(fd, f"# tsc-ros green plan key {key.key_id}\n{key.secret.hex()}\n".encode())
    finally:
        os.close(fd)
    os.replace(aside, path)
    return key


def key_file_name(ros_name: str) -> str:
    """The file of an intersection's key in a keys directory (by its ROS name, msgs_py.names)."""
    return f"{ros_name}.key"


class KeyFile:
    """A key file in use: its key, reread when the file changes (`reload`)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.key = read_plan_key(self.path)
        self._seen = self._signature()

    def _signature(self):
        try:
            info = self.path.stat()
        except OSError:
            return None
        return info.st_ino, info.st_mtime_ns, info.st_size, info.st_mode

    def reload(self) -> PlanKey | None:
        """The new key if the file changed to a readable key file since the last look, else
        None; PlanKeyError if it changed to something unusable (the key in use stays)."""
        seen = self._signature()
        if seen == self._seen:
            return None
        self._seen = seen
        key = read_plan_key(self.path)
        if key.key_id == self.key.key_id:
            return None
        self.key = key
        return key


class PlanVerifier:
    """The sim node's side: checks a decoded plan against its intersection's keys (current, and
    the previous one for `rotation_window_s` after a change) and the replay rule."""

    def __init__(self, key_files: Mapping[str, str | Path], rotation_window_s: float = 60.0,
                 clock: Callable[[], float] = time.monotonic):
        self.files = {ident: KeyFile(path) for ident, path in key_files.items()}
        self.rotation_window_s = rotation_window_s
        self._clock = clock
        self._previous: dict[str, tuple[PlanKey, float]] = {}     # ident -> (key, accepted until)
        self._last_decision: dict[str, int] = {}

    def reload(self) -> list[str]:
        """Look at every key file; returns what happened, one line per change or refusal."""
        return [line for ident in self.files for line in self._reload(ident)]

    def _reload(self, ident: str) -> list[str]:
        keys = self.files[ident]
        old = keys.key
        try:
            new = keys.reload()
        except PlanKeyError as error:
            return [f"{ident}: {error}; still using key {old.key_id}"]
        if new is None:
            return []
        self._previous[ident] = (old, self._clock() + self.rotation_window_s)
        return [f"{ident}: key {new.key_id} from {keys.path}; the previous key {old.key_id} is accepted "
                f"for {self.rotation_window_s:g} s more"]

    def _key(self, ident: str, key_id: str) -> PlanKey | None:
        current = self.files[ident].key
        if key_id == current.key_id:
            return current
        previous = self._previous.get(ident)
        if previous is not None and key_id == previous[0].key_id and self._clock() < previous[1]:
            return previous[0]
        return None

    def verify(self, ident: str, plan: GreenPlan) -> tuple[str | None, list[str]]:
        """(None if `plan`, received on `ident`'s topic, is authentic and new, else one of
        REASONS; key changes noticed meanwhile, as `reload` gives them)."""
        notes: list[str] = []
        if not plan.auth:
            return UNSIGNED, notes
        scheme, _, rest = plan.auth.partition(":")
        key_id, _, mac = rest.partition(":")
        if scheme != AUTH_SCHEME or not key_id or len(mac) != 64 or not set(mac) <= _HEX:
            return MALFORMED_TAG, notes
        key = self._key(ident, key_id)
        if key is None:
            notes = self._reload(ident)       # a signer that saw a new key before we did
            key = self._key(ident, key_id)
            if key is None:
                return UNKNOWN_KEY, notes
        if not hmac.compare_digest(mac, _mac(plan, key)):
            return BAD_SIGNATURE, notes
        if plan.decision_id <= self._last_decision.get(ident, -1):
            return REPLAYED, notes
        self._last_decision[ident] = plan.decision_id
        return None, notes
