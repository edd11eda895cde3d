"""CAN over TCP loopback: a python-can interface (``evtol_tcp``) and the bus hub the plant owns.

There is no SocketCAN ``vcan`` on these machines and multicast is not allowed, so the motor bus
crosses processes as a star: ``TcpCanHub`` (in the plant process) listens on 127.0.0.1:4561 and
gives every frame any participant sends to every OTHER participant, in order per sender. The
plant itself is a participant without a socket (``hub.local_bus()``). Other processes attach with
``TcpCanBus``, registered under python-can's ``can.interface`` entry point as ``evtol_tcp``::

    bus = can.Bus(interface="evtol_tcp", channel="127.0.0.1:4561")
    python -m can.logger -i evtol_tcp -c 127.0.0.1:4561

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

A record that breaks any rule above is malformed: the hub counts it and drops that connection
(a byte stream cannot be resynchronised reliably); the client raises ``can.CanOperationError``.

Timing: the hub has no thread. The plant drives it with ``hub.poll(timeout_s)`` (selectors), or
implicitly through ``local_bus().recv(timeout)``, which polls until a frame arrives or the timeout
passes. Sends are non-blocking; a participant whose unsent backlog exceeds
``max_backlog_bytes`` is dropped and counted, never waited for.
"""

from __future__ import annotations

import collections
import inspect
import ipaddress
import math
import selectors
import socket
import struct
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any, Final

import can

DEFAULT_HOST: Final = "127.0.0.1"
DEFAULT_PORT: Final = 4561
DEFAULT_CHANNEL: Final = f"{DEFAULT_HOST}:{DEFAULT_PORT}"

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

_RECV_CHUNK: Final = 65536


class MalformedRecordError(ValueError):
    """A wire record that violates the framing rules (the message says which)."""


# ---- addresses ------------------------------------------------------------------------------------
def _loopback_host(host: str) -> str:
    """``host`` if it is an IPv4 loopback literal (127.0.0.0/8); 'localhost' means 127.0.0.1."""
    if host == "localhost":
        return DEFAULT_HOST
    try:
        addr = ipaddress.ip_address(host)
    except ValueError:
        raise ValueError(
            f"address {host!r} is not an IPv4 literal; the motor bus is loopback only (127.0.0.0/8)"
        ) from None
    if addr.version != 4 or not addr.is_loopback:
        raise ValueError(f"address {host!r} is not loopback; the motor bus is loopback only (127.0.0.0/8)")
    return host


def parse_channel(channel: Any) -> tuple[str, int]:
    """'127.0.0.1:4561', '4561', ':4561' or an int port -> (host, port). Loopback only."""
    if channel is None or channel == "":
        return DEFAULT_HOST, DEFAULT_PORT
    if isinstance(channel, int) and not isinstance(channel, bool):
        host, port_text = DEFAULT_HOST, str(channel)
    elif isinstance(channel, str):
        host, sep, port_text = channel.strip().rpartition(":")
        if not sep:
            host, port_text = DEFAULT_HOST, channel.strip()
        host = host or DEFAULT_HOST
    else:
        raise ValueError(f"channel must be 'host:port' or a port number, got {channel!r}")
    try:
        port = int(port_text)
    except ValueError:
        raise ValueError(f"channel {channel!r}: port {port_text!r} is not an integer") from None
    if not 0 <= port <= 65535:
        raise ValueError(f"channel {channel!r}: port must be in 0..65535")
    return _loopback_host(host), port


# ---- records --------------------------------------------------------------------------------------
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

    Like ``split_records``: scanning stops at the first incomplete record or at the first bad
    header, returned as ``error`` (the messages before it are good and returned).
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


def split_records(buf: bytes | bytearray) -> tuple[list[bytes], int, MalformedRecordError | None]:
    """Complete records at the start of ``buf``: (records as bytes, bytes they use, error).

    Scanning stops at the first incomplete record, or at the first bad header, which is returned
    as ``error`` (the records before it are good and returned).
    """
    out: list[bytes] = []
    pos, end = 0, len(buf)
    unpack, kinds, magic_ok = _HEADER_U16.unpack_from, _RECORD_KINDS, _MAGIC_U16
    while end - pos >= HEADER_SIZE:
        magic, fl_n, arb, ts = unpack(buf, pos)
        kind = kinds.get(fl_n) if magic == magic_ok else None
        if kind is None or arb > kind[1] or ts - ts != 0.0:
            return out, pos, _header_error(buf, pos)
        size = kind[0]
        if end - pos < size:
            break
        out.append(bytes(buf[pos : pos + size]))
        pos += size
    return out, pos, None


