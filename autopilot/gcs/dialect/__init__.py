"""MAVLink definitions the endpoint needs that pymavlink 2.4.50 lacks: PROTOCOL_VERSION (message 300).

Why a generated dialect: pymavlink 2.4.50's dialects are ArduPilot's copy of the MAVLink definitions, which
never took message 300 (upstream had it in minimal.xml from 2019, mavlink/mavlink PR #1178, and moved it to
common.xml in 2025, PR #2318). QGroundControl asks for it first on connecting (MAV_CMD_REQUEST_MESSAGE 300,
or MAV_CMD_REQUEST_PROTOCOL_VERSION) and reads ``max_version`` from it. MAVLink goes through pymavlink's own
generated classes only, so the message is defined once in ``protocol_version.xml`` (as upstream defines it)
and ``protocol_version.py`` is pymavlink's mavgen output for it, committed and never edited by hand
(``tests/test_gcs_dialect.py`` regenerates it and compares). Regenerate: ``python -m autopilot.gcs.dialect``
or ``make dialect`` (``regenerate``).

Sending: a ``MAVLink_protocol_version_message`` packs itself with its own module's framing code, taking only
the sequence number, the ids and the signing state from the ``MAVLink`` object that sends it, so the
endpoint's ardupilotmega encoders send it, and sign it on a signed link, as any message of their own. No
table of pymavlink's (``ardupilotmega.mavlink_map``) is touched.

Receiving: an ardupilotmega parser does not know id 300; it hands such a frame on as ``UNKNOWN_300``
(``MAVLink_unknown``) without checking its CRC or its signature. ``decode_protocol_version`` parses the raw
frame with the generated module's own parser, which checks both.
"""

from __future__ import annotations

from autopilot.gcs.dialect import protocol_version

__all__ = ["protocol_version", "decode_protocol_version"]


def decode_protocol_version(frame: bytes | bytearray, secret_key: bytes | None = None
                            ) -> protocol_version.MAVLink_protocol_version_message | None:
    """The PROTOCOL_VERSION in ``frame``, one raw MAVLink frame of message id 300 (e.g. ``get_msgbuf()`` of
    the ``UNKNOWN_300`` an ardupilotmega parser returns), parsed by the generated module's ``MAVLink``.

    None if ``frame`` is not a whole, valid PROTOCOL_VERSION frame (another id, a wrong CRC, cut short). With
    ``secret_key`` (the 32-byte signing key) the frame must also carry a valid signature made with it; the
    parser is a fresh one each call, so this checks the signature, not the replay order of a stream.
    """
    parser = protocol_version.MAVLink(None)
    parser.robust_parsing = True
    if secret_key is not None:
        parser.signing.secret_key = bytes(secret_key)
    for m in parser.parse_buffer(bytes(frame)) or []:
        if m.get_type() == "PROTOCOL_VERSION":
            return m
    return None
