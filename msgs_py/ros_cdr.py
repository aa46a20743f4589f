"""The CDR wire bytes of diagnostic_msgs/msg/DiagnosticArray, without rclpy message objects.

Details: docs/internals.md, "Module notes", `msgs_py/ros_cdr.py`."""
from __future__ import annotations

import itertools
import struct
from collections.abc import Sequence
from typing import NamedTuple

_ENCAPSULATION_LE = b"\x00\x01\x00\x00"
_U32 = struct.Struct("<I")
_STAMP = struct.Struct("<iI")
_PAD = (b"", b"\x00\x00\x00", b"\x00\x00", b"\x00")   # by current length mod 4
_NUL_PAD = tuple(b"\x00" * (1 + n) for n in range(4))     # a string's NUL and n bytes of padding


# per length byte L of a string (its text's length + 1): L - 1, and the padding after the string
_TEXT_LENGTH = bytes(max(b - 1, 0) for b in range(256))
_PADDING_AFTER = bytes((-b) & 3 for b in range(256))


class CdrError(ValueError):
    """Bytes that are not a little-endian CDR DiagnosticArray."""


class Stamp(NamedTuple):
    sec: int
    nanosec: int


class Header(NamedTuple):
    stamp: Stamp
    frame_id: str


class KeyValue(NamedTuple):
    key: str
    value: str


class Status(NamedTuple):
    level: bytes
    name: str
    message: str
    hardware_id: str
    values: list[KeyValue]


class DiagnosticArrayView(NamedTuple):
    header: Header
    status: list[Status]


def cdr_string(text: str) -> bytes:
    """`text` as a CDR string (length with NUL, bytes, NUL), unaligned."""
    data = text.encode()
    return _U32.pack(len(data) + 1) + data + b"\x00"


def cdr_key(text: str) -> bytes:
    """`text` as a CDR string followed by the padding that aligns what comes next, for a string
    that itself starts aligned (every KeyValue key does): the form `write_diagnostic_array`
    takes keys in."""
    data = cdr_string(text)
    return data + _PAD[len(data) & 3]


def write_diagnostic_array(sec: int, nanosec: int, frame_id: str,
                           statuses: Sequence[tuple[int, str, str, str, Sequence[bytes], Sequence[str]]]) -> bytes:
    """The serialized DiagnosticArray of header (sec, nanosec, frame_id) and `statuses`.

    Each status is (level, name, message, hardware_id, keys, values): its KeyValues' keys, each
    as `cdr_key(key)`, and their values as str, as many. Keys come pre-encoded because they
    repeat from message to message and callers cache them.
    """
    out = bytearray(_ENCAPSULATION_LE)
    out += _STAMP.pack(sec, nanosec)
    out += cdr_string(frame_id)
    out += _PAD[len(out) & 3]
    out += _U32.pack(len(statuses))
    pack = _U32.pack
    for level, name, message, hardware_id, keys, values in statuses:
        if len(keys) != len(values):
            raise ValueError(f"{len(keys)} keys for {len(values)} values")
        out.append(level)
        for text in (name, message, hardware_id):
            out += _PAD[len(out) & 3]
            out += cdr_string(text)
        out += _PAD[len(out) & 3]
        out += pack(len(keys))
        # every key starts aligned and carries its own trailing padding; each value is followed
        # by the padding that aligns the next key (the last one's is cut off below), so a
        # value's bytes do not depend on where it stands and repeated values are encoded once.
        # Keys and values are interleaved by slice assignment, not a loop of appends.
        encoded = list(map(_VALUE_CDR.get, values))
        if None in encoded:
            encoded = [e if e is not None else _value_cdr(v) for e, v in zip(encoded, values)]
        parts = [b""] * (2 * len(keys))
        parts[0::2], parts[1::2] = keys, encoded
        out += b"".join(parts)
        if values:
            tail = (-(len(values[-1].encode()) + 1)) & 3
            if tail:
                del out[-tail:]
    return bytes(out)


