"""The bus hub the plant owns: ``TcpCanHub`` on TCP loopback.

``TcpCanHub`` (in the plant process) listens on 127.0.0.1:4561 and gives every frame any
participant sends to every OTHER participant, in order per sender. The plant itself is a
participant without a socket (``hub.local_bus()``, a python-can bus: ``HubLocalBus`` in
``evtol.wire.can_tcp.local_bus``). Other processes attach with ``TcpCanBus`` (``evtol.wire.can_tcp.client``).

Timing: the hub has no thread. The plant drives it with ``hub.poll(timeout_s)`` (selectors), or
implicitly through ``local_bus().recv(timeout)``, which polls until a frame arrives or the timeout
passes. Sends are non-blocking; a participant whose unsent backlog exceeds
``max_backlog_bytes`` is dropped and counted, never waited for. A participant that sends a
malformed record (``evtol.wire.can_tcp.record``) is counted and dropped: a byte stream cannot be
resynchronised reliably.

Who may send (``commander_token``): an open hub (no token, the default) relays every participant's
frames. A guarded hub (the plant's) admits ONE commanding TCP participant, the connection whose first
record is an AUTH control record carrying the token (``evtol.wire.can_tcp.token``); every other
connection is read-only: it receives every frame, and whatever it sends is counted
(``frames_refused_reader``, of them ``commands_refused_reader`` for the ids in ``command_ids``) and
dropped, never relayed. A wrong token is counted, answered with a refusal and closed. A new commander
replaces the old one (an autopilot restarted while its old connection lingers). The client limit never
locks the commander out: ``max_clients`` bounds the readers, the commander has its own slot, and a
connection that arrives while the reader slots are full waits (receiving nothing) up to
``auth_timeout_s`` for its AUTH, in one of ``max_pending`` places (a newcomer evicts the oldest); its
first bytes are read at once when it is accepted, so a commander whose AUTH is already there is
admitted before a flood of silent connections queued behind it can evict it.
``send_local_many(..., mark=k)`` follows the frames with a MARK control record to the authenticated
clients: the end of step k, so that a client can tell a lost frame from a late one.
"""

from __future__ import annotations

import collections
import hmac
import selectors
import socket
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import can

from evtol.realtime import fine_selector
from evtol.wire.can_tcp.channel import _RECV_CHUNK, DEFAULT_HOST, DEFAULT_PORT, _loopback_host
from evtol.wire.can_tcp.local_bus import HubLocalBus
from evtol.wire.can_tcp.record import (
    CONTROL_AUTH,
    CONTROL_ROLE,
    REASON_BAD_TOKEN,
    REASON_NOT_FIRST,
    REASON_OK,
    REASON_OPEN_BUS,
    REASON_TEXT,
    ROLE_COMMANDER,
    ROLE_REFUSED,
    MalformedRecordError,
    is_control,
    pack_control,
    pack_mark,
    pack_record,
    pack_records,
    parse_control,
    parse_records,
)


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
    # guarded hub (commander_token set): who may send
    auth_accepted: int = 0  # AUTH records with the right token (or any, on an open hub)
    auth_refused: int = 0  # AUTH records with a wrong token, or not first: answered and closed
    commanders_replaced: int = 0  # a commander connection closed because a new one authenticated
    frames_refused_reader: int = 0  # frames a read-only participant sent: counted, never relayed
    commands_refused_reader: int = 0  # of those, frames with an id in command_ids (ESC commands)
    pending_accepted: int = 0  # connections accepted while the reader slots were full (to authenticate)
    pending_expired: int = 0  # of those, closed for sending no AUTH in time or data instead (in refused)
    marks_sent: int = 0  # MARK records queued (one per authenticated client and mark)


READER = "reader"
COMMANDER = "commander"
PENDING = "pending"  # readers are full: may only authenticate, receives nothing