# ---- the hub --------------------------------------------------------------------------------------
@dataclass
class HubStats:
    """Counters of a TcpCanHub (mutable; the hub updates them)."""

    clients_accepted: int = 0
    clients_refused: int = 0  # over max_clients
    clients_closed: int = 0  # peer closed or reset the connection
    clients_dropped_malformed: int = 0
    clients_dropped_backlog: int = 0  # unsent backlog over max_backlog_bytes
    frames_received: int = 0  # valid records from TCP participants
    frames_sent_local: int = 0  # frames the local participant sent
    frames_delivered: int = 0  # record copies queued for other participants (TCP and local)
    malformed_records: int = 0  # bad headers, and partial records cut off by a disconnect
    local_queue_drops: int = 0  # oldest local frames dropped because nobody read them


class _Client:
    __slots__ = ("sock", "peer", "inbuf", "outbuf", "writing")

    def __init__(self, sock: socket.socket, peer: Any) -> None:
        self.sock = sock
        self.peer = peer
        self.inbuf = bytearray()
        self.outbuf = bytearray()
        self.writing = False


class TcpCanHub:
    """CAN bus hub on TCP loopback, driven by the owner's loop (no threads).

    Ports: listens on (host, port); port 0 lets the OS choose (see ``address`` / ``channel``).
    Bus semantics: a frame from any participant (TCP client or the local endpoint) is delivered to
    every other participant, in order per sender; a participant never gets its own frames. A
    participant attached later sees only later frames.

    Parameters: host must be in 127.0.0.0/8 (ValueError otherwise); max_clients TCP participants
    (more are accepted and closed at once, counted); max_backlog_bytes of unsent data per client
    before it is dropped; local_queue_len frames kept for the local endpoint before the oldest is
    dropped (counted).
    """

    def __init__(
        self,
        host: str = DEFAULT_HOST,
        port: int = DEFAULT_PORT,
        *,
        max_clients: int = 16,
        max_backlog_bytes: int = 4 << 20,
        local_queue_len: int = 100_000,
    ) -> None:
        host = _loopback_host(host)
        if not 0 <= port <= 65535:
            raise ValueError(f"port must be in 0..65535, got {port}")
        self.max_clients = max_clients
        self.max_backlog_bytes = max_backlog_bytes
        self.local_queue_len = local_queue_len
        self.stats = HubStats()
        self.last_drop_reason: str | None = None  # why the hub last dropped a participant
        self._clients: dict[int, _Client] = {}
        self._local: collections.deque[can.Message] = collections.deque()  # parsed once, on arrival
        self._local_bus: HubLocalBus | None = None
        self._dirty: set[int] = set()
        self._sel = selectors.DefaultSelector()
        self._listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            self._listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self._listener.bind((host, port))
            self._listener.listen(max_clients)
            self._listener.setblocking(False)
            self._sel.register(self._listener, selectors.EVENT_READ, None)
        except OSError:
            self._listener.close()
            self._sel.close()
            raise
        self._closed = False
        host, port = self._listener.getsockname()[:2]
        self._address: tuple[str, int] = (host, port)
        self._channel = f"{host}:{port}"

    # ---- properties -----------------------------------------------------------------------------
    @property
    def address(self) -> tuple[str, int]:
        """(host, port) actually bound."""
        return self._address

    @property
    def channel(self) -> str:
        """'host:port' for ``can.Bus(interface='evtol_tcp', channel=...)``."""
        return self._channel

    @property
    def n_clients(self) -> int:
        """Connected TCP participants (accepted by a poll)."""
        return len(self._clients)

    @property
    def closed(self) -> bool:
        return self._closed

    # ---- driving --------------------------------------------------------------------------------
    def poll(self, timeout_s: float | None = 0.0) -> int:
        """Wait up to ``timeout_s`` (None: until something happens) for socket events, accept,
        read, route and flush once. Returns the number of frames received from TCP participants.
        """
        if self._closed:
            raise can.CanOperationError("hub is closed")
        if self._dirty:
            self._flush_all()
        received = 0
        for key, events in self._sel.select(timeout_s):
            if key.data is None:
                self._accept()
                continue
            fd = key.data
            client = self._clients.get(fd)
            if client is None:
                continue
            if events & selectors.EVENT_READ:
                received += self._read(client)
            if events & selectors.EVENT_WRITE and fd in self._clients:
                self._dirty.add(fd)
        if self._dirty:
            self._flush_all()
        return received

    def wait_for_clients(self, n: int, timeout_s: float) -> bool:
        """Poll until at least ``n`` TCP participants are connected or ``timeout_s`` passes."""
        deadline = time.monotonic() + timeout_s
        while self.n_clients < n:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return False
            self.poll(min(remaining, 0.05))
        return True

    # ---- local participant ------------------------------------------------------------------------
    def local_bus(self) -> HubLocalBus:
        """The hub owner's endpoint as a python-can bus (one per hub; the same object every call)."""
        if self._local_bus is None or self._local_bus._is_shutdown:
            self._local_bus = HubLocalBus(self)
        return self._local_bus

    def send_local(self, msg: can.Message) -> None:
        """Send ``msg`` from the local participant to every TCP participant (non-blocking).

        Raises ValueError for a message no CAN bus could carry (see ``pack_record``).
        """
        self._send_local_blob(pack_record(msg), 1)

    def send_local_many(self, msgs: Iterable[can.Message]) -> None:
        """Send several frames from the local participant with one write per client."""
        msgs = msgs if isinstance(msgs, list | tuple) else list(msgs)
        if msgs:
            self._send_local_blob(pack_records(msgs), len(msgs))

    def _send_local_blob(self, blob: bytes, n_frames: int) -> None:
        if self._closed:
            raise can.CanOperationError("hub is closed")
        self.stats.frames_sent_local += n_frames
        for fd, c in self._clients.items():
            c.outbuf += blob
            self.stats.frames_delivered += n_frames
            self._dirty.add(fd)
        self._flush_all()

    def recv_local(self, timeout_s: float | None = 0.0) -> can.Message | None:
        """Next frame for the local participant, polling the hub up to ``timeout_s`` (None: forever)."""
        return self._recv_local_message(timeout_s)

    def recv_local_batch(self, timeout_s: float | None = 0.0) -> list[can.Message]:
        """Every frame queued for the local participant, polling up to ``timeout_s`` for the first."""
        first = self._recv_local_message(timeout_s)
        if first is None:
            return []
        q = self._local
        out = [first, *q]
        q.clear()
        return out

    def _recv_local_message(self, timeout_s: float | None) -> can.Message | None:
        if self._local:
            return self._local.popleft()
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            remaining = None if deadline is None else max(0.0, deadline - time.monotonic())
            self.poll(remaining)
            if self._local:
                return self._local.popleft()
            if deadline is not None and time.monotonic() >= deadline:
                return None

    # ---- shutdown -------------------------------------------------------------------------------
    def close(self) -> None:
        """Close every socket (idempotent). Unsent data is discarded."""
        if self._closed:
            return
        self._closed = True
        for c in list(self._clients.values()):
            self._drop(c, None)
        self._sel.close()
        self._listener.close()
        self._local.clear()
        if self._local_bus is not None:
            self._local_bus.shutdown()

    def __enter__(self) -> TcpCanHub:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- internals ------------------------------------------------------------------------------
    def _accept(self) -> None:
        while True:
            try:
                sock, peer = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            if len(self._clients) >= self.max_clients:
                self.stats.clients_refused += 1
                sock.close()
                continue
            sock.setblocking(False)
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            c = _Client(sock, peer)
            self._clients[sock.fileno()] = c
            self._sel.register(sock, selectors.EVENT_READ, sock.fileno())
            self.stats.clients_accepted += 1

    def _read(self, c: _Client) -> int:
        try:
            data = c.sock.recv(_RECV_CHUNK)
        except (BlockingIOError, InterruptedError):
            return 0
        except OSError:
            data = b""
        if not data:
            if c.inbuf:
                self.stats.malformed_records += 1  # a record cut off by the disconnect
            self.stats.clients_closed += 1
            self._drop(c, "closed by peer" + (" inside a record" if c.inbuf else ""))
            return 0
        buf = c.inbuf
        buf += data
        msgs, used, error = parse_records(buf, self._channel)  # validates each header once
        if used:
            blob = bytes(buf[:used])
            del buf[:used]
            self._route(msgs, blob, c)
        if error is not None:  # the good records before it were delivered; the sender goes
            self.stats.malformed_records += 1
            self.stats.clients_dropped_malformed += 1
            self._drop(c, f"malformed record: {error}")
        return len(msgs)

    def _route(self, msgs: list[can.Message], blob: bytes, sender: _Client) -> None:
        """Queue ``blob`` (the records of ``msgs``) for every TCP participant but the sender, and
        ``msgs`` for the local one."""
        k = len(msgs)
        self.stats.frames_received += k
        sender_fd = sender.sock.fileno()
        for fd, c in self._clients.items():
            if fd != sender_fd:
                c.outbuf += blob
                self._dirty.add(fd)
                self.stats.frames_delivered += k
        q = self._local
        q.extend(msgs)
        self.stats.frames_delivered += k
        over = len(q) - self.local_queue_len
        if over > 0:
            for _ in range(over):
                q.popleft()
            self.stats.local_queue_drops += over

    def _flush_all(self) -> None:
        dirty, self._dirty = self._dirty, set()
        for fd in dirty:
            c = self._clients.get(fd)
            if c is None:
                continue
            if c.outbuf:
                try:
                    n = c.sock.send(c.outbuf)
                except (BlockingIOError, InterruptedError):
                    n = 0
                except OSError as exc:
                    self.stats.clients_closed += 1
                    self._drop(c, f"send failed: {exc}")
                    continue
                if n:
                    del c.outbuf[:n]
            if len(c.outbuf) > self.max_backlog_bytes:
                self.stats.clients_dropped_backlog += 1
                self._drop(c, f"unsent backlog {len(c.outbuf)} B > {self.max_backlog_bytes} B (not reading)")
                continue
            want_write = bool(c.outbuf)
            if want_write != c.writing:
                ev = selectors.EVENT_READ | (selectors.EVENT_WRITE if want_write else 0)
                self._sel.modify(c.sock, ev, fd)
                c.writing = want_write

    def _drop(self, c: _Client, reason: str | None) -> None:
        if reason is not None:
            self.last_drop_reason = f"{c.peer[0]}:{c.peer[1]}: {reason}"
        fd = c.sock.fileno()
        self._clients.pop(fd, None)
        self._dirty.discard(fd)
        try:
            self._sel.unregister(c.sock)
        except (KeyError, ValueError, OSError):
            pass
        c.sock.close()


