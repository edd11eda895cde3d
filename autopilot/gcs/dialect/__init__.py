"""MAVLink definitions the endpoint needs that pymavlink 2.4.50 lacks: PROTOCOL_VERSION (message 300) and
COMPONENT_METADATA (message 397).

Why a generated dialect: pymavlink 2.4.50's dialects are ArduPilot's copy of the MAVLink definitions, which
never took message 300 (upstream had it in minimal.xml from 2019, mavlink/mavlink PR #1178, and moved it to
common.xml in 2025, PR #2318) nor message 397 (upstream's common dialect, work in progress, the successor of
COMPONENT_INFORMATION 395). QGroundControl asks for PROTOCOL_VERSION first on connecting (MAV_CMD_REQUEST_MESSAGE
300, or MAV_CMD_REQUEST_PROTOCOL_VERSION) and reads ``max_version`` from it; it asks for COMPONENT_METADATA next
and downloads the component metadata files it names over MAVLink FTP (``autopilot.gcs.component_metadata``,
``autopilot.gcs.ftp``). MAVLink goes through pymavlink's own generated classes only, so each message is defined
once in an XML of its own (as upstream defines it: ``protocol_version.xml``, ``component_metadata.xml``) and the
module of the same name next to it is pymavlink's mavgen output for it, committed and never edited by hand
(``tests/test_gcs_dialect.py`` regenerates them and compares). Regenerate: ``python -m autopilot.gcs.dialect``
or ``make dialect`` (``regenerate``).

Sending: a generated message (``MAVLink_protocol_version_message``, ``MAVLink_component_metadata_message``)
packs itself with its own module's framing code, taking only the sequence number, the ids and the signing state
from the ``MAVLink`` object that sends it, so the endpoint's ardupilotmega encoders send it, and sign it on a
signed link, as any message of their own. No table of pymavlink's (``ardupilotmega.mavlink_map``) is touched.

Receiving: an ardupilotmega parser does not know ids 300 and 397; it hands such a frame on as ``UNKNOWN_300`` /
``UNKNOWN_397`` (``MAVLink_unknown``) without checking its CRC or its signature. ``decode_protocol_version`` and
``decode_component_metadata`` parse the raw frame with the generated module's own parser, which checks both.
"""

from __future__ import annotations

from autopilot.gcs.dialect import component_metadata, protocol_version

__all__ = ["protocol_version", "component_metadata", "decode_protocol_version", "decode_component_metadata"]


def _decode(module, msg_type: str, frame: bytes | bytearray, secret_key: bytes | None):
    """The ``msg_type`` message in ``frame``, parsed by generated ``module``'s own ``MAVLink`` (a fresh one, so
    this checks the CRC and, with ``secret_key``, the signature; not the replay order of a stream)."""
    parser = module.MAVLink(None)
    parser.robust_parsing = True
    if secret_key is not None:
        parser.signing.secret_key = bytes(secret_key)
    for m in parser.parse_buffer(bytes(frame)) or []:
        if m.get_type() == msg_type:
            return m
    return None


def decode_protocol_version(frame: bytes | bytearray, secret_key: bytes | None = None
                            ) -> protocol_version.MAVLink_protocol_version_message | None:
    """The PROTOCOL_VERSION in ``frame``, one raw MAVLink frame of message id 300 (e.g. ``get_msgbuf()`` of
    the ``UNKNOWN_300`` an ardupilotmega parser returns), parsed by the generated module's ``MAVLink``.

    None if ``frame`` is not a whole, valid PROTOCOL_VERSION frame (another id, a wrong CRC, cut short). With
    ``secret_key`` (the 32-byte signing key) the frame must also carry a valid signature made with it; the
    parser is a fresh one each call, so this checks the signature, not the replay order of a stream.
    """
    return _decode(protocol_version, "PROTOCOL_VERSION", frame, secret_key)


def decode_component_metadata(frame: bytes | bytearray, secret_key: bytes | None = None
                              ) -> component_metadata.MAVLink_component_metadata_message | None:
    """The COMPONENT_METADATA in ``frame`` (message id 397, e.g. ``get_msgbuf()`` of an ``UNKNOWN_397``), as
    ``decode_protocol_version`` does for 300: None unless it is a whole, valid frame (and signed with
    ``secret_key`` when given)."""
    return _decode(component_metadata, "COMPONENT_METADATA", frame, secret_key)
