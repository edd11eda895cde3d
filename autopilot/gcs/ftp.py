"""A read-only MAVLink FTP server for a few virtual files (the component metadata), pure: a request in, replies out.

Inputs: the 251-byte payload of a FILE_TRANSFER_PROTOCOL message and who sent it (a hashable client key; the
endpoint uses (link, host, port, system id, component id)); the files, fixed at construction (path -> bytes).
Outputs: the reply payloads (each 251 bytes), which the endpoint sends in FILE_TRANSFER_PROTOCOL messages
encoded by pymavlink. State: per client its open sessions and its last request with the replies it got (a
retransmitted request, byte for byte the same, gets the same replies again, as the spec asks).
Counters: ``FtpStats``. Nothing here raises on a client's bytes: whatever they hold is answered or counted.

Payload (https://mavlink.io/en/services/ftp.html, the encoding PX4 and QGroundControl use), little-endian:
seq u16, session u8, opcode u8, size u8, req_opcode u8, burst_complete u8, padding u8, offset u32, data[239].
Replies carry the request's seq + 1 (a burst: + 1, + 2, ... per packet), req_opcode = the request's opcode,
ACK (128) or NAK (129, size 1, data[0] the error code).

What is served (the opcodes QGroundControl's FTPManager downloads with, plus the cheap ones):

- None (0): ACK.
- TerminateSession (1): closes the client's ``session``; NAK InvalidSession if it has no such session.
- ResetSessions (2): closes every session of this client (not other clients': several ground stations may
  download at once), ACK.
- ListDirectory (3): the entries of a directory from index ``offset``, as many as fit (``F<name>\\t<size>\\0``,
  ``D<name>\\0``); NAK EOF past the last one; NAK FileNotFound if the path is not a directory.
- OpenFileRO (4): a session on the file (the session id the client asked for if it is free for it, else the
  lowest free one; MAVProxy keeps its own id, QGroundControl takes the one in the ACK), ACK with size 4 and the
  file length; NAK FileNotFound for an unknown path, NoSessionsAvailable past ``max_sessions_per_client``.
- ReadFile (5): ``size`` bytes (0: as many as fit, as PX4 reads) from ``offset``; NAK EOF at or past the end.
- BurstReadFile (15): no separate ACK; data ACKs of up to 239 bytes from ``offset`` with seq + 1, + 2, ...,
  at most ``burst_packets`` of them; the last one says burst_complete 1 when the file goes on (the client then
  asks for the next burst), or a NAK EOF follows in the same sequence when the file has ended (as PX4 does).
- CalcFileCRC32 (14): ACK with the file's CRC32 (``mavlink_crc32``).
- Anything that writes (CreateFile, WriteFile, RemoveFile, CreateDirectory, RemoveDirectory, OpenFileWO,
  TruncateFile, Rename): NAK FileProtected: the files are read-only. Any other opcode: NAK UnknownCommand.
- A ``size`` over 239: NAK InvalidDataSize (as PX4), counted as a bad request. A payload shorter than the
  12-byte header, or longer than 251 bytes, is not an FTP request: counted as a bad request and dropped (a
  payload cut short has no seq to answer with). Over the link this cannot happen: pymavlink hands on every
  FILE_TRANSFER_PROTOCOL with its payload padded back to 251 bytes (MAVLink 2 drops trailing zeros on the
  wire), and a frame cut short in transit fails its length or CRC check in the parser, which the endpoint
  counts (rx_bad_data, rx_truncated) before any handler sees it.

Paths: the data up to ``size`` bytes (and up to the first NUL), ASCII; a leading ``[;comp=N]`` (what is left of
an ``mftp://[;comp=N]/path`` URI when a client passes it on) is dropped, and so are empty and ``.`` parts, so
``/a/b``, ``//a/b`` (QGroundControl's form of ``mftp://[;comp=1]/a/b``) and ``a/b`` all name ``a/b``. ``..``
names nothing.
"""

from __future__ import annotations

import enum
import re
import struct
import zlib
from collections import OrderedDict
from collections.abc import Hashable, Mapping, Sequence
from dataclasses import dataclass, field

PAYLOAD_LEN = 251
"""FILE_TRANSFER_PROTOCOL.payload: uint8_t[251]."""
HEADER = struct.Struct("<HBBBBBBI")
"""seq, session, opcode, size, req_opcode, burst_complete, padding, offset: 12 bytes."""
MAX_DATA = PAYLOAD_LEN - HEADER.size
"""239 data bytes per payload."""


