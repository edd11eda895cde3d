"""The python-can interface ``evtol_tcp``: ``TcpCanBus`` attaches to a ``TcpCanHub`` over TCP loopback.

Registered under python-can's ``can.interface`` entry point as ``evtol_tcp`` (pyproject.toml)::

    bus = can.Bus(interface="evtol_tcp", channel="127.0.0.1:4561")
    python -m can.logger -i evtol_tcp -c 127.0.0.1:4561

A malformed record from the hub (``evtol.wire.can_tcp.record``) or a lost connection raises
``can.CanOperationError``; later calls raise it again, with the reason in ``bus.error``.

Without a token a client is read-only on a guarded hub (the plant's): it receives every frame, and
what it sends is counted and dropped by the hub. The commanding node (the autopilot) passes
``token=`` (bytes) or ``token_file=`` (the plant's token file, ``evtol.wire.can_tcp.token``)::

    bus = can.Bus(interface="evtol_tcp", channel="127.0.0.1:4561",
                  token_file="/run/user/1000/evtol-sitl/can-4561.token")

and the constructor waits for the hub's answer (``can.CanInitializationError`` if it refuses).
``bus.mark`` is the newest end-of-step MARK the hub sent (authenticated clients only).
"""

from __future__ import annotations

import selectors
import socket
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import can

from evtol.realtime import fine_selector
from evtol.wire.can_tcp.channel import _RECV_CHUNK, DEFAULT_CHANNEL, parse_channel
from evtol.wire.can_tcp.record import (
    CONTROL_AUTH,
    CONTROL_MARK,
    CONTROL_ROLE,
    HEADER_SIZE,
    REASON_TEXT,
    ROLE_COMMANDER,
    MalformedRecordError,
    is_control,
    pack_control,
    pack_record,
    pack_records,
    parse_control,
    parse_record,
    parse_records,
)
from evtol.wire.can_tcp.token import TokenFileError, read_token_file


