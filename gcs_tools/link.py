"""One MAVLink connection for the ground-station tools (listens like QGroundControl: udpin 127.0.0.1:PORT).

What it does, as pymavlink's ``mavfile`` and MAVProxy do, but with bounded, non-blocking waits:

- binds a UDP socket on a loopback address (never another address, never multicast) and learns the
  vehicle's address from the first valid packet it receives; replies go there;
- parses each datagram on its own with pymavlink's generated MAVLink 2 parser (ardupilotmega dialect,
  which holds ESC_TELEMETRY_*): a packet never spans datagrams on UDP, so a truncated one is dropped with
  its datagram; bad data (wrong CRC, bad prefix, bad length) is counted and dropped, never raised;
- keeps the latest message of each type (``messages``), dispatches every message through a table
  (type -> handlers, ``"*"`` for all), hands every raw packet with its receive time to raw handlers
  (the recorder), counts sequence gaps per sender (``SequenceCounter``), reassembles chunked STATUSTEXT
  (``StatusTextAssembler``) and keeps them numbered so a command can ask "what was said since I sent it";
- sends a GCS HEARTBEAT at 1 Hz while it is polled (as QGroundControl does), once the vehicle is known;
- with ``signing_key`` signs everything it sends (MAVLink 2 signing, pymavlink's, see ``gcs_tools.signing``) and
  drops what the vehicle sends unsigned or wrongly signed (counted in ``stats.bad_data``), a message id the
  dialect does not know included: pymavlink hands such a frame on as ``UNKNOWN_<id>`` without checking its
  signature, so it is checked here (``signing.unknown_frame_accepted``) before it can set ``remote``, count
  as a message or reach a handler, the tlog recorder or ``messages``.

Time: ``clock`` (monotonic seconds, for waits and the heartbeat) and ``wall_clock`` (epoch seconds,
for tlog timestamps) are injectable, so tests can drive them.
"""

from __future__ import annotations

import contextlib
import errno
import ipaddress
import os
import select
import socket
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from gcs_tools import signing  # noqa: E402

__all__ = [
    "GCS_SYSTEM_ID",
    "GCS_COMPONENT_ID",
    "LinkError",
    "LinkStats",
    "SequenceCounter",
    "StatusText",
    "StatusTextAssembler",
    "MavLink",
    "packet_header",
    "result_name",
    "landed_state_name",
    "severity_name",
]

GCS_SYSTEM_ID = 255
"""Our MAVLink system id (QGroundControl and MAVProxy use 255)."""
GCS_COMPONENT_ID = mavlink.MAV_COMP_ID_MISSIONPLANNER
"""Our component id (190, a ground station)."""

STATUSTEXT_CHUNK = 50
_MAX_DATAGRAMS_PER_POLL = 2000
_MAX_TEXTS_KEPT = 500
_RCVBUF_BYTES = 4 * 1024 * 1024


class LinkError(Exception):
    """The link cannot be opened or used (one-line message for the user)."""


def result_name(result: int) -> str:
    """'ACCEPTED', 'DENIED', ... for a MAV_RESULT value."""
    e = mavlink.enums["MAV_RESULT"].get(result)
    return e.name.removeprefix("MAV_RESULT_") if e is not None else f"RESULT_{result}"


def landed_state_name(state: int | None) -> str:
    """'ON_GROUND', 'IN_AIR', ... for a MAV_LANDED_STATE value ('?' when unknown)."""
    if state is None:
        return "?"
    e = mavlink.enums["MAV_LANDED_STATE"].get(state)
    return e.name.removeprefix("MAV_LANDED_STATE_") if e is not None else str(state)


def severity_name(severity: int) -> str:
    """'CRITICAL', 'WARNING', ... for a MAV_SEVERITY value."""
    e = mavlink.enums["MAV_SEVERITY"].get(severity)
    return e.name.removeprefix("MAV_SEVERITY_") if e is not None else str(severity)


def packet_header(raw: bytes | bytearray) -> tuple[int, int, int, int] | None:
    """(seq, system id, component id, message id) from a raw MAVLink 1 or 2 packet, None if too short."""
    if len(raw) >= 10 and raw[0] == mavlink.PROTOCOL_MARKER_V2:
        return raw[4], raw[5], raw[6], raw[7] | (raw[8] << 8) | (raw[9] << 16)
    if len(raw) >= 6 and raw[0] == mavlink.PROTOCOL_MARKER_V1:
        return raw[2], raw[3], raw[4], raw[5]
    return None


