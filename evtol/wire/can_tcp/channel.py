"""Where an evtol_tcp bus lives: loopback-only addresses, the default port and channel.

Shared by the hub and the client. Both refuse an address outside 127.0.0.0/8: the motor bus never
leaves the machine. ``parse_channel`` reads python-can's ``channel`` argument ('host:port').
"""

from __future__ import annotations

import ipaddress
from typing import Any, Final

DEFAULT_HOST: Final = "127.0.0.1"
DEFAULT_PORT: Final = 4561
DEFAULT_CHANNEL: Final = f"{DEFAULT_HOST}:{DEFAULT_PORT}"

_RECV_CHUNK: Final = 65536  # bytes asked of one socket recv (hub and client)


def _loopback_host(host: str) -> str:
    """``host`` if it is an IPv4 loopback literal (127.0.0.0/8); 'localhost' means 127.0.0.1."""
    if host == "localhost":
        return DEFAULT_HOST
    try:
        addr = ipaddress.ip_address(host)
    except ValueError:
        raise ValueError(
            f"address {host!r} is not an IPv4 literal; the motor bus is loopback only (127.0.0.0/8)"
        ) from None
    if addr.version != 4 or not addr.is_loopback:
        raise ValueError(f"address {host!r} is not loopback; the motor bus is loopback only (127.0.0.0/8)")
    return host


def parse_channel(channel: Any) -> tuple[str, int]:
    """'127.0.0.1:4561', '4561', ':4561' or an int port -> (host, port). Loopback only."""
    if channel is None or channel == "":
        return DEFAULT_HOST, DEFAULT_PORT
    if isinstance(channel, int) and not isinstance(channel, bool):
        host, port_text = DEFAULT_HOST, str(channel)
    elif isinstance(channel, str):
        host, sep, port_text = channel.strip().rpartition(":")
        if not sep:
            host, port_text = DEFAULT_HOST, channel.strip()
        host = host or DEFAULT_HOST
    else:
        raise ValueError(f"channel must be 'host:port' or a port number, got {channel!r}")
    try:
        port = int(port_text)
    except ValueError:
        raise ValueError(f"channel {channel!r}: port {port_text!r} is not an integer") from None
    if not 0 <= port <= 65535:
        raise ValueError(f"channel {channel!r}: port must be in 0..65535")
    return _loopback_host(host), port
