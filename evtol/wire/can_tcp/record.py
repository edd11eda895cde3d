"""The evtol_tcp wire record: one python-can message <-> one record of bytes (format version 1).

Wire record (little-endian), one per CAN frame, ``HEADER`` (16 bytes) then ``length`` data bytes::

    offset size  field
    0      2     magic b"\\xca\\x01" (0xCA, format version 1)
    2      1     flags: bit0 extended id, bit1 FD, bit2 bit-rate switch, bit3 error-state
                 indicator, bit4 remote frame, bit5 error frame; bits 6-7 must be 0
    3      1     length: data bytes (classic 0..8; FD 0..8, 12, 16, 20, 24, 32, 48, 64);
                 for a remote frame the DLC, and no data bytes follow
    4      4     arbitration id (u32; <= 0x7FF standard, <= 0x1FFFFFFF extended)
    8      8     timestamp (f64, s): the sender's msg.timestamp if non-zero, else its time.time()
    16     n     data

A record that breaks any rule above is malformed (``MalformedRecordError``, the message says which
rule; ``check_header`` is the one statement of the rules).

Inputs/outputs: ``pack_record(msg)`` / ``pack_records(msgs)`` -> bytes (ValueError for a frame no
CAN bus could carry); ``parse_record(buf, offset)`` -> (size, can.Message | None) and
``parse_records(buf)`` -> (messages, bytes used, error) read records as they arrive on a stream;
``unpack_record(buf, offset)`` -> can.Message of one complete record. ``new_message`` is
can.Message's constructor called positionally (the fast form).
"""

from __future__ import annotations

import inspect
import math
import struct
import time
from collections.abc import Callable, Iterable
from typing import Any, Final

import can

MAGIC: Final = b"\xca\x01"
HEADER: Final = struct.Struct("<2sBBId")  # magic, flags, length, arbitration id, timestamp
HEADER_SIZE: Final = HEADER.size  # 16
FD_LENGTHS: Final = frozenset((*range(9), 12, 16, 20, 24, 32, 48, 64))
MAX_RECORD_SIZE: Final = HEADER_SIZE + 64

F_EXTENDED: Final = 0x01
F_FD: Final = 0x02
F_BRS: Final = 0x04
F_ESI: Final = 0x08
F_REMOTE: Final = 0x10
F_ERROR: Final = 0x20
_F_KNOWN: Final = 0x3F


class MalformedRecordError(ValueError):
    """A wire record that violates the framing rules (the message says which)."""


# can.Message's constructor arguments in python-can 4.x order. Passed by keyword they cost 2.5-6x as
# much as passed by position (measured: 0.9-2.2 us against 0.36 us per frame), so ``new_message`` is
# can.Message itself when its signature has exactly this order, else an adapter passing them by name.
MESSAGE_ARGS: Final = (
    "timestamp", "arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame", "channel", "dlc", "data",
    "is_fd", "is_rx", "bitrate_switch", "error_state_indicator", "check",
)  # fmt: skip


def _positional_message_constructor() -> Callable[..., can.Message]:
    try:
        params = tuple(inspect.signature(can.Message).parameters)
    except (TypeError, ValueError):
        params = ()
    if params == MESSAGE_ARGS:
        return can.Message

    def by_keyword(*args: Any) -> can.Message:
        return can.Message(**dict(zip(MESSAGE_ARGS, args, strict=True)))

    return by_keyword


new_message: Final[Callable[..., can.Message]] = _positional_message_constructor()
"""``new_message(timestamp, arbitration_id, is_extended_id, is_remote_frame, is_error_frame, channel,
dlc, data, is_fd, is_rx, bitrate_switch, error_state_indicator, check) -> can.Message`` (all 13)."""


