"""``GcsEndpoint``: the links, the poll loop, the receiver and its dispatch table, the stream commands.

Inputs: UDP datagrams (``UdpLink``); ``VehicleTelemetry`` snapshots from the ``VehicleAPI``; the
``ParamStore``; the sim time ``now_s`` passed to ``poll``.
Outputs: whatever the protocol handlers answer, the telemetry streams when they are due, STATUSTEXT.

One ``poll(now_s)``: read what is pending on each link (bounded, and per sender address), parse it (with
signing on, pymavlink drops what is unsigned, wrongly signed or replayed), drop what is not a valid message
from someone else, note the sender as a ground station to stream to, count sequence gaps, dispatch each message
through a table (message type -> handler, each guarded: an exception is counted, the link lives on);
then expire pending commands, send a batch of any parameter-list transfer, and send the streams that
are due at their rates in sim time. The streams run on sim time; how long a ground station has been silent
(peers, control) is measured on an injected monotonic clock, and signing timestamps and SYSTEM_TIME on an
injected wall clock, so a test drives all three.

The handlers live with their protocol: ``param_protocol.ParamProtocol``,
``command_protocol.CommandProtocol``, ``mission_ftp.MissionFtp`` (missions) and ``ftp.FtpServer`` (MAVLink FTP of
the component metadata files that ``component_metadata`` makes from the parameter declarations at start-up;
the endpoint hands it each FILE_TRANSFER_PROTOCOL payload and sends its replies); which stream is due on which
destination, the telemetry snapshot of the poll and the sending of the streams are
``stream_schedule.StreamScheduler``'s (the endpoint owns one and drives it from ``poll``); the stream
messages are built by the pure builders of ``streams``; STATUSTEXT is encoded by ``statustext``. What
stays here is what needs the endpoint's own state: the links, the clocks, the receiver, control and
signing, and the commands about the streams (MAV_CMD_SET/GET_MESSAGE_INTERVAL, MAV_CMD_REQUEST_MESSAGE, which
also answers COMPONENT_METADATA).
"""

from __future__ import annotations

import copy
import logging
import math
import time
from collections.abc import Callable, Hashable

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from autopilot.gcs import signing
from autopilot.gcs.command_protocol import (
    Command,
    CommandProtocol,
    CommandReply,
    as_int,
    autopilot_version_message,
    final,
    protocol_version_message,
)
from autopilot.gcs.component_metadata import ComponentMetadata, build_component_metadata, component_metadata_message
from autopilot.gcs.config import GcsConfig, GcsStats
from autopilot.gcs.dialect import component_metadata as component_metadata_dialect
from autopilot.gcs.dialect import protocol_version
from autopilot.gcs.ftp import FtpServer
from autopilot.gcs.links import Sender, UdpLink
from autopilot.gcs.mission_ftp import MissionFtp
from autopilot.gcs.param_protocol import ParamProtocol, param_value_message
from autopilot.gcs.peers import ControlArbiter, Destination, PeerId, RateLimiter
from autopilot.gcs.signing import SetupAction, SigningKey, setup_signing_action, signing_timestamp
from autopilot.gcs.statustext import StatustextEncoder
from autopilot.gcs.stream_schedule import StreamScheduler
from autopilot.gcs.streams import STREAM_RATE_PARAMS, heartbeat, time_boot_ms
from autopilot.params import ParamStore
from autopilot.vehicle_api import CommandOutcome, VehicleAPI

_log = logging.getLogger("autopilot.gcs")

_MAX_INTERVAL_US = 2**31 - 1  # MESSAGE_INTERVAL.interval_us is an int32
#: Messages a ground station asks for on connecting that this vehicle does not serve: COMPONENT_INFORMATION 395
#: (deprecated upstream for COMPONENT_METADATA 397, which is served; neither is in pymavlink 2.4.50: 397 and
#: PROTOCOL_VERSION 300 come from the generated dialect ``autopilot.gcs.dialect``).
_NOT_SERVED = frozenset((395,))
_REQUIRED_PARAMS = STREAM_RATE_PARAMS + ("SYS_FAILURE_EN", "SYS_FAIL_PWR", "MIS_TAKEOFF_ALT", "HOME_ALT_M")
_EXPIRE_EVERY_S = 0.25  # peers and the controller are looked at this often (monotonic s)
_SIGNING_CLOCK_EVERY_S = 1.0  # signing timestamps are brought up to the wall clock this often
_REFUSED_LOG_EVERY_S = 10.0  # the log line about refused (unsigned / badly signed) packets, at most this often


