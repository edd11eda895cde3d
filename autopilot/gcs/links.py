"""UDP links of the ground-station endpoint: their configuration, the address rules, the socket wrapper.

Inputs: a ``LinkConfig``; datagrams arriving on the bound socket.
Outputs: ``(data, address)`` pairs from ``UdpLink.receive``; datagrams sent by pymavlink through the
link's own ``MAVLink`` encoder (so each link has its own sequence numbers).
Counters: the datagram, byte, address and socket-error counters of the shared ``GcsStats``.
"""

from __future__ import annotations

import ipaddress
import socket
from collections.abc import Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import ardupilotmega as mavlink

if TYPE_CHECKING:
    from autopilot.gcs.config import GcsStats

UDP_MAX = 65535


def check_host(host: str, what: str, allow_non_loopback: bool) -> None:
    """Raise ValueError unless ``host`` is an IPv4 address we may use (loopback unless allowed;
    multicast and broadcast never)."""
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


class UdpLink:
    """One non-blocking UDP socket with its own MAVLink encoder/parser (so each link has its own sequence).

    Per-link stream state, owned by the endpoint's scheduler: ``interval_override_us`` (msg id -> -1
    disabled, or an interval set by MAV_CMD_SET_MESSAGE_INTERVAL) and ``next_due_us`` (msg id -> sim time).
    """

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

    # file-like interface for pymavlink's MAVLink.send
    def write(self, buf: bytes) -> None:
        try:
            self.sock.sendto(buf, self.remote)
            self.stats.tx_messages += 1
        except OSError:
            self.stats.tx_errors += 1

    def send(self, msg) -> None:
        self.mav.send(msg)

    def receive(self, max_datagrams: int, allow_non_loopback: bool) -> Iterator[tuple[bytes, tuple[str, int]]]:
        """Yield up to ``max_datagrams`` pending datagrams with their sender, stopping when none is left.

        Counted: every datagram read (rx_datagrams, rx_bytes), those from a non-loopback sender that are
        dropped unless allowed (rx_dropped_address), socket errors (tx_errors: on UDP they report an
        earlier send).
        """
        for _ in range(max_datagrams):
            try:
                data, addr = self.sock.recvfrom(UDP_MAX)
            except (BlockingIOError, InterruptedError):
                return
            except ConnectionRefusedError:
                # an ICMP error for an earlier send (only on connected sockets); the next read may have data
                self.stats.tx_errors += 1
                continue
            except OSError:
                self.stats.tx_errors += 1
                return
            self.stats.rx_datagrams += 1
            self.stats.rx_bytes += len(data)
            if not allow_non_loopback and not ipaddress.ip_address(addr[0]).is_loopback:
                self.stats.rx_dropped_address += 1
                continue
            yield data, addr

    def reset_parser(self) -> None:
        """Drop any partial packet: on UDP a MAVLink packet never spans datagrams."""
        self.mav.buf = bytearray()
        self.mav.buf_index = 0
        self.mav.expected_length = mavlink.HEADER_LEN_V1 + 2

    def close(self) -> None:
        self.sock.close()
