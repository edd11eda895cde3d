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

Control records (hub <-> client only, never a CAN frame, never delivered to python-can): the same
16-byte header with magic b"\xca\xc1", then ``length`` data bytes::

    offset size  field
    0      2     magic b"\xca\xc1" (``CONTROL_MAGIC``)
    2      1     kind: 1 AUTH (client -> hub, data = the commander token, 0..64 bytes, the first record
                 a client sends), 2 ROLE (hub -> client, the answer to AUTH: data[0] 1 = commander,
                 0 = refused; data[1] reason code), 3 MARK (hub owner -> authenticated clients, data =
                 u64 step: every frame the owner sent before it for that step has been sent)
    3      1     length of the data
    4      4     reserved, 0
    8      8     timestamp (f64, s), finite
    16     n     data

``pack_control(kind, data)`` / ``parse_control(buf, offset)`` write and read them; a control record
that breaks a rule is malformed as well.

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
from dataclasses import dataclass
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


class FixedRecords:
    """The wire records of a fixed sequence of data frames, packed with one ``struct`` call.

    ``frames``: (arbitration id, data length, FD, bit-rate switch) of each record, in order (standard ids,
    data frames; checked here by the same rules as every record, ValueError otherwise).
    ``pack(payloads, now) -> bytes``: the records with those payloads (one bytes of exactly its length per
    frame; struct pads a short one and truncates a long one, so callers pass the length they declared) and
    timestamp ``now`` (s, finite) -- byte for byte what ``pack_records`` writes for the same can.Messages
    with timestamp 0 and ``now``. For a sender of the same frames every step (the motor bus's six statuses
    or six commands): no can.Message, no per-frame header, one allocation for the whole step.
    """

    __slots__ = ("n_frames", "size", "_struct", "_fixed")

    def __init__(self, frames: Iterable[tuple[int, int, bool, bool]]) -> None:
        fmt, fixed = ["<"], []
        for arb, n, fd, brs in frames:
            flags = (F_FD if fd else 0) | (F_BRS if brs else 0)
            _record_size(MAGIC, flags, n, arb, 0.0)  # the rules of every record (MalformedRecordError)
            fmt.append(f"2sBBId{n}s")
            fixed.append((flags, n, arb))
        if not fixed:
            raise ValueError("FixedRecords needs at least one frame")
        self.n_frames = len(fixed)
        self._struct = struct.Struct("".join(fmt))
        self.size = self._struct.size
        self._fixed = tuple(fixed)

    def pack(self, payloads: Iterable[bytes], now: float) -> bytes:
        """The records with these payloads (one per frame, in order) and timestamp ``now``."""
        if not math.isfinite(now):
            raise ValueError(f"non-finite timestamp {now!r}")
        args: list[Any] = []
        for (flags, n, arb), data in zip(self._fixed, payloads, strict=True):
            args += (MAGIC, flags, n, arb, now, data)
        return self._struct.pack(*args)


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
    as ``error`` (the messages before it are good and returned); a control record there gives the shared
    ``CONTROL_AHEAD`` (``is_control`` tells it apart as before).
    """
    out: list[can.Message] = []
    pos, end = 0, len(buf)
    unpack, kinds, magic_ok = _HEADER_U16.unpack_from, _RECORD_KINDS, _MAGIC_U16
    while end - pos >= HEADER_SIZE:
        magic, fl_n, arb, ts = unpack(buf, pos)
        kind = kinds.get(fl_n) if magic == magic_ok else None
        if kind is None or arb > kind[1] or ts - ts != 0.0:
            if buf[pos : pos + 2] == CONTROL_MAGIC:  # a MARK after every step's frames: no exception built
                return out, pos, CONTROL_AHEAD
            return out, pos, _header_error(buf, pos)
        size, _max, dlc, ext, remote, err, fd, brs, esi = kind
        if end - pos < size:
            break
        out.append(new_message(ts, arb, ext, remote, err, channel, dlc, buf[pos + HEADER_SIZE : pos + size], fd, True,
                               brs, esi, False))  # fmt: skip
        pos += size
    return out, pos, None


# ---- control records (hub <-> client, never CAN frames) ------------------------------------------
CONTROL_MAGIC: Final = b"\xca\xc1"
#: ``parse_records``' error when it stops at a control record (not a CAN frame; ``parse_control`` reads it).
#: One instance, never raised: a MARK follows every step's frames, and an exception with its traceback per
#: step was the largest source of garbage-collector work in the autopilot (docs/performance.md).
CONTROL_AHEAD: Final = MalformedRecordError("a control record, not a CAN frame")
CONTROL_AUTH: Final = 1  # client -> hub: the commander token (data, 0..64 bytes)
CONTROL_ROLE: Final = 2  # hub -> client: (granted 0/1, reason code)
CONTROL_MARK: Final = 3  # hub owner -> authenticated clients: u64 step, sent after that step's frames
ROLE_REFUSED: Final = 0
ROLE_COMMANDER: Final = 1
#: ROLE reason codes (data[1]).
REASON_OK: Final = 0
REASON_OPEN_BUS: Final = 1  # the hub has no token: every client may send
REASON_BAD_TOKEN: Final = 2
REASON_NOT_FIRST: Final = 3  # AUTH after data records
REASON_TEXT: Final = {REASON_OK: "token accepted", REASON_OPEN_BUS: "open bus (the hub has no commander token)",
                      REASON_BAD_TOKEN: "wrong or missing commander token",
                      REASON_NOT_FIRST: "AUTH must be the first record a client sends"}
MAX_TOKEN_BYTES: Final = 64
_CONTROL_LENGTHS: Final = {CONTROL_AUTH: range(MAX_TOKEN_BYTES + 1), CONTROL_ROLE: range(2, 3),
                           CONTROL_MARK: range(8, 9)}
_U64: Final = struct.Struct("<Q")


@dataclass(frozen=True, slots=True)
class ControlRecord:
    """A hub <-> client control record: ``kind`` (CONTROL_AUTH / ROLE / MARK) and its data bytes."""

    kind: int
    data: bytes

    @property
    def mark(self) -> int:
        """The step of a MARK record (u64)."""
        return _U64.unpack(self.data)[0]


def pack_control(kind: int, data: bytes = b"", now: float | None = None) -> bytes:
    """One control record. Raises ValueError for an unknown kind or a length its kind does not allow."""
    lengths = _CONTROL_LENGTHS.get(kind)
    if lengths is None:
        raise ValueError(f"unknown control record kind {kind!r}")
    if len(data) not in lengths:
        raise ValueError(f"control record kind {kind}: {len(data)} data bytes not allowed")
    ts = time.time() if now is None else now
    return HEADER.pack(CONTROL_MAGIC, kind, len(data), 0, ts) + bytes(data)


def pack_mark(step: int, now: float | None = None) -> bytes:
    """A MARK control record for step ``step`` (0 <= step < 2**64)."""
    return pack_control(CONTROL_MARK, _U64.pack(step), now)


def is_control(buf: bytes | bytearray | memoryview, offset: int = 0) -> bool:
    """True if the bytes at ``offset`` start with the control magic (at least 2 bytes needed)."""
    return bytes(buf[offset : offset + 2]) == CONTROL_MAGIC


def parse_control(buf: bytes | bytearray | memoryview, offset: int = 0) -> tuple[int, ControlRecord | None]:
    """(record size, ControlRecord) at ``offset``; None if not complete yet (size is then the header's
    or, with fewer than HEADER_SIZE bytes, HEADER_SIZE). Raises MalformedRecordError."""
    if len(buf) - offset < HEADER_SIZE:
        return HEADER_SIZE, None
    magic, kind, n, reserved, ts = HEADER.unpack_from(buf, offset)
    if magic != CONTROL_MAGIC:
        raise MalformedRecordError(f"bad control magic {bytes(magic).hex()}")
    lengths = _CONTROL_LENGTHS.get(kind)
    if lengths is None:
        raise MalformedRecordError(f"unknown control record kind {kind}")
    if n not in lengths:
        raise MalformedRecordError(f"control record kind {kind} with {n} data bytes")
    if reserved != 0:
        raise MalformedRecordError("control record reserved field not 0")
    if not math.isfinite(ts):
        raise MalformedRecordError("non-finite timestamp")
    size = HEADER_SIZE + n
    if len(buf) - offset < size:
        return size, None
    return size, ControlRecord(kind, bytes(buf[offset + HEADER_SIZE : offset + size]))
