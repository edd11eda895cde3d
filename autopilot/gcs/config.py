"""Settings and counters of the ground-station endpoint: ``GcsConfig`` (validated, frozen) and ``GcsStats``."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from autopilot.gcs.links import API_LINK, GCS_LINK, LinkConfig, check_host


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
            check_host(lk.bind_host, f"link {lk.name} bind", self.allow_non_loopback)
            check_host(lk.remote_host, f"link {lk.name} remote", self.allow_non_loopback)
        if self.params_per_poll < 1 or self.max_datagrams_per_poll < 1:
            raise ValueError("params_per_poll and max_datagrams_per_poll must be >= 1")
        if not math.isfinite(self.pending_timeout_s) or self.pending_timeout_s <= 0:
            raise ValueError("pending_timeout_s must be > 0")
        if len(self.flight_sw_version) != 3 or not all(0 <= v <= 255 for v in self.flight_sw_version):
            raise ValueError("flight_sw_version must be (major, minor, patch), each 0..255")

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
    time_resets: int = 0
    seq_gaps: dict[int, int] = field(default_factory=dict)
    seq_duplicates: int = 0