@dataclass
class SequenceCounter:
    """Packets lost between received ones, per sender (system id, component id), from the 8-bit
    MAVLink sequence number — pymavlink's ``mavfile.mav_loss`` rule: after seq s, the next packet should
    carry (s + 1) mod 256; a packet with seq t means (t - s - 1) mod 256 were lost. A repeated number
    (t == s) is counted as a duplicate, not as 255 losses. The first packet of a sender counts nothing.
    """

    last: dict[tuple[int, int], int] = field(default_factory=dict)
    gaps: dict[tuple[int, int], int] = field(default_factory=dict)
    received: int = 0
    duplicates: int = 0

    def update(self, system_id: int, component_id: int, seq: int) -> int:
        """Record one packet; returns the packets lost just before it."""
        key = (system_id, component_id)
        self.received += 1
        prev = self.last.get(key)
        self.last[key] = seq
        if prev is None:
            self.gaps.setdefault(key, 0)
            return 0
        if seq == prev:
            self.duplicates += 1
            return 0
        lost = (seq - prev - 1) % 256
        self.gaps[key] = self.gaps.get(key, 0) + lost
        return lost

    @property
    def total_gaps(self) -> int:
        return sum(self.gaps.values())


@dataclass(frozen=True)
class StatusText:
    """One (reassembled) STATUSTEXT: its number on this link, severity, text, receive time (monotonic s)."""

    index: int
    severity: int
    text: str
    received_s: float
    system_id: int = 0


class StatusTextAssembler:
    """Joins MAVLink 2 STATUSTEXT chunks: id 0 is a whole message; chunks sharing a non-zero id are
    joined in chunk_seq order until one holds fewer than 50 characters (it carried the NUL). At most
    ``max_pending`` unfinished texts are kept (the oldest is emitted as it is)."""

    def __init__(self, max_pending: int = 16) -> None:
        self._parts: dict[tuple[int, int], dict[int, str]] = {}
        self._max_pending = max_pending

    def feed(self, system_id: int, msg_id: int, chunk_seq: int, text: str) -> str | None:
        """One STATUSTEXT; returns the complete text when this chunk finishes one, else None."""
        if msg_id == 0:
            return text
        key = (system_id, msg_id)
        parts = self._parts.setdefault(key, {})
        parts[chunk_seq] = text
        if len(text) >= STATUSTEXT_CHUNK:
            if len(self._parts) > self._max_pending:
                oldest = next(iter(self._parts))
                self._parts.pop(oldest)
            return None
        done = self._parts.pop(key)
        return "".join(done[k] for k in sorted(done))


@dataclass
class LinkStats:
    datagrams: int = 0
    bytes: int = 0
    messages: int = 0
    bad_data: int = 0
    unknown_messages: int = 0
    sent: int = 0
    send_errors: int = 0
    unsent_no_remote: int = 0
    handler_errors: int = 0
    last_handler_error: str = ""


Handler = Callable[[object], None]
RawHandler = Callable[[float, bytes, object], None]


