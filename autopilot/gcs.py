"""MAVLink 2 ground-station endpoint of the autopilot (PX4 conventions), driven by the autopilot loop.

Inputs: UDP datagrams from ground stations and API clients; ``VehicleTelemetry`` snapshots from a
``VehicleAPI``; the ``ParamStore``; the sim time ``now_s`` passed to ``poll``.
Outputs: HEARTBEAT, telemetry streams, command acknowledgements, PARAM_VALUE, mission-protocol
answers and STATUSTEXT on every link; calls to ``VehicleAPI`` for commands.

Links (PX4 SITL's ports, px4-rc.mavlink): "gcs" bound on 127.0.0.1:18570 sending to 127.0.0.1:14550
(QGroundControl, MAVProxy), "api" bound on 127.0.0.1:14580 sending to 127.0.0.1:14540 (MAVSDK,
scripts). Each link learns its remote from the last datagram that carried a valid MAVLink message,
so a client sending from another port gets its replies there. Loopback only unless
``GcsConfig.allow_non_loopback``; multicast and broadcast addresses are always refused.

Non-blocking: ``poll(now_s)`` reads what is pending (bounded per poll), dispatches each message
through a table (message type -> handler, each guarded: an exception is counted, the link lives on),
expires pending commands, sends a bounded number of PARAM_VALUE of any list transfer in progress, and
sends the telemetry streams that are due at their rates in sim time. Nothing here reads the wall
clock, so a test drives time explicitly and every run is deterministic.

Encoding and decoding use pymavlink's generated MAVLink 2 classes (the ardupilotmega dialect, a
superset of common that also holds ESC_TELEMETRY_1_TO_4/5_TO_8); the sockets are ours because no
mavutil connection binds a fixed local port and sends to a default remote before a client appears.

See docs/gcs.md for the message list, the commands, the parameter encoding and client set-up.
"""

from __future__ import annotations

import copy
import ipaddress
import logging
import math
import socket
import struct
from collections import deque
from collections.abc import Callable, Hashable
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from autopilot.params import ParamStore, to_float32
from autopilot.vehicle_api import (
    N_MOTORS,
    CommandOutcome,
    FlightMode,
    PendingCommand,
    VehicleAPI,
    VehicleTelemetry,
)

__all__ = [
    "LinkConfig",
    "GcsConfig",
    "GcsStats",
    "GcsEndpoint",
    "GCS_LINK",
    "API_LINK",
    "PX4_FORCE_MAGIC",
    "EARTH_RADIUS_M",
    "STREAM_RATE_PARAMS",
    "ned_to_global",
]

_log = logging.getLogger(__name__)

PX4_FORCE_MAGIC = 21196
"""MAV_CMD_COMPONENT_ARM_DISARM param2 value that forces arming/disarming (PX4 and MAVLink)."""

EARTH_RADIUS_M = 6371000.0
"""Mean Earth radius used for the flat-earth NED -> lat/lon map (PX4's CONSTANTS_RADIUS_OF_EARTH)."""

STATUSTEXT_LEN = 50
_MAX_STATUSTEXT_CHUNKS = 255  # chunk_seq is a uint8
_UDP_MAX = 65535
_STATUS_POLL_US = 20_000  # telemetry is read at least every 20 ms sim time to report state changes

_CUSTOM = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
_PARAM_INT_TYPES = {
    mavlink.MAV_PARAM_TYPE_UINT8: "<B",
    mavlink.MAV_PARAM_TYPE_INT8: "<b",
    mavlink.MAV_PARAM_TYPE_UINT16: "<H",
    mavlink.MAV_PARAM_TYPE_INT16: "<h",
    mavlink.MAV_PARAM_TYPE_UINT32: "<I",
    mavlink.MAV_PARAM_TYPE_INT32: "<i",
}


# ---------------------------------------------------------------------------- configuration
def _check_host(host: str, what: str, allow_non_loopback: bool) -> None:
    try:
        ip = ipaddress.ip_address(host)
    except ValueError as exc:
        raise ValueError(f"{what}: {host!r} is not an IP address (use 127.0.0.1)") from exc
    if ip.version != 4:
        raise ValueError(f"{what}: only IPv4 is supported, got {host!r}")
    if ip.is_multicast or host == "255.255.255.255":
        raise ValueError(f"{what}: multicast/broadcast address {host!r} is never allowed")
    if not ip.is_loopback and not allow_non_loopback:
        raise ValueError(f"{what}: {host!r} is not a loopback address; pass allow_non_loopback=True to use it")


@dataclass(frozen=True)
class LinkConfig:
    """One UDP link: bind locally, send to ``remote`` until a client has been heard from.

    ``bind_port`` 0 lets the OS pick a free port (tests); ``GcsEndpoint.local_address`` tells it.
    """

    name: str
    bind_host: str = "127.0.0.1"
    bind_port: int = 18570
    remote_host: str = "127.0.0.1"
    remote_port: int = 14550

    def __post_init__(self) -> None:
        if not self.name or not isinstance(self.name, str):
            raise ValueError("LinkConfig.name must be a non-empty string")
        if not isinstance(self.bind_port, int) or not 0 <= self.bind_port <= 65535:
            raise ValueError(f"link {self.name}: bind_port must be in 0..65535, got {self.bind_port!r}")
        if not isinstance(self.remote_port, int) or not 1 <= self.remote_port <= 65535:
            raise ValueError(f"link {self.name}: remote_port must be in 1..65535, got {self.remote_port!r}")


GCS_LINK = LinkConfig("gcs", "127.0.0.1", 18570, "127.0.0.1", 14550)
"""PX4 SITL's GCS link: QGroundControl and MAVProxy listen on 14550."""
API_LINK = LinkConfig("api", "127.0.0.1", 14580, "127.0.0.1", 14540)
"""PX4 SITL's offboard/API link: MAVSDK and MAVROS listen on 14540."""


@dataclass(frozen=True)
class GcsConfig:
    """Endpoint settings.

    Attributes:
        system_id: our MAVLink system id, 1..255 (PX4 default 1).
        component_id: our component id (MAV_COMP_ID_AUTOPILOT1 = 1; MAVSDK expects it).
        links: the UDP links (names unique).
        allow_non_loopback: permit non-loopback bind/remote addresses (default: loopback only).
        params_per_poll: PARAM_VALUE messages sent per poll per link during a list transfer.
        max_datagrams_per_poll: datagrams read per poll per link (bounds the time a poll takes).
        pending_timeout_s: sim time after which a command still pending gets MAV_RESULT_FAILED
            (MAVSDK gives up after about 1.5 s).
        auto_statustext: send STATUSTEXT when the telemetry shows a change of armed state, flight
            mode, landed state or detected failure.
        flight_sw_version: (major, minor, patch) reported in AUTOPILOT_VERSION (type DEV).
    """

    system_id: int = 1
    component_id: int = mavlink.MAV_COMP_ID_AUTOPILOT1
    links: tuple[LinkConfig, ...] = (GCS_LINK, API_LINK)
    allow_non_loopback: bool = False
    params_per_poll: int = 4
    max_datagrams_per_poll: int = 256
    pending_timeout_s: float = 1.0
    auto_statustext: bool = True
    flight_sw_version: tuple[int, int, int] = (0, 1, 0)

    def __post_init__(self) -> None:
        if not isinstance(self.system_id, int) or not 1 <= self.system_id <= 255:
            raise ValueError(f"system_id must be in 1..255, got {self.system_id!r}")
        if not isinstance(self.component_id, int) or not 1 <= self.component_id <= 255:
            raise ValueError(f"component_id must be in 1..255, got {self.component_id!r}")
        if not self.links:
            raise ValueError("at least one link is required")
        names = [lk.name for lk in self.links]
        if len(set(names)) != len(names):
            raise ValueError(f"link names must be unique, got {names}")
        for lk in self.links:
            _check_host(lk.bind_host, f"link {lk.name} bind", self.allow_non_loopback)
            _check_host(lk.remote_host, f"link {lk.name} remote", self.allow_non_loopback)
        if self.params_per_poll < 1 or self.max_datagrams_per_poll < 1:
            raise ValueError("params_per_poll and max_datagrams_per_poll must be >= 1")
        if not math.isfinite(self.pending_timeout_s) or self.pending_timeout_s <= 0:
            raise ValueError("pending_timeout_s must be > 0")
        if len(self.flight_sw_version) != 3 or not all(0 <= v <= 255 for v in self.flight_sw_version):
            raise ValueError("flight_sw_version must be (major, minor, patch), each 0..255")