@dataclass
class ClientStats:
    """Counters of a TcpCanBus."""

    frames_sent: int = 0
    frames_received: int = 0
    send_timeouts: int = 0
    marks_received: int = 0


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

    token (bytes, 0..64) or token_file (path of the plant's token file): authenticate as the bus's
    commanding node; the constructor waits up to connect_timeout_s for the hub's answer and raises
    can.CanInitializationError if it refuses (the reason, never the token, in the message). An
    empty token is refused by a guarded hub and accepted by an open one. ``commander`` says whether
    this client may send; ``mark`` is the newest end-of-step MARK received (None before any).
    """

    _can_protocol = can.CanProtocol.CAN_FD

    def __init__(
        self,
        channel: Any = DEFAULT_CHANNEL,
        can_filters: Any = None,
        *,
        connect_timeout_s: float = 2.0,
        token: bytes | None = None,
        token_file: Any = None,
        **kwargs: Any,
    ) -> None:
        try:
            host, port = parse_channel(channel)
        except ValueError as exc:
            raise can.CanInitializationError(str(exc)) from None
        if token is not None and token_file is not None:
            raise can.CanInitializationError("give token or token_file, not both")
        if token_file is not None:
            try:
                token = read_token_file(token_file)
            except TokenFileError as exc:
                raise can.CanInitializationError(str(exc)) from None
        if token is not None and not (isinstance(token, bytes | bytearray) and len(token) <= 64):
            raise can.CanInitializationError("token must be at most 64 bytes")
        self.commander = False
        self.mark: int | None = None
        self._early: list[can.Message] = []  # frames that came before the hub's answer to AUTH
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
        self._sel = fine_selector()  # sub-millisecond timeouts (evtol.realtime)
        self._sel.register(sock, selectors.EVENT_READ)
        self._in = bytearray()
        self._out = bytearray()
        self._send_lock = threading.Lock()
        self._error: str | None = None
        self._role: tuple[int, int] | None = None  # the hub's answer to AUTH: (granted, reason)
        try:
            super().__init__(channel=f"{host}:{port}", can_filters=can_filters, **kwargs)
            if token is not None:
                self._authenticate(bytes(token), float(connect_timeout_s))
        except Exception:
            self._close_socket()
            self._sel.close()
            raise

    def _authenticate(self, token: bytes, timeout_s: float) -> None:
        """Send AUTH and wait for the hub's ROLE answer (frames before it are kept for recv)."""
        try:
            self._write(pack_control(CONTROL_AUTH, token), 0, timeout_s)
            deadline = time.monotonic() + timeout_s
            while self._role is None:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise can.CanInitializationError(f"the evtol_tcp hub at {self._channel} did not answer AUTH "
                                                     f"within {timeout_s:g} s")
                self._early += self._pop_all()
                if self._role is None:
                    if self._sel.select(remaining):
                        self._fill()
        except can.CanOperationError as exc:
            raise can.CanInitializationError(f"evtol_tcp hub at {self._channel}: {exc}") from None
        granted, reason = self._role
        if granted != ROLE_COMMANDER:
            self._close_socket()
            raise can.CanInitializationError(f"the evtol_tcp hub at {self._channel} refused this client as "
                                             f"commander: {REASON_TEXT.get(reason, f'reason {reason}')}")
        self.commander = True

    def _fill(self) -> None:
        """One socket read into the input buffer (raises can.CanOperationError on a lost connection)."""
        sock = self._live_socket()
        try:
            data = sock.recv(_RECV_CHUNK)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            self._fail(f"connection to the hub lost: {exc}")
        if not data:
            self._fail("the hub closed the connection")
        self._in += data

    def _take_control(self) -> bool:
        """A control record at the start of the input buffer: handle and remove it. False if it is not
        complete yet; fails the bus if it is malformed or not one a hub sends."""
        try:
            size, ctl = parse_control(self._in)
        except MalformedRecordError as exc:
            self._fail(f"malformed record from the hub: {exc}")
        if ctl is None:
            return False
        del self._in[:size]
        if ctl.kind == CONTROL_MARK:
            self.mark = ctl.mark
            self.stats.marks_received += 1
        elif ctl.kind == CONTROL_ROLE:
            self._role = (ctl.data[0], ctl.data[1])
        else:
            self._fail(f"malformed record from the hub: control record kind {ctl.kind}")
        return True

    # ---- receive --------------------------------------------------------------------------------
    def _pop_record(self) -> can.Message | None:
        if self._early:
            return self._early.pop(0)
        buf = self._in
        while True:
            if len(buf) < HEADER_SIZE:
                return None
            if is_control(buf):  # a MARK or ROLE: read as such, no exception built (as in parse_records)
                if not self._take_control():
                    return None
                continue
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
        out: list[can.Message] = []
        if self._early:
            out, self._early = self._early, []
        while len(buf) >= HEADER_SIZE:
            got, used, error = parse_records(buf, self._channel)
            if used:
                del buf[:used]
                self.stats.frames_received += len(got)
                out += got
            if error is None:
                break
            if is_control(buf):
                if not self._take_control():
                    break
                continue
            if not out and fail:
                self._fail(f"malformed record from the hub: {error}")
            break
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
        self._live_socket()  # raises on a closed bus
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            remaining = None if deadline is None else max(0.0, deadline - time.monotonic())
            if not self._sel.select(remaining):
                if deadline is not None and time.monotonic() >= deadline:
                    return None, False
                continue
            self._fill()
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

    def send_records(self, blob: bytes, n_frames: int, timeout: float | None = None) -> None:
        """Send ``n_frames`` frames already packed as wire records (``FixedRecords``,
        ``MotorBusCodec.pack_step``) with one write: ``send_batch`` without the can.Messages (an evtol_tcp
        extension; python-can's tools use ``send``). The hub checks every record as it does any other."""
        if n_frames:
            self._write(blob, n_frames, timeout)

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
