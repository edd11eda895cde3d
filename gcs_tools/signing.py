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

import hashlib
import os
import stat
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as mavlink

KEY_LEN = 32
_MAX_FILE = 1024
_EPOCH_2015_S = 1420070400
_ALLOWED_UNSIGNED = frozenset({mavlink.MAVLINK_MSG_ID_RADIO_STATUS, mavlink.MAVLINK_MSG_ID_RADIO})


class KeyFileError(ValueError):
    """A key file that cannot be used (one line for the user, never the key)."""


def passphrase_key(passphrase: str) -> bytes:
    """SHA-256 of the ASCII passphrase: MAVProxy's ``passphrase_to_key``."""
    if not passphrase or not passphrase.isascii() or any(c.isspace() for c in passphrase):
        raise KeyFileError("a passphrase is ASCII without spaces")
    return hashlib.sha256(passphrase.encode("ascii")).digest()


def load_key_file(path: str | os.PathLike) -> bytes:
    """The 32-byte key in ``path`` (see the module docstring)."""
    p = Path(path)
    try:
        st = p.stat()
        if not stat.S_ISREG(st.st_mode):
            raise KeyFileError(f"signing key file {p}: not a regular file")
        if st.st_mode & 0o077:
            raise KeyFileError(f"signing key file {p}: mode {stat.S_IMODE(st.st_mode):04o} lets others read it; "
                               f"chmod 600 {p}")
        if st.st_size == 0 or st.st_size > _MAX_FILE:
            raise KeyFileError(f"signing key file {p}: {st.st_size} bytes; expected {KEY_LEN} raw bytes or one "
                               "passphrase line")
        data = p.read_bytes()
    except FileNotFoundError:
        raise KeyFileError(f"signing key file {p}: no such file") from None
    except OSError as exc:
        raise KeyFileError(f"signing key file {p}: {exc.strerror}") from None
    if len(data) == KEY_LEN:
        key = data
    else:
        text = data.decode("ascii", errors="replace")
        lines = text.splitlines()
        if len(lines) != 1 or text.rstrip("\r\n") != lines[0]:
            raise KeyFileError(f"signing key file {p}: expected {KEY_LEN} raw bytes or exactly one passphrase line")
        try:
            key = passphrase_key(lines[0])
        except KeyFileError as exc:
            raise KeyFileError(f"signing key file {p}: {exc}") from None
    if key == bytes(KEY_LEN):
        raise KeyFileError(f"signing key file {p}: an all-zero key means 'signing off'")
    return key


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