@dataclass
class GcsStats:
    """Counters (a copy is returned by ``GcsEndpoint.stats``).

    rx_bad_data counts pymavlink BAD_DATA results (bad prefix, bad CRC, bad length); rx_bad_crc the
    CRC failures among them. seq_gaps maps a remote system id to the number of MAVLink packets it
    sent that we never saw (from its sequence numbers); seq_duplicates counts repeated numbers.
    """

    rx_datagrams: int = 0
    rx_bytes: int = 0
    rx_messages: int = 0
    rx_bad_data: int = 0
    rx_bad_crc: int = 0
    rx_unknown_messages: int = 0
    rx_truncated: int = 0
    rx_dropped_address: int = 0
    rx_own_sysid: int = 0
    unhandled_messages: int = 0
    not_for_us: int = 0
    commands_received: int = 0
    commands_ignored_other_target: int = 0
    commands_unsupported: int = 0
    duplicate_commands: int = 0
    pending_timeouts: int = 0
    late_completions: int = 0
    handler_errors: int = 0
    last_handler_error: str = ""
    telemetry_errors: int = 0
    tx_messages: int = 0
    tx_errors: int = 0
    param_sets_accepted: int = 0
    param_sets_refused: int = 0
    statustexts_sent: int = 0
    time_resets: int = 0
    seq_gaps: dict[int, int] = field(default_factory=dict)
    seq_duplicates: int = 0


# ---------------------------------------------------------------------------- small pure helpers
def _clamp_int(x: float, lo: int, hi: int, nan_value: int = 0) -> int:
    """Round ``x`` and clamp to [lo, hi]; NaN gives ``nan_value``, +-inf the bound."""
    if x != x:  # NaN
        return nan_value
    if x >= hi:
        return hi
    if x <= lo:
        return lo
    return int(round(x))


def _as_int(x: float, tol: float = 1e-3) -> int | None:
    """The integer a float command parameter names, or None if it is not (nearly) integral."""
    if not math.isfinite(x) or abs(x - round(x)) > tol or abs(x) > 2**31:
        return None
    return int(round(x))


def ned_to_global(
    north_m: float, east_m: float, down_m: float, home_lat_deg: float, home_lon_deg: float, home_alt_m: float
) -> tuple[float, float, float]:
    """Flat-earth map of a NED offset from home to (lat deg, lon deg, alt m AMSL).

    Equirectangular approximation on a sphere of radius ``EARTH_RADIUS_M``: good to millimetres over
    the few hundred metres a hover flight covers; not for long distances or near the poles (the
    longitude offset is dropped where cos(lat) < 1e-6).
    """
    lat0 = math.radians(home_lat_deg)
    dlat = north_m / EARTH_RADIUS_M
    c = math.cos(lat0)
    dlon = east_m / (EARTH_RADIUS_M * c) if abs(c) > 1e-6 else 0.0
    return home_lat_deg + math.degrees(dlat), home_lon_deg + math.degrees(dlon), home_alt_m - down_m


def _statustext_chunks(text: str) -> list[bytes]:
    """Split UTF-8 ``text`` into STATUSTEXT chunks of 50 bytes; the last one carries a NUL (an empty
    chunk is added when the text is an exact multiple of 50 bytes, as MAVLink 2 requires)."""
    raw = text.encode("utf-8")
    if len(raw) <= STATUSTEXT_LEN:
        return [raw]
    max_bytes = STATUSTEXT_LEN * _MAX_STATUSTEXT_CHUNKS
    if len(raw) >= max_bytes:
        raw = raw[: max_bytes - 1]
    chunks = [raw[i : i + STATUSTEXT_LEN] for i in range(0, len(raw), STATUSTEXT_LEN)]
    if len(chunks[-1]) == STATUSTEXT_LEN:
        chunks.append(b"")
    return chunks


@dataclass(frozen=True)
class _Command:
    """A COMMAND_LONG or COMMAND_INT normalized: p has 7 floats (COMMAND_INT x, y as raw ints)."""

    command: int
    p: tuple[float, float, float, float, float, float, float]
    frame: int | None
    src_sys: int
    src_comp: int


@dataclass
class _Pending:
    link: str
    command: int
    src_sys: int
    src_comp: int
    started_us: int


@dataclass(frozen=True)
class _StreamDef:
    msg_id: int
    rate_param: str | None  # None: fixed_hz
    fixed_hz: float
    build: Callable[[VehicleTelemetry | None, int], list]  # (telemetry, now_us) -> messages


STREAM_RATE_PARAMS = (
    "GCS_RATE_STATUS",
    "GCS_RATE_ATT",
    "GCS_RATE_POS",
    "GCS_RATE_HUD",
    "GCS_RATE_ESC",
    "GCS_RATE_HOME",
)
_REQUIRED_PARAMS = STREAM_RATE_PARAMS + ("SYS_FAILURE_EN", "SYS_FAIL_PWR", "MIS_TAKEOFF_ALT", "HOME_ALT_M")


class _Link:
    """One UDP socket with its own MAVLink encoder/parser (so each link has its own sequence)."""

    def __init__(self, cfg: LinkConfig, system_id: int, component_id: int, stats: GcsStats) -> None:
        self.cfg = cfg
        self.name = cfg.name
        self.stats = stats
        self.remote: tuple[str, int] = (cfg.remote_host, cfg.remote_port)
        self.remote_learned = False
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.setblocking(False)
            self.sock.bind((cfg.bind_host, cfg.bind_port))
        except OSError:
            self.sock.close()
            raise
        self.mav = mavlink.MAVLink(self, srcSystem=system_id, srcComponent=component_id)
        self.mav.robust_parsing = True
        self.interval_override_us: dict[int, int] = {}  # msg id -> -1 (disabled) or interval
        self.next_due_us: dict[int, int] = {}
        self.param_queue: deque[int] = deque()

    # file-like interface for pymavlink's MAVLink.send
    def write(self, buf: bytes) -> None:
        try:
            self.sock.sendto(buf, self.remote)
            self.stats.tx_messages += 1
        except OSError:
            self.stats.tx_errors += 1

    def send(self, msg) -> None:
        self.mav.send(msg)

    def reset_parser(self) -> None:
        """Drop any partial packet: on UDP a MAVLink packet never spans datagrams."""
        self.mav.buf = bytearray()
        self.mav.buf_index = 0
        self.mav.expected_length = mavlink.HEADER_LEN_V1 + 2

    def close(self) -> None:
        self.sock.close()