_VALUE_CDR: dict[str, bytes] = {}     # value text -> its CDR string and the padding after it


def _value_cdr(value: str) -> bytes:
    data = value.encode()
    encoded = _U32.pack(len(data) + 1) + data + _NUL_PAD[(-(len(data) + 1)) & 3]
    if len(_VALUE_CDR) >= 4096:        # frames' values repeat (counts, phases, flags); speeds less
        _VALUE_CDR.clear()
    _VALUE_CDR[value] = encoded
    return encoded


def _string(data: bytes, pos: int) -> tuple[str, int]:
    """The CDR string at `pos` (aligned first) and the position after it; CdrError if it is not
    one. struct.error / UnicodeDecodeError for bytes cut short or not UTF-8 (the readers turn
    them into CdrError)."""
    pos += (-pos) & 3                  # aligned from the buffer start: 4 is a multiple of 4
    (length,) = _U32.unpack_from(data, pos)
    start, stop = pos + 4, pos + 4 + length
    if length < 1 or stop > len(data) or data[stop - 1] != 0:
        raise CdrError(f"bad string at byte {pos}")
    return data[start:stop - 1].decode(), stop


def _count(data: bytes, pos: int) -> tuple[int, int]:
    """The sequence length at `pos` (aligned first) and the position after it."""
    pos += (-pos) & 3
    (n,) = _U32.unpack_from(data, pos)
    if n > len(data):
        raise CdrError(f"bad sequence length {n} at byte {pos}")
    return n, pos + 4


def read_header(data: bytes) -> Header:
    """Only the header (stamp, frame_id) of the serialized DiagnosticArray `data`: a few
    microseconds, for deciding whether a message is worth reading in full."""
    if data[:2] != _ENCAPSULATION_LE[:2]:
        raise CdrError(f"not little-endian CDR (encapsulation {bytes(data[:4])!r})")
    try:
        sec, nanosec = _STAMP.unpack_from(data, 4)
        return Header(Stamp(sec, nanosec), _string(data, 12)[0])
    except (struct.error, UnicodeDecodeError) as error:
        raise CdrError(f"truncated or corrupt DiagnosticArray header: {error}") from None


def _tail_texts(data: bytes, pos: int, n: int) -> list[bytes] | None:
    """The 2n texts (as bytes) of n KeyValues that fill `data` from `pos` to its end, when they
    lie as `write_diagnostic_array` writes them: zero padding, and every text non-empty and
    shorter than 255 bytes (so each length is one non-zero byte and three zeros). Read with bytes
    operations that run in C, not string by string: splitting at the zero bytes leaves each
    length byte and each text in turn, and the lengths and the total size are then checked
    against the texts. None for anything else (rclpy's bytes, whose padding is not zeroed; an
    empty or long text; anything malformed), which the caller reads string by string.

    Bytes this accepts and the string-by-string reader refuses: zero runs placed otherwise with
    the same total, giving the texts that are there; never other texts than the bytes hold. No
    text it returns contains a zero byte."""
    if n == 0:
        return None
    pos += (-pos) & 3
    pieces = list(filter(None, data[pos:].split(b"\x00")))
    if len(pieces) != 4 * n:
        return None
    lengths, texts = b"".join(pieces[0::2]), pieces[1::2]
    try:
        if len(lengths) != 2 * n or lengths.translate(_TEXT_LENGTH) != bytes(map(len, texts)):
            return None
    except ValueError:          # a text of 256 bytes or more
        return None
    if 8 * n + sum(lengths) + sum(lengths[:-1].translate(_PADDING_AFTER)) != len(data) - pos:
        return None
    return texts


