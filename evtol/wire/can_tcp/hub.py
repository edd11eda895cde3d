"""The bus hub the plant owns: ``TcpCanHub`` on TCP loopback and its local endpoint ``HubLocalBus``.

``TcpCanHub`` (in the plant process) listens on 127.0.0.1:4561 and gives every frame any
participant sends to every OTHER participant, in order per sender. The plant itself is a
participant without a socket (``hub.local_bus()``, a python-can bus). Other processes attach with
``TcpCanBus`` (``evtol.wire.can_tcp.client``).

Timing: the hub has no thread. The plant drives it with ``hub.poll(timeout_s)`` (selectors), or
implicitly through ``local_bus().recv(timeout)``, which polls until a frame arrives or the timeout
passes. Sends are non-blocking; a participant whose unsent backlog exceeds
``max_backlog_bytes`` is dropped and counted, never waited for. A participant that sends a
malformed record (``evtol.wire.can_tcp.record``) is counted and dropped: a byte stream cannot be
resynchronised reliably.
"""

from __future__ import annotations

import collections
import selectors
import socket
import time
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import can

from evtol.wire.can_tcp.channel import _RECV_CHUNK, DEFAULT_HOST, DEFAULT_PORT, _loopback_host
from evtol.wire.can_tcp.record import pack_record, pack_records, parse_records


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
