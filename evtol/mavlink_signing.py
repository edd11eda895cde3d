"""pymavlink's MAVLink 2 parser with one fix to its signature check, shared by the autopilot's ground-station
endpoint (``autopilot.gcs``) and the ground-station tools (``gcs_tools``), which do not import each other.

pymavlink's ``MAVLink.check_signature`` stores a packet's timestamp as its stream's (link id, system,
component) newest before it checks the hash. One forged packet with a huge timestamp would then make every
later genuine packet of that stream look replayed: a signed link locked out by one unsigned sender.
``check_signature_keeping_stream`` runs a ``check_signature`` and puts the stream's timestamp back when the
signature does not verify; ``VerifyingMAVLink`` is the ardupilotmega ``MAVLink`` whose parser does so.
"""

from __future__ import annotations

from collections.abc import Callable

from pymavlink.dialects.v20 import ardupilotmega as mavlink


def check_signature_keeping_stream(check: Callable[[bytearray, int, int], bool], msgbuf: bytearray, system_id: int,
                                   component_id: int) -> bool:
    """``check(msgbuf, system_id, component_id)`` (a bound pymavlink ``check_signature``); if it fails, the
    stream's last accepted timestamp is put back as it was (removed if the stream was new)."""
    known = check.__self__.signing.stream_timestamps
    stream = (msgbuf[-13], system_id, component_id)  # the link id is the signature block's first byte
    had, before = stream in known, known.get(stream)
    ok = bool(check(msgbuf, system_id, component_id))
    if not ok:
        if had:
            known[stream] = before
        else:
            known.pop(stream, None)
    return ok


class VerifyingMAVLink(mavlink.MAVLink):
    """pymavlink's ``MAVLink`` (ardupilotmega dialect) whose ``check_signature`` leaves a stream's last timestamp
    as it was when a packet's signature does not verify (pymavlink stores it before checking the hash)."""

    def check_signature(self, msgbuf: bytearray, srcSystem: int, srcComponent: int) -> bool:  # noqa: N803
        return check_signature_keeping_stream(super().check_signature, msgbuf, srcSystem, srcComponent)
