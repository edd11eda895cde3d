"""Settings and counters of the ground-station endpoint: ``GcsConfig`` (validated, frozen) and ``GcsStats``."""

from __future__ import annotations

import ipaddress
import math
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from autopilot.gcs.ftp import FtpStats
from autopilot.gcs.links import API_LINK, GCS_LINK, LinkConfig, check_host
from autopilot.gcs.signing import SigningKey


def is_loopback(host: str) -> bool:
    """Whether ``host`` (an IPv4 address) is a loopback address."""
    return ipaddress.ip_address(host).is_loopback


def remote_bind_error(links: tuple[LinkConfig, ...], signing_on: bool, insecure_opt_out: bool) -> str | None:
    """Why these links may not be bound as configured, or None. A link bound to a non-loopback address (a
    ground station on another machine) needs MAVLink 2 signing, or the explicit opt-out."""
    remote = [lk.name for lk in links if not is_loopback(lk.bind_host)]
    if remote and not signing_on and not insecure_opt_out:
        return (f"link {', '.join(remote)} bound to a non-loopback address needs signing "
                "(--signing-key-file) or --insecure-unsigned-remote")
    return None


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
        signing_key: MAVLink 2 signing on with this key (None: off). Everything sent is signed; everything
            received must be signed with it, except ``signing.ALLOWED_UNSIGNED`` (HEARTBEAT, RADIO_STATUS).
        max_peers: ground stations per link that get the telemetry besides the default remote (heard from
            within ``peer_timeout_s``); a new one replaces the least recently heard, never the controller.
        peer_timeout_s: monotonic seconds of silence after which a ground station stops getting telemetry.
        control_timeout_s: monotonic seconds of silence after which the controlling ground station loses
            control (any valid message keeps it; a GCS heartbeats at 1 Hz).
        peer_datagrams_per_poll: datagrams one address may have handled per poll per link (the rest are
            dropped and counted: a flood from one address cannot starve another).
        refusal_texts_per_s, refusal_text_burst: the STATUSTEXT sent to one ground station about its own
            refused requests is rate-limited to this (token bucket, monotonic seconds).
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
    signing_key: SigningKey | None = None
    max_peers: int = 8
    peer_timeout_s: float = 5.0
    control_timeout_s: float = 3.0
    peer_datagrams_per_poll: int = 32
    refusal_texts_per_s: float = 1.0
    refusal_text_burst: int = 5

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
            check_host(lk.bind_host, f"link {lk.name} bind", self.allow_non_loopback)
            check_host(lk.remote_host, f"link {lk.name} remote", self.allow_non_loopback)
        if self.params_per_poll < 1 or self.max_datagrams_per_poll < 1:
            raise ValueError("params_per_poll and max_datagrams_per_poll must be >= 1")
        if not math.isfinite(self.pending_timeout_s) or self.pending_timeout_s <= 0:
            raise ValueError("pending_timeout_s must be > 0")
        if len(self.flight_sw_version) != 3 or not all(0 <= v <= 255 for v in self.flight_sw_version):
            raise ValueError("flight_sw_version must be (major, minor, patch), each 0..255")
        if self.signing_key is not None and not isinstance(self.signing_key, SigningKey):
            raise ValueError("signing_key must be a SigningKey (autopilot.gcs.signing.load_key_file)")
        if not isinstance(self.max_peers, int) or not 1 <= self.max_peers <= 64:
            raise ValueError(f"max_peers must be in 1..64, got {self.max_peers!r}")
        for name in ("peer_timeout_s", "control_timeout_s", "refusal_texts_per_s"):
            v = getattr(self, name)
            if not math.isfinite(v) or v <= 0:
                raise ValueError(f"{name} must be > 0, got {v!r}")
        if self.peer_datagrams_per_poll < 1 or self.refusal_text_burst < 1:
            raise ValueError("peer_datagrams_per_poll and refusal_text_burst must be >= 1")

    @property
    def remote_bound(self) -> bool:
        """Whether a link is bound to a non-loopback address (a ground station on another machine)."""
        return any(not is_loopback(lk.bind_host) for lk in self.links)

    def is_target(self, target_system: int, target_component: int | None) -> bool:
        """Whether a message addressed to (``target_system``, ``target_component``) is for us: 0 is a
        broadcast; ``target_component`` None means the message names no component (SET_MODE)."""
        if target_system not in (0, self.system_id):
            return False
        return target_component is None or target_component in (0, self.component_id)


@dataclass
class GcsStats:
    """Counters (a copy is returned by ``GcsEndpoint.stats``).

    rx_bad_data counts pymavlink BAD_DATA results (bad prefix, bad CRC, bad length); rx_bad_crc the
    CRC failures among them (signature failures are rx_bad_signature, not rx_bad_data). seq_gaps maps a
    remote system id to the number of MAVLink packets it sent that we never saw (from its sequence
    numbers); seq_duplicates counts repeated numbers. ftp: the MAVLink FTP server's counters (``ftp.FtpStats``).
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
    messages_not_available: int = 0  # REQUEST_MESSAGE for a message the vehicle does not have (DENIED, no text)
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
    heartbeats_on_change: int = 0  # extra HEARTBEATs sent at once because armed, mode or system state changed
    time_resets: int = 0
    seq_gaps: dict[int, int] = field(default_factory=dict)
    seq_duplicates: int = 0
    rx_bad_signature: int = 0  # unsigned (not allowed), wrongly signed or replayed: dropped by the parser
    rx_unsigned_allowed: int = 0  # unsigned messages of signing.ALLOWED_UNSIGNED accepted while signing is on
    rx_dropped_budget: int = 0  # datagrams over an address's per-poll budget
    control_refused: int = 0  # flight-changing messages refused: another ground station has control
    control_changes: int = 0  # times a ground station took control
    texts_suppressed: int = 0  # refusal STATUSTEXTs not sent (rate limit)
    peers_evicted: int = 0
    setup_signing: int = 0  # SETUP_SIGNING messages handled
    ftp: FtpStats = field(default_factory=FtpStats)  # MAVLink FTP (the component metadata files)
