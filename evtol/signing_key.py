"""The MAVLink 2 signing key file, read the same way by ``python -m autopilot`` and by gcs_tools.

A key file holds exactly 32 raw bytes, or one line holding a passphrase, hashed with SHA-256 as MAVProxy's
``signing key PASSPHRASE`` does. It must be a regular file that only its owner can read (mode 600 or 400).
``load_key_file(path) -> bytes`` (32) raises ``KeyFileError``: one line for the user, never the key. An
all-zero key is refused (in SETUP_SIGNING it means "signing off").
"""

from __future__ import annotations

import hashlib
import os
import stat
from pathlib import Path

KEY_LEN = 32
MAX_KEY_FILE_BYTES = 1024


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
        if st.st_size == 0 or st.st_size > MAX_KEY_FILE_BYTES:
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