class Op(enum.IntEnum):
    """MAVLink FTP opcodes (the spec's table; 128 and 129 are the replies)."""

    NONE = 0
    TERMINATE_SESSION = 1
    RESET_SESSIONS = 2
    LIST_DIRECTORY = 3
    OPEN_FILE_RO = 4
    READ_FILE = 5
    CREATE_FILE = 6
    WRITE_FILE = 7
    REMOVE_FILE = 8
    CREATE_DIRECTORY = 9
    REMOVE_DIRECTORY = 10
    OPEN_FILE_WO = 11
    TRUNCATE_FILE = 12
    RENAME = 13
    CALC_FILE_CRC32 = 14
    BURST_READ_FILE = 15
    ACK = 128
    NAK = 129


class Err(enum.IntEnum):
    """MAVLink FTP NAK error codes (data[0] of a NAK)."""

    NONE = 0
    FAIL = 1
    FAIL_ERRNO = 2
    INVALID_DATA_SIZE = 3
    INVALID_SESSION = 4
    NO_SESSIONS_AVAILABLE = 5
    EOF = 6
    UNKNOWN_COMMAND = 7
    FILE_EXISTS = 8
    FILE_PROTECTED = 9
    FILE_NOT_FOUND = 10


WRITE_OPS = frozenset({Op.CREATE_FILE, Op.WRITE_FILE, Op.REMOVE_FILE, Op.CREATE_DIRECTORY, Op.REMOVE_DIRECTORY,
                       Op.OPEN_FILE_WO, Op.TRUNCATE_FILE, Op.RENAME})
"""Opcodes that would change the files: always NAK FileProtected."""
_COMP_PREFIX = re.compile(rb"^/?\[;comp=\d+\]")


def mavlink_crc32(data: bytes | bytearray, crc: int = 0) -> int:
    """MAVLink's CRC32 of ``data``, continuing from ``crc``: the reflected 0x04C11DB7 polynomial (table 0xEDB88320),
    as ISO 3309 but starting at 0 instead of 0xFFFFFFFF and without the final XOR (mavlink.io guide/crc.md; PX4's
    ``crc32part`` and its component_general generator, QGroundControl's ``QGC::crc32``). The same table as
    zlib's CRC-32, whose start value and final XOR are undone here: not ``zlib.crc32(data)``."""
    return ~zlib.crc32(bytes(data), ~crc & 0xFFFFFFFF) & 0xFFFFFFFF


@dataclass(frozen=True)
class Request:
    """One FTP payload read: the header fields and the ``size`` data bytes (cut to what the payload holds)."""

    seq: int
    session: int
    opcode: int
    size: int
    req_opcode: int
    burst_complete: int
    offset: int
    data: bytes

    @classmethod
    def parse(cls, payload: bytes) -> Request | None:
        """None if ``payload`` is shorter than the 12-byte header."""
        if len(payload) < HEADER.size:
            return None
        seq, session, opcode, size, req_opcode, burst, _pad, offset = HEADER.unpack_from(payload)
        data = bytes(payload[HEADER.size:HEADER.size + size])
        return cls(seq, session, opcode, size, req_opcode, burst, offset, data)


def pack_payload(seq: int, session: int, opcode: int, req_opcode: int, offset: int = 0, data: bytes = b"",
                 burst_complete: int = 0) -> list[int]:
    """A 251-byte FTP payload (as the list of ints pymavlink's FILE_TRANSFER_PROTOCOL takes); size = len(data)."""
    if len(data) > MAX_DATA:
        raise ValueError(f"FTP data of {len(data)} bytes: at most {MAX_DATA}")
    out = bytearray(PAYLOAD_LEN)
    HEADER.pack_into(out, 0, seq & 0xFFFF, session & 0xFF, opcode, len(data), req_opcode & 0xFF, burst_complete,
                     0, offset & 0xFFFFFFFF)
    out[HEADER.size:HEADER.size + len(data)] = data
    return list(out)


def normalize_path(raw: bytes) -> str | None:
    """The file name ``raw`` (a request's path bytes) names: ``a/b`` for ``/a/b``, ``//a/b``, ``[;comp=1]/a/b``;
    ``""`` for the root; None if it cannot name one of ours (not ASCII, or ``..``)."""
    raw = raw.split(b"\0", 1)[0]
    raw = _COMP_PREFIX.sub(b"", raw)
    try:
        text = raw.decode("ascii")
    except UnicodeDecodeError:
        return None
    parts = [p for p in text.split("/") if p not in ("", ".")]
    if ".." in parts:
        return None
    return "/".join(parts)