def _pack(msg: can.Message, now: float | None) -> tuple[bytes, bytes | bytearray]:
    """(16-byte header, data bytes) of ``msg``'s record; ValueError for a frame no CAN bus could carry."""
    data = msg.data
    n = len(data) if data is not None else 0
    if not n:
        data = b""
    elif type(data) is not bytearray and type(data) is not bytes:
        data = bytes(data)
    arb = msg.arbitration_id
    if msg.is_extended_id:
        flags = F_EXTENDED
        if not 0 <= arb <= 0x1FFFFFFF:
            raise ValueError(f"extended arbitration id {arb:#x} out of range")
    else:
        flags = 0
        if not 0 <= arb <= 0x7FF:
            raise ValueError(f"standard arbitration id {arb:#x} > 0x7FF")
    remote = msg.is_remote_frame
    if msg.is_fd:
        flags |= F_FD
        if msg.bitrate_switch:
            flags |= F_BRS
        if msg.error_state_indicator:
            flags |= F_ESI
        if n not in FD_LENGTHS:
            raise ValueError(f"CAN FD payload of {n} bytes is not a valid FD length")
        if remote:
            raise ValueError("CAN FD has no remote frames")
    elif n > 8:
        raise ValueError(f"classic CAN payload of {n} bytes > 8 (set is_fd=True for CAN FD)")
    if remote:
        flags |= F_REMOTE
        n, data = msg.dlc, b""
        if not 0 <= n <= 8:
            raise ValueError(f"remote frame DLC {n} out of 0..8")
    if msg.is_error_frame:
        flags |= F_ERROR
    ts = msg.timestamp
    if not ts:
        ts = time.time() if now is None else now
    if not math.isfinite(ts):
        raise ValueError(f"non-finite timestamp {ts!r}")
    return HEADER.pack(MAGIC, flags, n, arb, ts), data


def pack_record(msg: can.Message, now: float | None = None) -> bytes:
    """One wire record for ``msg``. Raises ValueError for a message no CAN bus could carry.

    ``now``: timestamp to use when ``msg.timestamp`` is 0 (default: time.time()).
    """
    head, data = _pack(msg, now)
    return head + data


def pack_records(msgs: Iterable[can.Message], now: float | None = None) -> bytes:
    """The records of ``msgs``, concatenated in order (one copy of each payload).

    Raises ValueError for the first message no CAN bus could carry (nothing is returned then).
    ``now``: timestamp for messages whose ``timestamp`` is 0 (default: one time.time() for all).
    """
    if now is None:
        now = time.time()
    parts: list[bytes | bytearray] = []
    for m in msgs:
        parts += _pack(m, now)
    return b"".join(parts)


def check_header(buf: bytes | bytearray | memoryview, offset: int = 0) -> int:
    """Validate the header at ``offset``; return the full record size. Raises MalformedRecordError."""
    return _record_size(*HEADER.unpack_from(buf, offset))


def _record_size(magic: bytes, flags: int, n: int, arb: int, ts: float) -> int:
    if magic != MAGIC:
        raise MalformedRecordError(f"bad magic {bytes(magic).hex()}")
    if flags & ~_F_KNOWN:
        raise MalformedRecordError(f"unknown flag bits {flags:#04x}")
    if flags & F_FD:
        if n not in FD_LENGTHS:
            raise MalformedRecordError(f"FD length {n} invalid")
        if flags & F_REMOTE:
            raise MalformedRecordError("FD remote frame")
    else:
        if flags & (F_BRS | F_ESI):
            raise MalformedRecordError("BRS/ESI flag on a classic frame")
        if n > 8:
            raise MalformedRecordError(f"classic length {n} > 8")
    if arb > _max_id(flags):
        raise MalformedRecordError(f"arbitration id {arb:#x} out of range")
    if not math.isfinite(ts):
        raise MalformedRecordError("non-finite timestamp")
    return HEADER_SIZE + (0 if flags & F_REMOTE else n)


def _max_id(flags: int) -> int:
    return 0x1FFFFFFF if flags & F_EXTENDED else 0x7FF


# The same header read as (magic u16, flags | length << 8 as u16, id, timestamp), and every valid
# (flags, length) pair -> (record size, max id, dlc, extended, remote, error, fd, brs, esi). The
# table is filled by ``_record_size`` itself (the one statement of the rules), so the fast checks
# below accept exactly what ``check_header`` accepts; on a rejection, ``check_header`` says why.
_HEADER_U16: Final = struct.Struct("<HHId")
_MAGIC_U16: Final = int.from_bytes(MAGIC, "little")
_RecordKind = tuple[int, int, int, bool, bool, bool, bool, bool, bool]


