"""MAVLink 2 signing for the ground-station tools: the key file, and pymavlink's signing on a link.

A key file is what ``python -m autopilot --signing-key-file`` reads (the same rules; gcs_tools does not import
the autopilot): exactly 32 raw bytes, or one line holding a passphrase, hashed with SHA-256 as MAVProxy's
``signing key PASSPHRASE`` does. The file must be a regular file that only its owner can read (mode 600 or
400). ``load_key_file`` raises ``KeyFileError`` (one line, never the key).

``enable(mav, key, now_s)``: sign everything ``mav`` sends (pymavlink's ``MAVLink.signing``, as
``mavfile.setup_signing`` fills it): link id 0, timestamp from the wall clock (10 us since 2015-01-01), and accept
unsigned only RADIO_STATUS / RADIO (what MAVProxy accepts).
"""

from __future__ import annotations

from pymavlink.dialects.v20 import ardupilotmega as mavlink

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


def refresh(mav: mavlink.MAVLink, wall_s: float) -> None:
    """Keep the next signing timestamp at least the wall clock's (MAVProxy's idle task does the same)."""
    if mav.signing.sign_outgoing:
        mav.signing.timestamp = max(mav.signing.timestamp, signing_timestamp(wall_s))