class HubLocalBus(can.BusABC):
    """The hub owner's participant as a python-can bus (``TcpCanHub.local_bus()``).

    ``recv(timeout)`` drives the hub (``poll``) until a frame arrives or the timeout passes, so the
    plant's loop stays the only clock. ``send`` is non-blocking. ``shutdown`` does not close the hub.
    """

    _can_protocol = can.CanProtocol.CAN_FD

    def __init__(self, hub: TcpCanHub, **kwargs: Any) -> None:
        self._hub = hub
        self.channel_info = f"evtol_tcp hub local endpoint {hub.channel}"
        super().__init__(channel=hub.channel, **kwargs)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self._is_shutdown:
            raise can.CanOperationError("local bus is shut down")
        try:
            self._hub.send_local(msg)
        except ValueError as exc:
            raise can.CanOperationError(f"cannot send {msg!r}: {exc}") from None

    def send_batch(self, msgs: Iterable[can.Message], timeout: float | None = None) -> None:
        """Send several frames with one write per client (fast path; same order as ``msgs``)."""
        if self._is_shutdown:
            raise can.CanOperationError("local bus is shut down")
        try:
            self._hub.send_local_many(msgs)
        except ValueError as exc:
            raise can.CanOperationError(f"cannot send batch: {exc}") from None

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._is_shutdown:
            raise can.CanOperationError("local bus is shut down")
        return self._hub.recv_local(timeout), False

    def recv_batch(self, timeout: float | None = None) -> list[can.Message]:
        """Every frame queued now, polling the hub up to ``timeout`` for the first (fast path).

        Returns [] on timeout. Software filters apply as in ``recv``.
        """
        if self._is_shutdown:
            raise can.CanOperationError("local bus is shut down")
        out = self._hub.recv_local_batch(timeout)
        if self._filters:
            out = [m for m in out if self._matches_filters(m)]
        return out


