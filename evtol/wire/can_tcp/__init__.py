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
- ``hub``: ``TcpCanHub`` and its ``HubStats``. The hub has no thread: the plant drives it with
  ``hub.poll(timeout_s)``, or implicitly through ``local_bus().recv(timeout)``. Sends are
  non-blocking; a participant whose unsent backlog exceeds ``max_backlog_bytes`` is dropped and
  counted, never waited for.
- ``local_bus``: ``HubLocalBus``, the hub owner's participant as a python-can bus (``hub.local_bus()``).
- ``client``: ``TcpCanBus``, the python-can interface ``evtol_tcp``.
- ``token``: the commander token of a guarded hub: its default file per CAN port, written 0600 by the
  plant, read by the autopilot (``TcpCanBus(token_file=...)``). Everyone else is read-only.
"""

from evtol.wire.can_tcp.channel import DEFAULT_CHANNEL, DEFAULT_HOST, DEFAULT_PORT, parse_channel
from evtol.wire.can_tcp.client import ClientStats, TcpCanBus
from evtol.wire.can_tcp.hub import HubStats, TcpCanHub
from evtol.wire.can_tcp.local_bus import HubLocalBus
from evtol.wire.can_tcp.record import (
    CONTROL_AUTH,
    CONTROL_MAGIC,
    CONTROL_MARK,
    CONTROL_ROLE,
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
    ControlRecord,
    MalformedRecordError,
    check_header,
    new_message,
    pack_control,
    pack_mark,
    pack_record,
    pack_records,
    parse_control,
    parse_record,
    parse_records,
    unpack_record,
)
from evtol.wire.can_tcp.token import (
    TokenFileError,
    default_token_path,
    new_token,
    read_token_file,
    remove_token_file,
    write_token_file,
)

__all__ = [
    "CONTROL_AUTH",
    "CONTROL_MAGIC",
    "CONTROL_MARK",
    "CONTROL_ROLE",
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
    "ControlRecord",
    "HubLocalBus",
    "HubStats",
    "MalformedRecordError",
    "TokenFileError",
    "TcpCanBus",
    "TcpCanHub",
    "check_header",
    "default_token_path",
    "new_message",
    "new_token",
    "pack_control",
    "pack_mark",
    "pack_record",
    "pack_records",
    "parse_channel",
    "parse_control",
    "parse_record",
    "parse_records",
    "read_token_file",
    "remove_token_file",
    "unpack_record",
    "write_token_file",
]