class MavLink:
    """A listening MAVLink endpoint on ``host:port`` (loopback only).

    Use::

        with MavLink(14550) as link:
            hb = link.wait_heartbeat(10.0)
            link.send(link.mav.command_long_encode(link.target_system, link.target_component, ...))
            ack = link.wait_for(lambda m: m.get_type() == "COMMAND_ACK", 3.0)

    ``poll(timeout_s)`` reads what is there (waiting at most ``timeout_s``) and returns the new messages;
    every wait is bounded. BAD_DATA never reaches handlers or ``wait_for``; it is counted in ``stats``.
    """

    def __init__(self, port: int, host: str = "127.0.0.1", *, system_id: int = GCS_SYSTEM_ID,
                 component_id: int = GCS_COMPONENT_ID, heartbeat_hz: float = 1.0,
                 clock: Callable[[], float] = time.monotonic, wall_clock: Callable[[], float] = time.time,
                 signing_key: bytes | None = None) -> None:
        try:
            ip = ipaddress.ip_address(host)
        except ValueError:
            raise LinkError(f"{host!r} is not an IP address (use 127.0.0.1)") from None
        if ip.version != 4 or not ip.is_loopback:
            raise LinkError(f"{host} is not a loopback IPv4 address: the tools listen on 127.0.0.1 only")
        if not isinstance(port, int) or not 1 <= port <= 65535:
            raise LinkError(f"port must be 1..65535, got {port!r}")
        self.host, self.port = host, port
        self.clock, self.wall_clock = clock, wall_clock
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            with contextlib.suppress(OSError):
                self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, _RCVBUF_BYTES)
            self.sock.bind((host, port))
            self.sock.setblocking(False)
        except OSError as exc:
            self.sock.close()
            why = "already in use (another ground station listening?)" if exc.errno == errno.EADDRINUSE else exc
            raise LinkError(f"cannot listen on udp {host}:{port}: {why}") from None
        self.mav = signing.VerifyingMAVLink(self, srcSystem=system_id, srcComponent=component_id)
        self.mav.robust_parsing = True
        if signing_key is not None:
            signing.enable(self.mav, signing_key, wall_clock())
        self.remote: tuple[str, int] | None = None
        self.target_system: int | None = None
        self.target_component: int = 1
        self.messages: dict[str, object] = {}
        self.stats = LinkStats()
        self.seq = SequenceCounter()
        self.texts: deque[StatusText] = deque(maxlen=_MAX_TEXTS_KEPT)
        self.text_count = 0
        self._assembler = StatusTextAssembler()
        self._handlers: dict[str, list[Handler]] = {}
        self._raw_handlers: list[RawHandler] = []
        self._hb_period = 1.0 / heartbeat_hz if heartbeat_hz > 0 else None
        self._next_hb = 0.0
        self._closed = False
        self._unseen: deque = deque(maxlen=_MAX_DATAGRAMS_PER_POLL * 4)

    # ---------------------------------------------------------------- lifecycle
    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self.sock.close()

    def __enter__(self) -> MavLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---------------------------------------------------------------- dispatch table
    def add_handler(self, msg_type: str, fn: Handler) -> None:
        """Call ``fn(msg)`` for every message of ``msg_type`` (``"*"``: every message)."""
        self._handlers.setdefault(msg_type, []).append(fn)

    def remove_handler(self, msg_type: str, fn: Handler) -> None:
        """Undo ``add_handler`` (no error if it is not there)."""
        with contextlib.suppress(KeyError, ValueError):
            self._handlers[msg_type].remove(fn)

    def add_raw_handler(self, fn: RawHandler) -> None:
        """Call ``fn(wall_time_s, raw_packet, msg)`` for every valid packet (recorders)."""
        self._raw_handlers.append(fn)

    # ---------------------------------------------------------------- sending
    def write(self, buf: bytes) -> None:
        """File-like sink for pymavlink's encoder: one datagram to the vehicle (dropped if unknown)."""
        if self.remote is None:
            self.stats.unsent_no_remote += 1
            return
        try:
            self.sock.sendto(buf, self.remote)
            self.stats.sent += 1
        except OSError:
            self.stats.send_errors += 1

    def send(self, msg) -> None:
        self.mav.send(msg)

    def _heartbeat(self) -> None:
        if self._hb_period is None or self.remote is None:
            return
        now = self.clock()
        if now >= self._next_hb:
            self._next_hb = now + self._hb_period
            signing.refresh(self.mav, self.wall_clock())
            self.send(mavlink.MAVLink_heartbeat_message(
                mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE, 3))

    # ---------------------------------------------------------------- receiving
    def poll(self, timeout_s: float = 0.0) -> list:
        """Read the pending datagrams (waiting up to ``timeout_s`` for the first); returns new messages."""
        out: list = []
        if self._closed:
            return out
        try:
            ready, _, _ = select.select([self.sock], [], [], max(0.0, timeout_s))
        except (OSError, ValueError):
            return out
        if ready:
            for _ in range(_MAX_DATAGRAMS_PER_POLL):
                try:
                    data, addr = self.sock.recvfrom(65535)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:
                    break  # e.g. ICMP port unreachable reported on a later recv
                self._datagram(data, addr, out)
        self._heartbeat()
        return out

    def _datagram(self, data: bytes, addr: tuple[str, int], out: list) -> None:
        self.stats.datagrams += 1
        self.stats.bytes += len(data)
        wall = self.wall_clock()
        try:
            msgs = self.mav.parse_buffer(data) or []
        except Exception:  # noqa: BLE001 - robust parsing should not raise; never let a datagram kill us
            msgs = []
            self.stats.bad_data += 1
        # On UDP a packet never spans datagrams: drop any partial packet left in the parser.
        self.mav.buf = bytearray()
        self.mav.buf_index = 0
        self.mav.expected_length = mavlink.HEADER_LEN_V1 + 2
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                self.stats.bad_data += 1
                continue
            raw = bytes(m.get_msgbuf())
            hdr = packet_header(raw)
            if hdr is None:
                self.stats.bad_data += 1
                continue
            seq, sysid, compid, msg_id = hdr
            mtype = m.get_type()
            unknown = mtype.startswith("UNKNOWN_")
            if unknown and not signing.unknown_frame_accepted(self.mav, raw, sysid, compid, msg_id):
                self.stats.bad_data += 1  # with a key: unsigned or not signed with it (the parser did not look)
                continue
            if sysid == self.mav.srcSystem and compid == self.mav.srcComponent:
                continue  # our own packet echoed back
            self.seq.update(sysid, compid, seq)
            self.stats.messages += 1
            if self.remote is None or sysid != GCS_SYSTEM_ID:
                self.remote = addr
            if unknown:
                self.stats.unknown_messages += 1
            for fn in self._raw_handlers:
                self._guard(fn, wall, raw, m)
            self.messages[mtype] = m
            if mtype == "HEARTBEAT":
                self._on_heartbeat(m)
            elif mtype == "STATUSTEXT":
                self._on_statustext(m)
            for fn in self._handlers.get(mtype, ()):
                self._guard(fn, m)
            for fn in self._handlers.get("*", ()):
                self._guard(fn, m)
            out.append(m)

    def _guard(self, fn: Callable, *args) -> None:
        try:
            fn(*args)
        except Exception as exc:  # noqa: BLE001 - a failing handler must not stop the link
            self.stats.handler_errors += 1
            self.stats.last_handler_error = f"{type(exc).__name__}: {exc}"

    def _on_heartbeat(self, m) -> None:
        if self.target_system is None and is_vehicle_heartbeat(m):
            self.target_system = m.get_srcSystem()
            self.target_component = m.get_srcComponent()

    def _on_statustext(self, m) -> None:
        text = self._assembler.feed(m.get_srcSystem(), getattr(m, "id", 0), getattr(m, "chunk_seq", 0), m.text)
        if text is not None:
            self.texts.append(StatusText(self.text_count, m.severity, text, self.clock(), m.get_srcSystem()))
            self.text_count += 1

    def texts_since(self, index: int) -> list[StatusText]:
        """STATUSTEXT received with number >= ``index`` (take ``text_count`` as the mark before acting)."""
        return [t for t in self.texts if t.index >= index]

    # ---------------------------------------------------------------- bounded waits
    def wait_for(self, pred: Callable[[object], bool], timeout_s: float) -> object | None:
        """The first message for which ``pred`` is true, or None after ``timeout_s`` (monotonic).

        Messages read in the same batch after the match are kept and looked at first by the next
        ``wait_for``, so two consecutive waits never lose a message between them (every message has
        already gone through the handlers and the cache either way)."""
        deadline = self.clock() + timeout_s
        while True:
            while self._unseen:
                m = self._unseen.popleft()
                if pred(m):
                    return m
            left = deadline - self.clock()
            batch = self.poll(min(0.05, max(0.0, left)))
            for i, m in enumerate(batch):
                if pred(m):
                    self._unseen.extend(batch[i + 1 :])
                    return m
            if left <= 0:
                return None

    def run_for(self, seconds: float, until: Callable[[], bool] | None = None) -> bool:
        """Keep polling for ``seconds`` (or until ``until()`` is true: returns True then)."""
        deadline = self.clock() + seconds
        while True:
            if until is not None and until():
                return True
            left = deadline - self.clock()
            if left <= 0:
                return False
            self.poll(min(0.05, left))

    def wait_heartbeat(self, timeout_s: float, request: bool = True) -> object:
        """The vehicle's first HEARTBEAT (sets ``target_system``); LinkError after ``timeout_s``.

        Heartbeats come at 1 Hz; with ``request`` the first packet heard from an autopilot component
        (component id 1) triggers one MAV_CMD_REQUEST_MESSAGE(HEARTBEAT), so a tool need not wait up to
        a second for the next one (MAVLink's standard request; a vehicle that ignores it costs nothing)."""
        asked: set[int] = set()

        def pred(m) -> bool:
            if m.get_type() == "HEARTBEAT" and is_vehicle_heartbeat(m):
                return True
            sysid = m.get_srcSystem()
            if request and not asked and m.get_srcComponent() == mavlink.MAV_COMP_ID_AUTOPILOT1 \
                    and sysid != self.mav.srcSystem:
                asked.add(sysid)
                self.send(mavlink.MAVLink_command_long_message(
                    sysid, mavlink.MAV_COMP_ID_AUTOPILOT1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                    mavlink.MAVLINK_MSG_ID_HEARTBEAT, 0, 0, 0, 0, 0, 0))
            return False

        m = self.wait_for(pred, timeout_s)
        if m is None:
            raise LinkError(f"no heartbeat from a vehicle on udp {self.host}:{self.port} within {timeout_s:g} s "
                            "(is the autopilot running and sending to this port?)")
        return m


def is_vehicle_heartbeat(m) -> bool:
    """A HEARTBEAT from an autopilot (not from another ground station or a companion without one)."""
    return m.type != mavlink.MAV_TYPE_GCS and m.autopilot != mavlink.MAV_AUTOPILOT_INVALID