def _record_kinds() -> dict[int, _RecordKind]:
    kinds: dict[int, _RecordKind] = {}
    for flags in range(_F_KNOWN + 1):  # any other bit is invalid
        for n in sorted(FD_LENGTHS):  # it holds 0..8 too: no other length is valid (tested exhaustively)
            try:
                size = _record_size(MAGIC, flags, n, 0, 0.0)
            except MalformedRecordError:
                continue
            kinds[flags | n << 8] = (size, _max_id(flags), n, bool(flags & F_EXTENDED), bool(flags & F_REMOTE),
                                     bool(flags & F_ERROR), bool(flags & F_FD), bool(flags & F_BRS),
                                     bool(flags & F_ESI))  # fmt: skip
    return kinds


_RECORD_KINDS: Final = _record_kinds()


def _header_error(buf: bytes | bytearray | memoryview, offset: int) -> MalformedRecordError:
    """The error ``check_header`` raises for the (rejected) header at ``offset``."""
    try:
        check_header(buf, offset)
    except MalformedRecordError as exc:
        return exc
    return MalformedRecordError("header rejected")  # unreachable: the table and check_header agree


def unpack_record(buf: bytes | bytearray | memoryview, offset: int = 0, channel: Any = None) -> can.Message:
    """The can.Message (is_rx=True) of the complete record at ``offset``. Raises MalformedRecordError."""
    size, msg = parse_record(buf, offset, channel)
    if msg is None:
        raise MalformedRecordError(f"incomplete record: {len(buf) - offset} of {size} bytes")
    return msg


def parse_record(
    buf: bytes | bytearray | memoryview, offset: int = 0, channel: Any = None
) -> tuple[int, can.Message | None]:
    """(record size, message) at ``offset``; message None if the record is not complete yet.

    ``buf`` must hold at least HEADER_SIZE bytes from ``offset``. Raises MalformedRecordError.
    """
    magic, fl_n, arb, ts = _HEADER_U16.unpack_from(buf, offset)
    kind = _RECORD_KINDS.get(fl_n) if magic == _MAGIC_U16 else None
    if kind is None or arb > kind[1] or ts - ts != 0.0:  # ts - ts is NaN for inf and NaN
        raise _header_error(buf, offset)
    size, _max, dlc, ext, remote, err, fd, brs, esi = kind
    if len(buf) - offset < size:
        return size, None
    data = buf[offset + HEADER_SIZE : offset + size]  # a bytearray slice is kept by can.Message as is
    return size, new_message(ts, arb, ext, remote, err, channel, dlc, data, fd, True, brs, esi, False)


def parse_records(
    buf: bytes | bytearray | memoryview, channel: Any = None
) -> tuple[list[can.Message], int, MalformedRecordError | None]:
    """Every complete record at the start of ``buf`` as can.Message: (messages, bytes used, error).

    Scanning stops at the first incomplete record, or at the first bad header, which is returned
    as ``error`` (the messages before it are good and returned).
    """
    out: list[can.Message] = []
    pos, end = 0, len(buf)
    unpack, kinds, magic_ok = _HEADER_U16.unpack_from, _RECORD_KINDS, _MAGIC_U16
    while end - pos >= HEADER_SIZE:
        magic, fl_n, arb, ts = unpack(buf, pos)
        kind = kinds.get(fl_n) if magic == magic_ok else None
        if kind is None or arb > kind[1] or ts - ts != 0.0:
            return out, pos, _header_error(buf, pos)
        size, _max, dlc, ext, remote, err, fd, brs, esi = kind
        if end - pos < size:
            break
        out.append(new_message(ts, arb, ext, remote, err, channel, dlc, buf[pos + HEADER_SIZE : pos + size], fd, True,
                               brs, esi, False))  # fmt: skip
        pos += size
    return out, pos, None