@dataclass
class FtpStats:
    """FTP counters (``GcsStats.ftp``): requests handled, bad ones (cut short, a size past the data), NAKs sent,
    retransmissions answered from the last replies, sessions opened, file bytes sent."""

    requests: int = 0
    bad_requests: int = 0
    naks: int = 0
    retransmissions: int = 0
    sessions_opened: int = 0
    bytes_sent: int = 0


@dataclass
class _Client:
    sessions: dict[int, str] = field(default_factory=dict)  # session id -> file path
    last_request: bytes | None = None
    last_replies: tuple[list[int], ...] = ()


class FtpServer:
    """The server. ``handle(client, payload)`` -> reply payloads.

    ``files``: path (as ``normalize_path`` gives it, e.g. ``component_information/general.json``) -> content.
    Bounds: ``max_sessions_per_client`` open sessions per client, ``max_clients`` clients remembered (the one
    heard from least recently is forgotten with its sessions), ``burst_packets`` data packets per BurstReadFile.
    """

    def __init__(self, files: Mapping[str, bytes], *, stats: FtpStats | None = None, max_sessions_per_client: int = 4,
                 max_clients: int = 16, burst_packets: int = 8) -> None:
        for path in files:
            if normalize_path(path.encode("ascii")) != path or not path:
                raise ValueError(f"FTP file name {path!r} is not in normal form (a/b, no leading slash)")
        if not 1 <= max_sessions_per_client <= 256 or max_clients < 1 or burst_packets < 1:
            raise ValueError("max_sessions_per_client must be 1..256, max_clients and burst_packets >= 1")
        self._files = {p: bytes(b) for p, b in files.items()}
        self.stats = stats if stats is not None else FtpStats()
        self._max_sessions = max_sessions_per_client
        self._max_clients = max_clients
        self._burst = burst_packets
        self._clients: OrderedDict[Hashable, _Client] = OrderedDict()

    # ------------------------------------------------------------------ public
    @property
    def files(self) -> Mapping[str, bytes]:
        return dict(self._files)

    def session_count(self, client: Hashable | None = None) -> int:
        """Open sessions of ``client`` (of every client if None)."""
        if client is not None:
            c = self._clients.get(client)
            return 0 if c is None else len(c.sessions)
        return sum(len(c.sessions) for c in self._clients.values())

    def handle(self, client: Hashable, payload: bytes | bytearray | Sequence[int]) -> list[list[int]]:
        """The replies to one request ``payload`` from ``client`` (empty if it cannot be answered)."""
        self.stats.requests += 1
        payload = bytes(payload)
        if not HEADER.size <= len(payload) <= PAYLOAD_LEN:
            self.stats.bad_requests += 1
            return []
        state = self._client(client)
        if payload == state.last_request:
            self.stats.retransmissions += 1
            replies = list(state.last_replies)
        else:
            req = Request.parse(payload)
            replies = self._dispatch(state, req)
            state.last_request, state.last_replies = payload, tuple(replies)
        self.stats.naks += sum(1 for r in replies if r[3] == Op.NAK)
        return [list(r) for r in replies]

    # ------------------------------------------------------------------ requests
    def _client(self, client: Hashable) -> _Client:
        state = self._clients.get(client)
        if state is None:
            state = self._clients[client] = _Client()
            while len(self._clients) > self._max_clients:
                self._clients.popitem(last=False)
        else:
            self._clients.move_to_end(client)
        return state

    def _dispatch(self, state: _Client, req: Request) -> list[list[int]]:
        if req.size > MAX_DATA:
            self.stats.bad_requests += 1
            return [self._nak(req, Err.INVALID_DATA_SIZE)]
        op = req.opcode
        if op == Op.NONE:
            return [self._ack(req)]
        if op == Op.TERMINATE_SESSION:
            if state.sessions.pop(req.session, None) is None:
                return [self._nak(req, Err.INVALID_SESSION)]
            return [self._ack(req)]
        if op == Op.RESET_SESSIONS:
            state.sessions.clear()
            return [self._ack(req)]
        if op == Op.LIST_DIRECTORY:
            return [self._list(req)]
        if op == Op.OPEN_FILE_RO:
            return [self._open(state, req)]
        if op == Op.READ_FILE:
            return [self._read(state, req)]
        if op == Op.BURST_READ_FILE:
            return self._burst_read(state, req)
        if op == Op.CALC_FILE_CRC32:
            path = normalize_path(req.data)
            if path not in self._files:
                return [self._nak(req, Err.FILE_NOT_FOUND)]
            return [self._ack(req, data=struct.pack("<I", mavlink_crc32(self._files[path])))]
        if op in WRITE_OPS:
            return [self._nak(req, Err.FILE_PROTECTED)]
        return [self._nak(req, Err.UNKNOWN_COMMAND)]

    def _open(self, state: _Client, req: Request) -> list[int]:
        path = normalize_path(req.data)
        if path not in self._files:
            return self._nak(req, Err.FILE_NOT_FOUND)
        if len(state.sessions) >= self._max_sessions:
            return self._nak(req, Err.NO_SESSIONS_AVAILABLE)
        sid = req.session if req.session not in state.sessions else min(set(range(256)) - set(state.sessions))
        state.sessions[sid] = path
        self.stats.sessions_opened += 1
        return self._ack(req, session=sid, data=struct.pack("<I", len(self._files[path])))

    def _read(self, state: _Client, req: Request) -> list[int]:
        path = state.sessions.get(req.session)
        if path is None:
            return self._nak(req, Err.INVALID_SESSION)
        content = self._files[path]
        if req.offset >= len(content):
            return self._nak(req, Err.EOF)
        chunk = content[req.offset:req.offset + (req.size or MAX_DATA)]
        self.stats.bytes_sent += len(chunk)
        return self._ack(req, data=chunk)

    def _burst_read(self, state: _Client, req: Request) -> list[list[int]]:
        path = state.sessions.get(req.session)
        if path is None:
            return [self._nak(req, Err.INVALID_SESSION)]
        content = self._files[path]
        if req.offset >= len(content):
            return [self._nak(req, Err.EOF)]
        out: list[list[int]] = []
        offset = req.offset
        while len(out) < self._burst and offset < len(content):
            chunk = content[offset:offset + MAX_DATA]
            more = offset + len(chunk) < len(content)
            complete = int(more and len(out) == self._burst - 1)
            out.append(pack_payload(req.seq + 1 + len(out), req.session, Op.ACK, Op.BURST_READ_FILE, offset, chunk,
                                    burst_complete=complete))
            self.stats.bytes_sent += len(chunk)
            offset += len(chunk)
        if offset >= len(content):  # the file ended within this burst: EOF follows in the same sequence
            out.append(pack_payload(req.seq + 1 + len(out), req.session, Op.NAK, Op.BURST_READ_FILE, offset,
                                    bytes([Err.EOF])))
        return out

    def _list(self, req: Request) -> list[int]:
        path = normalize_path(req.data)
        entries = None if path is None else self._listing(path)
        if entries is None:
            return self._nak(req, Err.FILE_NOT_FOUND)
        if req.offset >= len(entries):
            return self._nak(req, Err.EOF)
        data = bytearray()
        for entry in entries[req.offset:]:
            encoded = entry.encode("ascii") + b"\0"
            if len(data) + len(encoded) > MAX_DATA:
                break
            data += encoded
        if not data:  # one entry too long for a payload: cannot happen with our names, never sent cut
            return self._nak(req, Err.FAIL)
        return self._ack(req, data=bytes(data))

    def _listing(self, directory: str) -> list[str] | None:
        """The entries of ``directory`` (``""``: the root), sorted; None if it is not a directory."""
        prefix = f"{directory}/" if directory else ""
        if directory in self._files:
            return None
        found: dict[str, str] = {}
        for path, content in self._files.items():
            if not path.startswith(prefix):
                continue
            name, _, rest = path[len(prefix):].partition("/")
            found[name] = f"D{name}" if rest else f"F{name}\t{len(content)}"
        if not found and directory:
            return None
        return [found[name] for name in sorted(found)]

    # ------------------------------------------------------------------ replies
    @staticmethod
    def _ack(req: Request, *, session: int | None = None, data: bytes = b"") -> list[int]:
        return pack_payload(req.seq + 1, req.session if session is None else session, Op.ACK, req.opcode, req.offset,
                            data)

    @staticmethod
    def _nak(req: Request, error: Err) -> list[int]:
        return pack_payload(req.seq + 1, req.session, Op.NAK, req.opcode, req.offset, bytes([error]))
