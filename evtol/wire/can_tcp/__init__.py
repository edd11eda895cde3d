"""CAN over TCP loopback: a python-can interface (``evtol_tcp``) and the bus hub the plant owns.

There is no SocketCAN ``vcan`` on these machines and multicast is not allowed, so the motor bus
crosses processes as a star: ``TcpCanHub`` (in the plant process) listens on 127.0.0.1:4561 and
gives every frame any participant sends to every OTHER participant, in order per sender. The
plant itself is a participant without a socket (``hub.local_bus()``). Other processes attach with
``TcpCanBus``, registered under python-can's ``can.interface`` entry point as ``evtol_tcp``::

    bus = can.Bus(interface="evtol_tcp", channel="127.0.0.1:4561")
    python -m can.logger -i evtol_tcp -c 127.0.0.1:4561

Modules (every public name is re-exported here; import from ``evtol.wire.can_tcp``):

- ``record``: the wire record, one per CAN frame (16-byte header, then the data), and its
  pack / parse functions. A record that breaks a framing rule is malformed: the hub counts it and
  drops that connection (a byte stream cannot be resynchronised reliably); the client raises
  ``can.CanOperationError``.
- ``channel``: loopback-only addresses, the default port 4561 and channel parsing.
- ``hub``: ``TcpCanHub`` and its local endpoint ``HubLocalBus``. The hub has no thread: the plant
  drives it with ``hub.poll(timeout_s)``, or implicitly through ``local_bus().recv(timeout)``.
  Sends are non-blocking; a participant whose unsent backlog exceeds ``max_backlog_bytes`` is
  dropped and counted, never waited for.
- ``client``: ``TcpCanBus``, the python-can interface ``evtol_tcp``.
"""

from evtol.wire.can_tcp.channel import DEFAULT_CHANNEL, DEFAULT_HOST, DEFAULT_PORT, parse_channel
from evtol.wire.can_tcp.client import ClientStats, TcpCanBus
from evtol.wire.can_tcp.hub import HubLocalBus, HubStats, TcpCanHub
from evtol.wire.can_tcp.record import (
    F_BRS,
    F_ERROR,
    F_ESI,
    F_EXTENDED,
    F_FD,
    F_REMOTE,
    FD_LENGTHS,
    HEADER,
    HEADER_SIZE,
    MAGIC,
    MAX_RECORD_SIZE,
    MESSAGE_ARGS,
    MalformedRecordError,
    check_header,
    new_message,
    pack_record,
    pack_records,
    parse_record,
    parse_records,
    unpack_record,
)

__all__ = [
    "DEFAULT_CHANNEL",
    "DEFAULT_HOST",
    "DEFAULT_PORT",
    "FD_LENGTHS",
    "F_BRS",
    "F_ERROR",
    "F_ESI",
    "F_EXTENDED",
    "F_FD",
    "F_REMOTE",
    "HEADER",
    "HEADER_SIZE",
    "MAGIC",
    "MAX_RECORD_SIZE",
    "MESSAGE_ARGS",
    "ClientStats",
    "HubLocalBus",
    "HubStats",
    "MalformedRecordError",
    "TcpCanBus",
    "TcpCanHub",
    "check_header",
    "new_message",
    "pack_record",
    "pack_records",
    "parse_channel",
    "parse_record",
    "parse_records",
    "unpack_record",
]