# ---- the client (python-can interface "evtol_tcp") ------------------------------------------------
@dataclass
class ClientStats:
    """Counters of a TcpCanBus."""

    frames_sent: int = 0
    frames_received: int = 0
    send_timeouts: int = 0


class TcpCanBus(can.BusABC):
    """python-can bus that attaches to a ``TcpCanHub`` over TCP loopback (interface ``evtol_tcp``).

    channel: 'host:port' (default '127.0.0.1:4561'), host in 127.0.0.0/8. connect_timeout_s bounds
    the connection attempt (can.CanInitializationError if the hub is not there). Other keyword
    arguments python-can tools pass (bitrate, fd, data_bitrate, ...) are accepted and ignored: the
    bus always carries classic and FD frames.

    send(msg, timeout): writes one record; ``timeout`` None blocks until the kernel takes it, 0 tries
    once. can.CanTimeoutError if nothing of the frame could be written in time (the frame is not
    sent; a frame written in part is completed on the next send). recv(timeout) as python-can.
    A lost connection raises can.CanOperationError from send and recv (never hangs: EOF wakes recv).
    Thread use: one receiving thread and any number of sending threads (sends are serialised).
    """

    _can_protocol = can.CanProtocol.CAN_FD

    def __init__(
        self,
        channel: Any = DEFAULT_CHANNEL,
        can_filters: Any = None,
        *,
        connect_timeout_s: float = 2.0,
        **kwargs: Any,
    ) -> None:
        try:
            host, port = parse_channel(channel)
        except ValueError as exc:
            raise can.CanInitializationError(str(exc)) from None
        if port == 0:
            raise can.CanInitializationError("channel needs the hub's port, e.g. 127.0.0.1:4561")
        self.channel_info = f"evtol_tcp {host}:{port}"
        self._channel = f"{host}:{port}"  # msg.channel of received frames (one token: candump logs)
        self.address = (host, port)
        self.stats = ClientStats()
        try:
            sock = socket.create_connection((host, port), timeout=float(connect_timeout_s))
        except OSError as exc:
            raise can.CanInitializationError(f"cannot connect to the evtol_tcp hub at {host}:{port}: {exc}") from None
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.setblocking(False)
        self._sock: socket.socket | None = sock
        self._sel = selectors.DefaultSelector()
        self._sel.register(sock, selectors.EVENT_READ)
        self._in = bytearray()
        self._out = bytearray()
        self._send_lock = threading.Lock()
        self._error: str | None = None
        try:
            super().__init__(channel=f"{host}:{port}", can_filters=can_filters, **kwargs)
        except Exception:
            self._close_socket()
            self._sel.close()
            raise

    # ---- receive --------------------------------------------------------------------------------
    def _pop_record(self) -> can.Message | None:
        buf = self._in
        if len(buf) < HEADER_SIZE:
            return None
        try:
            size, msg = parse_record(buf, 0, self._channel)
        except MalformedRecordError as exc:
            self._fail(f"malformed record from the hub: {exc}")
        if msg is None:
            return None
        del buf[:size]
        self.stats.frames_received += 1
        return msg

    def _pop_all(self, fail: bool = True) -> list[can.Message]:
        """Every complete record buffered now, parsed in one pass. A malformed record after good ones
        stays buffered (the good ones are returned); with nothing before it, it fails the bus."""
        buf = self._in
        if len(buf) < HEADER_SIZE:
            return []
        out, used, error = parse_records(buf, self._channel)
        if used:
            del buf[:used]
            self.stats.frames_received += len(out)
        if error is not None and not out and fail:
            self._fail(f"malformed record from the hub: {error}")
        return out

    def recv_batch(self, timeout: float | None = None) -> list[can.Message]:
        """Every frame available now, waiting up to ``timeout`` for the first (fast path).

        Returns [] on timeout. Software filters (``can_filters``) apply as in ``recv``; a batch whose
        frames were all filtered out comes back empty before the timeout.
        """
        out = self._pop_all()
        if not out:
            first, _ = self._recv_internal(timeout)
            if first is None:
                return []
            out = [first, *self._pop_all(fail=False)]  # a malformed record after ``first``: next call
        if self._filters:
            out = [m for m in out if self._matches_filters(m)]
        return out

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        msg = self._pop_record()
        if msg is not None:
            return msg, False
        sock = self._live_socket()
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            remaining = None if deadline is None else max(0.0, deadline - time.monotonic())
            if not self._sel.select(remaining):
                if deadline is not None and time.monotonic() >= deadline:
                    return None, False
                continue
            try:
                data = sock.recv(_RECV_CHUNK)
            except (BlockingIOError, InterruptedError):
                continue
            except OSError as exc:
                self._fail(f"connection to the hub lost: {exc}")
            if not data:
                self._fail("the hub closed the connection")
            self._in += data
            msg = self._pop_record()
            if msg is not None:
                return msg, False
            if deadline is not None and time.monotonic() >= deadline:
                return None, False

    # ---- send -----------------------------------------------------------------------------------
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        try:
            rec = pack_record(msg)
        except ValueError as exc:
            raise can.CanOperationError(f"cannot send {msg!r}: {exc}") from None
        self._write(rec, 1, timeout)

    def send_batch(self, msgs: Iterable[can.Message], timeout: float | None = None) -> None:
        """Send several frames with one write (fast path; same order as ``msgs``)."""
        msgs = msgs if isinstance(msgs, list | tuple) else list(msgs)
        try:
            blob = pack_records(msgs)
        except ValueError as exc:
            raise can.CanOperationError(f"cannot send batch: {exc}") from None
        if msgs:
            self._write(blob, len(msgs), timeout)

    def _write(self, blob: bytes, n_frames: int, timeout: float | None) -> None:
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._send_lock:
            self._live_socket()
            if self._out and not self._flush(deadline):
                self.stats.send_timeouts += 1
                raise can.CanTimeoutError("send timed out: a previous frame is still pending")
            self._out += blob
            if not self._flush(deadline) and len(self._out) == len(blob):
                del self._out[:]
                self.stats.send_timeouts += 1
                raise can.CanTimeoutError("send timed out: the hub is not reading")
            self.stats.frames_sent += n_frames

    def _flush(self, deadline: float | None) -> bool:
        sock = self._live_socket()
        while self._out:
            try:
                n = sock.send(self._out)
            except (BlockingIOError, InterruptedError):
                n = 0
            except OSError as exc:
                self._fail(f"connection to the hub lost: {exc}")
            if n:
                del self._out[:n]
                continue
            remaining = None if deadline is None else deadline - time.monotonic()
            if remaining is not None and remaining <= 0:
                return False
            with selectors.DefaultSelector() as wsel:
                wsel.register(sock, selectors.EVENT_WRITE)
                wsel.select(remaining)
        return True

    def fileno(self) -> int:
        """The socket's descriptor, for a caller's own select() over several links (python-can API)."""
        return self._live_socket().fileno()

    # ---- state ----------------------------------------------------------------------------------
    def _live_socket(self) -> socket.socket:
        if self._sock is None:
            raise can.CanOperationError(self._error or "bus is shut down")
        return self._sock

    def _fail(self, reason: str) -> Any:
        self._error = reason
        self._close_socket()
        raise can.CanOperationError(reason)

    def _close_socket(self) -> None:
        sock, self._sock = self._sock, None
        if sock is not None:
            try:
                self._sel.unregister(sock)
            except (KeyError, ValueError, OSError):
                pass
            sock.close()

    @property
    def connected(self) -> bool:
        """False after shutdown or a lost connection (then ``error`` says why)."""
        return self._sock is not None

    @property
    def error(self) -> str | None:
        """Why the connection ended, or None."""
        return self._error

    def shutdown(self) -> None:
        """Close the connection (idempotent)."""
        if self._is_shutdown:
            return
        super().shutdown()
        self._close_socket()
        self._sel.close()
        if self._error is None:
            self._error = "bus is shut down"

    @staticmethod
    def _detect_available_configs() -> list[dict[str, Any]]:
        return [{"interface": "evtol_tcp", "channel": DEFAULT_CHANNEL}]