class _Client:
    __slots__ = ("sock", "peer", "inbuf", "outbuf", "writing", "role", "records", "authed", "since",
                 "refused")

    def __init__(self, sock: socket.socket, peer: Any, role: str, now: float) -> None:
        self.sock = sock
        self.peer = peer
        self.inbuf = bytearray()
        self.outbuf = bytearray()
        self.writing = False
        self.role = role
        self.records = 0  # records (data or control) received
        self.authed = False  # sent an accepted AUTH (gets MARK records)
        self.since = now  # monotonic time of the accept
        self.refused = 0  # frames refused from it (read-only)


class TcpCanHub:
    """CAN bus hub on TCP loopback, driven by the owner's loop (no threads).

    Ports: listens on (host, port); port 0 lets the OS choose (see ``address`` / ``channel``).
    Bus semantics: a frame from any participant (TCP client or the local endpoint) is delivered to
    every other participant, in order per sender; a participant never gets its own frames. A
    participant attached later sees only later frames.

    Parameters: host must be in 127.0.0.0/8 (ValueError otherwise); max_clients TCP participants
    (more are accepted and closed at once, counted; on a guarded hub: readers, and the commander has
    a slot of its own); max_backlog_bytes of unsent data per client before it is dropped;
    local_queue_len frames kept for the local endpoint before the oldest is dropped (counted).
    commander_token (1..64 bytes, None = open hub): see the module docstring; command_ids: arbitration
    ids counted as ``commands_refused_reader`` when a reader sends them; auth_timeout_s and
    max_pending: connections waiting to authenticate while the reader slots are full; on_event(text):
    called with a one-line description of every role change and refusal (the plant logs it; the
    token is never in it).
    """

    def __init__(
        self,
        host: str = DEFAULT_HOST,
        port: int = DEFAULT_PORT,
        *,
        max_clients: int = 16,
        max_backlog_bytes: int = 4 << 20,
        local_queue_len: int = 100_000,
        commander_token: bytes | None = None,
        command_ids: Iterable[int] = (),
        auth_timeout_s: float = 1.0,
        max_pending: int = 4,
        on_event: Callable[[str], None] | None = None,
    ) -> None:
        host = _loopback_host(host)
        if not 0 <= port <= 65535:
            raise ValueError(f"port must be in 0..65535, got {port}")
        if commander_token is not None and not (isinstance(commander_token, bytes) and 1 <= len(commander_token) <= 64):
            raise ValueError("commander_token must be 1..64 bytes (or None for an open hub)")
        if not (auth_timeout_s > 0 and max_pending >= 1 and max_clients >= 0):
            raise ValueError("auth_timeout_s must be > 0, max_pending >= 1, max_clients >= 0")
        self._token = commander_token
        self.command_ids = frozenset(int(i) for i in command_ids)
        self.auth_timeout_s = float(auth_timeout_s)
        self.max_pending = int(max_pending)
        self.on_event = on_event
        self._commander: _Client | None = None
        self._pending: dict[int, _Client] = {}
        self.max_clients = max_clients
        self.max_backlog_bytes = max_backlog_bytes
        self.local_queue_len = local_queue_len
        self.stats = HubStats()
        self.last_drop_reason: str | None = None  # why the hub last dropped a participant
        self._clients: dict[int, _Client] = {}
        self._local: collections.deque[can.Message] = collections.deque()  # parsed once, on arrival
        self._local_bus: HubLocalBus | None = None
        self._dirty: set[int] = set()
        self._sel = fine_selector()  # sub-millisecond timeouts (evtol.realtime)
        self._listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            self._listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self._listener.bind((host, port))
            # a deep backlog: a burst of connections must not make the commander's connect wait for SYN retries
            self._listener.listen(max(128, max_clients + max_pending + 1))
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
        """Connected TCP participants (accepted by a poll; not those still waiting to authenticate)."""
        return len(self._clients)

    @property
    def guarded(self) -> bool:
        """True if only the connection with the commander token may send."""
        return self._token is not None

    @property
    def commander_connected(self) -> bool:
        """A guarded hub: the commander is connected. An open hub: any participant is."""
        return self._commander is not None if self._token is not None else bool(self._clients)

    @property
    def commander_peer(self) -> str | None:
        """'host:port' of the commander's connection, or None."""
        c = self._commander
        return None if c is None else f"{c.peer[0]}:{c.peer[1]}"

    @property
    def n_pending(self) -> int:
        """Connections waiting to authenticate (the reader slots were full when they came)."""
        return len(self._pending)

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
        if self._pending:
            self._expire_pending()
        received = 0
        for key, events in self._sel.select(timeout_s):
            if key.data is None:
                self._accept()
                continue
            fd = key.data
            client = self._clients.get(fd) or self._pending.get(fd)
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

    def send_local_many(self, msgs: Iterable[can.Message], mark: int | None = None) -> None:
        """Send several frames from the local participant with one write per client.

        ``mark`` (a step, 0..2**64 - 1): follow them with a MARK control record to every client that
        authenticated (the end of that step's frames; see the module docstring)."""
        msgs = msgs if isinstance(msgs, list | tuple) else list(msgs)
        if msgs or mark is not None:
            self._send_local_blob(pack_records(msgs) if msgs else b"", len(msgs),
                                  None if mark is None else pack_mark(mark))

    def send_local_records(self, blob: bytes, n_frames: int, mark: int | None = None) -> None:
        """``send_local_many`` for frames already packed as wire records (``FixedRecords``,
        ``MotorBusCodec.pack_step``): ``n_frames`` records in ``blob``, then the MARK for step ``mark``."""
        if n_frames or mark is not None:
            self._send_local_blob(blob, n_frames, None if mark is None else pack_mark(mark))

    def send_mark(self, step: int) -> None:
        """A MARK control record for ``step`` to every authenticated client (no frame)."""
        self.send_local_many((), mark=step)

    def _send_local_blob(self, blob: bytes, n_frames: int, mark: bytes | None = None) -> None:
        if self._closed:
            raise can.CanOperationError("hub is closed")
        self.stats.frames_sent_local += n_frames
        marked = blob + mark if mark is not None else blob
        for fd, c in self._clients.items():
            if mark is not None and c.authed:
                c.outbuf += marked
                self.stats.marks_sent += 1
            elif not n_frames:
                continue
            else:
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
        for c in [*self._clients.values(), *self._pending.values()]:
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
            readers = len(self._clients) - (self._commander is not None)
            role = READER
            if readers >= self.max_clients:
                if self._token is None:
                    self.stats.clients_refused += 1
                    sock.close()
                    continue
                role = PENDING  # it may still be the commander: let it authenticate
                if len(self._pending) >= self.max_pending:
                    oldest = min(self._pending.values(), key=lambda p: p.since)
                    self.stats.clients_refused += 1
                    self.stats.pending_expired += 1
                    self._drop(oldest, "waited to authenticate; evicted by a newer connection (reader slots full)")
            sock.setblocking(False)
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            c = _Client(sock, peer, role, time.monotonic())
            if role is PENDING:
                self._pending[sock.fileno()] = c
                self.stats.pending_accepted += 1
            else:
                self._clients[sock.fileno()] = c
                self.stats.clients_accepted += 1
            self._sel.register(sock, selectors.EVENT_READ, sock.fileno())
            if role is PENDING:
                # The commander sends its AUTH as soon as it is connected, so it is usually here already:
                # read it now, before the next connection in the queue could evict this one.
                self._read(c)

    def _expire_pending(self) -> None:
        now = time.monotonic()
        for c in [p for p in self._pending.values() if now - p.since > self.auth_timeout_s]:
            self.stats.clients_refused += 1
            self.stats.pending_expired += 1
            self._drop(c, f"no AUTH within {self.auth_timeout_s:g} s while the reader slots were full")

    def _event(self, text: str) -> None:
        if self.on_event is not None:
            self.on_event(text)

    def _control(self, c: _Client, ctl: Any) -> bool:
        """Handle a control record from ``c``; False if ``c`` was dropped."""
        if ctl.kind != CONTROL_AUTH:
            self.stats.malformed_records += 1
            self.stats.clients_dropped_malformed += 1
            self._drop(c, f"malformed record: control record kind {ctl.kind} from a client")
            return False
        who = f"{c.peer[0]}:{c.peer[1]}"
        if c.records or c.authed:
            reason = REASON_NOT_FIRST
        elif self._token is None:
            reason = REASON_OPEN_BUS
        elif hmac.compare_digest(ctl.data, self._token):
            reason = REASON_OK
        else:
            reason = REASON_BAD_TOKEN
        c.records += 1
        if reason in (REASON_NOT_FIRST, REASON_BAD_TOKEN):
            self.stats.auth_refused += 1
            self._answer(c, ROLE_REFUSED, reason)
            self._event(f"CAN client {who} refused: {REASON_TEXT[reason]}; closed")
            self._drop(c, f"AUTH refused: {REASON_TEXT[reason]}")
            return False
        self.stats.auth_accepted += 1
        c.authed = True
        fd = c.sock.fileno()
        if c.role is PENDING:
            del self._pending[fd]
            self._clients[fd] = c
            self.stats.clients_accepted += 1
        if self._token is not None:
            old = self._commander
            if old is not None and old is not c:
                self.stats.commanders_replaced += 1
                self._event(f"CAN commander {old.peer[0]}:{old.peer[1]} replaced by {who}")
                self._drop(old, "replaced by a new commander connection")
            c.role = COMMANDER
            self._commander = c
            self._event(f"CAN commander connected from {who}")
        self._answer(c, ROLE_COMMANDER, reason)
        return True

    def _answer(self, c: _Client, granted: int, reason: int) -> None:
        rec = pack_control(CONTROL_ROLE, bytes((granted, reason)))
        if granted == ROLE_REFUSED:  # about to close: try to get it out now
            try:
                c.sock.send(bytes(c.outbuf) + rec if not c.outbuf else rec)
            except OSError:
                pass
            return
        c.outbuf += rec
        self._dirty.add(c.sock.fileno())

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
        n = 0
        while True:
            msgs, used, error = parse_records(buf, self._channel)  # validates each header once
            if used:
                blob = bytes(buf[:used])
                del buf[:used]
                c.records += len(msgs)
                if c.role is PENDING:  # data instead of AUTH while the reader slots are full
                    self.stats.clients_refused += 1
                    self.stats.pending_expired += 1
                    self._drop(c, "sent frames instead of AUTH while the reader slots were full")
                    return n
                if c.role is COMMANDER or self._token is None:
                    self._route(msgs, blob, c)
                    n += len(msgs)
                else:
                    self._refuse(msgs, c)
            if error is None:
                return n
            if len(buf) >= 2 and is_control(buf):
                try:
                    size, ctl = parse_control(buf)
                except MalformedRecordError as exc:
                    error = exc
                else:
                    if ctl is None:
                        return n  # the rest of it comes later
                    del buf[:size]
                    if not self._control(c, ctl):
                        return n
                    continue
            # the good records before it were delivered; the sender goes
            self.stats.malformed_records += 1
            self.stats.clients_dropped_malformed += 1
            self._drop(c, f"malformed record: {error}")
            return n

    def _refuse(self, msgs: list[can.Message], c: _Client) -> None:
        """Frames from a read-only participant: counted, never relayed."""
        k = len(msgs)
        ids = self.command_ids
        commands = sum(1 for m in msgs if m.arbitration_id in ids and not m.is_extended_id) if ids else 0
        self.stats.frames_refused_reader += k
        self.stats.commands_refused_reader += commands
        if not c.refused:
            self._event(f"CAN client {c.peer[0]}:{c.peer[1]} is read-only: its frames are refused "
                        f"(first {k}, {commands} of them ESC commands)")
        c.refused += k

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
        self._pending.pop(fd, None)
        if c is self._commander:
            self._commander = None
            if reason is not None:
                self._event(f"CAN commander {c.peer[0]}:{c.peer[1]} gone: {reason}")
        elif c.refused and reason is not None:
            self._event(f"CAN read-only client {c.peer[0]}:{c.peer[1]} gone ({reason}); "
                        f"{c.refused} of its frames refused")
        self._dirty.discard(fd)
        try:
            self._sel.unregister(c.sock)
        except (KeyError, ValueError, OSError):
            pass
        c.sock.close()