def _ignore(lk: UdpLink, m) -> None:
    """Messages we accept silently: a ground station's HEARTBEAT (its address is learned already),
    COMMAND_ACK and MISSION_ACK."""


class GcsEndpoint:
    """The autopilot's MAVLink ground-station endpoint.

    Use: ``ep = GcsEndpoint(vehicle, params, GcsConfig())``, then ``ep.poll(now_s)`` every loop step
    (sim time, seconds, non-decreasing; a jump backwards resets the stream schedules), ``ep.complete``
    for commands the vehicle answered with ``PendingCommand``, ``ep.statustext`` for messages, and
    ``ep.close()`` (or ``with GcsEndpoint(...) as ep``).
    """

    def __init__(self, vehicle: VehicleAPI, params: ParamStore, config: GcsConfig | None = None, *,
                 clock: Callable[[], float] = time.monotonic, wall_clock: Callable[[], float] = time.time) -> None:
        """``clock``: monotonic seconds, for how long a ground station has been silent (peers, control) and the
        rate limits; ``wall_clock``: Unix seconds, for signing timestamps and SYSTEM_TIME. Both injectable."""
        self._cfg = config or GcsConfig()
        self._clock = clock
        self._wall = wall_clock
        missing = [n for n in _REQUIRED_PARAMS if n not in params]
        if missing:
            raise KeyError(f"GcsEndpoint needs parameters {missing} (use autopilot.tunables.default_store())")
        self._vehicle = vehicle
        self._params = params
        self._stats = GcsStats()
        self._links: dict[str, UdpLink] = {}
        try:
            for i, lc in enumerate(self._cfg.links):
                self._links[lc.name] = UdpLink(lc, self._cfg.system_id, self._cfg.component_id, self._stats,
                                               link_id=i, max_peers=self._cfg.max_peers,
                                               peer_timeout_s=self._cfg.peer_timeout_s)
        except OSError:
            self.close()
            raise
        self._signing_key: SigningKey | None = None
        if self._cfg.signing_key is not None:
            self._set_signing(self._cfg.signing_key)
        elif self._cfg.remote_bound:
            where = ", ".join(f"{lc.bind_host}:{lc.bind_port}" for lc in self._cfg.links)
            _log.warning("GCS links bound to a non-loopback address WITHOUT MAVLink signing: anyone who can reach "
                         "%s can fly this vehicle", where)
        self._mono = self._clock()
        self._next_expire_s = -math.inf
        self._next_sign_clock_s = -math.inf
        self._next_refused_log_s = -math.inf
        self._refused_logged = 0
        self._arbiter = ControlArbiter(self._cfg.control_timeout_s)
        self._limiter = RateLimiter(self._cfg.refusal_texts_per_s, self._cfg.refusal_text_burst)
        self._now_us = 0  # sim time of the current poll, us
        self._started = False
        self._last_seq: dict[tuple[str, int, int], int] = {}
        self._statustext_encoder = StatustextEncoder()
        self._schedule = StreamScheduler(self._links, vehicle, params, self._cfg, self._stats, self.statustext,
                                         self._handler_error, wall_clock=self._wall)
        self._param_protocol = ParamProtocol(params, self._cfg, self._stats, self.refusal, self.send,
                                             gate=self.request_control)
        self._commands = CommandProtocol(
            vehicle, params, self._cfg, self._stats, self._links, self.statustext, self._handler_error,
            clock=lambda: self._now_us, telemetry=lambda: self._schedule.telemetry,
            refusal=self.refusal, gate=self.request_control,
        )
        self._commands.register(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, self._cmd_set_message_interval)
        self._commands.register(mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, self._cmd_get_message_interval)
        self._commands.register(mavlink.MAV_CMD_REQUEST_MESSAGE, self._cmd_request_message)
        mission_ftp = MissionFtp(self._cfg, self._stats, self.refusal)
        # The component metadata files, made once from the declarations (never a checked-in copy), served over FTP.
        self._metadata = build_component_metadata(params.definitions(), self._cfg.component_id,
                                                  self._cfg.flight_sw_version)
        self._ftp = FtpServer(self._metadata.files, stats=self._stats.ftp)
        self._handlers: dict[str, Callable[[UdpLink, object], None]] = {
            "HEARTBEAT": _ignore,
            "PARAM_REQUEST_LIST": self._param_protocol.on_request_list,
            "PARAM_REQUEST_READ": self._param_protocol.on_request_read,
            "PARAM_SET": self._param_protocol.on_set,
            "COMMAND_LONG": self._commands.on_command_long,
            "COMMAND_INT": self._commands.on_command_int,
            "COMMAND_ACK": _ignore,
            "SET_MODE": self._commands.on_set_mode,
            "MISSION_REQUEST_LIST": mission_ftp.on_mission_request_list,
            "MISSION_CLEAR_ALL": mission_ftp.on_mission_clear_all,
            "MISSION_COUNT": mission_ftp.on_mission_count,
            "MISSION_REQUEST_INT": mission_ftp.on_mission_request,
            "MISSION_REQUEST": mission_ftp.on_mission_request,
            "MISSION_ACK": _ignore,
            "FILE_TRANSFER_PROTOCOL": self._on_file_transfer_protocol,
            "CHANGE_OPERATOR_CONTROL": self._on_change_operator_control,
            "SETUP_SIGNING": self._on_setup_signing,
        }
        params.subscribe(self._schedule.on_param_changed)

    # ------------------------------------------------------------------ public API
    @property
    def config(self) -> GcsConfig:
        return self._cfg

    @property
    def params(self) -> ParamStore:
        """The parameter store served over MAVLink."""
        return self._params

    @property
    def component_metadata(self) -> ComponentMetadata:
        """The component metadata served (the general and parameter files, their CRCs and URIs)."""
        return self._metadata

    @property
    def stats(self) -> GcsStats:
        """A copy of the counters."""
        return copy.deepcopy(self._stats)

    def link_names(self) -> tuple[str, ...]:
        return tuple(self._links)

    def local_address(self, link: str) -> tuple[str, int]:
        """The bound (host, port) of ``link`` (useful with bind_port 0)."""
        return self._links[link].sock.getsockname()

    def remote_address(self, link: str) -> tuple[str, int]:
        """Where replies to 'the' ground station of ``link`` go: the last one heard from (still live), else
        the default remote. Telemetry goes to ``destinations(link)``."""
        return self._links[link].remote

    def destinations(self, link: str) -> tuple[tuple[str, int], ...]:
        """Every address ``link`` sends its telemetry to: the default remote first, then the live peers."""
        return tuple(d.addr for d in self._links[link].peers.destinations())

    def controller(self) -> PeerId | None:
        """The controlling ground station (link name, host, port) now, or None."""
        return self._arbiter.active(self._clock())

    @property
    def signing_on(self) -> bool:
        return self._signing_key is not None

    def message_interval_us(self, link: str, msg_id: int, addr: tuple[str, int] | None = None) -> int:
        """Effective interval of stream ``msg_id`` to ``addr`` on ``link`` (default: the ground station heard
        from last, else the default remote): > 0 us, -1 disabled, 0 not a stream."""
        if not self._schedule.is_stream(msg_id):
            return 0
        lk = self._links[link]
        dest = lk.peers.current() if addr is None else lk.peers.get(addr)
        if dest is None:
            return 0
        iv = self._schedule.interval_us(dest, msg_id)
        return -1 if iv is None else iv

    def pending_tokens(self) -> tuple[Hashable, ...]:
        return self._commands.pending_tokens()

    def close(self) -> None:
        """Close all sockets (idempotent)."""
        for lk in self._links.values():
            lk.close()

    def __enter__(self) -> GcsEndpoint:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def send(self, msg, link: str | None = None) -> None:
        """Send a pymavlink message on ``link``, or on every link if None."""
        for lk in self._targets(link):
            lk.send(msg)

    def statustext(self, severity: int, text: str, link: str | None = None) -> None:
        """Send STATUSTEXT to every ground station of every link (or of ``link``); texts over 50 bytes go in
        chunks with a shared non-zero id and chunk_seq 0, 1, ... as MAVLink 2 specifies."""
        for msg in self._statustext_encoder.messages(severity, text):
            for lk in self._targets(link):
                lk.send(msg)
        self._stats.statustexts_sent += 1

    def refusal(self, sender: Sender, text: str, severity: int = mavlink.MAV_SEVERITY_WARNING) -> None:
        """A STATUSTEXT about a request of ``sender``'s, to that ground station only, at most
        ``refusal_text_burst`` at once and ``refusal_texts_per_s`` after that per ground station (the rest
        are counted in texts_suppressed). ``text`` is ours: callers never pass a client's string unchecked."""
        if not text:
            return
        if not self._limiter.allow(sender.peer, self._clock()):
            self._stats.texts_suppressed += 1
            return
        for msg in self._statustext_encoder.messages(severity, text):
            sender.send(msg)
        self._stats.statustexts_sent += 1

    def request_control(self, sender: Sender) -> bool:
        """A flight-changing message from ``sender``: may it go on? Takes control if nobody has it (every
        ground station is told); else refused (counted, a rate-limited text to the sender)."""
        allowed, text = self._arbiter.request(sender.peer, self._clock())
        if allowed:
            if text:
                self._stats.control_changes += 1
                self.statustext(mavlink.MAV_SEVERITY_INFO, text)
            return True
        self._stats.control_refused += 1
        self.refusal(sender, text)
        return False

    def complete(self, token: Hashable, result: int, text: str = "") -> bool:
        """Send the final COMMAND_ACK of a command the vehicle answered with ``PendingCommand``.

        Returns False (and counts a late completion) if the token is unknown, e.g. already timed out.
        """
        return self._commands.complete(token, result, text)

    def poll(self, now_s: float) -> None:
        """Read everything pending, dispatch it, and send whatever is due at ``now_s`` (sim time, s)."""
        if not math.isfinite(now_s):
            raise ValueError(f"now_s must be finite, got {now_s!r}")
        now_us = int(round(now_s * 1e6))
        if self._started and now_us < self._now_us:
            self._stats.time_resets += 1
            self._schedule.reset_time()
            self._commands.restart_timeouts(now_us)
        self._now_us = now_us
        self._started = True
        self._mono = mono = self._clock()
        if mono >= self._next_sign_clock_s and self._signing_key is not None:
            self._next_sign_clock_s = mono + _SIGNING_CLOCK_EVERY_S
            ts = signing_timestamp(self._wall())
            for lk in self._links.values():
                lk.refresh_signing_time(ts)
        for lk in self._links.values():
            for data, addr in lk.receive(self._cfg.max_datagrams_per_poll, self._cfg.allow_non_loopback,
                                         self._cfg.peer_datagrams_per_poll):
                self._handle_datagram(lk, data, addr)
        if mono >= self._next_expire_s:
            self._next_expire_s = mono + _EXPIRE_EVERY_S
            pinned = self._pinned_check(mono)
            for lk in self._links.values():
                before = lk.peers.peer_count
                lk.peers.expire(mono, lambda a, lk=lk: pinned(lk.name, a))
                if lk.peers.peer_count != before:
                    self._schedule.invalidate()
        self._commands.expire(self._now_us)
        self._param_protocol.send_batches()
        self._schedule.send_due(self._now_us)

    # ------------------------------------------------------------------ receive and dispatch
    def _targets(self, link: str | None) -> list[UdpLink]:
        return list(self._links.values()) if link is None else [self._links[link]]

    def _pinned_check(self, mono: float) -> Callable[[str, tuple[str, int]], bool]:
        active = self._arbiter.active(mono)
        return lambda link, addr: active is not None and active == (link, addr[0], addr[1])

    def _refused_packet(self, lk: UdpLink, addr: tuple[str, int]) -> None:
        """An unsigned (not allowed), wrongly signed or replayed packet: counted; logged at most every 10 s."""
        self._stats.rx_bad_signature += 1
        if self._mono >= self._next_refused_log_s:
            self._next_refused_log_s = self._mono + _REFUSED_LOG_EVERY_S
            n = self._stats.rx_bad_signature - self._refused_logged
            self._refused_logged = self._stats.rx_bad_signature
            _log.warning("GCS link %s: %d packet(s) refused (unsigned, bad signature or replayed), the last from "
                         "%s:%d", lk.name, n, addr[0], addr[1])

    def _handle_datagram(self, lk: UdpLink, data: bytes, addr: tuple[str, int]) -> None:
        self._schedule.invalidate()  # whatever it carries may change stream rates or intervals
        try:
            msgs = lk.mav.parse_buffer(data) or []
        except Exception as exc:  # noqa: BLE001 - a parser failure must not kill the link
            self._handler_error("parser", exc)
            msgs = []
        if lk.mav.buf_len() > 0:
            self._stats.rx_truncated += 1
        lk.reset_parser()
        valid = []
        signing_on = self._signing_key is not None
        for m in msgs:
            mtype = m.get_type()
            if mtype == "BAD_DATA":
                reason = str(getattr(m, "reason", ""))
                if "signature" in reason:
                    self._refused_packet(lk, addr)
                    continue
                self._stats.rx_bad_data += 1
                if "CRC" in reason:
                    self._stats.rx_bad_crc += 1
                continue
            if signing_on and not m.get_signed():
                if m.get_msgId() not in signing.ALLOWED_UNSIGNED:  # the parser refuses these already
                    self._refused_packet(lk, addr)
                    continue
                self._stats.rx_unsigned_allowed += 1
            if mtype.startswith("UNKNOWN_"):
                self._stats.rx_unknown_messages += 1
                continue
            if m.get_srcSystem() == self._cfg.system_id:
                self._stats.rx_own_sysid += 1
                continue
            valid.append(m)
        if not valid:
            return
        addr = (addr[0], addr[1])
        dest: Destination | None
        if not signing_on or any(m.get_signed() for m in valid):
            # A ground station heard from: it gets the telemetry from now on (with signing on: only one that signs).
            before = lk.peers.peer_count
            evicted = lk.peers.evictions
            dest = lk.peers.heard(addr, self._mono, lambda a: self._pinned_check(self._mono)(lk.name, a))
            self._stats.peers_evicted += lk.peers.evictions - evicted
            self._arbiter.heard((lk.name, addr[0], addr[1]), self._mono)
            if lk.peers.peer_count != before:
                self._schedule.invalidate()
        else:
            dest = lk.peers.get(addr)  # an allowed unsigned message (HEARTBEAT): heard, not a new peer
            if dest is None:
                dest = Destination(addr, lk._make_encoder(addr))
        for m in valid:
            self._stats.rx_messages += 1
            self._track_sequence(lk, m)
            handler = self._handlers.get(m.get_type())
            if handler is None:
                self._stats.unhandled_messages += 1
                continue
            try:
                handler(lk.sender_for(dest, m.get_signed(), m.get_srcSystem()), m)
            except Exception as exc:  # noqa: BLE001 - one bad message cannot kill the link
                self._handler_error(m.get_type(), exc)

    def _handler_error(self, where: str, exc: BaseException) -> None:
        self._stats.handler_errors += 1
        self._stats.last_handler_error = f"{where}: {type(exc).__name__}: {exc}"
        _log.debug("GCS handler error in %s", where, exc_info=exc)

    def _track_sequence(self, lk: UdpLink, m) -> None:
        """Sequence numbers run per sender and per link (two ground stations may share sysid 255)."""
        key = (lk.name, m.get_srcSystem(), m.get_srcComponent())
        seq = m.get_seq()
        last = self._last_seq.get(key)
        self._last_seq[key] = seq
        if last is None:
            return
        if seq == last:
            self._stats.seq_duplicates += 1
            return
        gap = (seq - last - 1) % 256
        if gap:
            self._stats.seq_gaps[key[1]] = self._stats.seq_gaps.get(key[1], 0) + gap

    # ------------------------------------------------------------------ commands about the streams
    def _cmd_set_message_interval(self, lk: Sender, cmd: Command) -> CommandReply:
        msg_id = as_int(cmd.p[0])
        if not self._schedule.is_stream(msg_id):
            return final(mavlink.MAV_RESULT_DENIED, f"set message interval: message {cmd.p[0]:g} is not a stream")
        interval = cmd.p[1]
        if as_int(interval) == -1:
            lk.interval_override_us[msg_id] = -1
        elif as_int(interval) == 0:
            lk.interval_override_us.pop(msg_id, None)
        elif math.isfinite(interval) and 0 < interval <= _MAX_INTERVAL_US:
            lk.interval_override_us[msg_id] = max(1, int(round(interval)))
        else:  # refused before the ACK: MESSAGE_INTERVAL's int32 could not carry it back
            return final(mavlink.MAV_RESULT_DENIED, f"set message interval: bad interval {interval:g} us")
        lk.next_due_us.pop(msg_id, None)
        return final(mavlink.MAV_RESULT_ACCEPTED)

    def _cmd_get_message_interval(self, lk: Sender, cmd: Command) -> CommandReply:
        msg_id = as_int(cmd.p[0])
        if msg_id is None or not 0 <= msg_id < 2**24:
            return final(mavlink.MAV_RESULT_DENIED, f"get message interval: bad message id {cmd.p[0]:g}")
        if not self._schedule.is_stream(msg_id):
            interval = 0
        else:
            iv = self._schedule.interval_us(lk, msg_id)
            interval = -1 if iv is None else iv
        return CommandOutcome(mavlink.MAV_RESULT_ACCEPTED), [mavlink.MAVLink_message_interval_message(msg_id, interval)]

    def _cmd_request_message(self, lk: Sender, cmd: Command) -> CommandReply:
        msg_id = as_int(cmd.p[0])
        if msg_id == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return CommandOutcome(mavlink.MAV_RESULT_ACCEPTED), [autopilot_version_message(self._cfg)]
        if msg_id == protocol_version.MAVLINK_MSG_ID_PROTOCOL_VERSION:
            return CommandOutcome(mavlink.MAV_RESULT_ACCEPTED), [protocol_version_message()]
        if msg_id == component_metadata_dialect.MAVLINK_MSG_ID_COMPONENT_METADATA:
            return CommandOutcome(mavlink.MAV_RESULT_ACCEPTED), [component_metadata_message(self._metadata,
                                                                                             self._boot_ms())]
        if msg_id == mavlink.MAVLINK_MSG_ID_PARAM_VALUE:
            index = as_int(cmd.p[1])
            if index is None or not 0 <= index < self._params.count:
                return final(mavlink.MAV_RESULT_DENIED, f"request message: no parameter index {cmd.p[1]:g}")
            return CommandOutcome(mavlink.MAV_RESULT_ACCEPTED), [param_value_message(self._params, index)]
        if msg_id == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            return CommandOutcome(mavlink.MAV_RESULT_ACCEPTED), heartbeat(self._schedule.telemetry, self._now_us)
        if self._schedule.is_stream(msg_id):
            tel = self._schedule.fetch_telemetry(self._now_us)
            if tel is None:
                return final(mavlink.MAV_RESULT_TEMPORARILY_REJECTED, "request message: no telemetry now")
            built = self._schedule.build(msg_id, tel, self._now_us)
            if not built:  # a stream with nothing to say yet (BATTERY_STATUS before the first supply report)
                return final(mavlink.MAV_RESULT_TEMPORARILY_REJECTED)
            return CommandOutcome(mavlink.MAV_RESULT_ACCEPTED), built
        if msg_id in _NOT_SERVED:
            # COMPONENT_INFORMATION, deprecated: UNSUPPORTED (as the command protocol says for a feature the vehicle
            # does not have) and no text to the pilot; QGroundControl asks for it only when COMPONENT_METADATA fails.
            return final(mavlink.MAV_RESULT_UNSUPPORTED)
        # A message the vehicle does not have: DENIED (the command is supported, its parameter is not), once,
        # without a STATUSTEXT (a ground station asks for many messages on connecting; the pilot need not
        # read about each one). Counted in GcsStats.messages_not_available.
        self._stats.messages_not_available += 1
        return final(mavlink.MAV_RESULT_DENIED)

    def _boot_ms(self) -> int:
        """The vehicle's time as the streams give it (time_boot_ms of the telemetry snapshot, as SYSTEM_TIME), or
        the poll's sim time before the first snapshot."""
        tel = self._schedule.fetch_telemetry(self._now_us) or self._schedule.telemetry
        return time_boot_ms(tel) if tel is not None else (self._now_us // 1000) & 0xFFFFFFFF

    # ------------------------------------------------------------------ MAVLink FTP
    def _on_file_transfer_protocol(self, lk: Sender, m) -> None:
        """FILE_TRANSFER_PROTOCOL addressed to us: the FTP server's replies (``ftp.FtpServer``), each in a
        FILE_TRANSFER_PROTOCOL to the sender. A client is one ground station component on one link and address."""
        if not self._cfg.is_target(m.target_system, m.target_component):
            self._stats.not_for_us += 1
            return
        src_sys, src_comp = m.get_srcSystem(), m.get_srcComponent()
        for payload in self._ftp.handle((lk.peer, src_sys, src_comp), bytes(bytearray(m.payload))):
            lk.send(mavlink.MAVLink_file_transfer_protocol_message(0, src_sys, src_comp, payload))

    # ------------------------------------------------------------------ control and signing
    def _on_change_operator_control(self, lk: Sender, m) -> None:
        """CHANGE_OPERATOR_CONTROL: control_request 0 takes control now (a deliberate take-over; every ground
        station is told), 1 gives it up (silently; whoever takes it next is announced). The passkey is ignored:
        signing is the authentication. Answered with CHANGE_OPERATOR_CONTROL_ACK (ack 0 done, 3 'already under
        control' for a release by another one)."""
        if m.target_system not in (0, self._cfg.system_id):
            self._stats.not_for_us += 1
            return
        now = self._clock()
        if m.control_request == 0:
            text = self._arbiter.take_over(lk.peer, now)
            self._stats.control_changes += 1
            ack = 0
            self.statustext(mavlink.MAV_SEVERITY_NOTICE, text)
        elif m.control_request == 1:
            # Silent (gcs_tools releases on exit): the next ground station to take control is announced.
            ack = 0 if self._arbiter.release(lk.peer, now) else 3
        else:
            ack = 3
            self.refusal(lk, f"control: request {m.control_request} is not 0 (take) or 1 (release)")
        lk.send(mavlink.MAVLink_change_operator_control_ack_message(lk.src_sys, m.control_request & 0xFF, ack))

    def _set_signing(self, key: SigningKey | None, timestamp: int = 0) -> None:
        self._signing_key = key
        ts = max(int(timestamp), signing_timestamp(self._wall()))
        for lk in self._links.values():
            lk.set_signing(key, ts)
        if key is None:
            _log.warning("GCS: MAVLink signing OFF")
        else:
            _log.info("GCS: MAVLink signing on (key %s)", key.fingerprint)

    def _on_setup_signing(self, lk: Sender, m) -> None:
        """SETUP_SIGNING (see ``signing.setup_signing_action``): the key is never logged nor echoed."""
        if not self._cfg.is_target(m.target_system, m.target_component):
            self._stats.not_for_us += 1
            return
        self._stats.setup_signing += 1
        secret = bytes(bytearray(m.secret_key))
        zero = secret == bytes(len(secret))
        if zero and self._signing_key is None:
            return  # "signing off" to a vehicle that does not sign: nothing to do, nobody to refuse
        allowed = self.request_control(lk)
        self._schedule.fetch_telemetry(self._now_us)
        tel = self._schedule.telemetry  # the last good snapshot if none now
        armed = tel is not None and tel.armed
        action, text = setup_signing_action(self._signing_key, secret, armed, self._cfg.remote_bound, allowed)
        if not allowed:
            return  # request_control has told the sender
        if action is SetupAction.REFUSE:
            self.refusal(lk, text)
            return
        if action is SetupAction.CONFIRM:
            for link in self._links.values():
                link.refresh_signing_time(int(m.initial_timestamp))
            self.refusal(lk, text, mavlink.MAV_SEVERITY_INFO)
            return
        # Announced before the change (so every ground station can still read it with the key it has).
        self.statustext(mavlink.MAV_SEVERITY_NOTICE, text)
        self._set_signing(None if action is SetupAction.DISABLE else SigningKey(secret), int(m.initial_timestamp))
