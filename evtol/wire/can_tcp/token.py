"""The commander token of a guarded motor bus: where it lives, how it is written and read.

The plant generates a fresh random token per run (``new_token``: 32 bytes from ``secrets``) and writes
it, as 64 hex digits and a newline, to a file only its user can read (``write_token_file``: mode 0600,
in a directory of mode 0700 owned by the user, written atomically). The autopilot reads it
(``read_token_file``) and presents it in its AUTH record when it connects; the hub then admits that
connection as the one node that may send on the bus. Anyone else attaches read-only.

Default place (``default_token_path(can_port)``): ``$XDG_RUNTIME_DIR/evtol-sitl/can-<port>.token`` (a
per-user directory by definition), or without XDG_RUNTIME_DIR ``<tmp>/evtol-sitl-<uid>/can-<port>.token``.
The token itself is never printed or logged; only the path is.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import stat
import tempfile
from pathlib import Path
from typing import Final

from evtol.runtime import runtime_dir

TOKEN_BYTES: Final = 32


class TokenFileError(OSError):
    """The token file or its directory is missing, unsafe or malformed (the message says which)."""


def default_token_path(can_port: int) -> Path:
    """The token file of the motor bus on ``can_port`` (see the module docstring)."""
    port = int(can_port)
    if not 0 <= port <= 65535:
        raise ValueError(f"CAN port must be in 0..65535, got {can_port!r}")
    return runtime_dir() / f"can-{port}.token"


def new_token() -> bytes:
    """A fresh random commander token (TOKEN_BYTES bytes)."""
    return secrets.token_bytes(TOKEN_BYTES)


def _private_dir(d: Path) -> None:
    """Create ``d`` (mode 0700) or check that the existing one is ours and closed to others."""
    d.mkdir(mode=0o700, parents=True, exist_ok=True)
    st = d.stat()
    if st.st_uid != os.getuid() or st.st_mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise TokenFileError(f"{d} is not a private directory of this user (owner uid {st.st_uid}, "
                             f"mode {stat.S_IMODE(st.st_mode):o}); remove it or pass --can-token-file")


def write_token_file(path: Path, token: bytes) -> None:
    """Write ``token`` (hex) to ``path`` atomically with mode 0600. Raises TokenFileError / OSError."""
    if not 1 <= len(token) <= 64:
        raise ValueError("a commander token has 1..64 bytes")
    path = Path(path)
    _private_dir(path.parent)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(token.hex() + "\n")
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def read_token_file(path: Path) -> bytes:
    """The token in ``path``. Raises TokenFileError if it is missing, readable by others or not a token."""
    path = Path(path)
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
    except FileNotFoundError:
        raise TokenFileError(f"no commander token file {path} (is the plant running on this CAN port?)") from None
    except OSError as exc:
        raise TokenFileError(f"cannot open the commander token file {path}: {exc.strerror}") from None
    with os.fdopen(fd) as f:
        st = os.fstat(f.fileno())
        if st.st_uid != os.getuid() or st.st_mode & (stat.S_IRWXG | stat.S_IRWXO):
            raise TokenFileError(f"commander token file {path} is not private to this user "
                                 f"(mode {stat.S_IMODE(st.st_mode):o}); refusing it")
        text = f.read(200).strip()
    try:
        token = bytes.fromhex(text)
    except ValueError:
        raise TokenFileError(f"commander token file {path} does not hold a hex token") from None
    if not 1 <= len(token) <= 64:
        raise TokenFileError(f"commander token file {path} does not hold a 1..64-byte token")
    return token


def remove_token_file(path: Path, token: bytes) -> bool:
    """Remove ``path`` if it still holds ``token`` (not a newer plant's). Returns True if removed."""
    try:
        if read_token_file(path) != token:
            return False
        os.unlink(path)
    except OSError:
        return False
    return True
