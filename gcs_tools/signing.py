"""MAVLink 2 signing for the ground-station tools: the key file, and pymavlink's signing on a link.

A key file is what ``python -m autopilot --signing-key-file`` reads (the same rules; gcs_tools does not import
the autopilot): exactly 32 raw bytes, or one line holding a passphrase, hashed with SHA-256 as MAVProxy's
``signing key PASSPHRASE`` does. The file must be a regular file that only its owner can read (mode 600 or
400). ``load_key_file`` raises ``KeyFileError`` (one line, never the key).

``enable(mav, key, now_s)``: sign everything ``mav`` sends (pymavlink's ``MAVLink.signing``, as
``mavfile.setup_signing`` fills it): link id 0, timestamp from the wall clock (10 us since 2015-01-01), and accept
unsigned only RADIO_STATUS / RADIO (what MAVProxy accepts).

What pymavlink leaves open, closed here:

- A message id the dialect does not know comes out of pymavlink's parser as ``UNKNOWN_<id>`` before any
  signature (or CRC) check, so with a key set an unsigned or forged frame of any unknown id would pass.
  ``unknown_frame_accepted`` checks such a frame's signature as the parser checks a known one's (the key, and
  the replay window of its stream); ``gcs_tools.link`` drops the frame unless it passes.
- pymavlink's ``check_signature`` stores a stream's timestamp before it checks the hash, so one forged packet
  with a huge timestamp would make every later genuine packet of that stream look replayed.
  ``VerifyingMAVLink`` (the tools' parser, ``evtol.mavlink_signing``, the autopilot's too) and
  ``unknown_frame_accepted`` restore it when the hash fails.
"""

from __future__ import annotations

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from evtol.mavlink_signing import VerifyingMAVLink, check_signature_keeping_stream  # noqa: F401  (the tools' parser)
from evtol.signing_key import KEY_LEN, KeyFileError, load_key_file, passphrase_key  # noqa: F401  (the tools' API)

_EPOCH_2015_S = 1420070400
_ALLOWED_UNSIGNED = frozenset({mavlink.MAVLINK_MSG_ID_RADIO_STATUS, mavlink.MAVLINK_MSG_ID_RADIO})


def signing_timestamp(wall_s: float) -> int:
    """MAVLink signing time: 10 us units since 2015-01-01 UTC."""
    return int(max(0.0, wall_s - _EPOCH_2015_S) * 100_000)


def _allow_unsigned(mav: mavlink.MAVLink, msg_id: int) -> bool:
    return msg_id in _ALLOWED_UNSIGNED


def enable(mav: mavlink.MAVLink, key: bytes, wall_s: float, link_id: int = 0) -> None:
    """Sign what ``mav`` sends with ``key`` and check what it parses."""
    s = mav.signing
    s.secret_key = key
    s.sign_outgoing = True
    s.allow_unsigned_callback = _allow_unsigned
    s.link_id = link_id
    s.timestamp = max(int(s.timestamp or 0), signing_timestamp(wall_s))


def unknown_frame_accepted(mav: mavlink.MAVLink, raw: bytes | bytearray, system_id: int, component_id: int,
                           msg_id: int) -> bool:
    """Whether a frame ``mav``'s parser handed on as ``UNKNOWN_<msg_id>`` may be taken: always without a key;
    with one, only a whole MAVLink 2 frame whose signature verifies with it (pymavlink's ``check_signature``:
    the key and the stream's replay window), or an id the unsigned-allowed callback admits."""
    s = mav.signing
    if s.secret_key is None:
        return True
    raw = bytearray(raw)
    signed = (len(raw) >= mavlink.HEADER_LEN_V2 and raw[0] == mavlink.PROTOCOL_MARKER_V2
              and raw[2] & mavlink.MAVLINK_IFLAG_SIGNED
              and len(raw) == mavlink.HEADER_LEN_V2 + raw[1] + 2 + mavlink.MAVLINK_SIGNATURE_BLOCK_LEN)
    if signed and check_signature_keeping_stream(mav.check_signature, raw, system_id, component_id):
        return True
    return s.allow_unsigned_callback is not None and bool(s.allow_unsigned_callback(mav, msg_id))


def refresh(mav: mavlink.MAVLink, wall_s: float) -> None:
    """Keep the next signing timestamp at least the wall clock's (MAVProxy's idle task does the same)."""
    if mav.signing.sign_outgoing:
        mav.signing.timestamp = max(mav.signing.timestamp, signing_timestamp(wall_s))
