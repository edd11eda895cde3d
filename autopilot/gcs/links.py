"""UDP links of the ground-station endpoint: their configuration, the address rules, the socket wrapper.

Inputs: a ``LinkConfig``; datagrams arriving on the bound socket.
Outputs: ``(data, address)`` pairs from ``UdpLink.receive``; datagrams sent by pymavlink through the
encoder of each destination (``peers.Destination``: the default remote and every ground station heard from
recently, each with its own sequence numbers and, with signing on, its own signing timestamps).
Counters: the datagram, byte, address, budget and socket-error counters of the shared ``GcsStats``.
"""

from __future__ import annotations

import ipaddress
import socket
from collections.abc import Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from autopilot.gcs import signing
from autopilot.gcs.peers import Destination, PeerId, PeerTable
from autopilot.gcs.signing import SigningKey, VerifyingMAVLink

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


class _Sink:
    """The file pymavlink's encoder writes to: one datagram to one address."""

    __slots__ = ("sock", "addr", "stats")

    def __init__(self, sock: socket.socket, addr: tuple[str, int], stats: GcsStats) -> None:
        self.sock, self.addr, self.stats = sock, addr, stats

    def write(self, buf: bytes) -> None:
        try:
            self.sock.sendto(buf, self.addr)
            self.stats.tx_messages += 1
        except OSError:
            self.stats.tx_errors += 1


class Sender:
    """The ground station a message came from, as a handler sees it: ``name`` (the link's), ``addr``,
    ``send(msg)`` (a reply: to that ground station only) and its stream schedule (``interval_override_us``,
    ``next_due_us``). ``signed``: the message that made this view carried a valid signature."""

    __slots__ = ("link", "dest", "signed", "src_sys")

    def __init__(self, link: UdpLink, dest: Destination, signed: bool = False, src_sys: int = 0) -> None:
        self.link, self.dest, self.signed, self.src_sys = link, dest, signed, src_sys

    @property
    def name(self) -> str:
        return self.link.name

    @property
    def addr(self) -> tuple[str, int]:
        return self.dest.addr

    @property
    def peer(self) -> PeerId:
        return (self.link.name, self.dest.addr[0], self.dest.addr[1])

    @property
    def interval_override_us(self) -> dict[int, int]:
        return self.dest.interval_override_us

    @property
    def next_due_us(self) -> dict[int, int]:
        return self.dest.next_due_us

    def send(self, msg) -> None:
        self.dest.mav.send(msg)


class UdpLink:
    """One non-blocking UDP socket: a MAVLink parser (checking signatures when signing is on) and a table of
    destinations, each with its own encoder (``peers.PeerTable``).

    ``send(msg)`` goes to every destination; a handler replies through its ``Sender``.
    """

    def __init__(self, cfg: LinkConfig, system_id: int, component_id: int, stats: GcsStats, *,
                 link_id: int = 0, max_peers: int = 8, peer_timeout_s: float = 5.0) -> None:
        self.cfg = cfg
        self.name = cfg.name
        self.stats = stats
        self.system_id, self.component_id = system_id, component_id
        self.link_id = link_id
        self._key: SigningKey | None = None
        self._sign_ts = 0
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.setblocking(False)
            self.sock.bind((cfg.bind_host, cfg.bind_port))
        except OSError:
            self.sock.close()
            raise
        self.mav = VerifyingMAVLink(None, srcSystem=system_id, srcComponent=component_id)  # the parser
        self.mav.robust_parsing = True
        self.peers = PeerTable((cfg.remote_host, cfg.remote_port), self._make_encoder, max_peers, peer_timeout_s)

    def _make_encoder(self, addr: tuple[str, int]) -> mavlink.MAVLink:
        mav = mavlink.MAVLink(_Sink(self.sock, addr, self.stats), srcSystem=self.system_id,
                              srcComponent=self.component_id)
        if self._key is not None:
            signing.enable(mav, self._key, self.link_id, self._sign_ts)
        return mav

    # ---------------------------------------------------------------- signing
    @property
    def signing_key(self) -> SigningKey | None:
        return self._key

    def set_signing(self, key: SigningKey | None, timestamp: int) -> None:
        """Sign (and check) everything with ``key`` from now on; None: signing off."""
        self._key = key
        self._sign_ts = timestamp
        for mav in [self.mav, *(d.mav for d in self.peers.destinations())]:
            if key is None:
                signing.disable(mav)
            else:
                signing.enable(mav, key, self.link_id, timestamp)

    def refresh_signing_time(self, timestamp: int) -> None:
        """Keep every encoder's (and the parser's) signing clock at least ``timestamp``."""
        if self._key is None:
            return
        self._sign_ts = max(self._sign_ts, timestamp)
        signing.refresh_timestamp(self.mav, timestamp)
        for d in self.peers.destinations():
            signing.refresh_timestamp(d.mav, timestamp)

    # ---------------------------------------------------------------- sending
    @property
    def remote(self) -> tuple[str, int]:
        """Where replies to 'the' ground station go: the one heard from last, else the default remote."""
        return self.peers.current().addr

    def send(self, msg) -> None:
        """To every destination (the default remote and every live ground station)."""
        for d in self.peers.destinations():
            d.mav.send(msg)

    def sender_for(self, dest: Destination, signed: bool = False, src_sys: int = 0) -> Sender:
        return Sender(self, dest, signed, src_sys)

    def receive(self, max_datagrams: int, allow_non_loopback: bool,
                per_peer: int | None = None) -> Iterator[tuple[bytes, tuple[str, int]]]:
        """Yield up to ``max_datagrams`` pending datagrams with their sender, stopping when none is left;
        at most ``per_peer`` of them from any one address (the rest are read and dropped, so a flood from
        one address cannot starve another).

        Counted: every datagram read (rx_datagrams, rx_bytes), those from a non-loopback sender that are
        dropped unless allowed (rx_dropped_address), those over an address's budget (rx_dropped_budget),
        socket errors (tx_errors: on UDP they report an earlier send).
        """
        taken: dict[tuple[str, int], int] = {}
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
            if per_peer is not None:
                n = taken.get(addr, 0)
                if n >= per_peer:
                    self.stats.rx_dropped_budget += 1
                    continue
                taken[addr] = n + 1
            yield data, addr

    def reset_parser(self) -> None:
        """Drop any partial packet: on UDP a MAVLink packet never spans datagrams."""
        self.mav.buf = bytearray()
        self.mav.buf_index = 0
        self.mav.expected_length = mavlink.HEADER_LEN_V1 + 2

    def close(self) -> None:
        self.sock.close()