# ---------------------------------------------------------------------------- the endpoint
class GcsEndpoint:
    """The autopilot's MAVLink ground-station endpoint.

    Use: ``ep = GcsEndpoint(vehicle, params, GcsConfig())``, then ``ep.poll(now_s)`` every loop step
    (sim time, seconds, non-decreasing; a jump backwards resets the stream schedules), ``ep.complete``
    for commands the vehicle answered with ``PendingCommand``, ``ep.statustext`` for messages, and
    ``ep.close()`` (or ``with GcsEndpoint(...) as ep``).
    """

    def __init__(self, vehicle: VehicleAPI, params: ParamStore, config: GcsConfig | None = None) -> None:
        self._cfg = config or GcsConfig()
        missing = [n for n in _REQUIRED_PARAMS if n not in params]
        if missing:
            raise KeyError(f"GcsEndpoint needs parameters {missing} (use autopilot.params.DEFAULT_PARAMS)")
        self._vehicle = vehicle
        self._params = params
        self._stats = GcsStats()
        self._links: dict[str, _Link] = {}
        try:
            for lc in self._cfg.links:
                self._links[lc.name] = _Link(lc, self._cfg.system_id, self._cfg.component_id, self._stats)
        except OSError:
            self.close()
            raise
        self._now_us = 0
        self._started = False
        self._telemetry: VehicleTelemetry | None = None
        self._last_telemetry_us: int | None = None
        self._earliest_due_us: float | None = None  # no stream is due before this sim time (None: rescan)
        self._telemetry_ok = False
        self._pending: dict[Hashable, _Pending] = {}
        self._last_seq: dict[tuple[str, int, int], int] = {}
        self._statustext_id = 0
        self._reported: dict[str, object] = {}
        self._esc_count = 0
        self._streams: dict[int, _StreamDef] = {s.msg_id: s for s in self._stream_defs()}
        self._handlers: dict[str, Callable[[_Link, object], None]] = {
            "HEARTBEAT": self._on_heartbeat,
            "PARAM_REQUEST_LIST": self._on_param_request_list,
            "PARAM_REQUEST_READ": self._on_param_request_read,
            "PARAM_SET": self._on_param_set,
            "COMMAND_LONG": self._on_command_long,
            "COMMAND_INT": self._on_command_int,
            "COMMAND_ACK": self._on_ignored,
            "SET_MODE": self._on_set_mode,
            "MISSION_REQUEST_LIST": self._on_mission_request_list,
            "MISSION_CLEAR_ALL": self._on_mission_clear_all,
            "MISSION_COUNT": self._on_mission_count,
            "MISSION_REQUEST_INT": self._on_mission_request,
            "MISSION_REQUEST": self._on_mission_request,
            "MISSION_ACK": self._on_ignored,
            "FILE_TRANSFER_PROTOCOL": self._on_ftp,
        }
        self._commands: dict[int, Callable[[_Link, _Command], tuple[object, list]]] = {
            mavlink.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm,
            mavlink.MAV_CMD_NAV_TAKEOFF: self._cmd_takeoff,
            mavlink.MAV_CMD_NAV_LAND: self._cmd_land,
            mavlink.MAV_CMD_DO_SET_MODE: self._cmd_set_mode,
            mavlink.MAV_CMD_INJECT_FAILURE: self._cmd_inject_failure,
            mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: self._cmd_set_message_interval,
            mavlink.MAV_CMD_GET_MESSAGE_INTERVAL: self._cmd_get_message_interval,
            mavlink.MAV_CMD_REQUEST_MESSAGE: self._cmd_request_message,
            mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self._cmd_request_capabilities,
        }
        params.subscribe(self._on_param_changed)

    # ------------------------------------------------------------------ public API
    @property
    def config(self) -> GcsConfig:
        return self._cfg

    @property
    def params(self) -> ParamStore:
        """The parameter store served over MAVLink."""
        return self._params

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
        """Where ``link`` currently sends: the default remote, or the last client heard from."""
        return self._links[link].remote

    def message_interval_us(self, link: str, msg_id: int) -> int:
        """Effective interval of stream ``msg_id`` on ``link``: > 0 us, -1 disabled, 0 not a stream."""
        if msg_id not in self._streams:
            return 0
        iv = self._interval_us(self._links[link], msg_id)
        return -1 if iv is None else iv

    def pending_tokens(self) -> tuple[Hashable, ...]:
        return tuple(self._pending)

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
        """Send STATUSTEXT on every link (or ``link``); texts over 50 bytes go in chunks with a
        shared non-zero id and chunk_seq 0, 1, ... as MAVLink 2 specifies."""
        if isinstance(severity, bool) or not isinstance(severity, int) or not 0 <= severity <= 7:
            raise ValueError(f"severity must be a MAV_SEVERITY (0..7), got {severity!r}")
        if not isinstance(text, str):
            raise ValueError("text must be a str")
        chunks = _statustext_chunks(text)
        if len(chunks) == 1:
            msg_id = 0
        else:
            self._statustext_id = self._statustext_id % 65535 + 1
            msg_id = self._statustext_id
        for seq, chunk in enumerate(chunks):
            msg = mavlink.MAVLink_statustext_message(severity, chunk, msg_id, seq)
            for lk in self._targets(link):
                lk.send(msg)
        self._stats.statustexts_sent += 1

    def complete(self, token: Hashable, result: int, text: str = "") -> bool:
        """Send the final COMMAND_ACK of a command the vehicle answered with ``PendingCommand``.

        Returns False (and counts a late completion) if the token is unknown, e.g. already timed out.
        """
        outcome = CommandOutcome(result, text)  # validates result
        pending = self._pending.pop(token, None)
        if pending is None:
            self._stats.late_completions += 1
            return False
        lk = self._links[pending.link]
        self._ack(lk, pending.command, outcome.result, pending.src_sys, pending.src_comp)
        if outcome.result != mavlink.MAV_RESULT_ACCEPTED and outcome.text:
            self.statustext(mavlink.MAV_SEVERITY_WARNING, outcome.text)
        return True

    def poll(self, now_s: float) -> None:
        """Read everything pending, dispatch it, and send whatever is due at ``now_s`` (sim time, s)."""
        if not math.isfinite(now_s):
            raise ValueError(f"now_s must be finite, got {now_s!r}")
        now_us = int(round(now_s * 1e6))
        if self._started and now_us < self._now_us:
            self._stats.time_resets += 1
            for lk in self._links.values():
                lk.next_due_us.clear()
            for p in self._pending.values():
                p.started_us = now_us
            self._last_telemetry_us = None
            self._earliest_due_us = None
        self._now_us = now_us
        self._started = True
        for lk in self._links.values():
            self._receive(lk)
        self._expire_pending()
        for lk in self._links.values():
            self._send_param_batch(lk)
        self._send_streams()

    # ------------------------------------------------------------------ receive and dispatch
    def _targets(self, link: str | None) -> list[_Link]:
        return list(self._links.values()) if link is None else [self._links[link]]

    def _receive(self, lk: _Link) -> None:
        for _ in range(self._cfg.max_datagrams_per_poll):
            try:
                data, addr = lk.sock.recvfrom(_UDP_MAX)
            except (BlockingIOError, InterruptedError):
                return
            except ConnectionRefusedError:
                # an ICMP error for an earlier send (only on connected sockets); the next read may have data
                self._stats.tx_errors += 1
                continue
            except OSError:
                self._stats.tx_errors += 1
                return
            self._stats.rx_datagrams += 1
            self._stats.rx_bytes += len(data)
            if not self._cfg.allow_non_loopback and not ipaddress.ip_address(addr[0]).is_loopback:
                self._stats.rx_dropped_address += 1
                continue
            self._handle_datagram(lk, data, addr)

    def _handle_datagram(self, lk: _Link, data: bytes, addr: tuple[str, int]) -> None:
        self._earliest_due_us = None  # whatever it carries may change stream rates or intervals
        try:
            msgs = lk.mav.parse_buffer(data) or []
        except Exception as exc:  # noqa: BLE001 - a parser failure must not kill the link
            self._handler_error("parser", exc)
            msgs = []
        if lk.mav.buf_len() > 0:
            self._stats.rx_truncated += 1
        lk.reset_parser()
        valid = []
        for m in msgs:
            mtype = m.get_type()
            if mtype == "BAD_DATA":
                self._stats.rx_bad_data += 1
                if "CRC" in str(getattr(m, "reason", "")):
                    self._stats.rx_bad_crc += 1
                continue
            if mtype.startswith("UNKNOWN_"):
                self._stats.rx_unknown_messages += 1
                continue
            if m.get_srcSystem() == self._cfg.system_id:
                self._stats.rx_own_sysid += 1
                continue
            valid.append(m)
        if valid:
            lk.remote = (addr[0], addr[1])
            lk.remote_learned = True
        for m in valid:
            self._stats.rx_messages += 1
            self._track_sequence(lk, m)
            handler = self._handlers.get(m.get_type())
            if handler is None:
                self._stats.unhandled_messages += 1
                continue
            try:
                handler(lk, m)
            except Exception as exc:  # noqa: BLE001 - one bad message cannot kill the link
                self._handler_error(m.get_type(), exc)

    def _handler_error(self, where: str, exc: BaseException) -> None:
        self._stats.handler_errors += 1
        self._stats.last_handler_error = f"{where}: {type(exc).__name__}: {exc}"
        _log.debug("GCS handler error in %s", where, exc_info=exc)

    def _track_sequence(self, lk: _Link, m) -> None:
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

    def _for_us(self, target_system: int, target_component: int | None) -> bool:
        if target_system not in (0, self._cfg.system_id):
            return False
        return target_component is None or target_component in (0, self._cfg.component_id)

    # ------------------------------------------------------------------ simple handlers
    def _on_heartbeat(self, lk: _Link, m) -> None:
        """A ground station's heartbeat: nothing to answer (its address is learned already)."""

    def _on_ignored(self, lk: _Link, m) -> None:
        """Messages we accept silently (COMMAND_ACK, MISSION_ACK from ground stations)."""

    def _on_ftp(self, lk: _Link, m) -> None:
        """MAVLink FTP is not supported: answer every request with a NAK (FileNotFound) at once, so a
        client that tries FTP first (MAVProxy's parameter download) falls back without waiting for its
        retries to time out. Payload: seq u16, session u8, opcode u8, size u8, req_opcode u8,
        burst_complete u8, padding u8, offset u32, data (size bytes)."""
        if m.target_system not in (0, self._cfg.system_id):
            self._stats.not_for_us += 1
            return
        req = bytes(m.payload)
        if len(req) < 12:
            return
        seq = (req[0] | req[1] << 8) + 1
        nak = bytearray(251)
        nak[0], nak[1] = seq & 0xFF, (seq >> 8) & 0xFF
        nak[2] = req[2]  # session
        nak[3] = 129  # NAK
        nak[4] = 1  # size: one error byte
        nak[5] = req[3]  # the request's opcode
        nak[12] = 10  # FileNotFound
        lk.send(mavlink.MAVLink_file_transfer_protocol_message(0, m.get_srcSystem(), m.get_srcComponent(),
                                                               list(nak)))

    # ------------------------------------------------------------------ parameter protocol
    def _param_value_msg(self, index: int):
        d = self._params.by_index(index)
        value = float(self._params.get(d.name))
        return mavlink.MAVLink_param_value_message(
            d.name.encode("ascii"), value, mavlink.MAV_PARAM_TYPE_REAL32, self._params.count, index
        )

    def _on_param_request_list(self, lk: _Link, m) -> None:
        if not self._for_us(m.target_system, m.target_component):
            self._stats.not_for_us += 1
            return
        lk.param_queue = deque(range(self._params.count))

    def _send_param_batch(self, lk: _Link) -> None:
        for _ in range(self._cfg.params_per_poll):
            if not lk.param_queue:
                return
            lk.send(self._param_value_msg(lk.param_queue.popleft()))

    def _on_param_request_read(self, lk: _Link, m) -> None:
        if not self._for_us(m.target_system, m.target_component):
            self._stats.not_for_us += 1
            return
        if m.param_index >= 0:
            if m.param_index >= self._params.count:
                self.statustext(mavlink.MAV_SEVERITY_WARNING, f"PARAM_REQUEST_READ: no parameter index {m.param_index}",
                                link=lk.name)
                return
            lk.send(self._param_value_msg(m.param_index))
            return
        name = m.param_id
        if name not in self._params:
            self.statustext(mavlink.MAV_SEVERITY_WARNING, f"PARAM_REQUEST_READ: unknown parameter {name!r}",
                            link=lk.name)
            return
        lk.send(self._param_value_msg(self._params.index(name)))

    def _decode_param_set_value(self, name: str, raw: float, param_type: int) -> tuple[float | None, str]:
        """The value a PARAM_SET means, or (None, reason).

        REAL32: the float itself. Integer types: per MAVLink the float's bytes hold the integer
        (bytewise, PX4/QGC/MAVSDK); some clients C-cast instead (MAVProxy, pymavlink scripts). For
        parameters whose range lies within +-2**24 the two never collide (a C-cast integer k != 0 has
        a bit pattern >= 0x3F800000 as an integer, a small bytewise integer is a denormal float), so
        the bytewise reading is taken if it is in range, else the cast reading.
        """
        if param_type == mavlink.MAV_PARAM_TYPE_REAL32:
            return raw, ""
        fmt = _PARAM_INT_TYPES.get(param_type)
        if fmt is None:
            return None, f"{name}: param_type {param_type} unsupported"
        bits = struct.pack("<f", raw)
        size = struct.calcsize(fmt)
        bytewise = float(struct.unpack(fmt, bits[:size])[0])
        d = self._params.definition(name)
        if d.min <= bytewise <= d.max:
            return bytewise, ""
        return raw, ""

    def _on_param_set(self, lk: _Link, m) -> None:
        if not self._for_us(m.target_system, m.target_component):
            self._stats.not_for_us += 1
            return
        name = m.param_id
        if name not in self._params:
            self._stats.param_sets_refused += 1
            self.statustext(mavlink.MAV_SEVERITY_WARNING, f"param rejected: unknown {name!r}")
            return
        value, reason = self._decode_param_set_value(name, m.param_value, m.param_type)
        if value is None:
            result_ok, text = False, reason
        else:
            result = self._params.set(name, value)
            result_ok, text = result.ok, result.reason
        if result_ok:
            self._stats.param_sets_accepted += 1
        else:
            self._stats.param_sets_refused += 1
        # Broadcast the value now held (new on success, old on refusal) so every GCS stays in sync.
        self.send(self._param_value_msg(self._params.index(name)))
        if not result_ok:
            self.statustext(mavlink.MAV_SEVERITY_WARNING, f"param rejected: {text}")

    def _on_param_changed(self, name: str, value: float) -> None:
        if name in STREAM_RATE_PARAMS:
            for lk in self._links.values():
                for msg_id, s in self._streams.items():
                    if s.rate_param == name:
                        lk.next_due_us.pop(msg_id, None)

    # ------------------------------------------------------------------ mission protocol (empty)
    def _on_mission_request_list(self, lk: _Link, m) -> None:
        if not self._for_us(m.target_system, m.target_component):
            self._stats.not_for_us += 1
            return
        lk.send(mavlink.MAVLink_mission_count_message(
            m.get_srcSystem(), m.get_srcComponent(), 0, getattr(m, "mission_type", 0)))

    def _on_mission_clear_all(self, lk: _Link, m) -> None:
        if not self._for_us(m.target_system, m.target_component):
            self._stats.not_for_us += 1
            return
        lk.send(mavlink.MAVLink_mission_ack_message(
            m.get_srcSystem(), m.get_srcComponent(), mavlink.MAV_MISSION_ACCEPTED, getattr(m, "mission_type", 0)))

    def _on_mission_count(self, lk: _Link, m) -> None:
        """An upload: an empty one is accepted, anything else is MAV_MISSION_UNSUPPORTED."""
        if not self._for_us(m.target_system, m.target_component):
            self._stats.not_for_us += 1
            return
        result = mavlink.MAV_MISSION_ACCEPTED if m.count == 0 else mavlink.MAV_MISSION_UNSUPPORTED
        lk.send(mavlink.MAVLink_mission_ack_message(
            m.get_srcSystem(), m.get_srcComponent(), result, getattr(m, "mission_type", 0)))
        if m.count != 0:
            self.statustext(mavlink.MAV_SEVERITY_WARNING, "missions are not supported (hover only)", link=lk.name)

    def _on_mission_request(self, lk: _Link, m) -> None:
        """There are no items to request."""
        if not self._for_us(m.target_system, m.target_component):
            self._stats.not_for_us += 1
            return
        lk.send(mavlink.MAVLink_mission_ack_message(
            m.get_srcSystem(), m.get_srcComponent(), mavlink.MAV_MISSION_INVALID_SEQUENCE,
            getattr(m, "mission_type", 0)))

    # ------------------------------------------------------------------ command protocol
    def _on_command_long(self, lk: _Link, m) -> None:
        p = (m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7)
        self._dispatch_command(lk, m, _Command(m.command, p, None, m.get_srcSystem(), m.get_srcComponent()))

    def _on_command_int(self, lk: _Link, m) -> None:
        p = (m.param1, m.param2, m.param3, m.param4, float(m.x), float(m.y), m.z)
        self._dispatch_command(lk, m, _Command(m.command, p, m.frame, m.get_srcSystem(), m.get_srcComponent()))

    def _on_set_mode(self, lk: _Link, m) -> None:
        """SET_MODE (deprecated, still sent by some tools): handled as MAV_CMD_DO_SET_MODE with
        param1 = base_mode, custom_mode unpacked as PX4 does; acknowledged as MAV_CMD_DO_SET_MODE."""
        if not self._for_us(m.target_system, None):
            self._stats.not_for_us += 1
            return
        main = (m.custom_mode >> 16) & 0xFF
        sub = (m.custom_mode >> 24) & 0xFF
        p = (float(m.base_mode), float(main), float(sub), 0.0, 0.0, 0.0, 0.0)
        self._run_command(lk, _Command(mavlink.MAV_CMD_DO_SET_MODE, p, None, m.get_srcSystem(), m.get_srcComponent()))

    def _dispatch_command(self, lk: _Link, m, cmd: _Command) -> None:
        if not self._for_us(m.target_system, m.target_component):
            # MAVLink: a command for another system/component is not ours to acknowledge.
            self._stats.commands_ignored_other_target += 1
            return
        self._run_command(lk, cmd)

    def _run_command(self, lk: _Link, cmd: _Command) -> None:
        self._stats.commands_received += 1
        for p in self._pending.values():
            if (p.link, p.src_sys, p.src_comp, p.command) == (lk.name, cmd.src_sys, cmd.src_comp, cmd.command):
                # A retransmission of a command still being executed: tell the sender to keep waiting.
                self._stats.duplicate_commands += 1
                self._ack(lk, cmd.command, mavlink.MAV_RESULT_IN_PROGRESS, cmd.src_sys, cmd.src_comp, progress=255)
                return
        handler = self._commands.get(cmd.command)
        after: list = []
        if handler is None:
            self._stats.commands_unsupported += 1
            reply: object = CommandOutcome(mavlink.MAV_RESULT_UNSUPPORTED)
        else:
            try:
                reply, after = handler(lk, cmd)
                if not isinstance(reply, (CommandOutcome, PendingCommand)):
                    raise TypeError(f"vehicle returned {type(reply).__name__}, not CommandOutcome/PendingCommand")
            except Exception as exc:  # noqa: BLE001 - every command gets exactly one final ack
                self._handler_error(f"command {cmd.command}", exc)
                reply, after = CommandOutcome(mavlink.MAV_RESULT_FAILED, f"command {cmd.command} failed: {exc}"), []
        if isinstance(reply, PendingCommand):
            try:
                duplicate = reply.token in self._pending
            except TypeError:
                duplicate = True  # unhashable token
            if duplicate:
                self._handler_error(f"command {cmd.command}", ValueError(f"token {reply.token!r} already pending"))
                reply = CommandOutcome(mavlink.MAV_RESULT_FAILED, "internal error: duplicate pending token")
            else:
                self._pending[reply.token] = _Pending(lk.name, cmd.command, cmd.src_sys, cmd.src_comp, self._now_us)
                self._ack(lk, cmd.command, mavlink.MAV_RESULT_IN_PROGRESS, cmd.src_sys, cmd.src_comp, progress=255)
        if isinstance(reply, CommandOutcome):
            self._ack(lk, cmd.command, reply.result, cmd.src_sys, cmd.src_comp)
            if reply.result != mavlink.MAV_RESULT_ACCEPTED and reply.text:
                self.statustext(mavlink.MAV_SEVERITY_WARNING, reply.text, link=lk.name)
        for msg in after:
            lk.send(msg)

    def _ack(self, lk: _Link, command: int, result: int, src_sys: int, src_comp: int, progress: int = 0) -> None:
        lk.send(mavlink.MAVLink_command_ack_message(command, result, progress, 0, src_sys, src_comp))

    def _expire_pending(self) -> None:
        limit_us = int(self._cfg.pending_timeout_s * 1e6)
        for token in [t for t, p in self._pending.items() if self._now_us - p.started_us > limit_us]:
            p = self._pending.pop(token)
            self._stats.pending_timeouts += 1
            self._ack(self._links[p.link], p.command, mavlink.MAV_RESULT_FAILED, p.src_sys, p.src_comp)
            self.statustext(mavlink.MAV_SEVERITY_WARNING, f"command {p.command} timed out", link=p.link)

    @staticmethod
    def _final(result: int, text: str = "") -> tuple[CommandOutcome, list]:
        return CommandOutcome(result, text), []

    def _cmd_arm(self, lk: _Link, cmd: _Command) -> tuple[object, list]:
        arm = _as_int(cmd.p[0])
        if arm not in (0, 1):
            return self._final(mavlink.MAV_RESULT_DENIED, f"arm/disarm: param1 must be 0 or 1, got {cmd.p[0]}")
        force = _as_int(cmd.p[1]) == PX4_FORCE_MAGIC
        return self._vehicle.arm(bool(arm), force), []

    def _home_alt_m(self) -> float:
        if self._telemetry is not None:
            return self._telemetry.home_alt_m
        return float(self._params.get("HOME_ALT_M"))

    def _cmd_takeoff(self, lk: _Link, cmd: _Command) -> tuple[object, list]:
        """Altitude (param7): NaN -> MIS_TAKEOFF_ALT. COMMAND_INT uses its frame (GLOBAL* = AMSL,
        GLOBAL_RELATIVE_ALT* = above home, LOCAL_NED = -z). COMMAND_LONG has no frame: values at or
        above the home altitude are AMSL (PX4, QGroundControl), smaller ones above home (MAVProxy)."""
        z = cmd.p[6]
        home = self._home_alt_m()
        amsl = (mavlink.MAV_FRAME_GLOBAL, getattr(mavlink, "MAV_FRAME_GLOBAL_INT", 5))
        rel = (mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, getattr(mavlink, "MAV_FRAME_GLOBAL_RELATIVE_ALT_INT", 6))
        if math.isnan(z):
            alt = float(self._params.get("MIS_TAKEOFF_ALT"))
        elif cmd.frame in amsl:
            alt = z - home
        elif cmd.frame in rel:
            alt = z
        elif cmd.frame == mavlink.MAV_FRAME_LOCAL_NED:
            alt = -z
        else:
            alt = z - home if z >= home else z
        if not math.isfinite(alt) or alt <= 0.0:
            return self._final(mavlink.MAV_RESULT_DENIED, f"takeoff: altitude must be > 0 m above home (got {alt:g} m)")
        return self._vehicle.takeoff(alt), []

    def _cmd_land(self, lk: _Link, cmd: _Command) -> tuple[object, list]:
        return self._vehicle.land(), []

    def _cmd_set_mode(self, lk: _Link, cmd: _Command) -> tuple[object, list]:
        base = _as_int(cmd.p[0])
        if base is None or not base & _CUSTOM:
            return self._final(mavlink.MAV_RESULT_DENIED, "set mode: only PX4 custom modes are supported")
        main, sub = _as_int(cmd.p[1]), _as_int(cmd.p[2])
        if main is None:
            return self._final(mavlink.MAV_RESULT_DENIED, f"set mode: bad main mode {cmd.p[1]}")
        mode = FlightMode.from_px4(main, sub or 0)
        if mode is None:
            return self._final(mavlink.MAV_RESULT_DENIED, f"set mode: PX4 mode {main}.{sub or 0} is not supported")
        return self._vehicle.set_mode(mode), []

    def _cmd_inject_failure(self, lk: _Link, cmd: _Command) -> tuple[object, list]:
        """param1 unit (FAILURE_UNIT_SYSTEM_MOTOR only), param2 type (OK restores, OFF = 0 %, WRONG =
        partial with param4 = remaining fraction, NaN -> SYS_FAIL_PWR), param3 motor 1..6 (0 = all).
        DENIED while SYS_FAILURE_EN is 0, as PX4."""
        if self._params.get("SYS_FAILURE_EN") != 1:
            return self._final(mavlink.MAV_RESULT_DENIED, "failure injection disabled: set SYS_FAILURE_EN to 1")
        unit = _as_int(cmd.p[0])
        if unit != mavlink.FAILURE_UNIT_SYSTEM_MOTOR:
            return self._final(mavlink.MAV_RESULT_UNSUPPORTED, f"inject failure: unit {cmd.p[0]:g} not supported "
                               "(only FAILURE_UNIT_SYSTEM_MOTOR)")
        ftype = _as_int(cmd.p[1])
        if ftype not in (mavlink.FAILURE_TYPE_OK, mavlink.FAILURE_TYPE_OFF, mavlink.FAILURE_TYPE_WRONG):
            known = ftype is not None and 0 <= ftype < mavlink.FAILURE_TYPE_ENUM_END
            return self._final(mavlink.MAV_RESULT_UNSUPPORTED if known else mavlink.MAV_RESULT_DENIED,
                               f"inject failure: type {cmd.p[1]:g} not supported (OK, OFF, WRONG)")
        motor = _as_int(cmd.p[2])
        if motor is None or not 0 <= motor <= N_MOTORS:
            return self._final(mavlink.MAV_RESULT_DENIED, f"inject failure: instance {cmd.p[2]:g} is not 0..{N_MOTORS}")
        power: float | None
        if ftype == mavlink.FAILURE_TYPE_OK:
            power = None
        elif ftype == mavlink.FAILURE_TYPE_OFF:
            power = 0.0
        else:
            power = float(self._params.get("SYS_FAIL_PWR")) if math.isnan(cmd.p[3]) else cmd.p[3]
            if not math.isfinite(power) or not 0.0 <= power <= 1.0:
                return self._final(mavlink.MAV_RESULT_DENIED, f"inject failure: power fraction {power:g} not in [0, 1]")
        return self._vehicle.inject_failure(motor, ftype, power), []

    def _cmd_set_message_interval(self, lk: _Link, cmd: _Command) -> tuple[object, list]:
        msg_id = _as_int(cmd.p[0])
        if msg_id not in self._streams:
            return self._final(mavlink.MAV_RESULT_DENIED, f"set message interval: message {cmd.p[0]:g} is not a stream")
        interval = cmd.p[1]
        if _as_int(interval) == -1:
            lk.interval_override_us[msg_id] = -1
        elif _as_int(interval) == 0:
            lk.interval_override_us.pop(msg_id, None)
        elif math.isfinite(interval) and interval > 0:
            lk.interval_override_us[msg_id] = max(1, int(round(interval)))
        else:
            return self._final(mavlink.MAV_RESULT_DENIED, f"set message interval: bad interval {interval:g} us")
        lk.next_due_us.pop(msg_id, None)
        return self._final(mavlink.MAV_RESULT_ACCEPTED)

    def _cmd_get_message_interval(self, lk: _Link, cmd: _Command) -> tuple[object, list]:
        msg_id = _as_int(cmd.p[0])
        if msg_id is None or not 0 <= msg_id < 2**24:
            return self._final(mavlink.MAV_RESULT_DENIED, f"get message interval: bad message id {cmd.p[0]:g}")
        interval = self.message_interval_us(lk.name, msg_id)
        return CommandOutcome(mavlink.MAV_RESULT_ACCEPTED), [mavlink.MAVLink_message_interval_message(msg_id, interval)]

    def _cmd_request_message(self, lk: _Link, cmd: _Command) -> tuple[object, list]:
        msg_id = _as_int(cmd.p[0])
        if msg_id == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return CommandOutcome(mavlink.MAV_RESULT_ACCEPTED), [self._autopilot_version()]
        if msg_id == mavlink.MAVLINK_MSG_ID_PARAM_VALUE:
            index = _as_int(cmd.p[1])
            if index is None or not 0 <= index < self._params.count:
                return self._final(mavlink.MAV_RESULT_DENIED, f"request message: no parameter index {cmd.p[1]:g}")
            return CommandOutcome(mavlink.MAV_RESULT_ACCEPTED), [self._param_value_msg(index)]
        if msg_id == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            return CommandOutcome(mavlink.MAV_RESULT_ACCEPTED), self._build_heartbeat(self._telemetry, self._now_us)
        if msg_id in self._streams:
            tel = self._fetch_telemetry()
            if tel is None:
                return self._final(mavlink.MAV_RESULT_TEMPORARILY_REJECTED, "request message: no telemetry now")
            return CommandOutcome(mavlink.MAV_RESULT_ACCEPTED), self._streams[msg_id].build(tel, self._now_us)
        return self._final(mavlink.MAV_RESULT_DENIED, f"request message: message {cmd.p[0]:g} not available")

    def _cmd_request_capabilities(self, lk: _Link, cmd: _Command) -> tuple[object, list]:
        return CommandOutcome(mavlink.MAV_RESULT_ACCEPTED), [self._autopilot_version()]

    def _autopilot_version(self):
        caps = (
            mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
            | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
            | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
        )
        major, minor, patch = self._cfg.flight_sw_version
        version = (major << 24) | (minor << 16) | (patch << 8) | mavlink.FIRMWARE_VERSION_TYPE_DEV
        uid = int.from_bytes(b"evtolsim", "big") ^ self._cfg.system_id
        return mavlink.MAVLink_autopilot_version_message(
            caps, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, uid, [0] * 18
        )

    # ------------------------------------------------------------------ telemetry streams
    def _stream_defs(self) -> list[_StreamDef]:
        return [
            _StreamDef(mavlink.MAVLINK_MSG_ID_HEARTBEAT, None, 1.0, self._build_heartbeat),
            _StreamDef(mavlink.MAVLINK_MSG_ID_SYS_STATUS, "GCS_RATE_STATUS", 0.0, self._build_sys_status),
            _StreamDef(mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, "GCS_RATE_STATUS", 0.0, self._build_ext_sys_state),
            _StreamDef(mavlink.MAVLINK_MSG_ID_ATTITUDE, "GCS_RATE_ATT", 0.0, self._build_attitude),
            _StreamDef(mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, "GCS_RATE_ATT", 0.0, self._build_attitude_q),
            _StreamDef(mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, "GCS_RATE_POS", 0.0, self._build_local_position),
            _StreamDef(mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, "GCS_RATE_POS", 0.0, self._build_global_position),
            _StreamDef(mavlink.MAVLINK_MSG_ID_VFR_HUD, "GCS_RATE_HUD", 0.0, self._build_vfr_hud),
            _StreamDef(mavlink.MAVLINK_MSG_ID_ESC_TELEMETRY_1_TO_4, "GCS_RATE_ESC", 0.0, self._build_esc_1_to_4),
            _StreamDef(mavlink.MAVLINK_MSG_ID_ESC_TELEMETRY_5_TO_8, "GCS_RATE_ESC", 0.0, self._build_esc_5_to_8),
            _StreamDef(mavlink.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT, "GCS_RATE_ESC", 0.0, self._build_named_floats),
            _StreamDef(mavlink.MAVLINK_MSG_ID_NAMED_VALUE_INT, "GCS_RATE_ESC", 0.0, self._build_named_ints),
            _StreamDef(mavlink.MAVLINK_MSG_ID_HOME_POSITION, "GCS_RATE_HOME", 0.0, self._build_home_position),
        ]

    def _interval_us(self, lk: _Link, msg_id: int) -> int | None:
        """Interval of a stream on a link in us, None if disabled."""
        override = lk.interval_override_us.get(msg_id)
        if override is not None:
            return None if override < 0 else override
        s = self._streams[msg_id]
        hz = s.fixed_hz if s.rate_param is None else float(self._params.get(s.rate_param))
        if not hz > 0.0:
            return None
        return max(1, int(round(1e6 / hz)))

    def _fetch_telemetry(self) -> VehicleTelemetry | None:
        """A fresh snapshot (at most one vehicle call per poll), or None if the vehicle failed to
        give one now (counted; the last good snapshot stays in ``self._telemetry`` for HEARTBEAT)."""
        if self._last_telemetry_us == self._now_us:
            return self._telemetry if self._telemetry_ok else None
        self._last_telemetry_us = self._now_us
        try:
            tel = self._vehicle.telemetry()
            if not isinstance(tel, VehicleTelemetry):
                raise TypeError(f"vehicle.telemetry() returned {type(tel).__name__}")
        except Exception as exc:  # noqa: BLE001 - keep the link (and heartbeat) alive
            self._stats.telemetry_errors += 1
            self._handler_error("telemetry", exc)
            self._telemetry_ok = False
            return None
        self._telemetry_ok = True
        self._telemetry = tel
        if self._cfg.auto_statustext:
            self._report_changes(tel)
        return tel

    def _send_streams(self) -> None:
        now = self._now_us
        if self._earliest_due_us is not None and now < self._earliest_due_us:
            return  # nothing due (the common poll): skip the scan of every stream on every link
        due: list[tuple[_Link, int]] = []
        earliest = math.inf
        for lk in self._links.values():
            for msg_id in self._streams:
                interval = self._interval_us(lk, msg_id)
                if interval is None:
                    continue
                nxt = lk.next_due_us.get(msg_id)
                if nxt is None:
                    # Streams start together and stay in phase: the telemetry snapshot they share is taken
                    # once per poll that has anything due, so in-phase streams cost one snapshot per period.
                    nxt = now
                    lk.next_due_us[msg_id] = nxt
                if now >= nxt:
                    due.append((lk, msg_id))
                    nxt += interval
                    nxt = nxt if nxt > now else now + interval
                    lk.next_due_us[msg_id] = nxt
                earliest = min(earliest, nxt)
        stale = self._last_telemetry_us is None or now - self._last_telemetry_us >= _STATUS_POLL_US
        if self._cfg.auto_statustext:
            earliest = min(earliest, now + _STATUS_POLL_US if stale else self._last_telemetry_us + _STATUS_POLL_US)
        # Valid until something changes the schedule: a datagram (rates, intervals, commands) or a time reset.
        self._earliest_due_us = earliest
        if not due and not (self._cfg.auto_statustext and stale):
            return
        tel = self._fetch_telemetry()
        built: dict[int, list] = {}
        for lk, msg_id in due:
            if msg_id not in built:
                if msg_id == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
                    built[msg_id] = self._build_heartbeat(self._telemetry, now)
                elif tel is None:
                    built[msg_id] = []
                else:
                    try:
                        built[msg_id] = self._streams[msg_id].build(tel, now)
                    except Exception as exc:  # noqa: BLE001 - a bad value in one stream must not stop the others
                        self._handler_error(f"stream {msg_id}", exc)
                        built[msg_id] = []
            for msg in built[msg_id]:
                lk.send(msg)

    # builders: (telemetry, now_us) -> list of messages; telemetry is never None except for HEARTBEAT
    def _build_heartbeat(self, tel: VehicleTelemetry | None, now_us: int) -> list:
        if tel is None:
            mode, armed, status = FlightMode.IDLE, False, mavlink.MAV_STATE_BOOT
        else:
            mode, armed, status = tel.flight_mode, tel.armed, tel.system_status
        base = mode.base_mode_flags | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
        return [mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_HEXAROTOR, mavlink.MAV_AUTOPILOT_PX4, base, mode.custom_mode, status, 3)]

    @staticmethod
    def _time_boot_ms(tel: VehicleTelemetry) -> int:
        return (tel.time_usec // 1000) & 0xFFFFFFFF

    def _build_sys_status(self, tel: VehicleTelemetry, now_us: int) -> list:
        s = mavlink
        sensors = (
            s.MAV_SYS_STATUS_SENSOR_3D_GYRO | s.MAV_SYS_STATUS_SENSOR_3D_ACCEL | s.MAV_SYS_STATUS_SENSOR_3D_MAG
            | s.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | s.MAV_SYS_STATUS_SENSOR_GPS | s.MAV_SYS_STATUS_AHRS
        )
        control = (
            s.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | s.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
            | s.MAV_SYS_STATUS_SENSOR_YAW_POSITION | s.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
            | s.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
        )
        propulsion = s.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | s.MAV_SYS_STATUS_SENSOR_PROPULSION
        present = sensors | control | propulsion | s.MAV_SYS_STATUS_PREARM_CHECK
        enabled = sensors | s.MAV_SYS_STATUS_PREARM_CHECK | ((control | propulsion) if tel.armed else 0)
        # GEOFENCE: no fence, so never breached. Its health bit alone (not present, not enabled) says so, as
        # ArduPilot does; without it MAVProxy's fence module reports "fence breach" on connecting.
        health = sensors | control | s.MAV_SYS_STATUS_GEOFENCE
        if tel.detected_failure is None:
            health |= propulsion
        if tel.prearm_ok:
            health |= s.MAV_SYS_STATUS_PREARM_CHECK
        received = self._stats.rx_messages
        lost = sum(self._stats.seq_gaps.values())
        drop = _clamp_int(10000.0 * lost / (received + lost), 0, 10000) if received + lost else 0
        return [mavlink.MAVLink_sys_status_message(
            present, enabled, health, _clamp_int(1000.0 * tel.load_fraction, 0, 1000),
            65535, -1, -1, drop, _clamp_int(self._stats.rx_bad_data, 0, 65535), 0, 0, 0, 0)]

    def _build_ext_sys_state(self, tel: VehicleTelemetry, now_us: int) -> list:
        return [mavlink.MAVLink_extended_sys_state_message(mavlink.MAV_VTOL_STATE_UNDEFINED, tel.landed_state)]

    def _build_attitude(self, tel: VehicleTelemetry, now_us: int) -> list:
        p, q, r = tel.body_rates_rad_s
        return [mavlink.MAVLink_attitude_message(
            self._time_boot_ms(tel), tel.roll_rad, tel.pitch_rad, tel.yaw_rad, p, q, r)]

    def _build_attitude_q(self, tel: VehicleTelemetry, now_us: int) -> list:
        w, x, y, z = tel.attitude_q
        p, q, r = tel.body_rates_rad_s
        return [mavlink.MAVLink_attitude_quaternion_message(self._time_boot_ms(tel), w, x, y, z, p, q, r, [0.0] * 4)]

    def _build_local_position(self, tel: VehicleTelemetry, now_us: int) -> list:
        n, e, d = tel.position_ned_m
        vn, ve, vd = tel.velocity_ned_m_s
        return [mavlink.MAVLink_local_position_ned_message(self._time_boot_ms(tel), n, e, d, vn, ve, vd)]

    @staticmethod
    def _heading_cdeg(yaw_rad: float) -> int:
        return _clamp_int(math.degrees(yaw_rad) % 360.0 * 100.0, 0, 35999) % 36000

    def _build_global_position(self, tel: VehicleTelemetry, now_us: int) -> list:
        n, e, d = tel.position_ned_m
        vn, ve, vd = tel.velocity_ned_m_s
        lat, lon, alt = ned_to_global(n, e, d, tel.home_lat_deg, tel.home_lon_deg, tel.home_alt_m)
        i32 = (-(2**31), 2**31 - 1)
        i16 = (-(2**15), 2**15 - 1)
        return [mavlink.MAVLink_global_position_int_message(
            self._time_boot_ms(tel), _clamp_int(lat * 1e7, *i32), _clamp_int(lon * 1e7, *i32),
            _clamp_int(alt * 1000.0, *i32), _clamp_int(-d * 1000.0, *i32),
            _clamp_int(vn * 100.0, *i16), _clamp_int(ve * 100.0, *i16), _clamp_int(vd * 100.0, *i16),
            self._heading_cdeg(tel.yaw_rad))]

    def _build_vfr_hud(self, tel: VehicleTelemetry, now_us: int) -> list:
        vn, ve, vd = tel.velocity_ned_m_s
        ground_speed = math.hypot(vn, ve)
        heading = _clamp_int(math.degrees(tel.yaw_rad) % 360.0, 0, 359) % 360
        throttle = _clamp_int(100.0 * tel.throttle_fraction, 0, 100)
        alt = tel.home_alt_m - tel.position_ned_m[2]
        # No airspeed sensor and no wind model: airspeed is reported as the ground speed.
        return [mavlink.MAVLink_vfr_hud_message(ground_speed, ground_speed, heading, throttle, alt, -vd)]

    def _esc_fields(self, tel: VehicleTelemetry, motors: range) -> list:
        temp, volt, curr, rpm = [], [], [], []
        for i in range(4):
            k = motors.start + i
            if k < N_MOTORS:
                v = tel.motor_voltage_V[k]
                c = tel.motor_current_A[k]
                if c != c and v == v and v > 0.0:
                    c = tel.motor_power_W[k] / v
                temp.append(_clamp_int(tel.motor_temperature_degC[k], 0, 255))
                volt.append(_clamp_int(v * 100.0, 0, 65535))
                curr.append(_clamp_int(c * 100.0, 0, 65535))
                rpm.append(_clamp_int(abs(tel.rotor_speed_rad_s[k]) * 60.0 / (2.0 * math.pi), 0, 65535))
            else:
                temp.append(0)
                volt.append(0)
                curr.append(0)
                rpm.append(0)
        self._esc_count = (self._esc_count + 1) & 0xFFFF
        return [temp, volt, curr, [0] * 4, rpm, [self._esc_count] * 4]

    def _build_esc_1_to_4(self, tel: VehicleTelemetry, now_us: int) -> list:
        return [mavlink.MAVLink_esc_telemetry_1_to_4_message(*self._esc_fields(tel, range(0, 4)))]

    def _build_esc_5_to_8(self, tel: VehicleTelemetry, now_us: int) -> list:
        return [mavlink.MAVLink_esc_telemetry_5_to_8_message(*self._esc_fields(tel, range(4, 8)))]

    def _build_named_floats(self, tel: VehicleTelemetry, now_us: int) -> list:
        t = self._time_boot_ms(tel)
        out = [mavlink.MAVLink_named_value_float_message(t, f"MOT{k + 1}_PWR".encode(), _float32_or_nan(p))
               for k, p in enumerate(tel.motor_power_W)]
        fraction = 1.0 if tel.detected_failure is None else tel.detected_failure.remaining_power_fraction
        out.append(mavlink.MAVLink_named_value_float_message(t, b"FD_PWR", fraction))
        if tel.mpc_references is not None:
            for name, v in zip((b"REF_VZ", b"REF_Q", b"REF_P", b"REF_R"), tel.mpc_references, strict=True):
                out.append(mavlink.MAVLink_named_value_float_message(t, name, _float32_or_nan(v)))
        return out

    def _build_named_ints(self, tel: VehicleTelemetry, now_us: int) -> list:
        t = self._time_boot_ms(tel)
        mask = sum(1 << k for k, limited in enumerate(tel.motor_power_limited) if limited)
        motor = 0 if tel.detected_failure is None else tel.detected_failure.motor
        return [mavlink.MAVLink_named_value_int_message(t, b"MOT_PLIM", mask),
                mavlink.MAVLink_named_value_int_message(t, b"FD_MOTOR", motor)]

    def _build_home_position(self, tel: VehicleTelemetry, now_us: int) -> list:
        i32 = (-(2**31), 2**31 - 1)
        return [mavlink.MAVLink_home_position_message(
            _clamp_int(tel.home_lat_deg * 1e7, *i32), _clamp_int(tel.home_lon_deg * 1e7, *i32),
            _clamp_int(tel.home_alt_m * 1000.0, *i32), 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
            tel.time_usec)]

    # ------------------------------------------------------------------ state-change STATUSTEXT
    def _report_changes(self, tel: VehicleTelemetry) -> None:
        prev = self._reported
        first = not prev
        now = {
            "armed": tel.armed,
            "mode": tel.flight_mode,
            "landed": tel.landed_state,
            "status": tel.system_status,
            "failure": tel.detected_failure,
        }
        self._reported = now
        if first:
            # Only what is alarming is reported for the very first snapshot (e.g. an air start with a failure).
            prev = dict(now, status=mavlink.MAV_STATE_UNINIT, failure=None)
        if now["armed"] != prev["armed"]:
            self.statustext(mavlink.MAV_SEVERITY_INFO, "armed" if tel.armed else "disarmed")
        if now["mode"] != prev["mode"]:
            self.statustext(mavlink.MAV_SEVERITY_INFO,
                            f"flight mode: {tel.flight_mode.name} ({tel.flight_mode.px4_name})")
        if now["landed"] != prev["landed"]:
            text = {
                mavlink.MAV_LANDED_STATE_ON_GROUND: "landed",
                mavlink.MAV_LANDED_STATE_TAKEOFF: "taking off",
                mavlink.MAV_LANDED_STATE_IN_AIR: "in air",
                mavlink.MAV_LANDED_STATE_LANDING: "landing",
            }.get(tel.landed_state)
            if text:
                self.statustext(mavlink.MAV_SEVERITY_INFO, text)
        if now["status"] != prev["status"] and tel.system_status in (mavlink.MAV_STATE_CRITICAL,
                                                                      mavlink.MAV_STATE_EMERGENCY):
            sev = (mavlink.MAV_SEVERITY_EMERGENCY if tel.system_status == mavlink.MAV_STATE_EMERGENCY
                   else mavlink.MAV_SEVERITY_CRITICAL)
            self.statustext(sev, f"system status {mavlink.enums['MAV_STATE'][tel.system_status].name[10:]}")
        old_f, new_f = prev["failure"], tel.detected_failure
        if new_f is not None and (
            old_f is None
            or old_f.motor != new_f.motor
            or abs(old_f.remaining_power_fraction - new_f.remaining_power_fraction) >= 0.05
        ):
            pct = round(100.0 * new_f.remaining_power_fraction)
            self.statustext(mavlink.MAV_SEVERITY_CRITICAL, f"motor {new_f.motor} lost power: {pct}% left")
        elif new_f is None and old_f is not None:
            self.statustext(mavlink.MAV_SEVERITY_NOTICE, "motor failure cleared")
        elif new_f is not None and old_f is not None:
            # small estimate changes are not reported; keep the last reported estimate as reference
            self._reported["failure"] = old_f


def _float32_or_nan(x: float) -> float:
    """float32-rounded value for a float field; NaN stays NaN, overflow saturates to +-inf."""
    return x if x != x else to_float32(x)