def _tail_strings(data: bytes, pos: int, n: int) -> list[str] | None:
    """`_tail_texts` decoded: the 2n strings, key, value, key, ... (None as there, or when a
    text is not UTF-8)."""
    texts = _tail_texts(data, pos, n)
    if texts is None:
        return None
    try:
        return b"\x00".join(texts).decode().split("\x00")
    except UnicodeDecodeError:
        return None


def read_single_status(data: bytes) -> tuple[str, str, bytes, list[str]] | None:
    """For the bytes of a DiagnosticArray of exactly one status whose KeyValues lie as
    `write_diagnostic_array` writes them (`_tail_texts`): (header.frame_id, the status's name,
    its keys' UTF-8 bytes joined by zero bytes, its value texts), without decoding the keys (a
    caller that knows the key sequence compares the bytes). None for anything else, which
    `read_diagnostic_array` reads (or refuses, saying why)."""
    if data[:2] != _ENCAPSULATION_LE[:2]:
        return None
    try:
        frame_id, pos = _string(data, 12)
        n_status, pos = _count(data, pos)
        if n_status != 1:
            return None
        name, pos = _string(data, pos + 1)          # after the status's level octet
        _, pos = _string(data, pos)                  # message
        _, pos = _string(data, pos)                  # hardware_id
        n, pos = _count(data, pos)
        pairs = _tail_texts(data, pos, n)
        if pairs is None:
            return None
        return frame_id, name, b"\x00".join(pairs[0::2]), b"\x00".join(pairs[1::2]).decode().split("\x00")
    except (CdrError, struct.error, UnicodeDecodeError):
        return None


def read_diagnostic_array(data: bytes) -> DiagnosticArrayView:
    """The DiagnosticArray in `data` (as `write_diagnostic_array` or rclpy serialized it)."""
    if data[:2] != _ENCAPSULATION_LE[:2]:
        raise CdrError(f"not little-endian CDR (encapsulation {bytes(data[:4])!r})")
    unpack = _U32.unpack_from
    end = len(data)
    try:
        sec, nanosec = _STAMP.unpack_from(data, 4)
        frame_id, pos = _string(data, 12)
        n_status, pos = _count(data, pos)
        statuses = []
        for k in range(n_status):
            level = data[pos:pos + 1]
            name, pos = _string(data, pos + 1)
            message, pos = _string(data, pos)
            hardware_id, pos = _string(data, pos)
            n_values, pos = _count(data, pos)
            strings = _tail_strings(data, pos, n_values) if k == n_status - 1 else None
            if strings is not None:      # the last status's KeyValues run to the end
                # KeyValues made as tuple.__new__ makes them (what KeyValue(k, v) does, in C)
                pairs = zip(strings[0::2], strings[1::2])
                statuses.append(Status(bytes(level), name, message, hardware_id,
                                       list(map(tuple.__new__, itertools.repeat(KeyValue, n_values), pairs))))
                break
            values = []
            append = values.append
            # the hot loop of a detector frame (60-odd pairs): inlined string reads
            for _ in range(n_values):
                pos += (-pos) & 3            # aligned from the buffer start: 4 is a multiple of 4
                (length,) = unpack(data, pos)
                start, pos = pos + 4, pos + 4 + length
                if length < 1 or pos > end or data[pos - 1] != 0:
                    raise CdrError(f"bad string at byte {start - 4}")
                key = data[start:pos - 1].decode()
                pos += (-pos) & 3
                (length,) = unpack(data, pos)
                start, pos = pos + 4, pos + 4 + length
                if length < 1 or pos > end or data[pos - 1] != 0:
                    raise CdrError(f"bad string at byte {start - 4}")
                append(KeyValue(key, data[start:pos - 1].decode()))
            statuses.append(Status(bytes(level), name, message, hardware_id, values))
    except (struct.error, UnicodeDecodeError) as error:
        raise CdrError(f"truncated or corrupt DiagnosticArray: {error}") from None
    return DiagnosticArrayView(Header(Stamp(sec, nanosec), frame_id), statuses)
